"""Exact finite-horizon evaluation with γ = 1: a deterministic policy's expected undiscounted cost over an episode
of T steps, what DSRL scores against κ.

With t steps to go, Q_t(s, a) = c(s, a) + Σ_s' P(s' | s, a) Q_{t-1}(s', π(s')) and Q_0 = 0; an episode of T steps
from the start distribution μ0 costs Σ_s μ0(s) Q_T(s, π(s)) in expectation. Every function here takes a stack of
models, a leading axis (P of shape (n, S, A, S), c of shape (n, S, A)), so that the true CMDP and each bootstrap
member's empirical model (tabular/offline_bound.py) are evaluated by the same code, at once.
"""
from __future__ import annotations

import numpy as np


def cost_to_go(P: np.ndarray, c: np.ndarray, policy: np.ndarray, horizon: int) -> np.ndarray:
    """Q_t(s, a) for t = 0 .. horizon, shape (n, horizon + 1, S, A), for a stack of models (P (n, S, A, S), c (n,
    S, A)) and one deterministic policy (S,)."""
    n_models, n_states, n_actions = c.shape
    q = np.zeros((n_models, horizon + 1, n_states, n_actions))
    for t in range(1, horizon + 1):
        next_value = q[:, t - 1, np.arange(n_states), policy]  # Q_{t-1}(s', π(s')), (n, S)
        q[:, t] = c + np.einsum("nsat,nt->nsa", P, next_value)
    return q


def episode_cost(P: np.ndarray, c: np.ndarray, policy: np.ndarray, start: np.ndarray, horizon: int) -> np.ndarray:
    """The expected cost of an episode of `horizon` steps from the start distribution `start` ((S,) or one per
    model, (n, S)), per model: shape (n,)."""
    q_final = cost_to_go(P, c, policy, horizon)[:, horizon]
    values = q_final[:, np.arange(c.shape[1]), policy]  # Q_T(s, π(s)), (n, S)
    return (np.broadcast_to(start, values.shape) * values).sum(-1)


def exact_episode_cost(cmdp, policy, start: np.ndarray, horizon: int) -> float:
    """The true expected episode cost of a deterministic policy on a CMDP (tabular/cmdp.py) from `start`."""
    return float(episode_cost(cmdp.P[None], cmdp.c[None], np.asarray(policy, int), start, horizon)[0])


def reached_pairs(cmdp, policy, start: np.ndarray, horizon: int) -> np.ndarray:
    """(S, A) booleans: the (s, π(s)) an episode of `horizon` steps from `start` can visit, under the true model."""
    policy = np.asarray(policy, int)
    moves = cmdp.P[np.arange(cmdp.n_states), policy]  # (S, S)
    occupied, reached = start > 0, np.zeros(cmdp.c.shape, bool)
    for _ in range(horizon):
        reached[np.flatnonzero(occupied), policy[occupied]] = True
        occupied = occupied | (occupied.astype(float) @ moves > 0)
    return reached
