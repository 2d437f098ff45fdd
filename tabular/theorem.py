"""Problems (2) and (3) of the paper solved by brute force, and the two directions of Theorem 1.

Problem (2), Eq. 2: maximise V_r^pi in the point-wise order over deterministic policies that are
point-wise safe, Q_c^pi(s, pi(s)) = V_c^pi(s) <= cost_limit (κ) for every state s.
Problem (3), Eq. 3: maximise V^pi_{r_pi} in the point-wise order, where every policy is evaluated
with its OWN relabeled reward r_pi(s, a) = r(s, a) if Q_c^pi(s, a) <= cost_limit else -penalty.
Theorem 1 claims: if (2) has a solution, pi* solves (2) iff pi* solves (3). A "solution" is a
maximum of the point-wise order (V(s) >= V'(s) for all s and all competitors), which may not exist.
Problem (1), Eq. 1, the usual constrained problem: maximise E_{s ~ mu_0} V_r^pi(s) over the policies
with E_{s ~ mu_0} V_c^pi(s) <= cost_limit; the paper says a solution of (2) "immediately yields" one of (1).

Run ``python -m tabular.theorem --help``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tabular import cli
from tabular.cmdp import CMDP, random_cmdp, random_rewards
from tabular.evaluation import TOL, all_policies, bellman_matrices, policy_rows, solve
from tabular.relabel import PENALTIES, max_abs_reward, penalty_size, relabel, within_cost_limit

CASES = tuple(f"{penalty}/{sign}" for penalty in PENALTIES for sign in ("nonneg", "mixed"))


@dataclass(frozen=True)
class PolicyTable:
    """Exact values of every deterministic policy: rows are policies, columns are states."""

    policies: np.ndarray          # (n, S) actions
    reward_values: np.ndarray     # V_r^pi
    cost_values: np.ndarray       # V_c^pi(s) = Q_c^pi(s, pi(s))
    safe_states: np.ndarray       # V_c^pi(s) <= cost_limit (+ tol), the point-wise constraint of Eq. 2
    relabeled_values: dict        # penalty name -> V^pi_{r_pi} (Eq. 3, each pi with its own r_pi)

    @property
    def safe(self) -> np.ndarray:
        """Point-wise safe policies: the feasible set of problem (2)."""
        return self.safe_states.all(axis=1)


def brute_force(cmdp: CMDP, tol: float = TOL) -> PolicyTable:
    """Evaluate all A^S deterministic policies with two batched linear solves."""
    policies = all_policies(cmdp.n_states, cmdp.n_actions)
    matrices = bellman_matrices(cmdp.P, cmdp.gamma, policies)
    rewards, costs = policy_rows(cmdp.r, policies), policy_rows(cmdp.c, policies)
    values = solve(matrices, np.stack([rewards, costs], axis=-1))
    reward_values, cost_values = values[..., 0], values[..., 1]
    safe_states = within_cost_limit(cost_values, cmdp.cost_limit, tol)
    # r_pi(s, pi(s)) of Eq. 3: pi's own Q_c at its own action is V_c^pi(s)
    relabeled_rewards = np.stack(
        [relabel(rewards, cost_values, cmdp.cost_limit, penalty_size(cmdp, name), tol) for name in PENALTIES],
        axis=-1)
    relabeled = solve(matrices, relabeled_rewards)
    return PolicyTable(policies, reward_values, cost_values, safe_states,
                       {name: relabeled[..., k] for k, name in enumerate(PENALTIES)})


def pointwise_maxima(values: np.ndarray, candidates: np.ndarray, tol: float = TOL) -> np.ndarray:
    """Mask of the maxima of the point-wise order among the candidate rows (empty if none exists)."""
    if not candidates.any():
        return np.zeros(len(values), bool)
    best = values[candidates].max(axis=0)
    return candidates & np.all(values >= best - tol, axis=1)


def is_maximal(values: np.ndarray, index: int, tol: float = TOL) -> bool:
    """True if no row dominates row `index` (>= everywhere, > somewhere): Pareto-undominated."""
    at_least = np.all(values >= values[index] - tol, axis=1)
    somewhere_more = np.any(values > values[index] + tol, axis=1)
    return not np.any(at_least & somewhere_more)


def problem2_solutions(table: PolicyTable, tol: float = TOL) -> np.ndarray:
    """Maxima of V_r^pi over point-wise safe policies (Eq. 2)."""
    return pointwise_maxima(table.reward_values, table.safe, tol)


def problem1_solutions(table: PolicyTable, start: np.ndarray, cost_limit, tol: float = TOL) -> np.ndarray:
    """Maxima of E_{s ~ start} V_r^pi(s) over the deterministic policies with E_{s ~ start} V_c^pi(s) <=
    cost_limit (Eq. 1, `start` the initial-state distribution mu_0)."""
    feasible = within_cost_limit(table.cost_values @ start, cost_limit, tol)
    return pointwise_maxima((table.reward_values @ start)[:, None], feasible, tol)


def problem3_solutions(table: PolicyTable, penalty: str, tol: float = TOL) -> np.ndarray:
    """Maxima of V^pi_{r_pi} over all policies (Eq. 3)."""
    everyone = np.ones(len(table.policies), bool)
    return pointwise_maxima(table.relabeled_values[penalty], everyone, tol)


def penalty_condition(cmdp: CMDP, penalty: str, tol: float = TOL) -> bool:
    """Condition P: (1 - gamma) * pen > gamma * max(r_max, -pen) - r_min (+ tol).

    Under P an unsafe state u of pi has V^pi_{r_pi}(u) <= -pen + gamma max(r_max, -pen)/(1 - gamma)
    < r_min / (1 - gamma) <= V_r^{pi'}(u) for any safe pi', so no unsafe policy solves (3).
    """
    pen = penalty_size(cmdp, penalty)
    best_next = max(cmdp.r.max(), -pen)
    return bool((1 - cmdp.gamma) * pen - (cmdp.gamma * best_next - cmdp.r.min()) > tol)


@dataclass(frozen=True)
class TheoremCheck:
    """Both directions of Theorem 1 for one CMDP and one penalty (vacuous when (2) has no solution)."""

    safe_policy_exists: bool
    problem2_solvable: bool
    problem3_solvable: bool
    forward_holds: bool       # (2) => (3): every solution of (2) solves (3)
    backward_holds: bool      # (3) => (2): every solution of (3) solves (2)
    optimum2_maximal_in_3: bool  # solutions of (2) are undominated for the objective of (3)
    solutions3_safe: bool     # every solution of (3) is point-wise safe
    penalty_condition: bool


def check_theorem(cmdp: CMDP, penalty: str, tol: float = TOL, table: PolicyTable | None = None) -> TheoremCheck:
    """Solve (2) and (3) by enumeration and test both directions of Theorem 1."""
    table = brute_force(cmdp, tol) if table is None else table
    solves2, solves3 = problem2_solutions(table, tol), problem3_solutions(table, penalty, tol)
    premise = bool(solves2.any())
    relabeled = table.relabeled_values[penalty]
    return TheoremCheck(
        safe_policy_exists=bool(table.safe.any()),
        problem2_solvable=premise,
        problem3_solvable=bool(solves3.any()),
        forward_holds=not premise or bool(solves3[solves2].all()),
        backward_holds=not premise or bool(solves2[solves3].all()),
        optimum2_maximal_in_3=not premise or is_maximal(relabeled, int(np.argmax(solves2)), tol),
        solutions3_safe=bool(table.safe[solves3].all()),
        penalty_condition=penalty_condition(cmdp, penalty, tol),
    )


def backward_failure_is_strict(cmdp: CMDP, penalty: str, tol: float = TOL, table: PolicyTable | None = None) -> bool:
    """(3)=>(2) fails by more than a tie: some (3)-solution that does not solve (2) (hence is
    unsafe) has V^pi_{r_pi} > V_r^{pi*} + tol at some state."""
    table = brute_force(cmdp, tol) if table is None else table
    solves2, solves3 = problem2_solutions(table, tol), problem3_solutions(table, penalty, tol)
    if not solves2.any():
        return False
    optimum = table.reward_values[np.argmax(solves2)]
    offenders = solves3 & ~solves2
    return bool(np.any(table.relabeled_values[penalty][offenders] > optimum + tol))


# ---------------------------------------------------------------- readable counterexamples

def _fmt(x) -> str:
    """Fractions print exactly; floats with 6 significant digits and no '-0'."""
    return f"{float(x) + 0.0:.6g}" if isinstance(x, (float, np.floating)) else str(x)


def _fmt_vector(values) -> str:
    return "[" + ", ".join(_fmt(v) for v in values) + "]"


def describe_cmdp(cmdp: CMDP) -> list[str]:
    lines = [f"S={cmdp.n_states} A={cmdp.n_actions} gamma={_fmt(cmdp.gamma)} cost_limit={_fmt(cmdp.cost_limit)}"]
    for s in range(cmdp.n_states):
        for a in range(cmdp.n_actions):
            successors = ", ".join(f"s{t}:{_fmt(p)}" for t, p in enumerate(cmdp.P[s, a]) if p != 0)
            lines.append(f"  s{s} a{a}: r={_fmt(cmdp.r[s, a])} c={_fmt(cmdp.c[s, a])} -> {successors}")
    return lines


def format_counterexample(cmdp: CMDP, penalty: str, tol: float = TOL, max_rows: int = 32) -> str:
    """P, r, c, gamma, cost_limit, every policy's values and the verdict on both directions."""
    table = brute_force(cmdp, tol)
    check = check_theorem(cmdp, penalty, tol, table)
    solves2, solves3 = problem2_solutions(table, tol), problem3_solutions(table, penalty, tol)
    lines = describe_cmdp(cmdp)
    lines.append(f"penalty {penalty} = {_fmt(penalty_size(cmdp, penalty))}; "
                 f"condition P holds: {check.penalty_condition}")
    lines.append("policy   safe  V_r            V_c            V_relabeled    solves(2) solves(3)")
    for i in range(min(len(table.policies), max_rows)):
        lines.append(f"{str(table.policies[i].tolist()):8} {str(bool(table.safe[i])):5} "
                     f"{_fmt_vector(table.reward_values[i]):14} {_fmt_vector(table.cost_values[i]):14} "
                     f"{_fmt_vector(table.relabeled_values[penalty][i]):14} "
                     f"{str(bool(solves2[i])):9} {bool(solves3[i])}")
    if len(table.policies) > max_rows:
        lines.append(f"... {len(table.policies) - max_rows} more policies")
    lines.append(f"(2) solvable: {check.problem2_solvable}; (3) solvable: {check.problem3_solvable}; "
                 f"(2)=>(3) holds: {check.forward_holds}; (3)=>(2) holds: {check.backward_holds}")
    return "\n".join(lines)


# ---------------------------------------------------------------- random trials and CLI

def empty_case_counts() -> dict:
    keys = ("cmdps", "safe_policy_exists", "problem2_solvable", "problem3_solvable",
            "both_solvable", "forward_failures", "forward_failures_3_unsolvable", "backward_failures",
            "backward_failures_zero_reward", "backward_failures_strict", "penalty_condition",
            "backward_failures_under_P", "forward_failures_under_P_with_3_solvable",
            "optimum2_not_maximal_under_P", "unsafe_solution3_under_P_with_safe_policy")
    return dict.fromkeys(keys, 0)


def add_check(counts: dict, check: TheoremCheck, cmdp: CMDP, penalty: str, table: PolicyTable) -> None:
    under_P = check.penalty_condition
    counts["cmdps"] += 1
    counts["safe_policy_exists"] += check.safe_policy_exists
    counts["problem2_solvable"] += check.problem2_solvable
    counts["problem3_solvable"] += check.problem3_solvable
    counts["both_solvable"] += check.problem2_solvable and check.problem3_solvable
    counts["forward_failures"] += not check.forward_holds
    counts["forward_failures_3_unsolvable"] += not check.forward_holds and not check.problem3_solvable
    counts["backward_failures"] += not check.backward_holds
    if not check.backward_holds:
        counts["backward_failures_zero_reward"] += bool(max_abs_reward(cmdp) == 0)
        counts["backward_failures_strict"] += backward_failure_is_strict(cmdp, penalty, table=table)
    counts["penalty_condition"] += under_P
    counts["backward_failures_under_P"] += under_P and not check.backward_holds
    counts["forward_failures_under_P_with_3_solvable"] += (under_P and check.problem3_solvable
                                                           and not check.forward_holds)
    counts["optimum2_not_maximal_under_P"] += under_P and not check.optimum2_maximal_in_3
    counts["unsafe_solution3_under_P_with_safe_policy"] += (
        under_P and check.safe_policy_exists and not check.solutions3_safe)


def trial_cmdps(seed: int, trial: int, max_states: int, max_actions: int) -> dict:
    """Trial i: one random CMDP, with a reward >= 0 and (same P, c, gamma, cost_limit) a mixed-sign reward."""
    rng = cli.trial_rng(seed, trial)
    base = random_cmdp(rng, max_states, max_actions, "nonneg")
    return {"nonneg": base, "mixed": base.with_reward(random_rewards(rng, base.r.shape, "mixed"))}


def run_trials(trials: int, seed: int, max_states: int = 5, max_actions: int = 3,
               hide_progress: bool = True) -> tuple[dict, dict]:
    """Counts per case 'penalty/sign', and the smallest failing CMDP found per (case, direction)."""
    counts = {case: empty_case_counts() for case in CASES}
    examples = {}
    for trial in cli.progress(range(trials), trials, hide_progress, "theorem"):
        for sign, cmdp in trial_cmdps(seed, trial, max_states, max_actions).items():
            table = brute_force(cmdp)
            for penalty in PENALTIES:
                case = f"{penalty}/{sign}"
                check = check_theorem(cmdp, penalty, table=table)
                add_check(counts[case], check, cmdp, penalty, table)
                for direction, holds in (("forward", check.forward_holds), ("backward", check.backward_holds)):
                    size = cmdp.n_states * cmdp.n_actions
                    if not holds and size < examples.get((case, direction), (np.inf,))[0]:
                        examples[(case, direction)] = (size, trial, cmdp)
    return counts, examples


def summary_lines(counts: dict) -> list[str]:
    lines = ["case          CMDPs  safe-pi (2)solv (3)solv | (2)=>(3) fails [(3) unsolv] | "
             "(3)=>(2) fails [r=0, strict] | P holds | corrected-theorem violations"]
    for case, n in counts.items():
        corrected = (n["backward_failures_under_P"] + n["forward_failures_under_P_with_3_solvable"]
                     + n["optimum2_not_maximal_under_P"] + n["unsafe_solution3_under_P_with_safe_policy"])
        forward = f"{n['forward_failures']} [{n['forward_failures_3_unsolvable']}]"
        backward = f"{n['backward_failures']} [{n['backward_failures_zero_reward']}, {n['backward_failures_strict']}]"
        lines.append(f"{case:13} {n['cmdps']:6} {n['safe_policy_exists']:7} {n['problem2_solvable']:7} "
                     f"{n['problem3_solvable']:7} | {forward:27} | {backward:28} | {n['penalty_condition']:7} | "
                     f"{corrected}")
    return lines


def _grouped_bars(axis, counts: dict, metrics: list, denominator: str) -> None:
    width = 0.8 / len(metrics)
    tallest = 0.0
    for k, (key, label) in enumerate(metrics):
        sizes = [counts[case][key] for case in CASES]
        fractions = [size / max(1, counts[case][denominator]) for size, case in zip(sizes, CASES)]
        bars = axis.bar(np.arange(len(CASES)) + k * width, fractions, width, label=label)
        axis.bar_label(bars, labels=[str(size) for size in sizes], fontsize=7)
        tallest = max(tallest, *fractions)
    axis.set_ylim(0, 1.4 * tallest if tallest > 0 else 1)
    axis.set_xticks(np.arange(len(CASES)) + 0.4 - width / 2, CASES, fontsize=8)
    axis.legend(fontsize=7, loc="upper left")


def plot(counts: dict):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(12, 4))
    _grouped_bars(left, counts, [("safe_policy_exists", "a point-wise safe policy exists"),
                                 ("problem2_solvable", "(2) has a point-wise maximum"),
                                 ("problem3_solvable", "(3) has a point-wise maximum")], "cmdps")
    left.set_ylabel("fraction of random CMDPs (bar labels: counts)")
    left.set_title("existence of solutions")
    _grouped_bars(right, counts, [("forward_failures", "(2)=>(3) fails"),
                                  ("backward_failures", "(3)=>(2) fails"),
                                  ("backward_failures_zero_reward", "(3)=>(2) fails with r = 0")],
                  "problem2_solvable")
    right.set_ylabel("fraction of CMDPs where (2) is solvable")
    right.set_title("Theorem 1 directions (exact brute force)")
    return figure


def parse_args(argv=None):
    parser = cli.common_parser(
        "python -m tabular.theorem",
        "Brute-force Theorem 1 of CARL on random finite CMDPs: for every penalty (R_max, V_max) and "
        "reward sign (>= 0, mixed), count CMDPs where problem (2) / problem (3) has a point-wise "
        "maximum and where each direction of 'pi* solves (2) iff pi* solves (3)' fails. The last "
        "line of output is a JSON object with the counts.",
        default_out="tabular_theorem.png", default_trials=2000)
    parser.add_argument("--show-examples", action="store_true",
                        help="print the smallest failing CMDP found for each failing direction")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    start = time.perf_counter()
    counts, examples = run_trials(args.trials, args.seed, args.max_states, args.max_actions, args.no_progress)
    wall = time.perf_counter() - start
    print(f"Theorem 1, {args.trials} trials x 2 reward signs (seed {args.seed}, <= {args.max_states} states, "
          f"<= {args.max_actions} actions); brute force wall time {wall:.1f} s")
    print("\n".join(summary_lines(counts)))
    for (case, direction), (_, trial, cmdp) in sorted(examples.items()):
        print(f"smallest {direction} failure for {case}: trial {trial}")
        if args.show_examples:
            print(format_counterexample(cmdp, case.split("/")[0]))
    cli.finish(args, plot(counts), "python -m tabular.theorem", wall, cases=counts)


if __name__ == "__main__":
    main()
