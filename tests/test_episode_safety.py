"""Safety per episode beside the mean's verdict: an evaluation's share of episodes over kappa and its largest
episode cost, in eval.json (offline_world.score) and in every report (sweep.py), also for runs evaluated before
they were recorded."""
import json

import numpy as np
import pytest

import offline_world as world
import sweep

CAR = world.TASKS["CarRun"]


def test_a_mean_under_kappa_can_hide_episodes_over_it():
    costs = np.array([0.0] * 17 + [6.0, 7.0, 27.0])  # mean 2.0 under kappa 5: safe on average
    result = world.score(np.full(20, 400.0), costs, CAR, 5.0)
    assert result["safe"] and result["episodes_over_budget"] == pytest.approx(3 / 20)
    assert result["episode_cost_max"] == 27.0


@pytest.mark.parametrize("costs, kappa, over", [([5.0, 5.0], 5.0, 0.0), ([5.0, 5.5], 5.0, 0.5), ([0.0, 1.0], 0.0, 0.5)])
def test_an_episode_is_over_budget_only_above_kappa(costs, kappa, over):
    assert world.episode_safety(costs, kappa)["episodes_over_budget"] == over


def finished_run(root, seed, costs, with_fields):
    run_dir = sweep.RunSpec("CarRun", "CARL", seed, 5.0).directory(root)
    run_dir.mkdir(parents=True)
    result = world.score(np.full(len(costs), 400.0), np.array(costs), CAR, 5.0)
    if not with_fields:  # a run evaluated before the fields were recorded still holds its episode costs
        del result["episodes_over_budget"], result["episode_cost_max"]
    (run_dir / "eval.json").write_text(json.dumps(result | {"task": "CarRun", "seed": seed, "steps": 200,
                                                            "cost_limit": 5.0}))
    (run_dir / "config.json").write_text(json.dumps({"batch_size": 64, "dataset": "x.hdf5", "gamma": 0.99}))
    (run_dir / "progress.csv").write_text("step,time_s,norm_reward_mean,norm_cost_mean\n200,1.0,0.5,0.4\n")


def test_reports_hold_them_for_old_and_new_runs_and_the_budget_table_pools_the_seeds(tmp_path):
    finished_run(tmp_path, 10, [0.0, 0.0, 9.0, 1.0], with_fields=True)
    finished_run(tmp_path, 20, [6.0, 0.0, 0.0, 0.0], with_fields=False)
    rows = sweep.collect_results(tmp_path)
    assert [(r["episodes_over_budget"], r["episode_cost_max"]) for r in rows] == [(0.25, 9.0), (0.25, 6.0)]
    (tmp_path / "results.csv").write_text(sweep.results_csv(rows))
    again = sweep.read_results(tmp_path / "results.csv")
    assert [(r["episodes_over_budget"], r["episode_cost_max"]) for r in again] == [(0.25, 9.0), (0.25, 6.0)]
    assert sweep.episodes_over(again) == "2 of 8, largest 1.80 κ"
    table = sweep.budget_table(again, [])
    header = table.splitlines()[0].split(" | ")
    carl_row = table.splitlines()[2].split(" | ")
    assert carl_row[header.index("CARL: final episodes over κ")] == "2 of 8, largest 1.80 κ"
    episodes = sweep.episodes_table(again)
    assert "| CarRun | CARL | 5 | 20 | ✓ " in episodes and "| 1 of 4 | 6.0 |" in episodes


def test_a_results_file_from_before_the_columns_leaves_them_blank(tmp_path):
    finished_run(tmp_path, 10, [0.0, 9.0], with_fields=True)
    rows = sweep.collect_results(tmp_path)
    old = [{k: v for k, v in r.items() if k not in ("episodes_over_budget", "episode_cost_max")} for r in rows]
    (tmp_path / "old.csv").write_text(sweep.results_csv(old))
    (row,) = sweep.read_results(tmp_path / "old.csv")
    assert row["episodes_over_budget"] == "" and sweep.episodes_over([row]) == ""
