"""Datasets of episodes sampled on a finite CMDP by a behaviour policy: the offline data of tabular/offline_bound.py.

A behaviour policy is stochastic, an (S, A) table of probabilities; `covering_behaviour` gives every action at
least a share `floor` / A, so that as the data grow every (s, a) that an episode can reach is seen: the coverage
that an offline estimate of another policy's cost needs. An episode starts at s_0 ~ μ0 and runs `horizon` steps
(the CMDPs here have no terminal states, so every episode is T steps long, as a DSRL episode without a terminal).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Episodes:
    """n episodes of T steps: states, actions, costs c[s, a] and next states, each (n, T)."""

    states: np.ndarray
    actions: np.ndarray
    costs: np.ndarray
    next_states: np.ndarray

    @property
    def count(self) -> int:
        return self.states.shape[0]

    @property
    def horizon(self) -> int:
        return self.states.shape[1]


def random_start(rng: np.random.Generator, n_states: int) -> np.ndarray:
    """A start distribution μ0 on a random non-empty subset of the states."""
    support = rng.random(n_states) < 0.6
    support[rng.integers(n_states)] = True
    weights = rng.integers(1, 4, n_states) * support
    return weights / weights.sum()


def covering_behaviour(rng: np.random.Generator, n_states: int, n_actions: int, floor: float = 0.3) -> np.ndarray:
    """A random stochastic policy, (S, A), that takes each action with probability at least floor / A."""
    skewed = rng.dirichlet(np.ones(n_actions), size=n_states)
    return (1 - floor) * skewed + floor / n_actions


def draw(rng: np.random.Generator, probabilities: np.ndarray) -> np.ndarray:
    """One index per row of `probabilities` (..., k), by inverse transform sampling."""
    cumulative = probabilities.cumsum(-1)
    u = rng.random(probabilities.shape[:-1])[..., None] * cumulative[..., -1:]
    return np.minimum((u >= cumulative).sum(-1), probabilities.shape[-1] - 1)


def sample_episodes(rng: np.random.Generator, cmdp, behaviour: np.ndarray, start: np.ndarray, count: int,
                    horizon: int) -> Episodes:
    """`count` episodes of `horizon` steps of `behaviour` on the CMDP from s_0 ~ `start`, played side by side."""
    states = np.zeros((count, horizon), int)
    actions, next_states = np.zeros_like(states), np.zeros_like(states)
    s = draw(rng, np.broadcast_to(start, (count, len(start))))
    for t in range(horizon):
        a = draw(rng, behaviour[s])
        s_next = draw(rng, cmdp.P[s, a])
        states[:, t], actions[:, t], next_states[:, t] = s, a, s_next
        s = s_next
    return Episodes(states, actions, cmdp.c[states, actions], next_states)
