"""What Eq. 2's point-wise bound on a discounted cost-to-go allows an episode of T steps to cost.

Eq. 2 (and CARL's relabel, Eq. 5) bounds Q_c^π(s, a), a discounted cost-to-go, by a budget β at every state; DSRL
scores the undiscounted cost of an episode of T steps against κ. Let q_t be the expected discounted cost-to-go from
step t of an episode, truncated at T (so q_T = 0, and q_t <= β wherever the untruncated Q_c <= β: costs are >= 0),
and c_t the expected cost at step t. Then c_t = q_t - γ q_{t+1}, and summing over the episode,

    c_0 + ... + c_{T-1} = q_0 + (1 - γ) (q_1 + ... + q_{T-1}) <= β (1 + (T - 1)(1 - γ)),

with equality for the costs β(1 - γ), ..., β(1 - γ), β, whose cost-to-go is β at every step. So Q_c <= κ allows
an expected episode cost of (1 + (T - 1)(1 - γ)) κ: 2.99 κ at T = 200 and 10.99 κ at T = 1000 for γ = 0.99.

    python -m tabular.episode_cost                 # the table for DSRL's horizons at γ = 0.99
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

from tabular.cli import OneLineErrorParser, bounded_int, print_json_line
from tabular.cmdp import CMDP
from tabular.evaluation import as_policy_stack, evaluate_policies, policy_rows

DSRL_HORIZONS = (100, 200, 300, 500, 1000)  # the episode lengths T of DSRL's tasks


def episode_factor(gamma, horizon: int):
    """The most an episode of `horizon` steps can cost, in units of the bound β on its cost-to-go."""
    return 1 + (horizon - 1) * (1 - gamma)


def constant_cost_factor(gamma, horizon: int):
    """An episode's cost in units of β when every step costs the same and the cost-to-go at its start is β."""
    return horizon * (1 - gamma) / (1 - gamma ** horizon)


def per_step_budget(cost_limit, gamma, horizon: int):
    """carl.py's --threshold discounted: κ spread evenly over T steps, then discounted."""
    return cost_limit * (1 - gamma ** horizon) / ((1 - gamma) * horizon)


def guaranteeing_budget(cost_limit, gamma, horizon: int):
    """The largest β whose point-wise bound keeps every episode's expected cost within κ (carl.py's --threshold
    guaranteed)."""
    return cost_limit / episode_factor(gamma, horizon)


def cost_to_go(costs: np.ndarray, gamma) -> np.ndarray:
    """q_t = c_t + γ q_{t+1} over one episode, q_T = 0 (floats or Fractions)."""
    q = costs.copy()
    for t in range(len(costs) - 2, -1, -1):
        q[t] = costs[t] + gamma * q[t + 1]
    return q


def tightest_costs(budget, gamma, horizon: int) -> np.ndarray:
    """The episode that costs the most with its cost-to-go at most `budget` at every step (Fractions stay exact)."""
    return np.array([budget * (1 - gamma)] * (horizon - 1) + [budget],
                    dtype=object if isinstance(budget, Fraction) else float)


def episode_cost_and_reached_bound(cmdp: CMDP, policy, start: int, horizon: int) -> tuple[float, float]:
    """For a deterministic policy from `start`: the expected undiscounted cost of an episode of `horizon` steps, and
    the largest Q_c^π(s, π(s)) (untruncated) over the states it can reach in that episode."""
    stack = as_policy_stack(policy)
    step_costs = policy_rows(cmdp.c, stack)
    cost_values = evaluate_policies(cmdp.P, cmdp.gamma, stack, step_costs)[0]
    moves = policy_rows(cmdp.P, stack)[0]
    occupancy = np.eye(cmdp.n_states)[start]
    total, largest = 0.0, -np.inf
    for _ in range(horizon):
        total += occupancy @ step_costs[0]
        largest = max(largest, cost_values[occupancy > 0].max())
        occupancy = occupancy @ moves
    return float(total), float(largest)


def horizon_table(gamma: float, horizons) -> str:
    """Per episode length T: what an episode may cost under Q_c <= κ and under the per-step discounted budget, and
    the budget that keeps it within κ, all in units of κ."""
    lines = ["| T | most an episode can cost under Q_c <= κ (Eq. 5) | the same, every step costing alike | "
             "per-step discounted budget (--threshold discounted) | most an episode can cost under it | "
             "the budget that keeps every episode within κ |", "|---|---|---|---|---|---|"]
    for horizon in horizons:
        factor, per_step = episode_factor(gamma, horizon), per_step_budget(1.0, gamma, horizon)
        cells = (f"{factor:.2f} κ", f"{constant_cost_factor(gamma, horizon):.2f} κ", f"{per_step:.3f} κ",
                 f"{per_step * factor:.2f} κ", f"{guaranteeing_budget(1.0, gamma, horizon):.3f} κ")
        lines.append(f"| {horizon} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = OneLineErrorParser(prog="python -m tabular.episode_cost", description=__doc__.split("\n\n")[0])
    parser.add_argument("--gamma", type=float, default=0.99, help="the discount (default: 0.99, the paper's)")
    parser.add_argument("--horizons", type=bounded_int(1), nargs="+", default=list(DSRL_HORIZONS),
                        help=f"episode lengths T (default: DSRL's, {' '.join(map(str, DSRL_HORIZONS))})")
    args = parser.parse_args(argv)
    if not 0 < args.gamma < 1:
        parser.error(f"--gamma must lie in (0, 1), got {args.gamma}")
    print(horizon_table(args.gamma, args.horizons))
    print_json_line({"gamma": args.gamma,
                     "episode_factor": {str(t): round(episode_factor(args.gamma, t), 6) for t in args.horizons}})


if __name__ == "__main__":
    main()
