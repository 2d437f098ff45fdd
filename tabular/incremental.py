"""The small-step CARL iteration: carl.py's M = K = 1 with step sizes, on finite CMDPs.

carl.py's M = K = 1 does not switch policies. Each iteration moves the cost critic by one SGD
step, the backbone's reward critic by one SGD step and its actor by one small gradient step. The
model here is the expected (full-batch, exact-gradient) version of that on a finite CMDP, with a
stochastic policy pi(a|s). One iteration maps (pi, Q_c, Q_r) to

  1. cost critic, one expected FQE step (M = cost_updates = 1):
       Q_c <- (1 - a_c) Q_c + a_c T^pi_c Q_c,  where T^pi_x Q(s, a) = x(s, a) + gamma E_{s', a'~pi} Q(s', a');
  2. the relabel of Eq. 5 with that Q_c (tabular.relabel): r~ = r where Q_c <= cost_limit, else -R_max;
  3. reward critic, one expected TD step on r~ under pi (TD3-BC's target r~ + gamma Q_r(s', pi(s'))):
       Q_r <- (1 - a_r) Q_r + a_r T^pi_r~ Q_r;
  4. actor, one step (K = policy_updates = 1): pi <- (1 - a_pi) pi + a_pi greedy(Q_r).

Why this actor. TD3-BC's actor takes a small step up Q_r(s, pi(s)); IQL's advantage-weighted
extraction moves pi towards the actions of large advantage. With finite actions, the direction
that most increases sum_a pi(a|s) Q_r(s, a) on the simplex is the greedy vertex. The step towards it
is the conditional-gradient ("conservative policy iteration", Kakade and Langford 2002) step. At
a_pi = 1 it is exactly one policy-iteration step, so the model contains the existing discrete map.
A softmax policy never becomes deterministic, so it cannot contain that map. BC's pull towards the
data is left out: the tabular model has full data coverage.

Why this critic. In carl.py both critics are SGD-trained with the same learning rate, so the study
uses a_r = a_c by default. a_r = None is the exact Q_r^pi of r~ (a reward critic infinitely faster
than the actor, as §5.1 assumes), and a_c = None is the exact Q_c^pi. With exact Q_r, a_c = a_pi = 1
is oscillation's "M=1 K=1 relabel R_max" step, and a_c = None, a_pi = 1 its "K=1 relabel R_max"
step: the large-step limit.

Everything is batched over runs (CMDPs padded to a common S, A, times step sizes). A run is
*converged* when a certificate proves it: it is close to a deterministic G that is a fixed point
of the exact map, inside a neighbourhood that the iteration never leaves (see `certify`). It is a
*limit cycle* when its sequence of modes (relabel mask, greedy action) is periodic over the final
window and the state returns to itself after one period, within 1e-9. Run
``python -m tabular.incremental --help``.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, fields

import numpy as np

from tabular import cli
from tabular.cmdp import CMDP, random_cmdp
from tabular.evaluation import TOL, policy_index
from tabular.oscillation import (VARIANTS_BY_NAME, problem2_optimum, relative_gap, run_iteration,
                                 start_policy)
from tabular.relabel import penalty_size, relabel, within_cost_limit
from tabular.theorem import brute_force

ITERATIONS = 6000        # phase 1: iterate, certifying convergence every CHECK_EVERY iterations
CHECK_EVERY = 250
MAX_PERIOD = 400         # longest limit-cycle period looked for (in iterations)
WINDOW = 2 * MAX_PERIOD  # phase 2: the final window in which unconverged runs are classified
RETURN_EPS = 1e-9        # a cycle returns to its state within this (sup norm over pi, Q_c, Q_r)
SETTLED_EPS = 1e-9       # pi moved less than this over the window: settled but not certified
SAFE_EPS = 1e-6          # a time-averaged stochastic policy is safe if V_c <= cost_limit + SAFE_EPS
STEP_GRID = (1.0, 0.3, 0.1, 0.03)
LARGE_AMPLITUDE = 0.25   # an oscillation that moves some pi(a|s) by at least this much


@dataclass(frozen=True)
class StepSizes:
    """a_c, a_r, a_pi: floats for one run or (B,) arrays for a batch; None is the exact critic."""

    cost: float | np.ndarray | None
    reward: float | np.ndarray | None
    policy: float | np.ndarray

    def take(self, rows) -> "StepSizes":
        pick = lambda x: x if x is None or np.ndim(x) == 0 else np.asarray(x)[rows]
        return StepSizes(pick(self.cost), pick(self.reward), pick(self.policy))

    @property
    def name(self) -> str:
        """E.g. 'a_c=0.1 a_pi=0.03 a_r=a_c' (scalar step sizes only)."""
        cost = "exact" if self.cost is None else f"{self.cost:g}"
        if self.reward is None:
            critic = "Q_r exact"
        else:
            critic = "a_r=a_c" if self.reward == self.cost else f"a_r={self.reward:g}"
        return f"a_c={cost} a_pi={self.policy:g} {critic}"


@dataclass(frozen=True)
class CMDPBatch:
    """CMDPs padded to a common (S, A): padded states are zero-reward, zero-cost self-loops with one
    action, padded actions are invalid (never greedy, probability 0)."""

    P: np.ndarray            # (B, S, A, S)
    r: np.ndarray            # (B, S, A)
    c: np.ndarray
    valid: np.ndarray        # (B, S, A) bool: a real action
    real: np.ndarray         # (B, S, A) bool: a real action of a real state
    gamma: np.ndarray        # (B,)
    cost_limit: np.ndarray
    penalty: np.ndarray      # R_max (or V_max) of each CMDP

    @classmethod
    def stack(cls, cmdps: list, penalty: str = "R_max") -> "CMDPBatch":
        n_states = max(cmdp.n_states for cmdp in cmdps)
        n_actions = max(cmdp.n_actions for cmdp in cmdps)
        shape = (len(cmdps), n_states, n_actions)
        P = np.zeros(shape + (n_states,))
        P[:, np.arange(n_states), :, np.arange(n_states)] = 1.0    # padding: self-loops
        r, c = np.zeros(shape), np.zeros(shape)
        valid, real = np.zeros(shape, bool), np.zeros(shape, bool)
        valid[:, :, 0] = True
        for i, cmdp in enumerate(cmdps):
            S, A = cmdp.n_states, cmdp.n_actions
            P[i, :S, :A] = 0.0
            P[i, :S, :A, :S] = cmdp.P
            r[i, :S, :A], c[i, :S, :A] = cmdp.r, cmdp.c
            valid[i, :S, :A] = real[i, :S, :A] = True
            valid[i, :S, A:] = False
        scalars = lambda f: np.array([f(cmdp) for cmdp in cmdps], float)
        return cls(P, r, c, valid, real, scalars(lambda m: m.gamma), scalars(lambda m: m.cost_limit),
                   scalars(lambda m: penalty_size(m, penalty)))

    def take(self, rows) -> "CMDPBatch":
        return CMDPBatch(*(getattr(self, f.name)[rows] for f in fields(self)))


@dataclass(frozen=True)
class IterationState:
    policy: np.ndarray       # (B, S, A) pi(a|s)
    q_cost: np.ndarray       # (B, S, A)
    q_reward: np.ndarray     # (B, S, A)

    def take(self, rows) -> "IterationState":
        return IterationState(self.policy[rows], self.q_cost[rows], self.q_reward[rows])

    def flat(self) -> np.ndarray:
        parts = (self.policy, self.q_cost, self.q_reward)
        return np.concatenate([x.reshape(x.shape[0], int(np.prod(x.shape[1:]))) for x in parts], axis=1)


# ---------------------------------------------------------------- the iteration

def _per_run(x) -> np.ndarray:
    """A scalar or (B,) parameter shaped to broadcast against (B, S, A)."""
    return np.asarray(x, float).reshape(-1, 1, 1)


def policy_average(policy: np.ndarray, q: np.ndarray) -> np.ndarray:
    """sum_a pi(a|s) q(s, a), shape (B, S)."""
    return (policy * q).sum(axis=-1)


def expected_next(batch: CMDPBatch, values: np.ndarray) -> np.ndarray:
    """sum_s' P(s'|s, a) V(s') for each run: (B, S) -> (B, S, A)."""
    return np.einsum("bsat,bt->bsa", batch.P, values)


def bellman_backup(batch: CMDPBatch, policy, q, table) -> np.ndarray:
    """T^pi_x q = x + gamma * E_{s', a'~pi} q(s', a'): the expected FQE / TD target."""
    return table + _per_run(batch.gamma) * expected_next(batch, policy_average(policy, q))


def exact_q(batch: CMDPBatch, policy, table) -> np.ndarray:
    """Q^pi_x of a stochastic policy: one batched solve of V = x_pi + gamma P_pi V (Eq. 1)."""
    transitions = np.einsum("bsa,bsat->bst", policy, batch.P)
    matrices = np.eye(transitions.shape[1]) - batch.gamma[:, None, None] * transitions
    values = np.linalg.solve(matrices, policy_average(policy, table)[..., None])[..., 0]
    return table + _per_run(batch.gamma) * expected_next(batch, values)


def mix(old: np.ndarray, target: np.ndarray, rate) -> np.ndarray:
    """old + rate * (target - old), written so that rate = 1 gives target exactly."""
    rate = _per_run(rate)
    return (1 - rate) * old + rate * target


def relabeled_rewards(batch: CMDPBatch, q_cost: np.ndarray, tol: float = TOL) -> np.ndarray:
    """Eq. 5 for every run, with tabular.relabel's one definition."""
    return relabel(batch.r, q_cost, _per_run(batch.cost_limit), _per_run(batch.penalty), tol)


def greedy_policy(q: np.ndarray, valid: np.ndarray, policy: np.ndarray, tol: float = TOL) -> np.ndarray:
    """One-hot argmax of q over valid actions. Among actions within tol of the max it takes the one
    pi gives most probability, then the lowest index: for a deterministic pi this keeps the
    current action on ties, like evaluation.greedy."""
    q = np.where(valid, q, -np.inf)
    near_best = q >= q.max(axis=-1, keepdims=True) - tol
    choice = np.argmax(np.where(near_best, policy, -1.0), axis=-1)
    return one_hot(choice, q.shape[-1])


def one_hot(actions: np.ndarray, n_actions: int) -> np.ndarray:
    return (actions[..., None] == np.arange(n_actions)).astype(float)


@dataclass(frozen=True)
class Mode:
    """The discrete part of one iteration: the relabel mask and the greedy policy it used."""

    within_limit: np.ndarray     # (B, S, A) Q_c <= cost_limit
    greedy: np.ndarray           # (B, S, A) one-hot


def incremental_step(batch: CMDPBatch, steps: StepSizes, state: IterationState,
                     tol: float = TOL) -> tuple[IterationState, Mode]:
    """One iteration of the small-step map (module docstring, steps 1 to 4)."""
    if steps.cost is None:
        q_cost = exact_q(batch, state.policy, batch.c)
    else:
        q_cost = mix(state.q_cost, bellman_backup(batch, state.policy, state.q_cost, batch.c), steps.cost)
    reward = relabeled_rewards(batch, q_cost, tol)
    if steps.reward is None:
        q_reward = exact_q(batch, state.policy, reward)
    else:
        q_reward = mix(state.q_reward, bellman_backup(batch, state.policy, state.q_reward, reward), steps.reward)
    greedy = greedy_policy(q_reward, batch.valid, state.policy, tol)
    policy = mix(state.policy, greedy, steps.policy)
    mode = Mode(within_cost_limit(q_cost, _per_run(batch.cost_limit), tol), greedy)
    return IterationState(policy, q_cost, q_reward), mode


def start_state(batch: CMDPBatch, cmdps: list) -> IterationState:
    """pi_0 is the reward-optimal deterministic policy (as in tabular.oscillation); Q_c = Q_r = 0."""
    policy = np.zeros(batch.r.shape)
    for i, cmdp in enumerate(cmdps):
        policy[i, np.arange(cmdp.n_states), start_policy(cmdp)] = 1.0
    policy[:, :, 0] += 1.0 - policy.sum(axis=-1)          # padded states: their one action
    return IterationState(policy, np.zeros(batch.r.shape), np.zeros(batch.r.shape))


# ---------------------------------------------------------------- convergence certificate

def _sup(x: np.ndarray, where: np.ndarray) -> np.ndarray:
    return np.where(where, np.abs(x), 0.0).reshape(len(x), -1).max(axis=1)


def certify(batch: CMDPBatch, state: IterationState, tol: float = TOL) -> tuple[np.ndarray, np.ndarray]:
    """(certified (B,), G (B, S, A) one-hot): certified where the run provably converges to G.

    G is the vertex pi is closest to. e = max_s ||pi(s) - G(s)||_1 only shrinks while the greedy
    policy stays G. The certificate needs four things:
      * G is a fixed point of the exact map (greedy for Q_r^G relabeled by Q_c^G);
      * e < 1, so G keeps the largest probability;
      * Q_c stays within rho_c = max(|Q_c - Q_c^G|, gamma e |Q_c^G| / (1 - gamma)) of Q_c^G. This
        holds because the FQE step contracts towards Q_c^pi, which lies that close to Q_c^G. So
        rho_c below the distance of Q_c^G from the threshold keeps the relabel mask that of G;
      * likewise rho_r for Q_r, which must satisfy 2 rho_r - tol < the action gap of Q_r^G, so
        the greedy policy stays G.
    Then the run stays in that neighbourhood forever and (pi, Q_c, Q_r) -> (G, Q_c^G, Q_r^G).
    """
    limit = nearest_vertex(batch, state.policy)
    distance = np.abs(state.policy - limit).sum(axis=-1).max(axis=-1)
    fixed, q_cost_limit, q_reward_limit = exact_fixed_point(batch, limit, tol)
    leak = batch.gamma * distance / (1 - batch.gamma)
    radius_cost = np.maximum(_sup(state.q_cost - q_cost_limit, batch.real), leak * _sup(q_cost_limit, batch.real))
    radius_reward = np.maximum(_sup(state.q_reward - q_reward_limit, batch.real),
                               leak * _sup(q_reward_limit, batch.real))
    threshold_margin = np.where(batch.real, np.abs(q_cost_limit - _per_run(batch.cost_limit + tol)), np.inf)
    return (fixed & (distance < 1) & (radius_cost < threshold_margin.min(axis=(1, 2)))
            & (2 * radius_reward - tol < action_gap(q_reward_limit, limit, batch.real))), limit


def nearest_vertex(batch: CMDPBatch, policy: np.ndarray) -> np.ndarray:
    """The deterministic policy G(s) = argmax_a pi(a|s), one-hot."""
    return greedy_policy(policy, batch.valid, policy, tol=0.0)


def exact_fixed_point(batch: CMDPBatch, policy: np.ndarray, tol: float = TOL):
    """(is a fixed point (B,), Q_c^G, Q_r^G): a deterministic G is a fixed point of the exact map
    when it is greedy, ties kept, for Q_r^G of the reward relabeled by Q_c^G."""
    q_cost = exact_q(batch, policy, batch.c)
    q_reward = exact_q(batch, policy, relabeled_rewards(batch, q_cost, tol))
    fixed = np.all(greedy_policy(q_reward, batch.valid, policy, tol) == policy, axis=(1, 2))
    return fixed, q_cost, q_reward


def action_gap(q: np.ndarray, policy: np.ndarray, real: np.ndarray) -> np.ndarray:
    """min over real states of q(s, G(s)) - max_{a != G(s)} q(s, a); inf without a second action."""
    chosen = policy_average(policy, q)
    others = np.where(real & (policy == 0), q, -np.inf).max(axis=-1)
    return (chosen - others).min(axis=-1)


# ---------------------------------------------------------------- running and classifying

@dataclass
class RunResults:
    """Per run: kind, the iteration it was classified at, the limit G (as actions; -1 if none), the
    period (0 if none), the amplitude of pi over the final window, and the time-averaged policy over
    that window (G for converged and settled runs). The kinds:
      converged    certified (see certify);
      settled      pi stopped moving (range < SETTLED_EPS over the window, or a constant mode and a
                   return within RETURN_EPS after one step) at a fixed point G of the exact map,
                   but not certified, e.g. because Q_c^G sits on the threshold;
      undecided    pi stopped moving at a G that is not a fixed point, so it must move again later;
      cycle        a period 2 <= p <= MAX_PERIOD of the modes, and a return within RETURN_EPS;
      oscillating  pi keeps moving without a period up to MAX_PERIOD."""

    kind: np.ndarray
    iterations: np.ndarray
    limit: np.ndarray
    period: np.ndarray
    amplitude: np.ndarray
    mean_policy: np.ndarray

    @classmethod
    def empty(cls, shape: tuple) -> "RunResults":
        runs, n_states, n_actions = shape
        return cls(np.full(runs, "", dtype=object), np.zeros(runs, int), np.full((runs, n_states), -1),
                   np.zeros(runs, int), np.zeros(runs), np.zeros(shape))

    def take(self, rows) -> "RunResults":
        return RunResults(*(getattr(self, f.name)[rows] for f in fields(self)))


def run_batch(batch: CMDPBatch, steps: StepSizes, state: IterationState, iterations: int = ITERATIONS,
              check_every: int = CHECK_EVERY, max_period: int = MAX_PERIOD, tol: float = TOL,
              bar=None) -> RunResults:
    """Phase 1: iterate and certify every check_every iterations, dropping certified runs. Phase 2:
    classify the rest over a final window of 2 * max_period iterations. `bar` (a tqdm bar, optional)
    advances by one per phase-1 iteration."""
    results = RunResults.empty(batch.r.shape)
    active = np.arange(len(batch.r))
    for t in range(1, iterations + 1):
        state, _ = incremental_step(batch, steps, state, tol)
        if bar is not None:
            bar.update(1)
        if t % check_every == 0 or t == iterations:
            certified, limit = certify(batch, state, tol)
            _record_converged(results, active[certified], limit[certified], t)
            batch, steps, state, active = _keep(~certified, batch, steps, state, active)
            if active.size == 0:
                if bar is not None:
                    bar.update(iterations - t)
                return results
    _classify_window(results, active, batch, steps, state, iterations, max_period, tol)
    return results


def _keep(rows, batch, steps, state, active):
    return batch.take(rows), steps.take(rows), state.take(rows), active[rows]


def _record_converged(results: RunResults, runs, limit, t: int) -> None:
    results.kind[runs] = "converged"
    results.iterations[runs] = t
    results.limit[runs] = limit.argmax(axis=-1)
    results.mean_policy[runs] = limit


def _classify_window(results, active, batch, steps, state, iterations, max_period, tol) -> None:
    """Phase 2 for the runs not certified yet (RunResults lists the kinds)."""
    window = 2 * max_period
    state, amplitude, mean_policy, modes = _track_window(batch, steps, state, window, tol)
    certified, limit = certify(batch, state, tol)
    fixed = exact_fixed_point(batch, limit, tol)[0]
    periods = first_return(batch, steps, state, np.where(certified, 0, mode_periods(modes, max_period)),
                           max_period, tol)
    still = (amplitude < SETTLED_EPS) | (periods == 1)
    kinds = np.select([certified, still & fixed, still, periods >= 2],
                      ["converged", "settled", "undecided", "cycle"], "oscillating")
    stopped = np.isin(kinds, ["converged", "settled"])
    results.kind[active], results.iterations[active] = kinds, iterations + window
    results.period[active] = np.where(kinds == "cycle", periods, 0)
    results.amplitude[active] = amplitude
    results.mean_policy[active] = np.where(stopped[:, None, None], limit, mean_policy)
    results.limit[active[stopped]] = limit[stopped].argmax(axis=-1)


def _track_window(batch, steps, state, window: int, tol: float):
    """Iterate `window` times; return the last state, the range of pi (max over s, a), the mean of
    pi and the mode of every iteration."""
    low, high, total = state.policy.copy(), state.policy.copy(), np.zeros_like(state.policy)
    modes = np.zeros((len(state.policy), window), dtype=np.int64)
    for k in range(window):
        state, mode = incremental_step(batch, steps, state, tol)
        low, high, total = np.minimum(low, state.policy), np.maximum(high, state.policy), total + state.policy
        modes[:, k] = mode_key(mode)
    amplitude = (high - low).reshape(len(modes), -1).max(axis=1, initial=0.0)
    return state, amplitude, total / window, modes


def mode_key(mode: Mode) -> np.ndarray:
    """The relabel mask and the greedy actions of each run as one int64 (at most 6 x 4 actions)."""
    runs = len(mode.greedy)
    mask_bits = mode.within_limit.reshape(runs, -1).astype(np.int64)
    key = (mask_bits << np.arange(mask_bits.shape[1], dtype=np.int64)).sum(axis=1)
    actions = mode.greedy.argmax(axis=-1).astype(np.int64)
    shift = mask_bits.shape[1] + 2 * np.arange(actions.shape[1], dtype=np.int64)
    return key + (actions << shift).sum(axis=1)


def mode_periods(modes: np.ndarray, max_period: int) -> np.ndarray:
    """Smallest p <= max_period with modes[t] = modes[t - p] over the window, else 0."""
    periods = np.zeros(len(modes), int)
    for p in range(1, max_period + 1):
        found = (periods == 0) & np.all(modes[:, p:] == modes[:, :-p], axis=1)
        periods[found] = p
    return periods


def first_return(batch, steps, state, mode_period, max_period: int, tol: float = TOL) -> np.ndarray:
    """The smallest multiple k <= max_period of each run's mode period after which (pi, Q_c, Q_r)
    is back within RETURN_EPS of the current state; 0 where there is none (or no mode period)."""
    periods = np.zeros(len(mode_period), int)
    if not mode_period.any():
        return periods
    start = state.flat()
    for k in range(1, max_period + 1):
        state, _ = incremental_step(batch, steps, state, tol)
        due = (periods == 0) & (mode_period > 0) & (k % np.maximum(mode_period, 1) == 0)
        back = np.abs(state.flat()[due] - start[due]).max(axis=1, initial=0.0) <= RETURN_EPS
        periods[np.flatnonzero(due)[back]] = k
    return periods


def run_cmdp(cmdp: CMDP, steps: StepSizes, iterations: int = ITERATIONS, **kwargs) -> RunResults:
    """run_batch for one CMDP and one setting of the step sizes (scalars)."""
    batch = CMDPBatch.stack([cmdp])
    return run_batch(batch, steps, start_state(batch, [cmdp]), iterations, **kwargs)


def trajectory(cmdp: CMDP, steps: StepSizes, iterations: int) -> list[IterationState]:
    """The states pi_t, Q_c, Q_r for t = 0..iterations of one run (for plots and tests)."""
    batch = CMDPBatch.stack([cmdp])
    states = [start_state(batch, [cmdp])]
    for _ in range(iterations):
        states.append(incremental_step(batch, steps, states[-1])[0])
    return states


def fails_to_converge(steps: StepSizes, min_amplitude: float = 0.0, iterations: int = 3000,
                      max_period: int = 100):
    """Condition for tabular.search: at these step sizes the run is a cycle or keeps oscillating,
    with pi moving by at least min_amplitude over the final window."""
    def condition(cmdp: CMDP) -> bool:
        result = run_cmdp(cmdp, steps, iterations, max_period=max_period)
        return result.kind[0] in ("cycle", "oscillating") and result.amplitude[0] >= min_amplitude
    return condition


# ---------------------------------------------------------------- the study

GROUPS = ("full-step cycles", "rest")
# With an exact reward critic, a_c = a_pi = 1 is oscillation's M=1 K=1 step and a_c = exact,
# a_pi = 1 its K=1 step (module docstring).
LARGE_STEP_LIMITS = (("M=1 K=1 relabel R_max", StepSizes(1.0, None, 1.0)),
                     ("K=1 relabel R_max", StepSizes(None, None, 1.0)))


def sweep(grid=STEP_GRID) -> list[StepSizes]:
    """a_c x a_pi over the grid, once with a reward critic at a_r = a_c (carl.py trains both critics
    at one learning rate) and once with an exact reward critic."""
    td = [StepSizes(a_c, a_c, a_pi) for a_c in grid for a_pi in grid]
    exact = [StepSizes(a_c, None, a_pi) for a_c in grid for a_pi in grid]
    return td + exact


def select_cmdps(trials: int, seed: int, max_states: int, max_actions: int, rest: int | None,
                 hide_progress: bool = True) -> dict:
    """Screen `trials` random CMDPs (r >= 0, as in tabular.oscillation) with the full-step iteration
    ("full relabel R_max"). Keep every CMDP on which it cycles and a random sample of `rest` of the
    others (rest=None: as many as cycle). Returns {group: [(trial, cmdp)]}."""
    full_step = VARIANTS_BY_NAME["full relabel R_max"]
    cycling, others = [], []
    for trial in cli.progress(range(trials), trials, hide_progress, "screening"):
        cmdp = random_cmdp(cli.trial_rng(seed, trial), max_states, max_actions, "nonneg")
        (cycling if run_iteration(cmdp, full_step).kind == "cycle" else others).append((trial, cmdp))
    sample_size = min(len(others), len(cycling) if rest is None else rest)
    picked = cli.trial_rng(seed, trials).choice(len(others), size=sample_size, replace=False)
    return {GROUPS[0]: cycling, GROUPS[1]: [others[i] for i in sorted(picked)]}


def run_sweep(cmdps: list, configs: list, iterations: int = ITERATIONS, bar=None) -> list[RunResults]:
    """Every setting of the step sizes on every CMDP. Settings with the same exact critics share one
    batch; returns one RunResults (rows in CMDP order) per setting."""
    results = [None] * len(configs)
    kinds = {}
    for k, steps in enumerate(configs):
        kinds.setdefault((steps.cost is None, steps.reward is None), []).append(k)
    for members in kinds.values():
        runs = [(k, cmdp) for k in members for cmdp in cmdps]
        batch = CMDPBatch.stack([cmdp for _, cmdp in runs])
        rate = lambda name: None if getattr(configs[members[0]], name) is None else np.array(
            [getattr(configs[k], name) for k, _ in runs])
        steps = StepSizes(rate("cost"), rate("reward"), rate("policy"))
        batch_results = run_batch(batch, steps, start_state(batch, [cmdp for _, cmdp in runs]), iterations, bar=bar)
        for j, k in enumerate(members):
            results[k] = batch_results.take(slice(j * len(cmdps), (j + 1) * len(cmdps)))
    return results


def empty_counts() -> dict:
    keys = ("runs", "converged", "settled", "undecided", "cycle", "oscillating", "limit_safe",
            "limit_unsafe", "limit_unsafe_though_safe_policy_exists", "limit_safe_problem2_solvable",
            "limit_safe_optimal", "moving", "moving_large_amplitude", "moving_mean_policy_safe",
            "moving_problem2_solvable", "moving_mean_value_at_least_optimum")
    return dict.fromkeys(keys, 0) | {"cycle_periods": [], "moving_amplitudes": []}


def mean_policy_values(cmdps: list, mean_policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact V_r and V_c of each (stochastic) time-averaged policy, shape (n, S)."""
    batch = CMDPBatch.stack(cmdps)
    value = lambda table: policy_average(mean_policy, exact_q(batch, mean_policy, table))
    return value(batch.r), value(batch.c)


def add_results(counts: dict, results: RunResults, cmdps: list, tables: list, optima: list) -> None:
    """Tally one setting on one group of CMDPs. A stopped run (converged or settled) is judged by
    its deterministic limit, as in tabular.oscillation; a moving one by its time-averaged policy."""
    reward_values, cost_values = mean_policy_values(cmdps, results.mean_policy)
    for i, (cmdp, table, optimum) in enumerate(zip(cmdps, tables, optima)):
        kind = str(results.kind[i])
        counts["runs"] += 1
        counts[kind] += 1
        if kind in ("converged", "settled"):
            _add_limit(counts, table, optimum, policy_index(results.limit[i, :cmdp.n_states], cmdp.n_actions))
        elif kind in ("cycle", "oscillating"):
            S = cmdp.n_states
            counts["moving"] += 1
            counts["moving_amplitudes"].append(float(results.amplitude[i]))
            counts["moving_large_amplitude"] += bool(results.amplitude[i] >= LARGE_AMPLITUDE)
            counts["moving_mean_policy_safe"] += bool(np.all(cost_values[i, :S] <= cmdp.cost_limit + SAFE_EPS))
            if optimum is not None:
                counts["moving_problem2_solvable"] += 1
                counts["moving_mean_value_at_least_optimum"] += bool(
                    np.all(reward_values[i, :S] >= optimum - SAFE_EPS))
            if kind == "cycle":
                counts["cycle_periods"].append(int(results.period[i]))


def _add_limit(counts: dict, table, optimum, limit: int) -> None:
    if not table.safe[limit]:
        counts["limit_unsafe"] += 1
        counts["limit_unsafe_though_safe_policy_exists"] += bool(table.safe.any())
        return
    counts["limit_safe"] += 1
    if optimum is not None:
        counts["limit_safe_problem2_solvable"] += 1
        counts["limit_safe_optimal"] += bool(relative_gap(optimum, table.reward_values[limit]) <= TOL)


def finish_counts(counts: dict) -> dict:
    """Replace the per-run lists by summaries (for the JSON line)."""
    amplitudes, periods = counts.pop("moving_amplitudes"), counts.pop("cycle_periods")
    quantile = lambda xs, q: round(float(np.quantile(xs, q)), 4) if xs else None
    counts["moving_amplitude_median"] = quantile(amplitudes, 0.5)
    counts["moving_amplitude_max"] = quantile(amplitudes, 1.0)
    counts["cycle_period_median"] = quantile(periods, 0.5)
    counts["cycle_period_max"] = max(periods, default=None)
    counts["converged_share"] = round((counts["converged"] + counts["settled"]) / max(1, counts["runs"]), 4)
    return counts


def study(selected: dict, configs: list, iterations: int = ITERATIONS, bar=None) -> dict:
    """{setting label: {group: counts}} for every setting of the sweep."""
    report = {}
    for group, members in selected.items():
        cmdps = [cmdp for _, cmdp in members]
        if not cmdps:
            continue
        tables = [brute_force(cmdp) for cmdp in cmdps]
        optima = [problem2_optimum(table) for table in tables]
        for steps, results in zip(configs, run_sweep(cmdps, configs, iterations, bar)):
            counts = empty_counts()
            add_results(counts, results, cmdps, tables, optima)
            report.setdefault(steps.name, {})[group] = finish_counts(counts)
    return report


def large_step_check(cmdps: list, iterations: int = ITERATIONS, bar=None) -> dict:
    """The large-step limit against tabular.oscillation's discrete map on the same CMDPs: a fixed
    point must be the same policy, a cycle must have the same period (discrete runs left
    undecided after 1000 iterations are not compared)."""
    report = {}
    names = [name for name, _ in LARGE_STEP_LIMITS]
    configs = [steps for _, steps in LARGE_STEP_LIMITS]
    for name, results in zip(names, run_sweep(cmdps, configs, iterations, bar)):
        counts = dict.fromkeys(("cmdps", "compared", "agree", "discrete_cycles", "incremental_cycles"), 0)
        for i, cmdp in enumerate(cmdps):
            discrete = run_iteration(cmdp, VARIANTS_BY_NAME[name])
            counts["cmdps"] += 1
            counts["discrete_cycles"] += discrete.kind == "cycle"
            counts["incremental_cycles"] += bool(results.kind[i] == "cycle")
            if discrete.kind == "undecided":
                continue
            counts["compared"] += 1
            counts["agree"] += _same_outcome(discrete, results.take([i]), cmdp.n_states)
        report[name] = counts
    return report


def _same_outcome(discrete, result: RunResults, n_states: int) -> bool:
    kind = result.kind[0]
    if discrete.kind == "fixed":
        return kind in ("converged", "settled") and tuple(result.limit[0, :n_states].tolist()) == discrete.cycle[0]
    return bool(kind == "cycle" and result.period[0] == discrete.period)


# ---------------------------------------------------------------- summary, figure and CLI

PHASE_EXAMPLE = dict(P=[[[1], [1]]], r=[[0, 1]], c=[[0, 1]], gamma="1/2", cost_limit="3/2")
PHASE_SETTINGS = (StepSizes(1.0, None, 1.0), StepSizes(1.0, None, 0.03), StepSizes(0.1, 0.1, 0.1),
                  StepSizes(0.03, 0.03, 0.03))


def summary_lines(report: dict, selected: dict) -> list[str]:
    lines = []
    for group, members in selected.items():
        lines.append(f"{group} ({len(members)} CMDPs): share of runs; limits as safe (2)-optimal/safe, unsafe; "
                     "moving runs as amplitude median, large (>= 0.25), time-average safe")
        lines.append("  setting                         converged  cycle  oscill.  undec.  safe opt/safe  unsafe"
                     "  amp.med  large  mean-pi safe")
        for name, groups in report.items():
            n = groups.get(group)
            if n is None:
                continue
            share = lambda key: f"{n[key] / max(1, n['runs']):.3f}"
            optimal = f"{n['limit_safe_optimal']}/{n['limit_safe']}"
            amplitude = "-" if n["moving_amplitude_median"] is None else f"{n['moving_amplitude_median']:.3f}"
            moving = f"{n['moving_mean_policy_safe']}/{n['moving']}"
            lines.append(f"  {name:31} {n['converged_share']:<10.3f} {share('cycle'):6} {share('oscillating'):8} "
                         f"{share('undecided'):7} {optimal:14} {n['limit_unsafe']:<7} {amplitude:8} "
                         f"{n['moving_large_amplitude']:<6} {moving}")
    return lines


def plot(report: dict, grid, groups):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = plt.figure(figsize=(16, 8))
    layout = figure.add_gridspec(2, 3)
    critics = (("a_r = a_c (TD reward critic)", lambda a_c: a_c), ("exact Q_r", lambda a_c: None))
    for col, (title, reward_rate) in enumerate(critics):
        share_axis, amplitude_axis = figure.add_subplot(layout[0, col]), figure.add_subplot(layout[1, col])
        for a_pi, color in zip(grid, plt.cm.viridis(np.linspace(0, 0.9, len(grid)))):
            ratios = [a_c / a_pi for a_c in grid]
            for group, style in zip(groups, ("-", "--")):
                cells = [report[StepSizes(a_c, reward_rate(a_c), a_pi).name].get(group) for a_c in grid]
                if any(cell is None for cell in cells):
                    continue
                name = f"a_pi={a_pi:g}, {group}"
                share_axis.plot(ratios, [cell["converged_share"] for cell in cells], style, color=color,
                                marker="o", label=name)
                amplitude_axis.plot(ratios, [cell["moving_amplitude_median"] or np.nan for cell in cells], style,
                                    color=color, marker="o", label=name)
        share_axis.set(xscale="log", ylim=(-0.03, 1.03), ylabel="share converged (certified or settled)",
                       title=f"{title}: convergence")
        amplitude_axis.set(xscale="log", xlabel="a_c / a_pi  (> 1: Q_c faster than pi)",
                           ylabel="median amplitude of pi, non-converged runs", title=f"{title}: oscillation size")
        share_axis.legend(fontsize=6)
    _phase_plot(figure.add_subplot(layout[:, 2]))
    figure.tight_layout()
    return figure


def _phase_plot(axis) -> None:
    """pi(a1|s0) against Q_c(s0, a1) on the one-state cycle of tabular.oscillation (cost_limit 3/2)."""
    from tabular.cmdp import make_cmdp

    cmdp = make_cmdp(**PHASE_EXAMPLE)
    for steps in PHASE_SETTINGS:
        states = trajectory(cmdp, steps, 3000)[2000:]
        probability = [state.policy[0, 0, 1] for state in states]
        q_cost = [state.q_cost[0, 0, 1] for state in states]
        axis.plot(probability, q_cost, marker=".", markersize=3, linewidth=0.7, label=steps.name)
    axis.axhline(cmdp.cost_limit, color="k", linestyle=":", label="cost_limit (relabel threshold)")
    axis.set(xlabel="pi(a1 | s0)", ylabel="Q_c(s0, a1)", xlim=(-0.03, 1.03),
             title="phase plot, iterations 2000-3000:\n"
                   "one state, a0 (r 0, c 0), a1 (r 1, c 1), gamma 1/2, cost_limit 3/2")
    axis.legend(fontsize=7)


def step_grid(text: str) -> tuple:
    """argparse type: comma-separated step sizes in (0, 1]."""
    try:
        grid = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not grid or any(not 0 < x <= 1 for x in grid):
        raise argparse.ArgumentTypeError(f"every step size must lie in (0, 1], got {text!r}")
    return grid


def parse_args(argv=None):
    parser = cli.common_parser(
        "python -m tabular.incremental",
        "The small-step CARL iteration (carl.py's M = K = 1 with step sizes a_c, a_r, a_pi) on the random "
        "CMDPs where the full-step §5.1 iteration cycles and on a sample of the others: share that "
        "converges (to a safe or unsafe, (2)-optimal or not, limit), limit cycles and their size, over "
        "a grid of a_c x a_pi, with a TD reward critic (a_r = a_c) and an exact one. The last line of "
        "output is a JSON object with all counts.",
        default_out="tabular_incremental.png", default_trials=1000)
    parser.add_argument("--rest", type=cli.bounded_int(0), default=None,
                        help="how many of the CMDPs on which the full-step iteration does not cycle "
                             "to sample; None: as many as cycle")
    parser.add_argument("--steps", type=step_grid, default=STEP_GRID, help="the grid of a_c and a_pi")
    parser.add_argument("--iterations", type=cli.bounded_int(CHECK_EVERY), default=ITERATIONS,
                        help="iterations before the final classification window")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    start = time.perf_counter()
    selected = select_cmdps(args.trials, args.seed, args.max_states, args.max_actions, args.rest,
                            args.no_progress)
    configs = sweep(args.steps)
    n_groups = sum(bool(members) for members in selected.values())
    bar = cli.progress(None, (2 * n_groups + 1) * args.iterations, args.no_progress, "incremental")
    report = study(selected, configs, args.iterations, bar)
    limit_check = large_step_check([cmdp for members in selected.values() for _, cmdp in members],
                                   args.iterations, bar)
    bar.close()
    wall = time.perf_counter() - start
    sizes = {group: len(members) for group, members in selected.items()}
    print(f"small-step CARL iteration: {args.trials} random CMDPs with r >= 0 screened (seed {args.seed}, "
          f"<= {args.max_states} states, <= {args.max_actions} actions); the full-step iteration cycles on "
          f"{sizes[GROUPS[0]]}, {sizes[GROUPS[1]]} others sampled; {len(configs)} step-size settings, "
          f"{args.iterations} + {WINDOW} iterations; wall time {wall:.1f} s")
    print("\n".join(summary_lines(report, selected)))
    for name, n in limit_check.items():
        print(f"large-step limit vs tabular.oscillation '{name}': {n['agree']}/{n['compared']} CMDPs agree "
              f"(cycles: {n['incremental_cycles']} incremental, {n['discrete_cycles']} discrete)")
    cli.finish(args, plot(report, args.steps, GROUPS), "python -m tabular.incremental", wall,
               iterations=args.iterations, window=WINDOW, step_grid=list(args.steps), selected=sizes,
               selected_trials={g: [t for t, _ in m] for g, m in selected.items()}, settings=report,
               large_step_limit=limit_check)


if __name__ == "__main__":
    main()
