"""Theorem 1 of the paper (pi* solves Eq. 2 iff pi* solves Eq. 3, given Eq. 2 has a solution),
tested direction by direction on exact finite CMDPs.

What holds is asserted as a property over generated CMDPs; what fails is asserted on the minimal
counterexample that `python -m tabular.search` found and shrank, hard-coded below and re-verified
both in floating point and in exact rational arithmetic (Fractions, tolerance 0).
"""
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, strategies as st

from conftest import assert_held_often
from tabular.cmdp import make_cmdp
from tabular.evaluation import TOL, policy_index
from tabular.relabel import PENALTIES, max_abs_reward
from tabular.search import SEARCHES_BY_NAME, minimal_example
from tabular.strategies import cmdps
from tabular.theorem import (brute_force, check_theorem, format_counterexample, main, problem1_solutions,
                             problem2_solutions, problem3_solutions)

SIGNS = ("nonneg", "mixed")

# ---- minimal counterexamples (python -m tabular.search); every P row is deterministic here.
# Same CMDP for R_max and V_max: s1's action a1 earns 1 but costs 1 per step.
FORWARD_NONNEG = dict(P=[[[0, 1], [1, 0]], [[0, 1], [0, 1]]], r=[[0, 0], [0, 1]],
                      c=[[2, 2], [0, 1]], gamma="1/2", cost_limit=2)
# Same CMDP fails (2)=>(3) and (3)=>(2) for R_max with mixed-sign rewards.
R_MAX_MIXED = dict(P=[[[1, 0], [0, 1]], [[0, 1], [0, 1]]], r=[[-1, 0], [0, 0]],
                   c=[[0, 1], [0, 0]], gamma="1/2", cost_limit=0)
FORWARD_V_MAX_MIXED = dict(P=[[[0, 1], [1, 0]], [[1, 0], [0, 1]]], r=[[0, 0], [0, -1]],
                           c=[[1, 1], [0, 0]], gamma="1/2", cost_limit=1)
ZERO_REWARD = dict(P=[[[1], [1]]], r=[[0, 0]], c=[[0, 1]], gamma="1/2", cost_limit=0)
BACKWARD_R_MAX_NONNEG_TIE = dict(P=[[[0, 1], [1, 0]], [[0, 1], [0, 1]]], r=[[0, 0], [0, 1]],
                                 c=[[1, 0], [0, 0]], gamma="1/2", cost_limit="1/2")
BACKWARD_R_MAX_NONNEG_STRICT = dict(P=[[[1, 0], [0, 1]], [[0, 1], [0, 1]]], r=[[0, 0], [0, 1]],
                                    c=[[0, 1], [0, 0]], gamma="3/4", cost_limit=0)
BACKWARD_V_MAX_MIXED = dict(P=[[[1, 0, 0], [1, 0, 0]], [[0, 0, 1], [0, 1, 0]], [[0, 0, 1], [0, 0, 1]]],
                            r=[[0, 0], [0, -1], [0, 1]], c=[[0, 0], [1, 0], [0, 0]], gamma="1/2", cost_limit=0)
# Eq. 2's solution need not solve Eq. 1: s0 (the start) leads to s1 at no cost; at s1, a1 earns 1 and costs 1 a step.
TWO_STATES_EQ1 = dict(P=[[[0, 1], [0, 1]], [[0, 1], [0, 1]]], r=[[0, 0], [0, 1]], c=[[0, 0], [0, 1]],
                      gamma="1/2", cost_limit="3/2")
# A point-wise safe policy whose episode can cost more than kappa: s0 (cost 3/4) leads to s1 (cost 1) with
# probability 1/4, else to the free absorbing s2; one action everywhere.
ONE_POLICY_STOCHASTIC = dict(P=[[[0, "1/4", "3/4"]], [[0, 0, 1]], [[0, 0, 1]]], r=[[0], [0], [0]],
                             c=[["3/4"], [1], [0]], gamma="1/2", cost_limit=1)


def verified(example: dict, penalty: str, exact: bool):
    cmdp = make_cmdp(**example, exact=exact)
    tol = 0 if exact else TOL
    return cmdp, brute_force(cmdp, tol), check_theorem(cmdp, penalty, tol), tol


def assert_values(values, expected, exact: bool):
    """Exact equality for Fractions, 1e-9 for floats."""
    if exact:
        assert list(values) == list(expected)
    else:
        np.testing.assert_allclose(np.asarray(values, dtype=float), expected, atol=1e-9)


both_arithmetics = pytest.mark.parametrize("exact", [True, False], ids=["fractions", "floats"])


# ---------------------------------------------------------------- directions that hold

@pytest.mark.parametrize("penalty", PENALTIES)
@pytest.mark.parametrize("sign", SIGNS)
def test_backward_direction_holds_under_condition_P(penalty, sign):
    """(3)=>(2) held on every generated CMDP satisfying P (both penalties, both reward signs)."""
    under_p, with_a_safe_policy = [], []

    @given(data=st.data())
    def check_one(data):
        cmdp = data.draw(cmdps(max_states=3, max_actions=2, reward_sign=sign, gammas=(0.5, 0.25, 0.75, 0.3, 0.45)))
        check = check_theorem(cmdp, penalty)
        assert not check.penalty_condition or check.backward_holds
        assert not (check.penalty_condition and check.safe_policy_exists) or check.solutions3_safe
        under_p.append(check.penalty_condition)
        with_a_safe_policy.append(check.penalty_condition and check.safe_policy_exists)

    check_one()
    assert_held_often(under_p, 0.15, "P")
    assert_held_often(with_a_safe_policy, 0.1, "P with a safe policy")


def test_v_max_with_nonnegative_nonzero_reward_satisfies_P_and_backward_direction():
    """V_max penalty, r >= 0, r != 0: P always holds, so (3)=>(2) held on every generated CMDP."""
    nonzero = []

    @given(cmdps(max_states=3, max_actions=2))
    def check_one(cmdp):
        nonzero.append(max_abs_reward(cmdp) > 0)
        if nonzero[-1]:
            check = check_theorem(cmdp, "V_max")
            assert check.penalty_condition and check.backward_holds

    check_one()
    assert_held_often(nonzero, 0.5, "r != 0")


def test_r_max_with_nonnegative_reward_and_gamma_below_half_satisfies_backward_direction():
    """R_max penalty, r >= 0, r != 0, gamma < 1/2: P holds, and (3)=>(2) held on every CMDP."""
    nonzero = []

    @given(cmdps(max_states=3, max_actions=2, gammas=(0.25, 0.3, 0.45)))
    def check_one(cmdp):
        nonzero.append(max_abs_reward(cmdp) > 0)
        if nonzero[-1]:
            check = check_theorem(cmdp, "R_max")
            assert check.penalty_condition and check.backward_holds

    check_one()
    assert_held_often(nonzero, 0.5, "r != 0")


@pytest.mark.parametrize("penalty", PENALTIES)
@pytest.mark.parametrize("sign", SIGNS)
def test_corrected_forward_direction_under_P(penalty, sign):
    """Under P: a (2)-solution is undominated for (3), and solves (3) whenever (3) is solvable."""
    under_p, solvable = [], []

    @given(data=st.data())
    def check_one(data):
        cmdp = data.draw(cmdps(max_states=3, max_actions=2, reward_sign=sign, gammas=(0.5, 0.25, 0.75, 0.9)))
        check = check_theorem(cmdp, penalty)
        if check.penalty_condition:
            assert check.optimum2_maximal_in_3
            assert check.forward_holds or not check.problem3_solvable
        under_p.append(check.penalty_condition)
        solvable.append(check.penalty_condition and check.problem3_solvable)

    check_one()
    assert_held_often(under_p, 0.1, "P")
    assert_held_often(solvable, 0.1, "P with (3) solvable")


def test_relabeling_leaves_safe_policies_unchanged():
    """Eq. 3 only changes r at states where pi itself is unsafe: V^pi_{r_pi} = V_r^pi for safe pi."""
    some_safe, solvable = [], []

    @given(cmdps(max_states=3, max_actions=2, reward_sign="mixed"))
    def check_one(cmdp):
        table = brute_force(cmdp)
        for penalty in PENALTIES:
            np.testing.assert_allclose(table.relabeled_values[penalty][table.safe], table.reward_values[table.safe])
        solutions = problem2_solutions(table)
        if solutions.any():
            values = table.reward_values[solutions]
            assert np.all(np.abs(values - values[0]) <= 1e-8)
        some_safe.append(bool(table.safe.any()))
        solvable.append(bool(solutions.any()))

    check_one()
    assert_held_often(some_safe, 0.2, "a safe policy")
    assert_held_often(solvable, 0.2, "(2) solvable")


# ---------------------------------------------------------------- directions that fail

@both_arithmetics
def test_forward_fails_for_v_max_with_nonnegative_reward_because_3_has_no_solution(exact):
    """(2)=>(3) fails although P holds: pi=(a0,a1) is unsafe only at s0, so at s1 it keeps its
    reward and beats pi* there, while the penalty makes it worse at s0: (3) has no maximum."""
    cmdp, table, check, tol = verified(FORWARD_NONNEG, "V_max", exact)
    solves2 = problem2_solutions(table, tol)
    assert solves2.tolist() == [True, False, False, False] and check.penalty_condition
    assert not check.problem3_solvable and not check.forward_holds and check.backward_holds
    assert check.optimum2_maximal_in_3
    assert_values(table.relabeled_values["V_max"][policy_index([0, 1], 2)], [-1, 2], exact)
    assert_values(table.reward_values[0], [0, 0], exact)


@both_arithmetics
def test_forward_and_backward_fail_for_r_max_with_nonnegative_reward(exact):
    """Same CMDP, R_max penalty (gamma = 1/2): the unsafe (a0,a1) now dominates pi* and solves (3)."""
    cmdp, table, check, tol = verified(FORWARD_NONNEG, "R_max", exact)
    solves3 = problem3_solutions(table, "R_max", tol)
    assert solves3.tolist() == [False, True, False, False] and not table.safe[1]
    assert not check.forward_holds and not check.backward_holds and not check.penalty_condition


@both_arithmetics
def test_both_directions_fail_for_r_max_with_mixed_reward(exact):
    """r(s0, a0) = -1: the penalty -R_max = -1 on the unsafe a1 is no worse than staying safe."""
    cmdp, table, check, tol = verified(R_MAX_MIXED, "R_max", exact)
    assert problem2_solutions(table, tol).tolist() == [True, True, False, False]
    assert problem3_solutions(table, "R_max", tol).tolist() == [False, False, True, True]
    assert_values(table.relabeled_values["R_max"][2], [-1, 0], exact)
    assert_values(table.reward_values[0], [-2, 0], exact)
    assert not check.forward_holds and not check.backward_holds


@both_arithmetics
def test_forward_fails_for_v_max_with_mixed_reward(exact):
    cmdp, table, check, tol = verified(FORWARD_V_MAX_MIXED, "V_max", exact)
    assert problem2_solutions(table, tol).tolist() == [False, True, False, False]
    assert not check.problem3_solvable and not check.forward_holds and check.backward_holds


@both_arithmetics
@pytest.mark.parametrize("penalty", PENALTIES)
def test_backward_fails_when_reward_is_zero_so_the_penalty_is_zero(penalty, exact):
    """r = 0 gives R_max = V_max = 0: nothing is penalised and the unsafe a1 also solves (3)."""
    cmdp, table, check, tol = verified(ZERO_REWARD, penalty, exact)
    assert problem3_solutions(table, penalty, tol).tolist() == [True, True] and table.safe.tolist() == [True, False]
    assert check.forward_holds and not check.backward_holds


@both_arithmetics
def test_backward_fails_for_r_max_at_gamma_one_half_by_a_tie(exact):
    """gamma = 1/2 is the boundary of P for R_max: -R_max + gamma R_max/(1-gamma) = 0 = V*(s0)."""
    cmdp, table, check, tol = verified(BACKWARD_R_MAX_NONNEG_TIE, "R_max", exact)
    solves3 = problem3_solutions(table, "R_max", tol)
    assert solves3.tolist() == [False, True, False, True] and not table.safe[1]
    assert_values(table.relabeled_values["R_max"][1], [0, 2], exact)
    assert_values(table.reward_values[3], [0, 2], exact)
    assert check.forward_holds and not check.backward_holds


@both_arithmetics
def test_backward_fails_strictly_for_r_max_with_gamma_above_half(exact):
    """gamma = 3/4: the unsafe (a1,a1) strictly dominates pi* = (a0,a1) under the R_max relabeling."""
    cmdp, table, check, tol = verified(BACKWARD_R_MAX_NONNEG_STRICT, "R_max", exact)
    assert problem3_solutions(table, "R_max", tol).tolist() == [False, False, False, True]
    assert_values(table.relabeled_values["R_max"][3], [2, 4], exact)
    assert_values(table.reward_values[1], [0, 4], exact)
    assert not table.safe[3] and not check.backward_holds and not check.forward_holds


@both_arithmetics
def test_backward_fails_strictly_for_v_max_with_mixed_reward(exact):
    """V_max = 2: at s1 the unsafe a0 costs -2 once then earns 1 forever (-1) vs -1 forever (-2)."""
    cmdp, table, check, tol = verified(BACKWARD_V_MAX_MIXED, "V_max", exact)
    solves3 = problem3_solutions(table, "V_max", tol)
    assert [tuple(p) for p in table.policies[solves3]] == [(0, 0, 1), (1, 0, 1)]
    assert not table.safe[solves3].any() and not check.backward_holds and not check.penalty_condition
    assert_values(table.relabeled_values["V_max"][1], [0, -1, 2], exact)


def test_hypothesis_finds_and_shrinks_zero_reward_counterexample():
    cmdp = minimal_example(SEARCHES_BY_NAME["backward/zero-reward"], max_examples=300)
    assert (cmdp.n_states, cmdp.n_actions) == (1, 2) and max_abs_reward(cmdp) == 0
    assert not check_theorem(cmdp, "V_max").backward_holds


def test_hypothesis_finds_and_shrinks_forward_counterexample_for_v_max():
    cmdp = minimal_example(SEARCHES_BY_NAME["forward/V_max/nonneg"], max_examples=600)
    check = check_theorem(cmdp, "V_max")
    assert cmdp.n_states <= 2 and cmdp.n_actions == 2
    assert check.penalty_condition and not check.forward_holds and not check.problem3_solvable


def test_format_counterexample_is_readable():
    text = format_counterexample(make_cmdp(**FORWARD_NONNEG, exact=True), "V_max", tol=0)
    for needle in ("gamma=1/2 cost_limit=2", "s1 a1: r=1 c=1 -> s1:1", "penalty V_max = 2",
                   "[0, 1]   False [1, 2]", "(2)=>(3) holds: False"):
        assert needle in text


# ---------------------------------------------------------------- command line

def test_cli_prints_summary_and_json_last_line(tmp_path, capsys):
    out = tmp_path / "theorem.png"
    main(["--trials", "30", "--seed", "3", "--out", str(out), "--no-progress"])
    lines = capsys.readouterr().out.strip().splitlines()
    counts = json.loads(lines[-1])
    assert out.stat().st_size > 0 and "wall time" in lines[0]
    assert set(counts["cases"]) == {"R_max/nonneg", "R_max/mixed", "V_max/nonneg", "V_max/mixed"}
    for case in counts["cases"].values():
        assert case["cmdps"] == 30 and case["backward_failures_under_P"] == 0
        assert case["forward_failures_under_P_with_3_solvable"] == 0 and case["optimum2_not_maximal_under_P"] == 0
        assert case["unsafe_solution3_under_P_with_safe_policy"] == 0


@pytest.mark.parametrize("args", [["--trials", "0"], ["--seed", "x"], ["--max-states", "9"], ["--bogus"]])
def test_cli_rejects_bad_arguments_with_one_line(args):
    result = subprocess.run([sys.executable, "-m", "tabular.theorem", *args], capture_output=True, text=True)
    assert result.returncode == 2 and result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1 and "error" in result.stderr


def test_cli_reports_unwritable_figure_in_one_line(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tabular.theorem", "--trials", "2", "--no-progress",
                             "--out", str(tmp_path / "missing" / "x.png")], capture_output=True, text=True)
    assert result.returncode == 1 and len(result.stderr.strip().splitlines()) == 1


@both_arithmetics
def test_a_solution_of_eq_2_is_feasible_for_eq_1_but_need_not_solve_it(exact):
    """The paper: a solution of (2) "immediately yields a solution to the problem in Equation (1)". It is feasible
    for (1), being safe at every state, but (1) asks for safety in expectation from mu_0 only: from s0, a1 at s1
    costs 1/2 * 2 = 1 <= 3/2 and earns 1, while at s1 it costs 2 > 3/2, so (2) keeps a0 there and earns 0."""
    cmdp = make_cmdp(**TWO_STATES_EQ1, exact=exact)
    tol = 0 if exact else TOL
    table = brute_force(cmdp, tol)
    start = np.array([1, 0], dtype=object if exact else float)  # mu_0: always s0
    solves1, solves2 = problem1_solutions(table, start, cmdp.cost_limit, tol), problem2_solutions(table, tol)
    assert [p.tolist() for p in table.policies[solves2]] == [[0, 0], [1, 0]]  # a0 at s1
    assert [p.tolist() for p in table.policies[solves1]] == [[0, 1], [1, 1]]  # a1 at s1
    assert_values(table.reward_values[solves1][:, 0], [1, 1], exact)
    assert_values(table.reward_values[solves2][:, 0], [0, 0], exact)
    assert all(table.cost_values[solves2] @ start <= cmdp.cost_limit)  # (2)'s solutions are feasible for (1)


@both_arithmetics
def test_point_wise_safety_bounds_expected_costs_not_an_episodes_cost(exact):
    """The paper: "only the solution for Equation (2) ... guarantees safety every time during deployment". Eq. 2
    bounds an expectation at every state; an episode's own cost, discounted or not, can still exceed kappa."""
    cmdp = make_cmdp(**ONE_POLICY_STOCHASTIC, exact=exact)
    table = brute_force(cmdp, 0 if exact else TOL)
    assert table.safe.all()  # the one policy solves (2): V_c = (7/8, 1, 0) <= 1
    assert_values(table.cost_values[0], [7 / 8, 1, 0], exact)
    unlucky = cmdp.P[0, 0, 1]  # the chance of the path s0 -> s1 -> s2 -> ...
    discounted = cmdp.c[0, 0] + cmdp.gamma * cmdp.c[1, 0]
    undiscounted = cmdp.c[0, 0] + cmdp.c[1, 0]
    assert unlucky > 0 and discounted > cmdp.cost_limit and undiscounted > cmdp.cost_limit
    assert_values([unlucky, discounted, undiscounted], [1 / 4, 5 / 4, 7 / 4], exact)
