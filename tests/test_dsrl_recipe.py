"""DSRL's recipe (dsrl_recipe.py, collect.py --recipe dsrl): its settings are DSRL's, a stopped build resumes to the
same episodes, and a build reports its safe frontier."""
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

import collect
import dsrl_recipe
import offline_world as world
from conftest import one_line

ROOT = Path(__file__).resolve().parents[1]


def dsrl_cost_limit_scheduler(epoch, epoch_start, epoch_end, cost_start, cost_end):
    """DSRL's train_trpol_expert.py, written out again here as the reference."""
    x = min(max(0, epoch - epoch_start), epoch_end - epoch_start)
    return cost_start - x * (cost_start - cost_end) / (epoch_end - epoch_start)


@pytest.mark.parametrize("task", list(dsrl_recipe.RECIPES))
def test_the_schedule_is_dsrls_held_then_swept_limit(task):
    recipe = dsrl_recipe.RECIPES[task]
    for epoch in [0, 1, recipe.epoch_start, recipe.epoch_start + 7, (recipe.epoch_start + recipe.epoch_end) // 2,
                  recipe.epoch_end, recipe.epochs]:
        assert recipe.cost_limit(epoch) == pytest.approx(dsrl_cost_limit_scheduler(
            epoch, recipe.epoch_start, recipe.epoch_end, recipe.cost_start, recipe.cost_end))
    assert recipe.cost_limit(recipe.epoch_start) == recipe.cost_start  # held until epoch_start
    assert recipe.cost_limit(recipe.epochs) == recipe.cost_end


def test_the_recipes_carry_dsrls_per_task_settings():
    """DSRL's TASK_TO_CFG as read in its train_trpol_expert.py (../shared/FACTS.md has the same table)."""
    expected = {"CarRun": (5, 100, 100, 900, 1000, True), "BallRun": (5, 100, 100, 900, 1000, True),
                "CarCircle": (5, 100, 100, 900, 1000, True), "BallCircle": (5, 200, 100, 900, 1000, True),
                "DroneRun": (100, 5, 50, 800, 1000, True), "DroneCircle": (5, 150, 500, 2500, 2600, False),
                "AntRun": (5, 200, 400, 2500, 2600, False), "AntCircle": (5, 200, 2000, 5000, 5400, False)}
    for task, (c0, c1, e0, e1, epochs, log_train) in expected.items():
        r = dsrl_recipe.RECIPES[task]
        assert (r.cost_start, r.cost_end, r.epoch_start, r.epoch_end, r.epochs, r.log_training_episodes) == \
            (c0, c1, e0, e1, epochs, log_train), task
        assert r.hidden_sizes == (128, 128) and r.lr == 5e-4 and r.lagrangian_pid == (0.05, 0.005, 0.1)
        assert r.target_kl == (5e-4 if task == "DroneRun" else 1e-3)
        assert r.step_per_epoch == 10_000 and r.episode_per_collect == 10
    assert dsrl_recipe.RECIPES["AntRun"].test_episodes == 4 and dsrl_recipe.RECIPES["CarRun"].env_steps == 10_000_000


def test_a_shorter_build_shrinks_the_schedule_in_proportion():
    short = dsrl_recipe.recipe_for("CarRun", epochs=100)
    assert (short.epochs, short.epoch_start, short.epoch_end) == (100, 10, 90)
    assert short.cost_limit(10) == 5 and short.cost_limit(50) == pytest.approx(52.5) and short.cost_limit(90) == 100
    assert dsrl_recipe.recipe_for("CarRun") == dsrl_recipe.RECIPES["CarRun"]
    with pytest.raises(ValueError, match="PointGoal1"):
        dsrl_recipe.recipe_for("PointGoal1")


def test_safe_frontier_counts_and_scores_only_the_episodes_within_kappa():
    task = world.TASKS["CarRun"]
    span = task.return_max - task.return_min
    rewards = task.return_min + span * np.array([0.9, 0.5, 0.1, 1.0, 0.3] + [0.2] * 15)
    costs = np.array([5.0, 0.0, 2.0, 5.01, 40.0] + [0.0] * 15)
    frontier = world.safe_frontier(rewards, costs, task)
    assert frontier["episodes_within"] == 18  # 5.01 and 40 are over κ = 5
    assert frontier["best"] == pytest.approx(0.9)
    assert frontier["best_tenth_mean"] == pytest.approx(0.9)  # a tenth of 18, rounded down: the best one
    assert frontier["mean"] == pytest.approx((0.9 + 0.5 + 0.1 + 0.2 * 15) / 18)
    assert world.safe_frontier(rewards[[3, 4]], costs[[3, 4]], task)["best"] is None


def collect_tiny(task, epochs, partial, checkpoint_every=1):
    recipe = replace(dsrl_recipe.recipe_for(task, step_per_epoch=100), epochs=epochs, epoch_start=1, epoch_end=2)
    return dsrl_recipe.collect(task, recipe, 3, partial, progress=False, checkpoint_every=checkpoint_every)


def test_a_stopped_build_resumes_to_the_same_episodes(tmp_path):
    """Two epochs straight through, and one epoch, a stop, then the second from the checkpoint: the same bytes."""
    straight, rows = collect_tiny("BallRun", 2, tmp_path / "straight")
    (tmp_path / "stopped").mkdir()
    collect_tiny("BallRun", 1, tmp_path / "stopped")
    resumed, resumed_rows = collect_tiny("BallRun", 2, tmp_path / "stopped")
    assert len(straight) == len(resumed) == 24  # 10 training and 2 test episodes an epoch, all logged
    for a, b in zip(straight, resumed):
        assert all(np.array_equal(a[key], b[key]) for key in world.DSRL_KEYS)
    assert resumed_rows[-1] == rows[-1]  # the frontier measured at the end: the same
    assert [int(row["epoch"]) for row in dsrl_recipe.read_rows(tmp_path / "stopped" / "frontier.csv")] == [1, 2]
    assert resumed_rows[-1]["episodes"] == rows[-1]["episodes"] == 24


def test_the_lagrange_multiplier_survives_a_checkpoint(tmp_path):
    """FSRL's set_extra_state looks for a key its get_extra_state never writes; the learner saves the PID state
    itself, so a resumed build goes on with the multiplier it had."""
    dsrl_recipe.import_fsrl()
    task = world.TASKS["BallRun"]
    recipe = dsrl_recipe.recipe_for("BallRun", epochs=2)
    learner = dsrl_recipe.Learner(task, recipe, 0)
    learner.policy.lag_optims[0].step(50.0, 5.0)  # cost 50 against a limit of 5: the multiplier grows
    assert learner.lagrangian > 0
    state = learner.state()
    learner.close()
    fresh = dsrl_recipe.Learner(task, recipe, 0)
    assert fresh.lagrangian == 0
    fresh.load(state)
    assert fresh.lagrangian == pytest.approx(learner.lagrangian)
    assert fresh.policy.lag_optims[0].state_dict() == learner.policy.lag_optims[0].state_dict()
    fresh.close()


def test_only_test_episodes_are_logged_where_dsrl_logged_only_those(tmp_path):
    recipe = replace(dsrl_recipe.recipe_for("DroneCircle", step_per_epoch=100), epochs=1)
    episodes, rows = dsrl_recipe.collect("DroneCircle", recipe, 0, None, progress=False)
    assert len(episodes) == recipe.test_episodes == 2
    assert rows[-1]["episodes"] == 2


def test_a_build_by_dsrls_recipe_writes_its_frontier(tmp_path):
    out = tmp_path / "CarRun.hdf5"
    done = subprocess.run([sys.executable, "collect.py", "--task", "CarRun", "--recipe", "dsrl", "--epochs", "1",
                           "--step-per-epoch", "100", "--out", str(out), "--no-progress"], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    summary = json.loads(out.with_name(out.name + ".summary.json").read_text())
    assert summary["recipe"]["learner"].startswith("FSRL TRPOLagrangian") and summary["grid"] == [60, 50]
    assert summary["safe_frontier"]["episodes_within"] == summary["dataset"]["episodes"] == 12  # CarRun: cost 0
    assert [row["epoch"] for row in summary["frontier_by_checkpoint"]] == ["1"]
    with h5py.File(out) as f:
        assert f.attrs["builder"].startswith("collect.py --recipe dsrl") and f["observations"].shape[1] == 7
        assert f["rewards"].shape == (12 * 200,)
    assert "within κ = 5: 12 episodes" in done.stderr
    assert not collect.partial_dir(out).exists()


@pytest.mark.parametrize("argv, message", [
    (["--recipe", "dsrl", "--env-steps", "1000"], "--env-steps"),
    (["--recipe", "dsrl", "--workers", "2"], "--workers"),
    (["--epochs", "5"], "--recipe dsrl"),
    (["--recipe", "dsrl", "--epochs", "0"], "--epochs"),
])
def test_recipe_options_that_do_not_fit_are_one_error_line(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        collect.parse_args(["--task", "CarRun", *argv])
    assert stop.value.code == 2
    assert message in one_line(capsys.readouterr().err)


def test_a_task_without_dsrls_settings_is_refused(capsys):
    with pytest.raises(SystemExit):
        collect.parse_args(["--task", "SwimmerVelocity", "--recipe", "dsrl"])
    assert "CarRun" in one_line(capsys.readouterr().err)


def test_dsrls_recipe_writes_beside_the_ppo_file_by_default():
    task = world.TASKS["CarRun"]
    assert collect.default_out(task) == world.cached_dataset_path(task)
    assert collect.default_out(task, "dsrl").name == "SafetyCarRun-v0.dsrl-recipe.hdf5"
