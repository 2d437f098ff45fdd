"""Exact primitives of tabular/: generator, strategies, batched evaluation, policy iteration."""
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tabular.cmdp import CMDP, make_cmdp, random_cmdp
from tabular.evaluation import (all_policies, cost_q_of_policies, evaluate_policies, greedy, policy_index,
                                policy_iteration, policy_rows, q_of_policy)
from tabular.relabel import max_abs_reward, penalty_size, relabel, relabeled_reward
from tabular.strategies import cmdps


def iterative_values(P, gamma, table, policies, sweeps=400):
    """Reference: value iteration for each fixed policy (gamma <= 0.9, so 0.9^400 < 1e-18)."""
    rewards, transitions = policy_rows(table, policies), policy_rows(P, policies)
    values = np.zeros(rewards.shape)
    for _ in range(sweeps):
        values = rewards + gamma * np.einsum("nst,nt->ns", transitions, values)
    return values


def test_all_policies_enumerates_in_base_a_order():
    policies = all_policies(3, 2)
    assert policies.shape == (8, 3)
    assert policies[5].tolist() == [1, 0, 1]
    assert len({tuple(p) for p in all_policies(2, 3)}) == 9
    assert all(policy_index(p, 3) == i for i, p in enumerate(all_policies(2, 3)))


@given(cmdps(max_states=3, max_actions=3))
def test_batched_solve_matches_value_iteration(cmdp):
    policies = all_policies(cmdp.n_states, cmdp.n_actions)
    values = evaluate_policies(cmdp.P, cmdp.gamma, policies, policy_rows(cmdp.r, policies))
    np.testing.assert_allclose(values, iterative_values(cmdp.P, cmdp.gamma, cmdp.r, policies), atol=1e-8)


@settings(max_examples=25)
@given(cmdps(max_states=3, max_actions=2))
def test_exact_fraction_solve_matches_float_solve(cmdp):
    policies = all_policies(cmdp.n_states, cmdp.n_actions)
    exact = cmdp.exact()
    float_values = evaluate_policies(cmdp.P, cmdp.gamma, policies, policy_rows(cmdp.c, policies))
    exact_values = evaluate_policies(exact.P, exact.gamma, policies, policy_rows(exact.c, policies))
    assert exact_values.dtype == object and isinstance(exact_values[0, 0], Fraction)
    np.testing.assert_allclose(exact_values.astype(float), float_values, atol=1e-9)


@given(cmdps(max_states=3, max_actions=3))
def test_cost_q_satisfies_the_bellman_equation(cmdp):
    policy = all_policies(cmdp.n_states, cmdp.n_actions)[-1]
    q = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, policy)[0]
    next_values = q[np.arange(cmdp.n_states), policy]
    np.testing.assert_allclose(q, cmdp.c + cmdp.gamma * cmdp.P @ next_values, atol=1e-9)


@given(cmdps(max_states=3, max_actions=3, reward_sign="mixed"))
def test_policy_iteration_dominates_every_deterministic_policy(cmdp):
    optimum = policy_iteration(cmdp.P, cmdp.r, cmdp.gamma, canonical=True)
    policies = all_policies(cmdp.n_states, cmdp.n_actions)
    values = evaluate_policies(cmdp.P, cmdp.gamma, policies, policy_rows(cmdp.r, policies))
    best = values[policy_index(optimum, cmdp.n_actions)]
    assert np.all(best >= values.max(axis=0) - 1e-8)


def test_policy_iteration_with_one_step_and_allowed_actions():
    cmdp = make_cmdp(P=[[[1, 0], [0, 1]], [[0, 1], [0, 1]]], r=[[0, 0], [1, 2]], c=[[0, 0], [0, 0]],
                     gamma="1/2", cost_limit=0)
    one_step = policy_iteration(cmdp.P, cmdp.r, cmdp.gamma, start=[0, 0], max_steps=1)
    assert one_step.tolist() == [1, 1]
    allowed = np.array([[True, True], [True, False]])
    restricted = policy_iteration(cmdp.P, cmdp.r, cmdp.gamma, start=[0, 1], allowed=allowed)
    assert restricted.tolist() == [1, 0]


def test_greedy_keeps_the_current_action_on_ties_else_lowest_index():
    q = np.array([[1.0, 1.0, 0.0], [0.0, 2.0, 2.0]])
    assert greedy(q).tolist() == [0, 1]
    assert greedy(q, current=np.array([1, 2])).tolist() == [1, 2]
    assert greedy(q, allowed=np.array([[False, True, True], [True, False, True]])).tolist() == [1, 2]
    assert q_of_policy(np.ones((1, 1, 1)), 0.5, np.array([[2.0]]), [0]).tolist() == [[4.0]]


@pytest.mark.parametrize("seed", range(5))
def test_random_cmdp_is_valid_and_small(seed):
    cmdp = random_cmdp(np.random.default_rng(seed))
    assert 1 <= cmdp.n_states <= 5 and 1 <= cmdp.n_actions <= 3
    np.testing.assert_allclose(cmdp.P.sum(axis=2), 1)
    assert np.all(cmdp.c >= 0) and np.all(cmdp.r >= 0) and cmdp.cost_limit >= 0


def test_random_budgets_hit_achievable_cost_values():
    hits = 0
    for seed in range(40):
        cmdp = random_cmdp(np.random.default_rng(seed))
        q = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, all_policies(cmdp.n_states, cmdp.n_actions))
        hits += bool(np.any(np.abs(q - cmdp.cost_limit) < 1e-12))
    assert hits >= 20  # boundary ties Q_c^pi(s, a) == cost_limit are exercised


@given(st.data())
def test_strategy_budgets_and_transitions(data):
    cmdp = data.draw(cmdps(max_states=2, max_actions=2, reward_sign="mixed"))
    assert isinstance(cmdp, CMDP)
    np.testing.assert_allclose(cmdp.P.sum(axis=2), 1)
    assert cmdp.r.min() >= -2 and cmdp.r.max() <= 2


def test_cmdp_rejects_bad_input():
    with pytest.raises(ValueError):
        make_cmdp(P=[[[0.5]]], r=[[0]], c=[[0]], gamma=0.5, cost_limit=0)
    with pytest.raises(ValueError):
        make_cmdp(P=[[[1]]], r=[[0]], c=[[0]], gamma=1, cost_limit=0)


def test_relabel_keeps_the_reward_within_the_cost_limit_else_minus_the_penalty():
    """Eq. 3 / Eq. 5 on a table; the boundary Q_c = cost_limit keeps the reward."""
    cmdp = make_cmdp(P=[[[1], [1], [1]]], r=[[-3, 1, 2]], c=[[0, 0, 0]], gamma="1/2", cost_limit=1)
    assert max_abs_reward(cmdp) == 3 and penalty_size(cmdp, "V_max") == 6
    q_cost = np.array([[0.0, 1.0, 1.5]])
    assert relabeled_reward(cmdp, q_cost, "R_max").tolist() == [[-3, 1, -3]]
    assert relabeled_reward(cmdp, q_cost, "V_max").tolist() == [[-3, 1, -6]]
    assert relabel(np.array([5.0]), np.array([2.0]), 2.0, 7.0, tol=0).tolist() == [5.0]
    with pytest.raises(ValueError):
        penalty_size(cmdp, "bogus")


def test_library_modules_do_not_import_hypothesis():
    code = ("import sys, tabular.theorem, tabular.oscillation, tabular.incremental; "
            "assert 'hypothesis' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
