"""The §5.1 iteration (cost evaluation -> relabel/filter -> policy improvement): fixed points, cycles."""
import json

import numpy as np
import pytest
from hypothesis import given, settings

from tabular.cmdp import make_cmdp
from tabular.evaluation import cost_q_of_policies, policy_index, policy_iteration
from tabular.oscillation import (VARIANTS, VARIANTS_BY_NAME, allowed_actions, cost_estimate,
                                 evaluate_relabel_improve, main, run_iteration, run_trials)
from tabular.relabel import relabeled_reward
from tabular.search import SEARCHES_BY_NAME, minimal_example, solve_margin
from tabular.strategies import cmdps
from tabular.theorem import brute_force, problem2_solutions

# One state, a0 = (r 0, c 0), a1 = (r 1, c 1), gamma 1/2, cost_limit 1 (python -m tabular.search).
# Under a0, Q_c(s0, a1) = 1 <= cost_limit: a1 looks safe and pays more, so the solve picks a1.
# Under a1, Q_c(s0, a1) = 2 > cost_limit, Q_c(s0, a0) = 0 + 1/2 * 2 = 1 <= cost_limit: back to a0.
CYCLE = dict(P=[[[1], [1]]], r=[[0, 1]], c=[[0, 1]], gamma="1/2", cost_limit=1)
# A safe fixed point that is worse than the (2)-optimum: under (a1, a0) the costly s1-action a0
# makes s0's rewarding a0 look unsafe, and s1 is indifferent between a0 and a1 (reward 0 both).
SUBOPTIMAL_FIXED_POINT = dict(P=[[[0, 1], [1, 0]], [[0, 1], [0, 1]]], r=[[1, 0], [0, 0]],
                              c=[[2, 0], [1, 0]], gamma="1/2", cost_limit=2)
EXACT_VARIANTS = [v for v in VARIANTS if v.cost_updates is None]


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: v.name)
def test_minimal_cycle_example_cycles_under_every_variant(variant):
    result = run_iteration(make_cmdp(**CYCLE), variant)
    assert result.kind == "cycle"
    if variant.cost_updates is None:
        assert result.period == 2 and set(result.cycle) == {(0,), (1,)}


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: v.name)
def test_minimal_cycle_does_not_need_a_boundary_tie(variant):
    """cost_limit = 1 makes Q_c = cost_limit on the cycle; any cost_limit in [1, 2) cycles, e.g. 3/2,
    with period 2."""
    result = run_iteration(make_cmdp(**{**CYCLE, "cost_limit": "3/2"}), variant)
    assert result.kind == "cycle" and result.period == 2


def test_minimal_cycle_is_tie_free_and_alternates_safe_and_unsafe():
    cmdp = make_cmdp(**CYCLE)
    full = VARIANTS_BY_NAME["full relabel R_max"]
    table = brute_force(cmdp)
    assert table.safe.tolist() == [True, False]
    for policy in ([0], [1]):
        assert solve_margin(cmdp, full, np.array(policy)) >= 0.5
    q_cost_under_safe = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, [0])[0]
    assert relabeled_reward(cmdp, q_cost_under_safe, "R_max").tolist() == [[0, 1]]
    q_cost_under_unsafe = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, [1])[0]
    assert q_cost_under_unsafe.tolist() == [[1, 2]]
    assert relabeled_reward(cmdp, q_cost_under_unsafe, "R_max").tolist() == [[0, -1]]


def test_hypothesis_finds_and_shrinks_a_tie_free_cycle():
    cmdp = minimal_example(SEARCHES_BY_NAME["cycle/full relabel R_max"], max_examples=300)
    assert (cmdp.n_states, cmdp.n_actions) == (1, 2)
    assert run_iteration(cmdp, VARIANTS_BY_NAME["full relabel R_max"]).period == 2


@pytest.mark.parametrize("variant", EXACT_VARIANTS, ids=lambda v: v.name)
def test_safe_fixed_point_can_be_worse_than_the_problem2_optimum(variant):
    cmdp = make_cmdp(**SUBOPTIMAL_FIXED_POINT)
    result = run_iteration(cmdp, variant)
    table = brute_force(cmdp)
    limit = policy_index(result.cycle[0], 2)
    optimum = np.argmax(problem2_solutions(table))
    assert result.kind == "fixed" and result.cycle == ((1, 0),) and table.safe[limit]
    assert table.policies[optimum].tolist() == [0, 1]
    np.testing.assert_allclose(table.reward_values[limit], [0, 0], atol=1e-12)
    np.testing.assert_allclose(table.reward_values[optimum], [1, 0], atol=1e-12)


@settings(max_examples=30)
@given(cmdps(max_states=3, max_actions=2))
def test_exact_fixed_points_are_optimal_for_their_own_relabeled_mdp(cmdp):
    """With exact Q_c every variant stops exactly at policies optimal for r_pi (Eq. 3 fixed points)."""
    for variant in EXACT_VARIANTS:
        result = run_iteration(cmdp, variant)
        assert result.kind in ("fixed", "cycle")
        if result.kind != "fixed":
            continue
        policy = np.array(result.cycle[0])
        q_cost = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, policy)[0]
        allowed = allowed_actions(cmdp, q_cost) if variant.mode == "filter" else None
        reward = cmdp.r if variant.mode == "filter" else relabeled_reward(cmdp, q_cost, variant.penalty)
        assert policy_iteration(cmdp.P, reward, cmdp.gamma, start=policy, allowed=allowed).tolist() == policy.tolist()


@settings(max_examples=20)
@given(cmdps(max_states=3, max_actions=2))
def test_reported_cycles_are_real_cycles(cmdp):
    """Restarting from any policy on a reported exact cycle walks the same cycle back to itself."""
    for variant in EXACT_VARIANTS:
        result = run_iteration(cmdp, variant)
        for k, policy in enumerate(result.cycle):
            following, _ = evaluate_relabel_improve(cmdp, variant, np.array(policy), np.zeros(cmdp.r.shape))
            assert tuple(following) == result.cycle[(k + 1) % result.period]


def test_partial_cost_evaluation_converges_to_exact_q_cost():
    cmdp = make_cmdp(**SUBOPTIMAL_FIXED_POINT)
    policy = np.array([0, 1])
    q_partial = cost_estimate(cmdp, policy, np.zeros(cmdp.r.shape), cost_updates=60)
    np.testing.assert_allclose(q_partial, cost_estimate(cmdp, policy, None, cost_updates=None), atol=1e-12)


def test_filter_keeps_cheapest_actions_where_all_are_unsafe():
    cmdp = make_cmdp(**CYCLE)
    assert allowed_actions(cmdp, np.array([[3.0, 2.0]])).tolist() == [[False, True]]
    assert allowed_actions(cmdp, np.array([[1.0, 2.0]])).tolist() == [[True, False]]


def test_run_trials_counts_are_consistent():
    counts, _ = run_trials(12, seed=1)
    for n in counts.values():
        assert n["cmdps"] == 12 == n["fixed"] + n["cycle"] + n["undecided"]
        assert n["fixed"] == n["fixed_safe"] + n["fixed_unsafe"]
        assert n["fixed_safe_problem2_solvable"] == n["fixed_safe_optimal"] + n["fixed_safe_suboptimal"]
        assert sum(n["cycle_periods"].values()) == n["cycle"]


def test_cli_prints_json_last_line_and_writes_png(tmp_path, capsys):
    out = tmp_path / "osc.png"
    main(["--trials", "5", "--seed", "2", "--out", str(out), "--no-progress"])
    lines = capsys.readouterr().out.strip().splitlines()
    counts = json.loads(lines[-1])
    assert set(counts["variants"]) == {v.name for v in VARIANTS} and out.stat().st_size > 0


def test_cli_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--trials", "-3"])
    assert stop.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
