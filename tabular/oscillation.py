"""The evaluate-relabel-solve iteration of the paper's §5.1, with fixed-point and cycle detection.

One outer iteration maps pi_t to pi_{t+1}:
  1. cost evaluation: Q_c <- (T_c^{pi_t})^M Q_c, M Bellman sweeps warm-started from the previous
     estimate (M=None: the exact Q_c^{pi_t});
  2. relabel (Eq. 3: r_t(s, a) = r(s, a) if Q_c(s, a) <= cost_limit else -penalty) or filter
     (forbid actions with Q_c(s, a) > cost_limit; where every action is forbidden, keep the
     cheapest ones);
  3. policy improvement on the resulting MDP: K policy-iteration steps from pi_t (K=None: an
     exact solve, i.e. policy iteration warm-started at pi_t and run to convergence), or, for
     the 'one-state' variant, a change of pi_t at the single state of largest advantage.
Improvement keeps pi_t(s) on ties, so with exact cost evaluation every variant has the same fixed
points: the policies that are optimal for their own relabeled (or filtered) MDP. Full steps
(M=None, K=None) are the exact analogue of large M, K; one-state, K=1 and M=1 are gradual
analogues of small M, K. Run ``python -m tabular.oscillation --help``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tabular import cli
from tabular.cmdp import CMDP, random_cmdp
from tabular.evaluation import (TOL, cost_q_of_policies, first_allowed, greedy, policy_index,
                                policy_iteration, q_from_values, q_of_policy)
from tabular.relabel import relabeled_reward, within_cost_limit
from tabular.theorem import brute_force, problem2_solutions

MAX_ITERATIONS = 1000
MAX_PERIOD = 64          # longest period searched for when the state is continuous (finite M)
STATE_EPS = 1e-10        # two continuous states (pi, Q_c) are "equal" when Q_c differs by less


@dataclass(frozen=True)
class Variant:
    """One point of the M, K grid (carl.py's cost_updates and backbone_updates, here cost_updates and
    policy_updates); M or K None means exact."""

    name: str
    mode: str = "relabel"           # "relabel" (Eq. 3) or "filter" (action filter)
    penalty: str = "R_max"
    cost_updates: int | None = None     # M: Bellman sweeps of the cost evaluation per iteration
    policy_updates: int | None = None   # K: policy-iteration steps per iteration
    one_state: bool = False


VARIANTS = (
    Variant("full relabel R_max"),
    Variant("full relabel V_max", penalty="V_max"),
    Variant("full filter", mode="filter"),
    Variant("K=1 relabel R_max", policy_updates=1),
    Variant("K=1 filter", mode="filter", policy_updates=1),
    Variant("one-state relabel R_max", policy_updates=1, one_state=True),
    Variant("M=1 full relabel R_max", cost_updates=1),
    Variant("M=1 K=1 relabel R_max", cost_updates=1, policy_updates=1),
    Variant("M=10 K=1 relabel R_max", cost_updates=10, policy_updates=1),
)
VARIANTS_BY_NAME = {variant.name: variant for variant in VARIANTS}


def cost_estimate(cmdp: CMDP, policy: np.ndarray, previous: np.ndarray,
                  cost_updates: int | None) -> np.ndarray:
    """Q_c for policy: exact (cost_updates=None) or M = cost_updates Bellman backups from `previous`."""
    if cost_updates is None:
        return cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, policy)[0]
    q_cost = previous
    for _ in range(cost_updates):
        next_values = q_cost[np.arange(cmdp.n_states), policy]
        q_cost = q_from_values(cmdp.P, cmdp.gamma, cmdp.c, next_values[None])[0]
    return q_cost


def allowed_actions(cmdp: CMDP, q_cost: np.ndarray, tol: float = TOL) -> np.ndarray:
    """The action filter: Q_c(s, a) <= cost_limit; a state with no such action keeps its cheapest ones."""
    allowed = within_cost_limit(q_cost, cmdp.cost_limit, tol)
    cheapest = q_cost <= q_cost.min(axis=1, keepdims=True) + tol
    return np.where(allowed.any(axis=1, keepdims=True), allowed, cheapest)


def improve_one_state(cmdp: CMDP, reward: np.ndarray, policy: np.ndarray, allowed, tol: float = TOL):
    """Switch pi at the one state with the largest advantage max_a Q(s, a) - Q(s, pi(s)) > tol."""
    policy = first_allowed(policy, allowed)
    q = np.where(allowed, q_of_policy(cmdp.P, cmdp.gamma, reward, policy), -np.inf)
    advantage = q.max(axis=1) - q[np.arange(cmdp.n_states), policy]
    state = int(np.argmax(advantage))
    if advantage[state] <= tol:
        return policy
    improved = policy.copy()
    improved[state] = greedy(q, allowed, current=policy, tol=tol)[state]
    return improved


def evaluate_relabel_improve(cmdp: CMDP, variant: Variant, policy: np.ndarray, q_cost: np.ndarray,
                             tol: float = TOL):
    """One outer iteration of §5.1: (pi_t, Q_c estimate) -> (pi_{t+1}, new Q_c estimate)."""
    q_cost = cost_estimate(cmdp, policy, q_cost, variant.cost_updates)
    if variant.mode == "filter":
        reward, allowed = cmdp.r, allowed_actions(cmdp, q_cost, tol)
    else:
        reward, allowed = relabeled_reward(cmdp, q_cost, variant.penalty, tol), None
    if variant.one_state:
        mask = np.ones(cmdp.r.shape, bool) if allowed is None else allowed
        return improve_one_state(cmdp, reward, policy, mask, tol), q_cost
    improved = policy_iteration(cmdp.P, reward, cmdp.gamma, start=policy, allowed=allowed,
                                max_steps=variant.policy_updates, tol=tol)
    return improved, q_cost


@dataclass(frozen=True)
class IterationResult:
    kind: str                 # "fixed", "cycle" or "undecided"
    period: int               # 1 for a fixed point, 0 when undecided
    cycle: tuple              # the policies on the cycle (one for a fixed point), as tuples
    iterations: int


def start_policy(cmdp: CMDP) -> np.ndarray:
    """pi_0: the canonical reward-optimal policy, ignoring costs."""
    return policy_iteration(cmdp.P, cmdp.r, cmdp.gamma, canonical=True)


def _result_from_cycle(cycle_policies: list, iterations: int) -> IterationResult:
    cycle = tuple(tuple(int(a) for a in policy) for policy in cycle_policies)
    period = len(cycle)
    return IterationResult("fixed" if period == 1 else "cycle", period, cycle, iterations)


def run_iteration(cmdp: CMDP, variant: Variant, start=None, max_iterations: int = MAX_ITERATIONS,
                  tol: float = TOL) -> IterationResult:
    """Iterate until the state repeats. With exact cost evaluation the state is pi_t alone, so a
    repeat is an exact cycle; with finite M it is (pi_t, Q_c), compared up to STATE_EPS and over
    periods <= MAX_PERIOD."""
    policy = start_policy(cmdp) if start is None else np.asarray(start, int)
    q_cost = np.zeros(cmdp.r.shape)
    policies = [policy]
    q_history = np.full((max_iterations + 1,) + cmdp.r.shape, np.inf)
    visits = {policy.tobytes(): [0]}
    for t in range(1, max_iterations + 1):
        policy, q_cost = evaluate_relabel_improve(cmdp, variant, policy, q_cost, tol)
        policies.append(policy)
        q_history[t] = q_cost
        earlier = visits.setdefault(policy.tobytes(), [])
        repeat = _repeated_state(q_history, earlier, t, exact=variant.cost_updates is None)
        if repeat is not None:
            return _result_from_cycle(policies[repeat:t], t)
        earlier.append(t)
    return IterationResult("undecided", 0, (), max_iterations)


def _repeated_state(q_history: np.ndarray, earlier: list, t: int, exact: bool):
    """The latest earlier time whose state equals the state at time t (same policy), or None."""
    if exact:
        return earlier[0] if earlier else None
    recent = np.array([old for old in earlier[-MAX_PERIOD:] if t - old <= MAX_PERIOD], dtype=int)
    if recent.size == 0:
        return None
    distance = np.abs(q_history[recent] - q_history[t]).reshape(recent.size, -1).max(axis=1)
    close = np.flatnonzero(distance < STATE_EPS)
    return int(recent[close[-1]]) if close.size else None


# ---------------------------------------------------------------- comparing limits with problem (2)

def empty_variant_counts() -> dict:
    keys = ("cmdps", "fixed", "fixed_safe", "fixed_unsafe", "cycle", "cycle_with_safe_policy",
            "undecided", "safe_policy_exists", "fixed_unsafe_though_safe_policy_exists", "problem2_solvable",
            "fixed_safe_problem2_solvable", "fixed_safe_optimal", "fixed_safe_suboptimal")
    counts = dict.fromkeys(keys, 0)
    counts.update(cycle_periods={}, iterations_total=0, max_relative_gap=0.0, sum_relative_gap=0.0)
    return counts


def relative_gap(optimum: np.ndarray, values: np.ndarray) -> float:
    """max_s (V*(s) - V(s)) / max(1, max_s |V*(s)|): 0 when the limit attains the (2)-optimum."""
    return float(np.max(optimum - values) / max(1.0, np.max(np.abs(optimum))))


def add_result(counts: dict, result: IterationResult, table, optimum) -> None:
    """Record one run; `optimum` is the (2)-optimal value vector, or None when (2) has no solution."""
    n_actions = int(table.policies.max()) + 1
    indices = [policy_index(policy, n_actions) for policy in result.cycle]
    counts["cmdps"] += 1
    counts["iterations_total"] += result.iterations
    counts["problem2_solvable"] += optimum is not None
    counts["safe_policy_exists"] += bool(table.safe.any())
    counts[result.kind] += 1
    if result.kind == "cycle":
        counts["cycle_periods"][str(result.period)] = counts["cycle_periods"].get(str(result.period), 0) + 1
        counts["cycle_with_safe_policy"] += bool(any(table.safe[i] for i in indices))
    if result.kind != "fixed":
        return
    limit = indices[0]
    if not table.safe[limit]:
        counts["fixed_unsafe"] += 1
        counts["fixed_unsafe_though_safe_policy_exists"] += bool(table.safe.any())
        return
    counts["fixed_safe"] += 1
    if optimum is None:
        return
    counts["fixed_safe_problem2_solvable"] += 1
    gap = relative_gap(optimum, table.reward_values[limit])
    optimal = gap <= TOL
    counts["fixed_safe_optimal"] += optimal
    counts["fixed_safe_suboptimal"] += not optimal
    counts["sum_relative_gap"] += gap
    counts["max_relative_gap"] = max(counts["max_relative_gap"], gap)


def problem2_optimum(table):
    solutions = problem2_solutions(table)
    return table.reward_values[np.argmax(solutions)] if solutions.any() else None


def run_trials(trials: int, seed: int, max_states: int = 5, max_actions: int = 3,
               variants=VARIANTS, hide_progress: bool = True) -> tuple[dict, dict]:
    """Counts per variant and, per variant, the smallest CMDP (S*A) on which it cycled."""
    counts = {variant.name: empty_variant_counts() for variant in variants}
    cycling = {}
    for trial in cli.progress(range(trials), trials, hide_progress, "oscillation"):
        cmdp = random_cmdp(cli.trial_rng(seed, trial), max_states, max_actions, "nonneg")
        table = brute_force(cmdp)
        optimum = problem2_optimum(table)
        for variant in variants:
            result = run_iteration(cmdp, variant)
            add_result(counts[variant.name], result, table, optimum)
            size = cmdp.n_states * cmdp.n_actions
            if result.kind == "cycle" and size < cycling.get(variant.name, (np.inf,))[0]:
                cycling[variant.name] = (size, trial, result.period)
    for variant_counts in counts.values():
        gap_sum = variant_counts.pop("sum_relative_gap")
        denominator = variant_counts["fixed_safe_problem2_solvable"]
        variant_counts["mean_relative_gap"] = round(gap_sum / denominator, 6) if denominator else None
        variant_counts["max_relative_gap"] = round(variant_counts["max_relative_gap"], 6)
    return counts, cycling


def summary_lines(counts: dict) -> list[str]:
    lines = ["variant                   cycle  fixed&safe  fixed&unsafe  undecided  "
             "limit=(2)-opt/safe limits where (2) solvable  mean rel. gap  periods"]
    for name, n in counts.items():
        share = lambda key: f"{n[key] / n['cmdps']:.3f}"
        optimal = f"{n['fixed_safe_optimal']}/{n['fixed_safe_problem2_solvable']}"
        periods = ",".join(f"{p}:{k}" for p, k in sorted(n["cycle_periods"].items(), key=lambda x: int(x[0])))
        lines.append(f"{name:25} {share('cycle'):6} {share('fixed_safe'):11} {share('fixed_unsafe'):13} "
                     f"{share('undecided'):10} {optimal:44} {str(n['mean_relative_gap']):14} {periods or '-'}")
    return lines


def plot(counts: dict):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = [("fixed, safe, (2)-optimal", lambda n: n["fixed_safe_optimal"]),
             ("fixed, safe, not (2)-optimal or (2) unsolvable", lambda n: n["fixed_safe"] - n["fixed_safe_optimal"]),
             ("fixed, unsafe, a safe policy exists", lambda n: n["fixed_unsafe_though_safe_policy_exists"]),
             ("fixed, unsafe, no safe policy",
              lambda n: n["fixed_unsafe"] - n["fixed_unsafe_though_safe_policy_exists"]),
             ("cycle", lambda n: n["cycle"]), ("undecided", lambda n: n["undecided"])]
    names = list(counts)
    figure, axis = plt.subplots(figsize=(9, 0.45 * len(names) + 1.5))
    left = np.zeros(len(names))
    for label, size in parts:
        fractions = np.array([size(counts[v]) / counts[v]["cmdps"] for v in names])
        axis.barh(names, fractions, left=left, label=label)
        left += fractions
    axis.invert_yaxis()
    axis.set_xlabel("fraction of random CMDPs")
    axis.set_title("§5.1 iteration: where it ends (exact, random CMDPs, r >= 0)")
    axis.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3)
    return figure


def parse_args(argv=None):
    parser = cli.common_parser(
        "python -m tabular.oscillation",
        "Run the §5.1 iteration (cost evaluation -> relabel or filter -> policy improvement) on "
        "random finite CMDPs for every variant of the M, K grid, detect fixed points and cycles, "
        "and compare fixed points with the problem-(2) optimum. The last line of output is a "
        "JSON object with the counts per variant.",
        default_out="tabular_oscillation.png", default_trials=1000, epilog=variants_help())
    return parser.parse_args(argv)


def variants_help() -> str:
    describe = lambda x, exact: exact if x is None else str(x)
    lines = ["variants (per iteration, M = cost_updates cost-evaluation sweeps and K = policy_updates "
             "policy-improvement steps):"]
    for v in VARIANTS:
        improvement = "one state" if v.one_state else describe(v.policy_updates, "solve")
        target = "filter" if v.mode == "filter" else f"relabel -{v.penalty}"
        lines.append(f"  {v.name:25} M={describe(v.cost_updates, 'exact'):5} K={improvement:9} {target}")
    return "\n".join(lines)


def main(argv=None) -> None:
    args = parse_args(argv)
    start = time.perf_counter()
    counts, cycling = run_trials(args.trials, args.seed, args.max_states, args.max_actions,
                                 hide_progress=args.no_progress)
    wall = time.perf_counter() - start
    print(f"§5.1 iteration on {args.trials} random CMDPs with r >= 0 (seed {args.seed}, <= {args.max_states} "
          f"states, <= {args.max_actions} actions, start: reward-optimal policy); wall time {wall:.1f} s")
    print("\n".join(summary_lines(counts)))
    for name, (size, trial, period) in cycling.items():
        print(f"smallest cycle for {name}: trial {trial} (S*A={size}, period {period})")
    cli.finish(args, plot(counts), "python -m tabular.oscillation", wall, variants=counts)


if __name__ == "__main__":
    main()
