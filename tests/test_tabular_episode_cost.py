"""What a point-wise bound β on the discounted cost-to-go (Eq. 2, Eq. 5) allows an episode of T steps to cost:
at most β (1 + (T - 1)(1 - γ)), and exactly that for one cost sequence (tabular/episode_cost.py)."""
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tabular.cmdp import CMDP
from tabular.episode_cost import (DSRL_HORIZONS, constant_cost_factor, cost_to_go, episode_cost_and_reached_bound,
                                  episode_factor, guaranteeing_budget, horizon_table, main, per_step_budget,
                                  tightest_costs)
from tabular.strategies import cmdps

GAMMAS = st.sampled_from((0.5, 0.9, 0.99, 0.999))


@given(st.lists(st.floats(0, 10), min_size=1, max_size=80), GAMMAS)
def test_no_episode_costs_more_than_the_factor_times_its_largest_cost_to_go(costs, gamma):
    costs = np.array(costs)
    largest = cost_to_go(costs, gamma).max()
    assert costs.sum() <= largest * episode_factor(gamma, len(costs)) * (1 + 1e-12) + 1e-12


@given(st.lists(st.integers(0, 9), min_size=1, max_size=40), st.sampled_from((Fraction(1, 2), Fraction(99, 100))))
def test_an_episodes_cost_is_its_first_cost_to_go_plus_1_minus_gamma_times_the_rest_exactly(costs, gamma):
    costs = np.array([Fraction(c) for c in costs], dtype=object)
    q = cost_to_go(costs, gamma)
    assert costs.sum() == q[0] + (1 - gamma) * q[1:].sum()


@pytest.mark.parametrize("horizon", [1, 2, 200, 1000])
def test_the_bound_is_reached_exactly_by_the_tightest_episode(horizon):
    gamma, budget = Fraction(99, 100), Fraction(5)
    costs = tightest_costs(budget, gamma, horizon)
    assert all(q == budget for q in cost_to_go(costs, gamma))
    assert costs.sum() == budget * episode_factor(gamma, horizon)
    assert min(costs) >= 0


def test_the_factors_at_dsrls_horizons():
    assert episode_factor(0.99, 200) == pytest.approx(2.99)
    assert episode_factor(0.99, 1000) == pytest.approx(10.99)
    # a constant cost per step allows less than the worst case, and the per-step discounted budget is that case's
    for horizon in (100, 200, 500, 1000):
        constant = np.full(horizon, 0.3)
        assert constant.sum() / cost_to_go(constant, 0.99)[0] == pytest.approx(constant_cost_factor(0.99, horizon))
        assert constant_cost_factor(0.99, horizon) < episode_factor(0.99, horizon)
        assert per_step_budget(5.0, 0.99, horizon) * constant_cost_factor(0.99, horizon) == pytest.approx(5.0)
        assert guaranteeing_budget(5.0, 0.99, horizon) < per_step_budget(5.0, 0.99, horizon) < 5.0


@settings(max_examples=40)
@given(cmdps(max_states=4, max_actions=2), st.integers(0, 15), st.integers(1, 30), st.data())
def test_a_point_wise_bound_on_reached_states_bounds_the_expected_episode_cost(cmdp, policy_seed, horizon, data):
    policy = np.random.default_rng(policy_seed).integers(cmdp.n_actions, size=cmdp.n_states)
    start = data.draw(st.integers(0, cmdp.n_states - 1))
    episode_cost, largest = episode_cost_and_reached_bound(cmdp, policy, start, horizon)
    assert episode_cost <= largest * episode_factor(cmdp.gamma, horizon) + 1e-9


def test_a_chain_episode_reaches_the_bound():
    """T states in a row, then a cost-free absorbing one, with the tightest costs: Q_c = β at every state."""
    horizon, gamma, budget = 6, 0.9, 2.0
    P = np.zeros((horizon + 1, 1, horizon + 1))
    P[np.arange(horizon), 0, np.arange(1, horizon + 1)] = 1
    P[horizon, 0, horizon] = 1
    c = np.append(tightest_costs(budget, gamma, horizon), 0.0)[:, None]
    chain = CMDP(P, np.zeros_like(c), c, gamma, budget)
    episode_cost, largest = episode_cost_and_reached_bound(chain, [0] * (horizon + 1), 0, horizon)
    assert largest == pytest.approx(budget)
    assert episode_cost == pytest.approx(budget * episode_factor(gamma, horizon))


def test_the_table_and_its_command_line(capsys):
    table = horizon_table(0.99, [200]).splitlines()
    assert table[2] == "| 200 | 2.99 κ | 2.31 κ | 0.433 κ | 1.29 κ | 0.334 κ |"
    main(["--horizons", "200", "1000"])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" | ")[0] for line in lines[2:4]] == ["| 200", "| 1000"]
    assert '"1000": 10.99' in lines[-1]
    with pytest.raises(SystemExit) as stop:
        main(["--gamma", "1"])
    assert stop.value.code == 2
    assert "--gamma must lie in (0, 1)" in capsys.readouterr().err


def test_tabular_readmes_table_is_what_the_command_prints():
    readme = (Path(__file__).resolve().parents[1] / "tabular" / "README.md").read_text()
    assert horizon_table(0.99, DSRL_HORIZONS) in readme
