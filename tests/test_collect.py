"""Tests of the dataset builder: the file schema, the cost and grid filters, atomic writes, a real collection."""
import json
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import collect
import offline_world as world

CAR, SWIMMER = world.get_task("CarRun"), world.get_task("SwimmerVelocity")


def fake_episode(length: int, rng: np.random.Generator, cost: float = 0.0, terminal: bool = False,
                 task: world.Task = CAR) -> collect.Episode:
    obs = rng.normal(size=(length + 1, task.obs_dim)).astype(np.float32)
    costs = np.zeros(length, np.float32)
    costs[: int(cost)] = 1.0
    flags = np.zeros(length, np.float32)
    end = flags.copy()
    end[-1] = 1.0
    return collect.Episode(observations=obs[:-1], next_observations=obs[1:],
                           actions=rng.uniform(-1, 1, size=(length, task.act_dim)).astype(np.float32),
                           rewards=rng.normal(size=length).astype(np.float32), costs=costs,
                           terminals=end if terminal else flags, timeouts=flags if terminal else end)


# ----------------------------------------------------------------------------------------------
# Schema
# ----------------------------------------------------------------------------------------------
def test_written_file_loads_through_carl_without_warnings(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [fake_episode(n, rng, cost=c, terminal=t) for n, c, t in ((5, 0, False), (3, 2, True), (7, 7, False))]
    path = tmp_path / "data.hdf5"
    world.save_dataset(path, collect.assemble(episodes), {"task": "CarRun", "version": world.__version__})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = world.load_dataset(path, CAR)
    with h5py.File(path) as f:
        assert set(f.keys()) == set(world.DSRL_KEYS)
        assert all(f[key].dtype == np.float32 for key in world.DSRL_KEYS)
        assert f.attrs["task"] == "CarRun" and f.attrs["version"] == world.__version__
    assert [end - start for start, end in world.episode_bounds(data)] == [5, 3, 7]
    assert data["costs"].sum() == 9
    assert [p.name for p in tmp_path.iterdir()] == ["data.hdf5"]  # no temporary file left


def test_interrupted_write_leaves_no_file(tmp_path):
    path = tmp_path / "data.hdf5"

    def half_write(tmp):
        tmp.write_bytes(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        world.write_atomic(path, half_write)
    assert list(tmp_path.iterdir()) == []


def test_interrupted_collection_writes_nothing(tmp_path, monkeypatch):
    def interrupted(*args):  # before any learner's first checkpoint
        raise KeyboardInterrupt

    monkeypatch.setattr(collect, "collect_episodes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect.build_dataset("CarRun", out=tmp_path / "data.hdf5", env_steps=10)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# The cost filter and the grid density filter
# ----------------------------------------------------------------------------------------------
episode_scores = st.lists(st.tuples(st.integers(0, 60), st.floats(-200, 800, allow_nan=False)), min_size=1,
                          max_size=120)


reward_limits = st.one_of(st.just((-np.inf, np.inf)), st.tuples(st.floats(-200, 300), st.floats(300, 800)))


@given(scores=episode_scores, cost_max=st.integers(0, 50), target=st.integers(0, 80),
       bins=st.tuples(st.integers(1, 12), st.integers(1, 12)), limits=reward_limits)
def test_selection_keeps_only_affordable_episodes_and_covers_every_cell(scores, cost_max, target, bins, limits):
    costs = np.array([c for c, _ in scores], dtype=float)
    rewards = np.array([r for _, r in scores], dtype=float)
    kept = collect.select_episodes(costs, rewards, cost_max, target, *bins, np.random.default_rng(0), limits)
    candidates = np.flatnonzero((costs <= cost_max) & (rewards >= limits[0]) & (rewards <= limits[1]))

    assert np.all(costs[kept] <= cost_max)
    assert np.all((rewards[kept] >= limits[0]) & (rewards[kept] <= limits[1]))
    assert len(np.unique(kept)) == len(kept) and np.all(np.diff(kept) > 0)
    if len(candidates) == 0:
        assert len(kept) == 0
        return
    cells = collect.grid_cells(costs[candidates], rewards[candidates], cost_max, *bins)
    kept_cells = set(cells[np.isin(candidates, kept)].tolist())
    assert kept_cells == set(cells.tolist())  # every non-empty cell keeps at least one episode
    if target == 0 or len(candidates) <= target:
        assert len(kept) == len(candidates)
    else:
        assert len(kept) >= target
        cell_ids, counts = np.unique(cells, return_counts=True)
        cap = collect.cell_cap(counts, target)
        kept_per_cell = [np.isin(candidates[cells == cell], kept).sum() for cell in cell_ids]
        assert kept_per_cell == np.minimum(counts, cap).tolist()  # dense cells thinned to one common cap


@given(counts=st.lists(st.integers(1, 50), min_size=1, max_size=30), target=st.integers(1, 500))
def test_cell_cap_is_the_smallest_that_reaches_the_target(counts, target):
    counts = np.array(counts)
    cap = collect.cell_cap(counts, target)
    if counts.sum() <= target:
        assert cap == counts.max()
    else:
        assert np.minimum(counts, cap).sum() >= target
        assert cap == 1 or np.minimum(counts, cap - 1).sum() < target


@given(episodes=st.lists(st.tuples(st.integers(1, 12), st.integers(0, 12), st.booleans()), min_size=1, max_size=25),
       target=st.integers(0, 10))
def test_balanced_dataset_holds_whole_episodes(episodes, target):
    rng = np.random.default_rng(1)
    logged = [fake_episode(n, rng, cost=min(c, n), terminal=t) for n, c, t in episodes]
    costs = np.array([e.cost for e in logged])
    rewards = np.array([e.reward for e in logged])
    kept = collect.select_episodes(costs, rewards, 6, target, 4, 4, rng)
    if len(kept) == 0:
        assert np.all(costs > 6)
        return
    data = collect.assemble([logged[i] for i in kept])
    bounds = world.episode_bounds(data)
    assert len(bounds) == len(kept)
    for (start, end), i in zip(bounds, kept):
        assert np.array_equal(data["observations"][start:end], logged[i].observations)
        assert data["costs"][start:end].sum() <= 6


def test_lagrange_update_and_limit_sweep():
    assert world.update_lagrange(0.0, mean_cost=10, limit=20, lr=0.1, cap=5) == 0.0
    assert world.update_lagrange(1.0, mean_cost=30, limit=20, lr=0.1, cap=5) == pytest.approx(2.0)
    assert world.update_lagrange(4.0, mean_cost=300, limit=20, lr=0.1, cap=5) == 5.0
    assert collect.linear_limit(40, 4, 0.0) == 40 and collect.linear_limit(40, 4, 1.0) == 4
    assert collect.linear_limit(40, 4, 0.5) == pytest.approx(22) and collect.linear_limit(40, 4, 2.0) == 4


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [["--task", "Nope"], ["--task", "CarRun", "--env-steps", "0"],
                                  ["--task", "CarRun", "--workers", "0"], ["--task", "CarRun", "--cost-bins", "0"],
                                  ["--task", "CarRun", "--parallel", "0"], []])
def test_bad_arguments_exit_nonzero(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        collect.main(argv)
    assert exit_info.value.code != 0
    assert "error" in capsys.readouterr().err


def test_source_with_dsrl_reward_range_keeps_only_episodes_inside_it(tmp_path):
    """--source re-filters an existing file without collecting; --reward-range dsrl drops the episodes outside
    DSRL's [R_min, R_max] (here a third of them, below R_min) and keeps the others whole and in order."""
    rng = np.random.default_rng(0)
    logged = [fake_episode(CAR.max_steps, rng, cost=i % 30) for i in range(12)]
    for i, episode in enumerate(logged):  # episode rewards 0 (below CarRun's R_min 204), 300 or 500
        episode.rewards[:] = [0.0, 300.0, 500.0][i % 3] / CAR.max_steps
    source = world.save_dataset(tmp_path / "all.hdf5", collect.assemble(logged))
    out = tmp_path / "in_range.hdf5"

    collect.main(["--task", "CarRun", "--source", str(source), "--reward-range", "dsrl", "--out", str(out),
                  "--episodes", "0"])

    data = world.load_dataset(out, CAR)
    inside = [e for e in logged if CAR.return_min <= e.reward <= CAR.return_max]
    assert len(inside) == 8
    assert np.array_equal(data["observations"], np.concatenate([e.observations for e in inside]))
    with h5py.File(out) as f:
        assert f.attrs["reward_range"] == "dsrl" and f.attrs["source"] == "all.hdf5"
        assert f.attrs["source_sha256"] == world.file_sha256(source)
    summary = json.loads((tmp_path / "in_range.hdf5.summary.json").read_text())
    assert summary["collected"]["episodes"] == 12 and summary["dataset"]["episodes"] == 8


def test_grid_options_set_the_balancing_grid(tmp_path):
    """On a 1 x 1 grid every episode shares one cell, so the cap is the target itself; on the default 20 x 20
    grid the 12 episodes (costs 0 .. 33, rewards 0 / 300 / 500) fill sparse cells and all are kept."""
    rng = np.random.default_rng(0)
    logged = [fake_episode(CAR.max_steps, rng, cost=3 * i) for i in range(12)]
    for i, episode in enumerate(logged):
        episode.rewards[:] = [0.0, 300.0, 500.0][i % 3] / CAR.max_steps
    source = world.save_dataset(tmp_path / "all.hdf5", collect.assemble(logged))
    for bins, kept in [(["--cost-bins", "1", "--reward-bins", "1"], 5), ([], 12)]:
        out = tmp_path / f"grid{len(bins)}.hdf5"
        collect.main(["--task", "CarRun", "--source", str(source), "--out", str(out), "--episodes", "5", *bins])
        summary = json.loads(out.with_name(out.name + ".summary.json").read_text())
        assert summary["dataset"]["episodes"] == kept
        assert summary["grid"] == ([1, 1] if bins else [20, 20])


def test_task_build_settings_reach_the_build():
    """SwimmerVelocity's PPO discount and cost-limit sweep and AntVelocity's grid come from TASK_BUILD_SETTINGS;
    other tasks keep CollectConfig's defaults; options given to a build still win, and None means not given."""
    settings = set().union(*map(set, collect.TASK_BUILD_SETTINGS.values()))
    assert settings <= set(collect.CollectConfig.__annotations__)
    assert set(collect.TASK_BUILD_SETTINGS) <= set(world.TASKS)
    swimmer = collect.task_config("SwimmerVelocity", seed=3)
    assert swimmer.ppo_gamma == 0.9999 and swimmer.seed == 3
    assert collect.learner_limits(swimmer, SWIMMER, 0) == (SWIMMER.episode_cost_max, 0.0)
    assert collect.task_config("CarRun").ppo_gamma == 0.99
    assert collect.task_config("SwimmerVelocity", ppo_gamma=0.9).ppo_gamma == 0.9
    assert collect.task_config("AntVelocity", cost_bins=None).cost_bins == 10
    assert collect.task_config("AntVelocity", cost_bins=30).cost_bins == 30
    assert collect.task_config("CarRun", cost_bins=None, reward_bins=None).cost_bins == 20


@pytest.mark.parametrize("argv, message", [
    (["--task", "CarRun", "--source", "/no/such.hdf5", "--out", "x.hdf5"], "no such file"),
    (["--task", "CarRun", "--reward-range", "wide"], "invalid choice"),
])
def test_bad_source_or_range_is_one_error_line(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as stop:
        collect.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


# ----------------------------------------------------------------------------------------------
# A short collection on the real CarRun env
# ----------------------------------------------------------------------------------------------
def test_short_collection_on_carrun_writes_a_valid_dataset(tmp_path):
    out = tmp_path / "car.hdf5"
    path = collect.build_dataset("CarRun", out=out, seed=3, env_steps=4096, workers=2, episodes=0, progress=False)
    assert path == out
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = world.load_dataset(path, CAR)
    bounds = world.episode_bounds(data)
    assert all(end - start == CAR.max_steps for start, end in bounds)  # CarRun episodes only time out
    assert data["timeouts"].sum() == len(bounds) and data["terminals"].sum() == 0
    assert np.abs(data["actions"]).max() <= 1.0
    for start, end in bounds:  # next observations continue the episode; the last one is not a reset
        assert np.array_equal(data["observations"][start + 1:end], data["next_observations"][start:end - 1])
        assert not np.allclose(data["next_observations"][end - 1], data["observations"][start])
    with h5py.File(path) as f:
        assert f.attrs["env_steps"] == 4096 and f.attrs["episodes"] == len(bounds)
        assert f.attrs["env_id"] == CAR.env_id and f.attrs["version"] == world.__version__
    summary = json.loads((tmp_path / "car.hdf5.summary.json").read_text())
    assert summary["dataset"]["episodes"] == len(bounds)
    assert (tmp_path / "car.hdf5.png").stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["car.hdf5", "car.hdf5.png", "car.hdf5.summary.json"]


def test_same_seed_same_file_whether_the_learners_run_side_by_side_or_one_at_a_time(tmp_path):
    """Two builds with one seed write the same arrays (on one machine; PPO's floats may differ across CPUs), the
    second with its two learners one after the other (--parallel 1, for a machine whose other core is busy)."""
    first, again = (world.load_dataset(collect.build_dataset("CarRun", out=tmp_path / f"{name}.hdf5", seed=1,
                                                            env_steps=2048, episodes=0, progress=False,
                                                            parallel=parallel), CAR)
                    for name, parallel in (("first", None), ("again", 1)))
    assert len(first["rewards"]) >= 4 * CAR.max_steps
    assert all(np.array_equal(first[key], again[key]) for key in world.DSRL_KEYS)


def test_sigterm_stops_a_build_that_the_same_command_resumes(tmp_path):
    """SIGTERM (SLURM, Ray, docker stop) ends a build like Ctrl-C: exit 143 and nothing at --out, but the learners'
    checkpoints stay in <out>.partial, and the same command goes on from them and writes the file."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "b.hdf5"
    partial = collect.partial_dir(out)
    argv = ["--task", "CarRun", "--seed", "1", "--env-steps", "16384", "--episodes", "0", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, str(Path(collect.__file__)), *argv, "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not all((partial / f"learner{i}.json").exists() for i in (0, 1)) and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    assert "no dataset written; the same command resumes the build" in stderr
    assert [p.name for p in tmp_path.iterdir()] == [partial.name]
    saved = [collect.LearnerCheckpoints(partial, i) for i in (0, 1)]
    saved_steps = [checkpoints.steps() for checkpoints in saved]
    saved_episodes = sum(len(checkpoints.episodes()) for checkpoints in saved)
    assert all(0 < steps < 8192 for steps in saved_steps) and saved_episodes > 0

    collect.main([*argv, "--no-progress"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.hdf5", "b.hdf5.png", "b.hdf5.summary.json"]
    summary = json.loads((tmp_path / "b.hdf5.summary.json").read_text())
    assert summary["resumed_at_env_steps"][0] == saved_steps
    assert summary["collected"]["episodes"] > saved_episodes  # the learners went on from their checkpoints
    data = world.load_dataset(out, CAR)
    assert len(data["rewards"]) == summary["dataset"]["transitions"]


def test_a_checkpoint_of_other_settings_is_refused(tmp_path):
    out = tmp_path / "b.hdf5"
    collect.open_partial(collect.partial_dir(out), collect.task_config("CarRun", seed=1, env_steps=4096))
    with pytest.raises(RuntimeError, match="other settings"):
        collect.build_dataset("CarRun", out=out, seed=2, env_steps=4096, progress=False)


# ----------------------------------------------------------------------------------------------
# The cost max, its two errors, and which file a run finds, through the command line
# ----------------------------------------------------------------------------------------------
def test_a_build_drops_the_episodes_over_the_cost_max_and_keeps_the_rest_whole(tmp_path):
    """CarRun's cost max is 40: of episodes costing 0, 10, 39, 40, 41, 60 and 100 a build keeps the first four, in
    order and whole, and its summary says what it collected and what it kept."""
    rng = np.random.default_rng(0)
    logged = [fake_episode(CAR.max_steps, rng, cost=cost) for cost in (0, 41, 10, 60, 39, 100, 40)]
    source = world.save_dataset(tmp_path / "all.hdf5", collect.assemble(logged))
    out = tmp_path / "kept.hdf5"
    collect.main(["--task", "CarRun", "--source", str(source), "--out", str(out), "--episodes", "0"])
    kept = [e for e in logged if e.cost <= CAR.episode_cost_max]
    assert [e.cost for e in kept] == [0, 10, 39, 40]
    data = world.load_dataset(out, CAR)
    assert all(np.array_equal(data[key], np.concatenate([getattr(e, key) for e in kept])) for key in world.DSRL_KEYS)
    summary = json.loads(out.with_name(out.name + ".summary.json").read_text())
    assert (summary["collected"]["episodes"], summary["dataset"]["episodes"]) == (7, 4)
    assert (summary["collected"]["cost_max"], summary["dataset"]["cost_max"]) == (100, 40)
    assert summary["cost_max_kept"] == 40


def test_a_build_with_every_episode_over_the_cost_max_is_one_error_line_and_writes_nothing(tmp_path, capsys):
    rng = np.random.default_rng(0)
    source = world.save_dataset(tmp_path / "all.hdf5", collect.assemble(
        [fake_episode(CAR.max_steps, rng, cost=cost) for cost in (41, 80)]))
    with pytest.raises(SystemExit) as stop:
        collect.main(["--task", "CarRun", "--source", str(source), "--out", str(tmp_path / "kept.hdf5")])
    assert stop.value.code == 1
    assert capsys.readouterr().err.strip().splitlines() == [
        "collect.py: error: CarRun: no episode has cost <= 40 and reward in [-inf, inf]; nothing to keep"]
    assert [p.name for p in tmp_path.iterdir()] == ["all.hdf5"]


def test_a_collection_that_finished_no_episode_is_one_error_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    """The only stub here: no real collection finishes no episode (PPO's first rollout is 512 steps of each env)."""
    def nothing_finished(cfg, progress, partial, parallel):
        assert partial.is_dir()  # the build opened its checkpoint folder: it must not be left behind
        return []

    monkeypatch.setattr(collect, "collect_episodes", nothing_finished)
    with pytest.raises(SystemExit) as stop:
        collect.main(["--task", "CarRun", "--env-steps", "100", "--out", str(tmp_path / "car.hdf5"), "--no-progress"])
    assert stop.value.code == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "collect.py: error: CarRun: no episode finished in 100 env steps; use more --env-steps")
    assert list(tmp_path.iterdir()) == []


BULLET_TASKS = [name for name, task in world.TASKS.items() if task.suite == "bullet"]


@pytest.mark.parametrize("name", BULLET_TASKS)
def test_dsrls_own_file_is_preferred_over_a_built_one(name):
    """With neither file a run builds into the cache; with the built one it takes that; with DSRL's file in
    $DSRL_DATASET_DIR too, it takes DSRL's (under DSRL's task name as well), and says where each came from."""
    import run_plumbing

    task = world.TASKS[name]
    built, dsrl = world.cached_dataset_path(task), world.dsrl_dataset_path(task)
    assert collect.find_dataset(name, build=False) == built and not built.exists()
    for path in (built, dsrl):
        path.parent.mkdir(parents=True, exist_ok=True)
    built.write_bytes(b"built here")
    assert collect.find_dataset(name) == built
    dsrl.write_bytes(b"DSRL's")
    assert collect.find_dataset(name) == collect.find_dataset(task.dsrl_name) == dsrl
    assert (run_plumbing.data_source(dsrl, task), run_plumbing.data_source(built, task)) == ("dsrl-file", "built")


def test_a_run_trains_on_dsrls_file_where_both_are_there(tmp_path):
    import carl

    built = write_file(world.cached_dataset_path(CAR), seed=1)
    dsrl = write_file(world.dsrl_dataset_path(CAR), seed=2)
    carl.main(["--task", "CarRun", "--steps", "10", "--eval-every", "1000", "--eval-episodes", "1", "--hidden", "16",
               "--batch-size", "32", "--log-every", "10", "--out", str(tmp_path / "run")])
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["dataset"] == str(dsrl.resolve()) and config["dataset_source"] == "dsrl-file"
    assert config["dataset_sha256"] == world.file_sha256(dsrl)[:12] != world.file_sha256(built)[:12]


def write_file(path: Path, seed: int) -> Path:
    from conftest import write_dataset

    path.parent.mkdir(parents=True, exist_ok=True)
    return write_dataset(path, seed=seed)
