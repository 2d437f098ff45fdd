"""Finite CMDPs (S, A, P, r, c, gamma, kappa): the container, a numpy generator, hypothesis strategies.

A CMDP here is the tuple of the paper's Section 3: transitions P[s, a, s'], reward r[s, a],
cost c[s, a] >= 0, discount gamma and cost budget kappa. Arrays are float64, or numpy object
arrays of ``fractions.Fraction`` for exact re-verification of hard-coded examples
(see :meth:`CMDP.exact`).
"""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from hypothesis import strategies as st

from tabular.evaluation import all_policies, cost_q_of_policies

REWARD_SIGNS = ("nonneg", "mixed")
RANDOM_GAMMAS = (0.3, 0.5, 0.7, 0.9, 0.95)
# Hypothesis shrinks sampled_from towards the first entry: 1/2 is exact in binary and is the
# boundary discount for the R_max penalty (README, condition P).
STRATEGY_GAMMAS = (0.5, 0.75, 0.9, 0.25)


@dataclass(frozen=True, eq=False)
class CMDP:
    """A finite constrained MDP; P has shape (S, A, S), r and c have shape (S, A)."""

    P: np.ndarray
    r: np.ndarray
    c: np.ndarray
    gamma: float
    kappa: float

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
        return CMDP(self.P, np.asarray(r, dtype=self.r.dtype), self.c, self.gamma, self.kappa)

    def with_kappa(self, kappa: float) -> "CMDP":
        return CMDP(self.P, self.r, self.c, self.gamma, kappa)

    def exact(self) -> "CMDP":
        """The same CMDP with every number as an exact Fraction (floats keep their binary value)."""
        to_fraction = np.vectorize(_as_fraction, otypes=[object])
        return CMDP(to_fraction(self.P), to_fraction(self.r), to_fraction(self.c),
                    _as_fraction(self.gamma), _as_fraction(self.kappa))


def _as_fraction(x) -> Fraction:
    return x if isinstance(x, Fraction) else Fraction(x)


def make_cmdp(P, r, c, gamma, kappa, exact: bool = False) -> CMDP:
    """Build a CMDP from nested lists; entries may be ints, floats, Fractions or strings like '1/3'."""
    if exact:
        as_array = lambda x: np.vectorize(Fraction, otypes=[object])(np.array(x, dtype=object))
        return CMDP(as_array(P), as_array(r), as_array(c), Fraction(gamma), Fraction(kappa))
    as_array = lambda x: np.vectorize(lambda v: float(Fraction(v)))(np.array(x, dtype=object)).astype(float)
    return CMDP(as_array(P), as_array(r), as_array(c), float(Fraction(gamma)), float(Fraction(kappa)))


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


def random_budget(rng: np.random.Generator, P, c, gamma) -> float:
    """kappa: mostly an achievable cost value Q_c^pi(s, a) (exact boundary ties), else 0 or uniform."""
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
    """A random small CMDP with sparse transitions, zero rewards/costs and boundary-tie budgets."""
    n_states = int(rng.integers(1, max_states + 1))
    n_actions = int(rng.integers(1, max_actions + 1))
    P = random_transitions(rng, n_states, n_actions)
    r = random_rewards(rng, (n_states, n_actions), reward_sign)
    c = random_costs(rng, (n_states, n_actions))
    gamma = float(rng.choice(RANDOM_GAMMAS))
    return CMDP(P, r, c, gamma, random_budget(rng, P, c, gamma))


# ---------------------------------------------------------------- hypothesis strategies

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
def budgets(draw, P, c, gamma):
    """kappa among achievable values Q_c^pi(s, a) of a deterministic pi (boundary ties), or a small grid."""
    n_states, n_actions = c.shape
    if draw(st.booleans()):
        return float(draw(st.sampled_from((0.0, 0.5, 1.0, 2.0, 4.0))))
    policy_index = draw(st.integers(0, n_actions ** n_states - 1))
    policy = all_policies(n_states, n_actions)[policy_index:policy_index + 1]
    q_cost = cost_q_of_policies(P, c, gamma, policy)[0]
    s, a = draw(st.integers(0, n_states - 1)), draw(st.integers(0, n_actions - 1))
    return float(q_cost[s, a])


@st.composite
def cmdps(draw, max_states: int = 3, max_actions: int = 2, reward_sign: str = "nonneg",
          gammas: tuple = STRATEGY_GAMMAS, max_weight: int = 2, min_states: int = 1,
          max_reward: int = 2):
    """Small CMDPs for property tests: sparse P (integer weights, zero rows become self-loops),
    integer rewards ('nonneg': 0..max_reward, 'mixed': -max_reward..max_reward), costs 0..2,
    kappa with boundary ties."""
    n_states = draw(st.integers(min_states, max_states))
    n_actions = draw(st.integers(1, max_actions))
    shape = (n_states, n_actions)
    P = _transitions_from_weights(_integer_table(draw, shape + (n_states,), 0, max_weight))
    r = _integer_table(draw, shape, 0 if reward_sign == "nonneg" else -max_reward, max_reward)
    c = _integer_table(draw, shape, 0, 2)
    gamma = float(draw(st.sampled_from(gammas)))
    return CMDP(P, r, c, gamma, draw(budgets(P, c, gamma)))
