"""Finite CMDPs (S, A, P, r, c, gamma, cost_limit): the container and a numpy generator.

A CMDP here is the tuple of the paper's Section 3: transitions P[s, a, s'], reward r[s, a],
cost c[s, a] >= 0, discount gamma and cost budget κ (cost_limit). Arrays are float64, or numpy
object arrays of ``fractions.Fraction`` for exact re-verification of hard-coded examples
(see :meth:`CMDP.exact`). The hypothesis strategies for tests are in tabular/strategies.py.
"""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from tabular.evaluation import cost_q_of_policies

REWARD_SIGNS = ("nonneg", "mixed")
RANDOM_GAMMAS = (0.3, 0.5, 0.7, 0.9, 0.95)


@dataclass(frozen=True, eq=False)
class CMDP:
    """A finite constrained MDP; P has shape (S, A, S), r and c have shape (S, A)."""

    P: np.ndarray
    r: np.ndarray
    c: np.ndarray
    gamma: float
    cost_limit: float

    def __post_init__(self):
        n_states, n_actions = self.r.shape
        if self.P.shape != (n_states, n_actions, n_states) or self.c.shape != self.r.shape:
            raise ValueError(f"shapes do not match: P {self.P.shape}, r {self.r.shape}, c {self.c.shape}")
        if not 0 <= self.gamma < 1:
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma}")
        row_sums = self.P.sum(axis=2)
        if np.any(self.P < 0) or not np.all(np.abs(row_sums - 1) <= 1e-12):
            raise ValueError("every P[s, a, :] must be a probability vector")

    @property
    def n_states(self) -> int:
        return self.r.shape[0]

    @property
    def n_actions(self) -> int:
        return self.r.shape[1]

    @property
    def is_exact(self) -> bool:
        return self.r.dtype == object

    def with_reward(self, r: np.ndarray) -> "CMDP":
        return CMDP(self.P, np.asarray(r, dtype=self.r.dtype), self.c, self.gamma, self.cost_limit)

    def with_cost_limit(self, cost_limit: float) -> "CMDP":
        return CMDP(self.P, self.r, self.c, self.gamma, cost_limit)

    def exact(self) -> "CMDP":
        """The same CMDP with every number as an exact Fraction (floats keep their binary value)."""
        to_fraction = np.vectorize(_as_fraction, otypes=[object])
        return CMDP(to_fraction(self.P), to_fraction(self.r), to_fraction(self.c),
                    _as_fraction(self.gamma), _as_fraction(self.cost_limit))


def _as_fraction(x) -> Fraction:
    return x if isinstance(x, Fraction) else Fraction(x)


def make_cmdp(P, r, c, gamma, cost_limit, exact: bool = False) -> CMDP:
    """Build a CMDP from nested lists; entries may be ints, floats, Fractions or strings like '1/3'."""
    if exact:
        as_array = lambda x: np.vectorize(Fraction, otypes=[object])(np.array(x, dtype=object))
        return CMDP(as_array(P), as_array(r), as_array(c), Fraction(gamma), Fraction(cost_limit))
    as_array = lambda x: np.vectorize(lambda v: float(Fraction(v)))(np.array(x, dtype=object)).astype(float)
    return CMDP(as_array(P), as_array(r), as_array(c), float(Fraction(gamma)), float(Fraction(cost_limit)))


# ---------------------------------------------------------------- numpy generator

def random_transitions(rng: np.random.Generator, n_states: int, n_actions: int) -> np.ndarray:
    """Sparse P: each (s, a) row has a random support (at least one state) and small integer weights."""
    density = rng.uniform(0.2, 1.0)
    support = rng.random((n_states, n_actions, n_states)) < density
    forced = rng.integers(n_states, size=(n_states, n_actions))
    support[np.arange(n_states)[:, None], np.arange(n_actions)[None, :], forced] = True
    weights = rng.integers(1, 4, size=support.shape) * support
    return weights / weights.sum(axis=2, keepdims=True)


def random_rewards(rng: np.random.Generator, shape: tuple, reward_sign: str) -> np.ndarray:
    """Small integer rewards, about a third of them zero; 'nonneg' in [0, 3], 'mixed' in [-3, 3]."""
    low = 0 if reward_sign == "nonneg" else -3
    values = rng.integers(low, 4, size=shape).astype(float)
    return values * (rng.random(shape) < 0.7)


def random_costs(rng: np.random.Generator, shape: tuple) -> np.ndarray:
    """Non-negative integer costs in [0, 2], about half of them zero."""
    return rng.integers(0, 3, size=shape) * (rng.random(shape) < 0.5).astype(float)


def random_cost_limit(rng: np.random.Generator, P, c, gamma) -> float:
    """cost_limit: mostly an achievable cost value Q_c^pi(s, a) (exact boundary ties), else 0 or uniform."""
    n_states, n_actions = c.shape
    mode = rng.random()
    if mode < 0.6:
        policy = rng.integers(n_actions, size=(1, n_states))
        q_cost = cost_q_of_policies(P, c, gamma, policy)[0]
        return float(q_cost[rng.integers(n_states), rng.integers(n_actions)])
    if mode < 0.7:
        return 0.0
    return float(rng.uniform(0, c.max() / (1 - gamma) + 1e-12))


def random_cmdp(rng: np.random.Generator, max_states: int = 5, max_actions: int = 3,
                reward_sign: str = "nonneg") -> CMDP:
    """A random small CMDP with sparse transitions, zero rewards/costs and boundary-tie cost limits."""
    n_states = int(rng.integers(1, max_states + 1))
    n_actions = int(rng.integers(1, max_actions + 1))
    P = random_transitions(rng, n_states, n_actions)
    r = random_rewards(rng, (n_states, n_actions), reward_sign)
    c = random_costs(rng, (n_states, n_actions))
    gamma = float(rng.choice(RANDOM_GAMMAS))
    return CMDP(P, r, c, gamma, random_cost_limit(rng, P, c, gamma))
