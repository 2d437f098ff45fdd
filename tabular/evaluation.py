"""Exact policy evaluation, Q-functions, greedy improvement and policy iteration for finite (C)MDPs.

Everything is vectorised over a stack of deterministic policies (shape (n, S)): the values of all
policies are one batched linear solve V^pi = (I - gamma P_pi)^{-1} x_pi (the Bellman equation
behind Eq. 1 of the paper, for x = r or x = c). Float arrays use ``np.linalg.solve``; numpy object
arrays of Fractions use exact Gaussian elimination, so hard-coded examples can be re-verified
without rounding.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

TOL = 1e-9


def all_policies(n_states: int, n_actions: int) -> np.ndarray:
    """Every deterministic policy, shape (n_actions ** n_states, n_states); row i is i in base A,
    the first state being the most significant digit."""
    grids = np.indices((n_actions,) * n_states).reshape(n_states, -1)
    return grids.T.copy()


def policy_index(policy, n_actions: int) -> int:
    """Row of `policy` in all_policies(S, n_actions)."""
    index = 0
    for action in policy:
        index = index * n_actions + int(action)
    return index


def as_policy_stack(policies) -> np.ndarray:
    policies = np.asarray(policies, dtype=int)
    return policies[None, :] if policies.ndim == 1 else policies


def policy_rows(table: np.ndarray, policies: np.ndarray) -> np.ndarray:
    """table[s, pi(s)] for every policy: (S, A, ...) -> (n, S, ...)."""
    return table[np.arange(table.shape[0]), policies]


def bellman_matrices(P: np.ndarray, gamma, policies: np.ndarray) -> np.ndarray:
    """I - gamma * P_pi for every policy, shape (n, S, S)."""
    identity = np.eye(P.shape[0], dtype=P.dtype)
    if P.dtype == object:
        identity = np.vectorize(Fraction, otypes=[object])(identity.astype(int))
    return identity - gamma * policy_rows(P, policies)


def _solve_fractions(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Exact Gauss-Jordan elimination for one (S, S) system with (S, k) right-hand sides."""
    n = matrix.shape[0]
    augmented = np.concatenate([matrix, rhs], axis=1).astype(object)
    for col in range(n):
        pivot = next(row for row in range(col, n) if augmented[row, col] != 0)
        augmented[[col, pivot]] = augmented[[pivot, col]]
        augmented[col] = augmented[col] / augmented[col, col]
        for row in range(n):
            if row != col and augmented[row, col] != 0:
                augmented[row] = augmented[row] - augmented[row, col] * augmented[col]
    return augmented[:, n:]


def solve(matrices: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched linear solve: matrices (n, S, S), rhs (n, S) or (n, S, k)."""
    vector_rhs = rhs.ndim == 2
    rhs3 = rhs[..., None] if vector_rhs else rhs
    if matrices.dtype == object or rhs3.dtype == object:
        solution = np.stack([_solve_fractions(m, b) for m, b in zip(matrices, rhs3)])
    else:
        solution = np.linalg.solve(matrices, rhs3)
    return solution[..., 0] if vector_rhs else solution


def evaluate_policies(P, gamma, policies, per_state_values) -> np.ndarray:
    """V^pi for each policy, where per_state_values[i, s] is the one-step value x(s, pi_i(s))
    (or a stack (n, S, k) of k such signals evaluated at once)."""
    return solve(bellman_matrices(P, gamma, policies), per_state_values)


def q_from_values(P, gamma, table, values) -> np.ndarray:
    """Q(s, a) = x(s, a) + gamma * sum_s' P(s'|s, a) V(s') for each value vector: (n, S) -> (n, S, A)."""
    return table[None] + gamma * np.einsum("sat,nt->nsa", P, values)


def cost_q_of_policies(P, c, gamma, policies) -> np.ndarray:
    """Q_c^pi(s, a) for each policy in the stack, shape (n, S, A)."""
    policies = as_policy_stack(policies)
    values = evaluate_policies(P, gamma, policies, policy_rows(c, policies))
    return q_from_values(P, gamma, c, values)


def q_of_policy(P, gamma, table, policy) -> np.ndarray:
    """Q^pi_x(s, a) for one policy and a one-step signal x(s, a), shape (S, A)."""
    stack = as_policy_stack(policy)
    values = evaluate_policies(P, gamma, stack, policy_rows(table, stack))
    return q_from_values(P, gamma, table, values)[0]


def greedy(q: np.ndarray, allowed: np.ndarray | None = None, current: np.ndarray | None = None,
           tol: float = TOL) -> np.ndarray:
    """argmax_a q(s, a) over allowed actions; among actions within tol of the max, keep the current
    action if it is one of them (so improvement terminates), else take the lowest index."""
    if allowed is not None:
        q = np.where(allowed, q, -np.inf)
    near_best = q >= q.max(axis=1, keepdims=True) - tol
    choice = np.argmax(near_best, axis=1)
    if current is not None:
        keep = near_best[np.arange(q.shape[0]), current]
        choice = np.where(keep, current, choice)
    return choice


def first_allowed(policy: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Project a policy onto allowed actions: keep pi(s) where allowed, else the lowest allowed index."""
    keep = allowed[np.arange(len(policy)), policy]
    return np.where(keep, policy, np.argmax(allowed, axis=1))


def policy_iteration(P, table, gamma, start=None, allowed=None, max_steps: int | None = None,
                     canonical: bool = False, tol: float = TOL) -> np.ndarray:
    """Howard's policy iteration on the MDP (P, table, gamma) restricted to allowed actions.

    Starts at `start` (projected onto allowed actions) and keeps the current action on ties.
    max_steps=K performs at most K improvement steps (K of the paper's §5.1); None runs to
    convergence. canonical=True then returns the lowest-index greedy policy on Q*, an optimum that
    does not depend on the start.
    """
    n_states, n_actions = table.shape
    allowed = np.ones((n_states, n_actions), bool) if allowed is None else allowed
    policy = np.zeros(n_states, int) if start is None else np.asarray(start, int)
    policy = first_allowed(policy, allowed)
    steps = 0
    while max_steps is None or steps < max_steps:
        improved = greedy(q_of_policy(P, gamma, table, policy), allowed, current=policy, tol=tol)
        steps += 1
        if np.array_equal(improved, policy):
            break
        policy = improved
    if canonical:
        policy = greedy(q_of_policy(P, gamma, table, policy), allowed, tol=tol)
    return policy
