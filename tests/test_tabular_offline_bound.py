"""The offline verdict's estimator and interval checked where the truth is known: on random finite CMDPs, datasets
sampled by a covering behaviour policy, against the exact expected episode cost (tabular/offline_bound.py)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tabular.cmdp import make_cmdp
from tabular.episode_cost import episode_cost_and_reached_bound
from tabular.episodes import Episodes, covering_behaviour, sample_episodes
from tabular.finite_horizon import exact_episode_cost, reached_pairs
from tabular.offline_bound import (LEVEL, binomial_lower_quantile, coverage, interval, main, offline_estimate,
                                   t_quantile, trial, verdict)
from tabular.strategies import cmdps

SEEDS = st.integers(0, 2**32 - 1)
ALPHA = 0.001  # each binomial check fails a correct interval with probability at most this


@pytest.mark.parametrize("dof, exact", [(3, 3.1824), (5, 2.5706), (15, 2.1314), (31, 2.0395), (200, 1.9719)])
def test_the_t_quantile_is_students(dof, exact):
    assert t_quantile(0.975, dof) == pytest.approx(exact, abs=0.005)


def test_the_interval_is_the_members_mean_widened_and_clipped_and_the_verdict_reads_its_ends():
    members = np.array([1.0, 2.0, 3.0, 4.0])
    estimate, lower, upper = interval(members, low=-math.inf, widen=1.0)
    half = t_quantile(0.975, 3) * members.std(ddof=1) * math.sqrt(1 + 1 / 4)
    assert (estimate, lower, upper) == pytest.approx((2.5, 2.5 - half, 2.5 + half))
    assert interval(members, widen=1.2)[2] == pytest.approx(2.5 + 1.2 * half)
    assert interval(members, low=0.0, high=5.0) == (2.5, 0.0, 5.0)  # no episode below 0 or above T c_max
    assert interval([3.0, 3.0]) == (3.0, 3.0, 3.0)
    with pytest.raises(ValueError, match="at least 2 members"):
        interval([1.0])
    assert [verdict(1, 4, 5), verdict(6, 9, 5), verdict(4, 6, 5), verdict(5, 5, 5)] == [
        "safe", "unsafe", "undecided", "safe"]


@settings(max_examples=40)
@given(cmdps(max_states=4, max_actions=3), st.integers(0, 15), st.integers(1, 25), st.data())
def test_the_exact_episode_cost_is_the_sum_of_the_expected_step_costs(cmdp, policy_seed, horizon, data):
    """Backward induction over the steps to go against forward propagation of the state distribution (another
    module's code)."""
    policy = np.random.default_rng(policy_seed).integers(cmdp.n_actions, size=cmdp.n_states)
    start = data.draw(st.integers(0, cmdp.n_states - 1))
    forward, _ = episode_cost_and_reached_bound(cmdp, policy, start, horizon)
    assert exact_episode_cost(cmdp, policy, np.eye(cmdp.n_states)[start], horizon) == pytest.approx(forward)


def test_an_action_the_data_never_take_costs_c_max_for_every_step_left():
    """Two states; the data stay at s0 and take only action 0, at a cost of 0.5 once an episode (0.1 a step on
    average); a policy that takes action 1 there is estimated at c_max = 0.5 a step, T c_max, with no spread: the
    estimate errs high where the data say nothing."""
    states = np.zeros((6, 5), int)
    costs = np.zeros(states.shape)
    costs[:, 0] = 0.5
    episodes = Episodes(states, np.zeros_like(states), costs, states)
    unseen = offline_estimate(episodes, 2, 2, [1, 1], 5, np.random.default_rng(0))
    assert (unseen["estimate"], unseen["lower"], unseen["upper"]) == pytest.approx((2.5, 2.5, 2.5))
    seen = offline_estimate(episodes, 2, 2, [0, 0], 5, np.random.default_rng(0))
    assert (seen["estimate"], seen["upper"]) == pytest.approx((0.5, 0.5))


def test_each_member_resamples_the_episodes_and_the_starts():
    """A chain s0 -(cost 1)-> s1 -(cost 0)-> s1 with a 50/50 start: an episode costs 1 iff it starts at s0, so the
    members' spread is the sampling error of the share of s0 starts, sqrt(p (1 - p) / n)."""
    cmdp = make_cmdp([[[0, 1]], [[0, 1]]], [[0], [0]], [[1], [0]], 0.5, 1.0)
    rng = np.random.default_rng(0)
    start = np.array([0.5, 0.5])
    episodes = sample_episodes(rng, cmdp, np.ones((2, 1)), start, 40, 3)
    result = offline_estimate(episodes, 2, 1, [0, 0], 3, rng, members=200)
    share = (episodes.states[:, 0] == 0).mean()
    assert result["estimate"] == pytest.approx(share, abs=0.02)  # an episode costs 1 iff it starts at s0
    assert result["members"].std() == pytest.approx(math.sqrt(share * (1 - share) / 40), rel=0.2)


def trials(seed: int, count: int) -> list[dict]:
    """`count` trials, each with its dataset size (30 to 300 episodes) and episode length (5 to 20 steps)."""
    rng = np.random.default_rng(seed)
    sizes, horizons = rng.choice([30, 100, 300], count), rng.choice([5, 10, 20], count)
    return [trial(np.random.default_rng([seed, i]), int(n), int(t)) for i, (n, t) in enumerate(zip(sizes, horizons))]


@settings(max_examples=6)
@given(SEEDS)
def test_the_interval_covers_the_exact_episode_cost_at_its_stated_level(seed):
    """Over 300 random CMDPs x datasets per example, of those whose data cover the policy and whose estimate is
    uncertain (interval width > 0): the count of intervals that hold the exact cost, and the count with the exact
    cost above the upper end (the direction that would call an unsafe policy safe), each checked by a one-sided
    binomial test at level ALPHA against the stated level (0.95, and 0.025 above): a correct interval fails
    either with probability at most 0.001."""
    results = trials(seed, 300)
    summary = coverage(results)
    assert summary["covered"] >= 0.95 * len(results)  # the assumption the interval needs held in most trials
    uncertain = summary["uncertain"]
    assert uncertain >= 0.3 * len(results)  # and the coverage is not measured on exact estimates alone
    held = round(summary["coverage"] * uncertain)
    not_above = round((1 - summary["above_upper"]) * uncertain)
    assert held >= binomial_lower_quantile(uncertain, LEVEL, ALPHA), summary
    assert not_above >= binomial_lower_quantile(uncertain, 1 - (1 - LEVEL) / 2, ALPHA), summary


def test_the_binomial_threshold_is_the_quantile_it_says():
    n, p = 200, 0.95
    k = binomial_lower_quantile(n, p, ALPHA)
    below = sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k))
    assert below <= ALPHA < below + math.comb(n, k) * p**k * (1 - p) ** (n - k)
    assert 0.88 * n < k < 0.95 * n


@settings(max_examples=6)
@given(SEEDS)
def test_the_estimate_converges_to_the_exact_cost_as_the_data_grow(seed):
    """The same 12 CMDPs, behaviour and policies with 30 and with 3000 episodes: a hundred times the data cut the
    mean error and the interval's width by about ten (asserted: by three at least)."""
    errors, widths = {30: [], 3000: []}, {30: [], 3000: []}
    for i in range(12):
        for count in (30, 3000):
            result = trial(np.random.default_rng([seed, i]), count, 10)  # the same CMDP for both sizes
            scale = max(result["c_max"], 1e-12)
            errors[count].append(abs(result["estimate"] - result["truth"]) / scale)
            widths[count].append((result["upper"] - result["lower"]) / scale)
    if max(widths[30]) == 0:  # twelve exact problems (no cost or no chance in any of them): nothing to converge
        return
    assert np.mean(errors[3000]) <= np.mean(errors[30]) / 3 + 1e-9
    assert np.mean(widths[3000]) <= np.mean(widths[30]) / 3
    assert max(errors[3000]) <= 1.0  # within one step's largest cost of the exact cost, over 10 steps


def test_coverage_needs_the_data_to_reach_the_policys_pairs():
    chain = make_cmdp([[[1, 0], [0, 1]], [[0, 1], [0, 1]]], [[0, 0], [0, 0]], [[0, 1], [1, 1]], 0.5, 1.0)
    assert reached_pairs(chain, [0, 0], np.array([1.0, 0.0]), 3).tolist() == [[True, False], [False, False]]
    assert reached_pairs(chain, [1, 0], np.array([1.0, 0.0]), 3).tolist() == [[False, True], [True, False]]
    assert reached_pairs(chain, [1, 0], np.array([1.0, 0.0]), 1).tolist() == [[False, True], [False, False]]
    assert covering_behaviour(np.random.default_rng(0), 3, 4).min() >= 0.3 / 4


def test_the_cli_prints_a_row_per_dataset_size_and_the_json_line(capsys):
    main(["--trials", "20", "--episodes", "10", "30", "--horizon", "5"])
    out = capsys.readouterr().out.strip().splitlines()
    assert [line.split("|")[1].strip() for line in out[2:4]] == ["10", "30"]
    assert '"by_episodes"' in out[-1] and '"level": 0.95' in out[-1]
