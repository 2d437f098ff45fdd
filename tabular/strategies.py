"""Hypothesis strategies for small finite CMDPs: for the tests and for tabular/search.py only.

Library code in tabular/ must not import this module (nor hypothesis).
"""
from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from tabular.cmdp import CMDP
from tabular.evaluation import all_policies, cost_q_of_policies

# Hypothesis shrinks sampled_from towards the first entry: 1/2 is exact in binary and is the
# boundary discount for the R_max penalty (README, condition P).
STRATEGY_GAMMAS = (0.5, 0.75, 0.9, 0.25)


def _integer_table(draw, shape, low, high):
    flat = draw(st.lists(st.integers(low, high), min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    return np.array(flat, dtype=float).reshape(shape)


def _transitions_from_weights(weights: np.ndarray) -> np.ndarray:
    """Normalise integer weights per (s, a); an all-zero row becomes a self-loop (shrinks to absorbing)."""
    n_states = weights.shape[0]
    zero_rows = weights.sum(axis=2) == 0
    self_loops = np.broadcast_to(np.eye(n_states)[:, None, :], weights.shape)
    weights = np.where(zero_rows[:, :, None], self_loops, weights)
    return weights / weights.sum(axis=2, keepdims=True)


@st.composite
def cost_limits(draw, P, c, gamma):
    """cost_limit among achievable values Q_c^pi(s, a) of a deterministic pi (boundary ties), or a small grid."""
    n_states, n_actions = c.shape
    if draw(st.booleans()):
        return float(draw(st.sampled_from((0.0, 0.5, 1.0, 2.0, 4.0))))
    index = draw(st.integers(0, n_actions ** n_states - 1))
    policy = all_policies(n_states, n_actions)[index:index + 1]
    q_cost = cost_q_of_policies(P, c, gamma, policy)[0]
    s, a = draw(st.integers(0, n_states - 1)), draw(st.integers(0, n_actions - 1))
    return float(q_cost[s, a])


@st.composite
def cmdps(draw, max_states: int = 3, max_actions: int = 2, reward_sign: str = "nonneg",
          gammas: tuple = STRATEGY_GAMMAS, max_weight: int = 2, min_states: int = 1,
          max_reward: int = 2):
    """Small CMDPs for property tests: sparse P (integer weights, zero rows become self-loops),
    integer rewards ('nonneg': 0..max_reward, 'mixed': -max_reward..max_reward), costs 0..2,
    cost_limit with boundary ties."""
    n_states = draw(st.integers(min_states, max_states))
    n_actions = draw(st.integers(1, max_actions))
    shape = (n_states, n_actions)
    P = _transitions_from_weights(_integer_table(draw, shape + (n_states,), 0, max_weight))
    r = _integer_table(draw, shape, 0 if reward_sign == "nonneg" else -max_reward, max_reward)
    c = _integer_table(draw, shape, 0, 2)
    gamma = float(draw(st.sampled_from(gammas)))
    return CMDP(P, r, c, gamma, draw(cost_limits(P, c, gamma)))
