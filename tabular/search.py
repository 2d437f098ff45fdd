"""Hypothesis searches that find and shrink minimal counterexamples to Theorem 1, §5.1 cycles and
CMDPs on which the small-step iteration (tabular.incremental) does not converge.

Each search looks for a CMDP satisfying a condition, trying 1, 2, ... states in turn so the
result is minimal in S first and then shrunk by hypothesis. ``python -m tabular.search`` prints
every minimal example readably (the examples hard-coded in tests/test_tabular_theorem.py,
tests/test_tabular_oscillation.py and tests/test_tabular_incremental.py were produced this way).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from hypothesis import HealthCheck, find, settings
from hypothesis.errors import NoSuchExample

from tabular.cli import OneLineErrorParser, bounded_int
from tabular.cmdp import CMDP
from tabular.evaluation import cost_q_of_policies, policy_iteration, q_of_policy
from tabular.incremental import StepSizes, fails_to_converge, run_cmdp
from tabular.oscillation import VARIANTS_BY_NAME, Variant, run_iteration
from tabular.relabel import max_abs_reward, relabeled_reward
from tabular.strategies import cmdps
from tabular.theorem import backward_failure_is_strict, check_theorem, format_counterexample


def search_settings(max_examples: int) -> settings:
    return settings(max_examples=max_examples, derandomize=True, database=None, deadline=None,
                    suppress_health_check=list(HealthCheck))


@dataclass(frozen=True)
class Search:
    name: str
    description: str
    condition: Callable[[CMDP], bool]
    reward_sign: str = "nonneg"
    gammas: tuple = (0.5, 0.75, 0.9, 0.25)
    max_states: int = 3
    max_reward: int = 2


def forward_fails(penalty: str):
    """(2) => (3) fails: a solution of (2) is not a solution of (3)."""
    return lambda cmdp: not check_theorem(cmdp, penalty).forward_holds


def backward_fails(penalty: str, strict: bool = False, zero_reward: bool = False):
    """(3) => (2) fails with a non-zero reward (or, zero_reward=True, with r = 0 and penalty 0);
    strict: the offending (3)-solution beats the (2)-optimum somewhere (not a mere tie)."""
    def condition(cmdp: CMDP) -> bool:
        if (max_abs_reward(cmdp) == 0) != zero_reward:
            return False
        if check_theorem(cmdp, penalty).backward_holds:
            return False
        return not strict or backward_failure_is_strict(cmdp, penalty)
    return condition


def solve_margin(cmdp: CMDP, variant: Variant, policy) -> float:
    """Smallest gap between the best and second-best action of Q* in the MDP relabeled with
    Q_c^policy: > 0 means the exact solve of step 3 of §5.1 has no ties."""
    if cmdp.n_actions == 1:
        return np.inf
    q_cost = cost_q_of_policies(cmdp.P, cmdp.c, cmdp.gamma, policy)[0]
    reward = relabeled_reward(cmdp, q_cost, variant.penalty)
    optimum = policy_iteration(cmdp.P, reward, cmdp.gamma, canonical=True)
    q_star = np.sort(q_of_policy(cmdp.P, cmdp.gamma, reward, optimum), axis=1)
    return float(np.min(q_star[:, -1] - q_star[:, -2]))


INCREMENTAL_EQUAL_STEPS = StepSizes(0.1, 0.1, 0.1)      # carl.py-like: both critics and the actor at one rate
INCREMENTAL_FAST_CRITICS = StepSizes(1.0, None, 0.03)   # two time scales: critics much faster than the actor


def cycles_without_ties(variant_name: str, margin: float = 1e-6):
    """The exact iteration of `variant_name` cycles and every solve on the cycle is tie-free."""
    variant = VARIANTS_BY_NAME[variant_name]
    def condition(cmdp: CMDP) -> bool:
        result = run_iteration(cmdp, variant)
        return result.kind == "cycle" and all(
            solve_margin(cmdp, variant, np.array(policy)) > margin for policy in result.cycle)
    return condition


SEARCHES = (
    Search("forward/R_max/nonneg", "(2)=>(3) fails, R_max penalty, r >= 0", forward_fails("R_max")),
    Search("forward/R_max/mixed", "(2)=>(3) fails, R_max penalty, mixed-sign r", forward_fails("R_max"), "mixed"),
    Search("forward/V_max/nonneg", "(2)=>(3) fails, V_max penalty, r >= 0", forward_fails("V_max")),
    Search("forward/V_max/mixed", "(2)=>(3) fails, V_max penalty, mixed-sign r", forward_fails("V_max"), "mixed"),
    Search("backward/zero-reward", "(3)=>(2) fails when r = 0 (penalty 0), any penalty rule",
           backward_fails("V_max", zero_reward=True)),
    Search("backward/R_max/nonneg/tie", "(3)=>(2) fails, R_max, r >= 0, r != 0",
           backward_fails("R_max")),
    Search("backward/R_max/nonneg/strict", "(3)=>(2) fails strictly, R_max, r >= 0, gamma > 1/2",
           backward_fails("R_max", strict=True), gammas=(0.75, 0.9)),
    Search("backward/R_max/mixed", "(3)=>(2) fails strictly, R_max, mixed-sign r",
           backward_fails("R_max", strict=True), "mixed"),
    Search("backward/V_max/mixed", "(3)=>(2) fails strictly, V_max, mixed-sign r",
           backward_fails("V_max", strict=True), "mixed", max_reward=1),
    Search("cycle/full relabel R_max", "the full-step relabel iteration cycles, no ties in any solve",
           cycles_without_ties("full relabel R_max")),
    Search("incremental/equal steps", "the small-step iteration does not converge at a_c = a_r = a_pi = 0.1",
           fails_to_converge(INCREMENTAL_EQUAL_STEPS)),
    Search("incremental/equal steps, large", "... and pi keeps moving by >= 0.25 (a_c = a_r = a_pi = 0.1)",
           fails_to_converge(INCREMENTAL_EQUAL_STEPS, min_amplitude=0.25)),
    Search("incremental/fast critics", "no convergence with a_c = 1, exact Q_r and a_pi = 0.03",
           fails_to_converge(INCREMENTAL_FAST_CRITICS)),
)
SEARCHES_BY_NAME = {search.name: search for search in SEARCHES}


def minimal_example(search: Search, max_examples: int = 3000, max_actions: int = 2) -> CMDP:
    """Smallest number of states first, then hypothesis shrinking; raises NoSuchExample."""
    for n_states in range(1, search.max_states + 1):
        strategy = cmdps(min_states=n_states, max_states=n_states, max_actions=max_actions,
                         reward_sign=search.reward_sign, gammas=search.gammas,
                         max_reward=search.max_reward)
        try:
            return find(strategy, search.condition, settings=search_settings(max_examples))
        except NoSuchExample:
            continue
    raise NoSuchExample(search.description)


def as_literal(cmdp: CMDP) -> str:
    """make_cmdp(...) arguments that rebuild the example (floats printed exactly)."""
    return (f"P={cmdp.P.tolist()},\nr={cmdp.r.tolist()},\nc={cmdp.c.tolist()},\n"
            f"gamma={cmdp.gamma!r}, cost_limit={cmdp.cost_limit!r}")


def main(argv=None) -> None:
    parser = OneLineErrorParser(
        prog="python -m tabular.search",
        description="Find and shrink (hypothesis, derandomized) minimal counterexamples to each "
                    "failing direction of Theorem 1, a tie-free cycle of the §5.1 iteration and "
                    "CMDPs on which the small-step iteration (tabular.incremental) does not converge.")
    parser.add_argument("--only", choices=list(SEARCHES_BY_NAME), help="run a single search")
    parser.add_argument("--max-examples", type=bounded_int(1), default=3000, help="hypothesis examples per state count")
    args = parser.parse_args(argv)
    for search in [SEARCHES_BY_NAME[args.only]] if args.only else SEARCHES:
        print(f"===== {search.name}: {search.description}")
        try:
            cmdp = minimal_example(search, args.max_examples)
        except NoSuchExample:
            print("no example found")
            continue
        penalty = "V_max" if "V_max" in search.name or "zero" in search.name else "R_max"
        print(format_counterexample(cmdp, penalty))
        if search.name.startswith("cycle"):
            print(run_iteration(cmdp, VARIANTS_BY_NAME["full relabel R_max"]))
        if search.name.startswith("incremental"):
            for steps in (INCREMENTAL_EQUAL_STEPS, INCREMENTAL_FAST_CRITICS):
                result = run_cmdp(cmdp, steps)
                print(f"{steps.name}: {result.kind[0]}, period {result.period[0]}, "
                      f"amplitude {result.amplitude[0]:.4f}")
        print(as_literal(cmdp))


if __name__ == "__main__":
    main()
