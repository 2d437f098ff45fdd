"""The small-step CARL iteration (tabular.incremental): its large-step limit, its critics, its
certificate and the minimal CMDPs on which it does not converge (python -m tabular.search)."""
import json

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

import tabular.oscillation
import tabular.relabel
import tabular.theorem
from tabular import incremental
from tabular.cmdp import make_cmdp
from tabular.evaluation import cost_q_of_policies
from tabular.incremental import (CMDPBatch, IterationState, StepSizes, certify, exact_q, greedy_policy,
                                 incremental_step, large_step_check, main, one_hot,
                                 relabeled_rewards, run_cmdp, start_state, trajectory)
from tabular.oscillation import VARIANTS_BY_NAME, evaluate_relabel_improve, run_iteration
from tabular.relabel import relabeled_reward
from tabular.strategies import cmdps

from conftest import assert_held_often

# Minimal CMDPs on which the small-step iteration does not converge (python -m tabular.search
# --only "incremental/..."): one state, two self-loops.
# At a_c = a_r = a_pi = 0.1 and at a_c = 1, exact Q_r, a_pi = 0.03: tabular.oscillation's minimal
# cycle. Q_c^{a0}(a1) = cost_limit exactly, so pi(a1) decays towards 0 until Q_c(a1) is within tol
# of the threshold; then a1 looks safe again and pi takes one step back towards it.
EQUAL_STEPS = dict(P=[[[1], [1]]], r=[[0, 1]], c=[[0, 1]], gamma="1/2", cost_limit=1)
FAST_CRITICS = dict(P=[[[1], [1]]], r=[[1, 0]], c=[[1, 0]], gamma="1/2", cost_limit=1)
# With pi(a0) = p: Q_c(a0) = 1 + 3p <= 2 iff p <= 1/3, so the relabel switches inside the simplex.
# At a_c = a_r = a_pi = 0.1 the lagging critics make pi swing by 0.76 (a limit cycle of period 43).
LARGE_CYCLE = dict(P=[[[1], [1]]], r=[[1, 0]], c=[[1, 0]], gamma="3/4", cost_limit=2)
# tabular.oscillation's minimal cycle with a tie-free cost_limit; the phase-plot example.
TIE_FREE_CYCLE = dict(P=[[[1], [1]]], r=[[0, 1]], c=[[0, 1]], gamma="1/2", cost_limit="3/2")
EQUAL = StepSizes(0.1, 0.1, 0.1)
FAST = StepSizes(1.0, None, 0.03)


def single(cmdp):
    return CMDPBatch.stack([cmdp])


def deterministic_state(cmdp, policy, q_cost):
    batch = single(cmdp)
    return batch, IterationState(one_hot(np.asarray(policy)[None], cmdp.n_actions), q_cost[None].copy(),
                                 np.zeros((1,) + cmdp.r.shape))


# ---------------------------------------------------------------- the large-step limit

@settings(max_examples=40)
@given(cmdps(max_states=3, max_actions=3), st.data())
def test_unit_steps_with_exact_reward_critic_are_the_discrete_map(cmdp, data):
    """a_c = a_pi = 1 (exact Q_r) is oscillation's M=1 K=1 step; a_c = exact is its K=1 step."""
    policy = np.array(data.draw(st.lists(st.integers(0, cmdp.n_actions - 1), min_size=cmdp.n_states,
                                         max_size=cmdp.n_states)))
    q_cost = data.draw(st.sampled_from([np.zeros(cmdp.r.shape), cmdp.c * 3.0, np.full(cmdp.r.shape, 1.5)]))
    for name, steps in incremental.LARGE_STEP_LIMITS:
        batch, state = deterministic_state(cmdp, policy, q_cost)
        following, _ = incremental_step(batch, steps, state)
        discrete_policy, discrete_q_cost = evaluate_relabel_improve(cmdp, VARIANTS_BY_NAME[name], policy, q_cost)
        assert following.policy[0].tolist() == one_hot(discrete_policy, cmdp.n_actions).tolist()
        np.testing.assert_allclose(following.q_cost[0], discrete_q_cost, rtol=0, atol=1e-12)


@pytest.mark.parametrize("example, periods", [(EQUAL_STEPS, (30, 2)), (TIE_FREE_CYCLE, (2, 2))])
def test_large_step_limit_reproduces_the_discrete_cycles(example, periods):
    cmdp = make_cmdp(**example)
    for (name, steps), period in zip(incremental.LARGE_STEP_LIMITS, periods):
        result = run_cmdp(cmdp, steps, iterations=500)
        assert result.kind[0] == "cycle" and result.period[0] == period
        assert run_iteration(cmdp, VARIANTS_BY_NAME[name]).period == period


def test_large_step_check_agrees_with_the_discrete_map():
    compared = []

    @settings(max_examples=8)
    @given(st.lists(cmdps(max_states=3, max_actions=2), min_size=3, max_size=3))
    def check(cmdp_list):
        for counts in large_step_check(cmdp_list, iterations=500).values():
            assert counts["agree"] == counts["compared"]
            compared.append(counts["compared"] > 0)

    check()
    assert_held_often(compared, 0.5, "a run compared with the discrete map")


# ---------------------------------------------------------------- critics and relabel

def random_policy(cmdp, rng):
    weights = rng.random(cmdp.r.shape) + 0.05
    return (weights / weights.sum(axis=1, keepdims=True))[None]


def reference_q(cmdp, policy, table):
    """Q^pi by plain value iteration on one CMDP (independent of exact_q)."""
    q = np.zeros(cmdp.r.shape)
    for _ in range(2000):
        q = table + cmdp.gamma * cmdp.P @ (policy[0] * q).sum(axis=1)
    return q


@settings(max_examples=25)
@given(cmdps(max_states=3, max_actions=3), st.integers(0, 2 ** 16))
def test_exact_q_of_a_stochastic_policy_matches_value_iteration(cmdp, seed):
    policy = random_policy(cmdp, np.random.default_rng(seed))
    np.testing.assert_allclose(exact_q(single(cmdp), policy, cmdp.c[None])[0],
                               reference_q(cmdp, policy, cmdp.c), atol=1e-8)


@settings(max_examples=20)
@given(cmdps(max_states=3, max_actions=3), st.integers(0, 2 ** 16))
def test_cost_critic_tracks_the_exact_q_cost_when_the_policy_moves_slowly(cmdp, seed):
    """a_pi -> 0: with a_pi = 0 the FQE steps converge to Q_c^pi; with a small a_pi the tracking
    error stays below drift / contraction = 2 gamma a_pi |Q_c| / (a_c (1 - gamma)^2)."""
    batch, a_c = single(cmdp), 0.5
    policy = random_policy(cmdp, np.random.default_rng(seed))
    state = IterationState(policy.copy(), np.zeros_like(policy), np.zeros_like(policy))
    for _ in range(600):
        state, _ = incremental_step(batch, StepSizes(a_c, None, 0.0), state)
    np.testing.assert_allclose(state.q_cost[0], reference_q(cmdp, policy, cmdp.c), atol=1e-8)
    a_pi, worst = 1e-4, 0.0
    state = IterationState(policy.copy(), exact_q(batch, policy, batch.c), np.zeros_like(policy))
    for _ in range(300):
        state, _ = incremental_step(batch, StepSizes(a_c, None, a_pi), state)
        worst = max(worst, np.abs(state.q_cost - exact_q(batch, state.policy, batch.c)).max())
    scale = max(1.0, cmdp.c.max() / (1 - cmdp.gamma))
    assert worst <= 2 * cmdp.gamma * a_pi * scale / (a_c * (1 - cmdp.gamma) ** 2) + 1e-12


def test_the_relabel_is_the_one_of_tabular_relabel():
    assert incremental.relabel is tabular.relabel.relabel
    assert tabular.theorem.relabel is tabular.relabel.relabel
    assert tabular.oscillation.relabeled_reward is tabular.relabel.relabeled_reward


@given(st.lists(cmdps(max_states=3, max_actions=3), min_size=1, max_size=4), st.integers(0, 2 ** 16))
def test_batched_relabel_equals_the_relabel_of_each_cmdp(cmdp_list, seed):
    batch, rng = CMDPBatch.stack(cmdp_list), np.random.default_rng(seed)
    q_cost = rng.integers(0, 5, size=batch.r.shape) / 2.0
    batched = relabeled_rewards(batch, q_cost)
    for i, cmdp in enumerate(cmdp_list):
        S, A = cmdp.r.shape
        assert batched[i, :S, :A].tolist() == relabeled_reward(cmdp, q_cost[i, :S, :A], "R_max").tolist()


def test_greedy_keeps_the_most_probable_action_on_ties():
    q = np.array([[[1.0, 1.0, 0.0], [0.0, 2.0, 2.0]]])
    valid = np.ones(q.shape, bool)
    policy = np.array([[[0.2, 0.8, 0.0], [0.5, 0.2, 0.3]]])
    assert greedy_policy(q, valid, policy).argmax(axis=-1).tolist() == [[1, 2]]
    assert greedy_policy(q, valid, np.zeros(q.shape)).argmax(axis=-1).tolist() == [[0, 1]]


def test_padding_does_not_change_a_cmdp():
    """Stacked with larger CMDPs (padded states and actions), a CMDP keeps its exact Q."""
    small, three_states = make_cmdp(**TIE_FREE_CYCLE), make_cmdp(
        P=[[[1, 0, 0]] * 3, [[0, 1, 0]] * 3, [[0, 0, 1]] * 3], r=[[0] * 3] * 3, c=[[1] * 3] * 3,
        gamma="1/2", cost_limit=1)
    policy = np.array([[[0.3, 0.7]]])
    alone = exact_q(single(small), policy, small.c[None])[0]
    batch = CMDPBatch.stack([small, three_states])
    padded = np.zeros(batch.r.shape)
    padded[:, :, 0] = 1.0
    padded[0, 0, :2] = policy[0, 0]
    np.testing.assert_allclose(exact_q(batch, padded, batch.c)[0, :1, :2], alone, atol=1e-12)
    assert batch.valid[0].tolist() == [[True, True, False], [True, False, False], [True, False, False]]


# ---------------------------------------------------------------- certificate and classification

def test_certified_runs_keep_their_relabel_and_greedy_policy():
    """After the certificate holds, the relabel mask and the greedy policy never change again."""
    certified_runs = []

    @settings(max_examples=15)
    @given(cmdps(max_states=3, max_actions=2), st.sampled_from([EQUAL, FAST, StepSizes(0.3, 0.3, 0.3)]))
    def check(cmdp, steps):
        batch = single(cmdp)
        state = start_state(batch, [cmdp])
        for t in range(1500):
            state, _ = incremental_step(batch, steps, state)
            if t % 100 == 99 and certify(batch, state)[0][0]:
                break
        certified, limit = certify(batch, state)
        certified_runs.append(bool(certified[0]))
        if not certified[0]:
            return
        limit_q_cost = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, limit[0].argmax(axis=-1))[0]
        distance = np.abs(state.q_cost[0] - limit_q_cost).max()
        _, first_mode = incremental_step(batch, steps, state)
        for _ in range(400):
            state, mode = incremental_step(batch, steps, state)
            assert np.array_equal(mode.greedy, limit)
            assert np.array_equal(mode.within_limit, first_mode.within_limit)
        assert certify(batch, state)[0][0]
        assert np.abs(state.q_cost[0] - limit_q_cost).max() <= distance + 1e-12

    check()
    assert_held_often(certified_runs, 0.3, "a certified run")


def test_reported_limit_cycles_return_and_limits_are_fixed_points():
    """A reported cycle comes back to its state after one period; a converged or settled run ends
    at a fixed point of the exact map."""
    cycles, fixed = [], []

    @settings(max_examples=12)
    @given(cmdps(max_states=2, max_actions=2))
    @example(make_cmdp(**EQUAL_STEPS))
    @example(make_cmdp(**LARGE_CYCLE))
    @example(make_cmdp(**FAST_CRITICS))
    def check(cmdp):
        batch = single(cmdp)
        for steps in (EQUAL, FAST):
            result = run_cmdp(cmdp, steps, iterations=1000, max_period=100)
            kind = result.kind[0]
            if kind == "cycle":
                period = int(result.period[0])
                states = trajectory(cmdp, steps, 1000 + 200 + 2 * period)
                np.testing.assert_allclose(states[-1].flat(), states[-1 - period].flat(), atol=1e-8)
            if kind in ("converged", "settled"):
                limit = one_hot(result.limit[:, :cmdp.n_states], cmdp.n_actions)
                assert incremental.exact_fixed_point(batch, limit)[0][0]
            cycles.append(kind == "cycle")
            fixed.append(kind in ("converged", "settled"))

    check()
    assert any(cycles), "no run reported a cycle (the examples above do): the cycle check never ran"
    assert_held_often(fixed, 0.3, "a converged or settled run")


def test_minimal_examples_do_not_converge_at_small_steps():
    """The search results: no convergence at these fixed small step sizes, in a one-state CMDP."""
    assert run_cmdp(make_cmdp(**EQUAL_STEPS), EQUAL).kind[0] in ("cycle", "oscillating")
    assert run_cmdp(make_cmdp(**FAST_CRITICS), FAST).kind[0] in ("cycle", "oscillating")
    large = run_cmdp(make_cmdp(**LARGE_CYCLE), EQUAL)
    assert large.kind[0] == "cycle" and large.amplitude[0] >= 0.25


def test_cycle_shrinks_with_fast_critics_but_not_at_equal_rates():
    """Tie-free one-state cycle: with fast critics pi chatters by about a_pi around the boundary
    policy pi(a1) = 1/2 (where Q_c(a1) = cost_limit); with a_c = a_r = a_pi the swing stays large."""
    cmdp = make_cmdp(**TIE_FREE_CYCLE)
    for a_pi in (0.1, 0.03):
        fast = run_cmdp(cmdp, StepSizes(1.0, None, a_pi), iterations=1000)
        equal = run_cmdp(cmdp, StepSizes(a_pi, a_pi, a_pi), iterations=1000)
        assert fast.kind[0] == equal.kind[0] == "cycle"
        assert fast.amplitude[0] <= 1.5 * a_pi and abs(fast.mean_policy[0, 0, 1] - 0.5) <= a_pi
        assert equal.amplitude[0] >= 0.5


def test_unconstrained_runs_converge():
    """Control: without the relabel (cost_limit = inf) every setting converges."""
    cmdp = make_cmdp(**LARGE_CYCLE).with_cost_limit(np.inf)
    for steps in (EQUAL, FAST, StepSizes(0.03, 0.03, 0.03)):
        assert run_cmdp(cmdp, steps, iterations=1000).kind[0] == "converged"


# ---------------------------------------------------------------- command line

def test_cli_prints_summary_json_and_writes_png(tmp_path, capsys):
    out = tmp_path / "incremental.png"
    main(["--trials", "60", "--seed", "1", "--rest", "2", "--iterations", "500", "--steps", "1,0.3",
          "--out", str(out), "--no-progress"])
    lines = capsys.readouterr().out.strip().splitlines()
    report = json.loads(lines[-1])
    assert out.stat().st_size > 0 and "wall time" in lines[0]
    assert len(report["settings"]) == 8 and report["selected"]["rest"] == 2
    for groups in report["settings"].values():
        for counts in groups.values():
            kinds = ("converged", "settled", "undecided", "cycle", "oscillating")
            assert sum(counts[k] for k in kinds) == counts["runs"]
    for counts in report["large_step_limit"].values():
        assert counts["agree"] == counts["compared"]


@pytest.mark.parametrize("args", [["--steps", "0,1"], ["--steps", "x"], ["--iterations", "10"], ["--rest", "-1"]])
def test_cli_rejects_bad_arguments_with_one_line(args, capsys):
    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
