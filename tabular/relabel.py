"""The constraint-aware reward relabel of the paper (Eq. 3 and Eq. 5), written once for tabular/.

    r_relabeled(s, a) = r(s, a)    if Q_c(s, a) <= cost_limit   (κ, the cost budget)
                      = -penalty   otherwise,

with penalty R_max = max |r(s, a)| (the paper's experiments; the largest reward when r >= 0) or
V_max = R_max / (1 - gamma) (the ablation). The same point-wise test Q_c <= cost_limit (+ tol) is
the constraint of Eq. 2, the relabel test and the action filter.
"""
from __future__ import annotations

import numpy as np

from tabular.cmdp import CMDP
from tabular.evaluation import TOL

PENALTIES = ("R_max", "V_max")


def max_abs_reward(cmdp: CMDP):
    """R_max = max |r(s, a)| (the largest reward when r >= 0)."""
    return np.abs(cmdp.r).max()


def penalty_size(cmdp: CMDP, penalty: str):
    """The relabel penalty: R_max (experiments) or V_max = R_max / (1 - gamma) (ablation)."""
    if penalty == "R_max":
        return max_abs_reward(cmdp)
    if penalty == "V_max":
        return max_abs_reward(cmdp) / (1 - cmdp.gamma)
    raise ValueError(f"unknown penalty {penalty!r}; expected one of {PENALTIES}")


def within_cost_limit(q_cost, cost_limit, tol: float = TOL):
    """The point-wise safety test Q_c <= cost_limit (+ tol; tol = 0 for Fractions)."""
    return q_cost <= cost_limit + tol


def relabel(reward, q_cost, cost_limit, penalty_value, tol: float = TOL):
    """Eq. 3 / Eq. 5, element-wise on broadcastable arrays: reward where Q_c <= cost_limit, else -penalty."""
    return np.where(within_cost_limit(q_cost, cost_limit, tol), reward, -penalty_value)


def relabeled_reward(cmdp: CMDP, q_cost: np.ndarray, penalty: str, tol: float = TOL) -> np.ndarray:
    """The relabeled reward table of the CMDP for a cost estimate Q_c (S, A) or a stack (..., S, A)."""
    return relabel(cmdp.r, q_cost, cmdp.cost_limit, penalty_size(cmdp, penalty), tol)
