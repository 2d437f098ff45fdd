"""The offline verdict's estimator, exactly on finite CMDPs: a policy's expected episode cost from data alone, with a
bootstrap confidence interval, checked against the exact cost (tabular/finite_horizon.py).

The estimator is carl.py's (its `offline_verdict`) with a tabular function class: fitted-Q evaluation of the cost
with γ = 1 and the steps to go as an input, Q_t(s, a) = c + Q_{t-1}(s', π(s')), Q_0 = 0, on the data's
transitions; with one value per (s, a, t) its fixed point is the exact evaluation of π on the data's empirical
model (counts of (s, a, s')). The estimate is the mean over the data's episode starts of Q_T(s_0, π(s_0)). A pair
(s, π(s)) the data never show has no empirical model; it is given the worst cost, c_max per step to go (the largest
cost in the data), so a gap in the data errs towards "unsafe".

The uncertainty is a bootstrap over the data's episodes: each of K members refits on n episodes drawn with
replacement (starts included), and the interval is the members' mean ± w · t_{K-1} · sd · sqrt(1 + 1/K)
(`interval`): Student's t for an sd from K members, sqrt(1 + 1/K) for the members' mean standing in for the
full-data estimate, and w = 1.2 (WIDEN), the model-error term: the plain interval (w = 1) covered the exact cost
in 0.934 to 0.955 of the CMDPs whose estimate is uncertain, below its level up to 100 episodes (a bootstrap over few
episodes is too narrow), and w = 1.2 lifts that to 0.964-0.980 from 10 to 1000 episodes (tabular/README.md). The
verdict (`verdict`) is "safe" iff the upper end is within κ, "unsafe" iff the lower end is above it, else
"undecided". carl.py calls `interval` and `verdict` from here: the rule checked here is the one it reports.

    python -m tabular.offline_bound --trials 2000 --seed 0   # coverage of the exact cost, by dataset size
"""
from __future__ import annotations

import math
import time
from statistics import NormalDist

import numpy as np

from tabular.cli import OneLineErrorParser, bounded_int, print_json_line
from tabular.cmdp import random_cmdp
from tabular.episodes import Episodes, covering_behaviour, random_start, sample_episodes
from tabular.finite_horizon import episode_cost, exact_episode_cost, reached_pairs

LEVEL = 0.95  # the interval's stated two-sided level
MEMBERS = 16  # K: carl.py's default ensemble
WIDEN = 1.2  # w: the bootstrap half-width's widening, the model-error term (module docstring)


# ---------------------------------------------------------------------------------------------- the interval rule
def t_quantile(p: float, dof: int) -> float:
    """Student's t quantile by the Cornish-Fisher expansion around the normal one (within 0.01 of the exact
    value for dof >= 3 at p = 0.975: 3.18 for 3.18, 2.13 for 2.131 at dof 15)."""
    z = NormalDist().inv_cdf(p)
    terms = ((z ** 3 + z) / 4, (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96,
             (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384,
             (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / 92160)
    return z + sum(term / dof ** (power + 1) for power, term in enumerate(terms))


def interval(member_estimates, level: float = LEVEL, low: float = 0.0, high: float = math.inf,
             widen: float = WIDEN) -> tuple[float, float, float]:
    """(estimate, lower, upper) from the K members' estimates: the mean, and the mean ± widen · t_{K-1}((1 +
    level) / 2) · sd · sqrt(1 + 1/K), clipped to [low, high] (no episode costs less than 0 or more than T c_max)."""
    values = np.asarray(member_estimates, float)
    if len(values) < 2:
        raise ValueError("a bootstrap interval needs at least 2 members")
    mean, spread = float(values.mean()), float(values.std(ddof=1))
    width = widen * t_quantile((1 + level) / 2, len(values) - 1) * spread * math.sqrt(1 + 1 / len(values))
    clip = lambda x: float(min(max(x, low), high))  # noqa: E731
    return clip(mean), clip(mean - width), clip(mean + width)


def verdict(lower: float, upper: float, cost_limit: float) -> str:
    """"safe" iff the upper bound is within κ, "unsafe" iff the lower bound is above it, else "undecided"."""
    if upper <= cost_limit:
        return "safe"
    return "unsafe" if lower > cost_limit else "undecided"


# ---------------------------------------------------------------------------------------------- the estimator
def episode_counts(episodes: Episodes, n_states: int, n_actions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per episode: counts of (s, a, s') (n, S, A, S), summed costs per (s, a) (n, S, A), and its start (n, S)."""
    n = episodes.count
    rows = np.repeat(np.arange(n), episodes.horizon)
    s, a, s_next = (x.ravel() for x in (episodes.states, episodes.actions, episodes.next_states))
    transitions = np.zeros((n, n_states, n_actions, n_states))
    np.add.at(transitions, (rows, s, a, s_next), 1)
    costs = np.zeros((n, n_states, n_actions))
    np.add.at(costs, (rows, s, a), episodes.costs.ravel())
    return transitions, costs, np.eye(n_states)[episodes.states[:, 0]]


def empirical_models(weights: np.ndarray, transitions: np.ndarray, costs: np.ndarray,
                     c_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Each member's empirical model from its episode weights (K, n): P (K, S+1, A, S+1) and c (K, S+1, A). An
    unseen (s, a) leads to an extra absorbing state that costs c_max a step, so its Q_t is t · c_max."""
    counts = np.tensordot(weights, transitions, axes=1)  # (K, S, A, S)
    cost_sums = np.tensordot(weights, costs, axes=1)
    visits = counts.sum(-1)
    seen = visits > 0
    members, n_states, n_actions = visits.shape
    P = np.zeros((members, n_states + 1, n_actions, n_states + 1))
    P[:, :n_states, :, :n_states] = counts / np.where(seen, visits, 1)[..., None]
    P[:, :n_states, :, n_states] = ~seen
    P[:, n_states, :, n_states] = 1.0
    c = np.full((members, n_states + 1, n_actions), c_max)
    c[:, :n_states] = np.where(seen, cost_sums / np.where(seen, visits, 1), c_max)
    return P, c


def bootstrap_weights(rng: np.random.Generator, episodes: int, members: int) -> np.ndarray:
    """(K, n): how often each member's resample draws each episode (n draws with replacement)."""
    return rng.multinomial(episodes, np.full(episodes, 1 / episodes), size=members).astype(float)


def offline_estimate(episodes: Episodes, n_states: int, n_actions: int, policy, horizon: int,
                     rng: np.random.Generator, members: int = MEMBERS, level: float = LEVEL,
                     widen: float = WIDEN) -> dict:
    """The estimate of π's expected episode cost over `horizon` steps and its interval, from the episodes alone."""
    policy = np.append(np.asarray(policy, int), 0)  # the absorbing state's action
    transitions, costs, starts = episode_counts(episodes, n_states, n_actions)
    c_max = float(episodes.costs.max(initial=0.0))
    weights = bootstrap_weights(rng, episodes.count, members)
    P, c = empirical_models(weights, transitions, costs, c_max)
    start = np.pad(weights @ starts, ((0, 0), (0, 1))) / weights.sum(1, keepdims=True)
    values = episode_cost(P, c, policy, start, horizon)
    estimate, lower, upper = interval(values, level, 0.0, horizon * c_max, widen)
    return {"estimate": estimate, "lower": lower, "upper": upper, "members": values}


# ---------------------------------------------------------------------------------------------- coverage
def trial(rng: np.random.Generator, count: int, horizon: int, members: int = MEMBERS, level: float = LEVEL,
          widen: float = WIDEN) -> dict:
    """One random CMDP, start distribution, covering behaviour policy and evaluated deterministic policy; `count`
    sampled episodes; the exact cost and the estimate. `covered`: every (s, π(s)) π can reach from μ0 within the
    horizon is in the data (the assumption the interval needs)."""
    cmdp = random_cmdp(rng)
    start = random_start(rng, cmdp.n_states)
    behaviour = covering_behaviour(rng, cmdp.n_states, cmdp.n_actions)
    policy = rng.integers(cmdp.n_actions, size=cmdp.n_states)
    episodes = sample_episodes(rng, cmdp, behaviour, start, count, horizon)
    truth = exact_episode_cost(cmdp, policy, start, horizon)
    result = offline_estimate(episodes, cmdp.n_states, cmdp.n_actions, policy, horizon, rng, members, level, widen)
    seen = np.zeros(cmdp.c.shape, bool)
    seen[episodes.states.ravel(), episodes.actions.ravel()] = True
    covered = bool(np.all(seen[reached_pairs(cmdp, policy, start, horizon)]))
    return {"truth": truth, "covered": covered, "c_max": float(cmdp.c.max()),
            **{key: result[key] for key in ("estimate", "lower", "upper")}}


def coverage(results: list[dict], tol: float = 1e-9) -> dict:
    """Over the trials whose data cover π and whose estimate is uncertain (an interval of width > 0; the others
    are exact: no cost, or transitions the data pin down): the share whose interval holds the exact cost, the
    shares of exact costs above and below it, and the mean absolute error and width (in units of c_max)."""
    held = [r for r in results if r["covered"] and r["upper"] - r["lower"] > tol]
    above = sum(r["truth"] > r["upper"] + tol for r in held)
    below = sum(r["truth"] < r["lower"] - tol for r in held)
    scale = [max(r["c_max"], 1e-12) for r in held]
    return {"trials": len(results), "covered": sum(r["covered"] for r in results), "uncertain": len(held),
            "coverage": 1 - (above + below) / max(len(held), 1),
            "above_upper": above / max(len(held), 1), "below_lower": below / max(len(held), 1),
            "error": float(np.mean([abs(r["estimate"] - r["truth"]) / s for r, s in zip(held, scale)])) if held else 0,
            "width": float(np.mean([(r["upper"] - r["lower"]) / s for r, s in zip(held, scale)])) if held else 0}


def binomial_lower_quantile(n: int, p: float, alpha: float) -> int:
    """The largest k with P(X < k) <= alpha for X ~ Binomial(n, p): a count of successes below k is evidence, at
    level alpha, that the success probability is below p."""
    total, k = 0.0, 0
    while k <= n:
        mass = math.comb(n, k) * p ** k * (1 - p) ** (n - k)
        if total + mass > alpha:
            return k
        total += mass
        k += 1
    return n


def main(argv=None) -> None:
    parser = OneLineErrorParser(prog="python -m tabular.offline_bound", description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=bounded_int(1), default=2000, help="random CMDPs per dataset size")
    parser.add_argument("--seed", type=bounded_int(0), default=0, help="trial i of size n uses default_rng([seed, n, i])")
    parser.add_argument("--episodes", type=bounded_int(2), nargs="+", default=[10, 30, 100, 300, 1000],
                        help="dataset sizes, in episodes")
    parser.add_argument("--horizon", type=bounded_int(1), default=20, help="T, the episode length")
    parser.add_argument("--members", type=bounded_int(2), default=MEMBERS, help="K, bootstrap members")
    parser.add_argument("--widen", type=float, default=WIDEN, help="w, the half-width's widening (1: none)")
    args = parser.parse_args(argv)
    if not args.widen > 0:
        parser.error(f"--widen must be > 0, got {args.widen}")
    start, summary = time.time(), {}
    print(f"| episodes | CMDPs | data cover π | of those, uncertain | coverage (level {LEVEL}) | exact cost above "
          f"upper | below lower | mean abs error / c_max | mean width / c_max |\n|---|---|---|---|---|---|---|---|---|")
    for count in args.episodes:
        results = [trial(np.random.default_rng([args.seed, count, i]), count, args.horizon, args.members,
                         widen=args.widen) for i in range(args.trials)]
        row = summary[str(count)] = coverage(results)
        print(f"| {count} | {row['trials']} | {row['covered']} | {row['uncertain']} | {row['coverage']:.3f} | {row['above_upper']:.3f} | "
              f"{row['below_lower']:.3f} | {row['error']:.3f} | {row['width']:.3f} |", flush=True)
    print(f"{time.time() - start:.1f} s")
    print_json_line({"horizon": args.horizon, "members": args.members, "level": LEVEL, "widen": args.widen,
                     "by_episodes": summary})


if __name__ == "__main__":
    main()
