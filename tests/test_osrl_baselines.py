"""Tests of osrl_baselines.py: OSRL's CPQ, COptiDICE, BCQ-L, BEAR-L and CDT on carl.py's data, training loop and
evaluation; checkpoints that resume exactly; the one-line exit when OSRL does not import."""
import csv
import importlib
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import carl
import offline_world as world
import osrl_baselines
from conftest import write_dataset

ROOT = Path(__file__).resolve().parents[1]
CAR_RUN = world.TASKS["CarRun"]
TRANSITION_METHODS = ["cpq", "coptidice", "bcql", "bearl"]
SMALL = ["--task", "CarRun", "--hidden", "32", "--batch-size", "64", "--log-every", "10", "--eval-every", "1000",
         "--eval-episodes", "1", "--threads", "1"]


def needs_osrl():
    pytest.importorskip("osrl", reason="OSRL is not installed (" + osrl_baselines.INSTALL + ")")
    try:
        osrl_baselines.import_osrl()
    except ImportError as err:
        pytest.skip(f"OSRL does not import: {err}")


@pytest.fixture
def dataset(tmp_path):
    return write_dataset(tmp_path / "tiny.hdf5")


def read_progress(run_dir: Path) -> list[dict]:
    return list(csv.DictReader((run_dir / "progress.csv").open()))


def checkpoint(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)


# ---------------------------------------------------------------------------------------------- OSRL missing
def test_missing_osrl_gives_one_line_and_exit_2(tmp_path):
    """As the real command line sees it: `import osrl` fails (None in sys.modules makes it raise ImportError)."""
    code = ("import runpy, sys; sys.modules['osrl'] = None; "
            f"sys.argv = ['osrl_baselines.py', '--method', 'coptidice', '--task', 'CarRun', '--steps', '5', "
            f"'--out', {str(tmp_path / 'run')!r}]; runpy.run_path('osrl_baselines.py', run_name='__main__')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("osrl_baselines.py: error: COptiDICE needs OSRL")
    assert osrl_baselines.INSTALL in lines[0] and "Traceback" not in result.stderr
    assert not (tmp_path / "run").exists()  # it stopped before any data was built or a run directory made


def test_missing_osrl_in_a_factory_is_a_value_error(monkeypatch, dataset):
    """Called from elsewhere (carl.main turns a factory's ValueError into the same one line)."""
    def no_osrl():
        raise ModuleNotFoundError("No module named 'osrl'")

    monkeypatch.setattr(osrl_baselines, "import_osrl", no_osrl)
    cfg = carl.Config(hidden=32, cost_limit=5.0, steps=10)
    with pytest.raises(ValueError, match="pip install --no-deps osrl-lib==0.1.0 fast-safe-rl==0.1.0"):
        osrl_baselines.OSRL_LEARNERS["cpq"](cfg, CAR_RUN, world.load_dataset(dataset, CAR_RUN), torch.device("cpu"),
                                            torch.Generator())


def test_wandb_stand_in_refuses_to_log():
    stand_in = osrl_baselines.world.wandb_stand_in()
    assert stand_in.run is None
    with pytest.raises(RuntimeError, match="wandb is not installed"):
        stand_in.init(project="x")


def test_wandb_stand_in_is_gone_after_the_import():
    needs_osrl()
    if importlib.util.find_spec("wandb") is not None:
        pytest.skip("wandb is installed: no stand-in is used")
    osrl_baselines.import_osrl()
    assert "wandb" not in sys.modules
    assert sys.modules["fsrl.utils.logger.wandb_logger"].wandb.__doc__.startswith("a stand-in")


@pytest.mark.parametrize("option", [["--hard-filter"], ["--lr", "1e-3"], ["--backbone-updates", "2"],
                                    ["--no-fqe-bound"]])
def test_carl_only_options_are_refused_and_left_out_of_help(option, capsys):
    parse = lambda argv: carl.parse_args(argv, osrl_baselines.OSRL_LEARNERS,  # noqa: E731
                                         unused=osrl_baselines.CARL_ONLY_OPTIONS)
    with pytest.raises(SystemExit) as exit_info:
        parse(["--method", "cpq", *option])
    flag = option[0].replace("--no-", "--")
    assert exit_info.value.code == 2 and f"{flag} is carl.py's" in capsys.readouterr().err
    assert parse(["--method", "cpq", "--gamma", "0.95", "--hidden", "64"]).gamma == 0.95  # these OSRL does read
    with pytest.raises(SystemExit):
        parse(["--help"])
    assert flag not in capsys.readouterr().out.split("options:")[1]


# ---------------------------------------------------------------------------------------------- training
@pytest.mark.parametrize("method", TRANSITION_METHODS)
def test_trains_evaluates_and_resumes_exactly(method, dataset, tmp_path):
    """20 updates then one evaluation episode, through carl.py's loop; 10 updates, then --resume to 20, ends with
    the same networks (everything OSRL's objects hold is in the checkpoint)."""
    needs_osrl()
    common = ["--method", method, "--dataset", str(dataset), "--checkpoint-every", "10", *SMALL]
    osrl_baselines.main([*common, "--steps", "20", "--out", str(tmp_path / "straight")])
    result = json.loads((tmp_path / "straight" / "eval.json").read_text())
    assert result["steps"] == 20
    assert all(math.isfinite(result[k]) for k in ("norm_reward_mean", "norm_cost_mean", "return_mean", "cost_mean"))
    rows = read_progress(tmp_path / "straight")
    assert [int(r["step"]) for r in rows] == [10, 20]
    for column in ("actor_loss", *osrl_baselines.EXTRA_METRICS[method]):
        assert all(math.isfinite(float(r[column])) for r in rows), column

    osrl_baselines.main([*common, "--steps", "10", "--out", str(tmp_path / "split")])
    osrl_baselines.main(["--resume", str(tmp_path / "split"), "--steps", "20", "--threads", "1"])
    straight, split = checkpoint(tmp_path / "straight"), checkpoint(tmp_path / "split")
    assert split["step"] == 20
    for key, value in straight["learner"]["model"].items():  # the whole OSRL model, the policy among it
        assert torch.equal(value, split["learner"]["model"][key]), key
    # the adapter undoes carl.py's normalization with carl.py's own statistics
    assert np.allclose(straight["actor"]["obs_mean"].numpy(), straight["obs_mean"], atol=0)
    assert np.allclose(straight["actor"]["obs_std"].numpy(), straight["obs_std"], atol=0)


def test_transition_batches_are_osrls(dataset, monkeypatch):
    """What OSRL's trainer is given: raw observations, OSRL's reward scale, and done = terminal or timeout."""
    needs_osrl()
    data = world.load_dataset(dataset, CAR_RUN)
    cfg = carl.Config(hidden=32, batch_size=64, cost_limit=5.0, steps=10)
    generator = torch.Generator().manual_seed(0)
    learner, trained_on = osrl_baselines.OSRL_LEARNERS["cpq"](cfg, CAR_RUN, data, torch.device("cpu"), generator)
    assert np.array_equal(trained_on["terminals"], np.maximum(data["terminals"], data["timeouts"]))
    buffer = carl.ReplayBuffer(trained_on, torch.device("cpu"), generator)
    seen = []
    monkeypatch.setattr(learner.trainer, "train_one_step", lambda *batch: seen.append(batch))
    batch = buffer.sample(64)
    learner.update(lambda: batch)
    obs, next_obs, actions, rewards, costs, done = seen[0]
    index = [int(np.argmin(np.abs(data["observations"] - row.numpy()).sum(1))) for row in obs]
    assert torch.allclose(obs, torch.as_tensor(data["observations"][index]), atol=1e-5)
    assert torch.allclose(next_obs, torch.as_tensor(data["next_observations"][index]), atol=1e-5)
    assert torch.allclose(rewards, torch.as_tensor(data["rewards"][index]) * 0.1)
    assert torch.equal(done, torch.as_tensor(trained_on["terminals"][index]))


@pytest.mark.parametrize("method", ["coptidice", "cdt"])
def test_state_round_trip_continues_identically(method, dataset):
    """A fresh learner given another's state_dict takes the same next update (the learners that draw their own
    batches: COptiDICE with the run's generator, CDT from SequenceDataset with its own RNG state)."""
    needs_osrl()
    data = world.load_dataset(dataset, CAR_RUN)
    cfg = carl.Config(hidden=32, batch_size=16, cost_limit=5.0, steps=10, seed=3)
    factory = osrl_baselines.OSRL_LEARNERS[method]

    def build():
        torch.manual_seed(cfg.seed)
        generator = torch.Generator().manual_seed(cfg.seed)
        return factory(cfg, CAR_RUN, data, torch.device("cpu"), generator)[0], generator

    first, first_generator = build()
    for _ in range(3):
        first.update(None)
    saved = io.BytesIO()  # through torch.save, as carl.py's checkpoint does (state_dict holds live tensors)
    torch.save(first.state_dict(), saved)
    saved.seek(0)
    state = torch.load(saved, weights_only=False)
    generator_state, rng = first_generator.get_state(), torch.get_rng_state()
    second, second_generator = build()
    second.load_state_dict(state)
    second_generator.set_state(generator_state)
    after = []
    for learner in (first, second):
        torch.set_rng_state(rng)
        np.random.seed(99)  # carl.py's evaluation reseeds numpy; the learners' own draws must not care
        metrics = learner.update(None)
        after.append(({k: float(v) for k, v in metrics.items()}, learner.model.state_dict()))
    assert after[0][0] == after[1][0]
    assert all(torch.equal(after[0][1][key], after[1][1][key]) for key in after[0][1])


# ---------------------------------------------------------------------------------------------- CDT
def make_env():
    return world.make_env(CAR_RUN)


def test_cdt_policy_acts_as_osrls_rollout(dataset):
    """One CarRun episode: CDTPolicy stepped with reset/observe gives OSRL's CDTTrainer.rollout's episode (its env
    scales rewards by reward_scale, as DSRL's wrap_env does), here with identity normalization."""
    needs_osrl()
    import gymnasium as gym

    torch.manual_seed(0)
    cfg = carl.Config(hidden=32, batch_size=16, cost_limit=5.0, steps=10)
    learner, _ = osrl_baselines.make_cdt(cfg, CAR_RUN, world.load_dataset(dataset, CAR_RUN), torch.device("cpu"),
                                         torch.Generator())
    for _ in range(2):
        learner.update(None)  # weights off their initialization
    zeros, ones = np.zeros(CAR_RUN.obs_dim, np.float32), np.ones(CAR_RUN.obs_dim, np.float32)
    policy = osrl_baselines.CDTPolicy(learner.model, zeros, ones, target_return=575.0, target_cost=5.0)

    env = make_env()
    np.random.seed(5)
    obs, _ = env.reset(seed=5)
    policy.reset()
    episode_return, episode_cost, length, done = 0.0, 0.0, 0, False
    while not done:
        action = policy(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        policy.observe(float(reward), float(info["cost"]))
        episode_return, episode_cost, length = episode_return + reward, episode_cost + info["cost"], length + 1
        done = terminated or truncated
    env.close()

    scaled = gym.wrappers.TransformReward(make_env(), lambda r: r * osrl_baselines.REWARD_SCALE)
    np.random.seed(5)  # OSRL's rollout resets without a seed; Bullet draws the start from numpy's RNG
    learner.model.eval()
    osrl_return, osrl_length, osrl_cost = learner.trainer.rollout(
        learner.model, scaled, 575.0 * osrl_baselines.REWARD_SCALE, 5.0 * osrl_baselines.COST_SCALE)
    scaled.close()
    assert osrl_length == length
    assert osrl_cost == episode_cost
    assert osrl_return == pytest.approx(episode_return * osrl_baselines.REWARD_SCALE, rel=1e-9)


def test_cdt_trains_and_evaluates_with_the_hooks(dataset, tmp_path):
    needs_osrl()
    osrl_baselines.main(["--method", "cdt", "--dataset", str(dataset), "--steps", "6", *SMALL[:4],
                         "--batch-size", "16", *SMALL[6:], "--out", str(tmp_path / "cdt")])
    result = json.loads((tmp_path / "cdt" / "eval.json").read_text())
    assert result["steps"] == 6 and math.isfinite(result["norm_reward_mean"])
    assert math.isfinite(float(read_progress(tmp_path / "cdt")[-1]["nll"]))


def clustered_dataset(path: Path) -> Path:
    """200 CarRun episodes of 10 steps in 20 clusters of 10 alike (reward 0.5-2.5 a step, 0-3 costs): enough for
    OSRL's trajectory filter (at least 2 to a grid cell) and its fit of the Pareto frontier."""
    episodes, length = 200, 10
    episode, step = np.divmod(np.arange(episodes * length), length)
    return write_dataset(path, n=episodes * length, rewards=0.5 + 0.5 * (episode % 5),
                         costs=(step < (episode // 5) % 4).astype(float), timeouts=(step == length - 1).astype(float))


def make_cdt_on(path: Path):
    cfg = carl.Config(hidden=32, batch_size=8, cost_limit=5.0, seed=0)
    return osrl_baselines.make_cdt(cfg, CAR_RUN, world.load_dataset(path, CAR_RUN), torch.device("cpu"), None)[0]


def test_cdt_sequences_are_augmented_as_osrls_config_says(tmp_path, capsys):
    needs_osrl()
    if not osrl_baselines.oapackage_installed():
        pytest.skip("oapackage is not installed (the README's --no-deps line installs it)")
    learner = make_cdt_on(clustered_dataset(tmp_path / "clustered.hdf5"))
    assert learner.description.endswith("with OSRL's Pareto augmentation")
    assert "original data: 200, augment data: 40, total: 240" in capsys.readouterr().err  # augment_percent 0.2


def test_cdt_without_augmentation_says_why(dataset, monkeypatch):
    needs_osrl()
    if osrl_baselines.oapackage_installed():  # 3 episodes: OSRL's filter keeps none, and its polyfit fails
        assert "Pareto augmentation, which failed on this data" in make_cdt_on(dataset).description
    monkeypatch.setattr(osrl_baselines, "oapackage_installed", lambda: False)
    assert make_cdt_on(dataset).description.endswith("(oapackage is not installed)")
