"""carl.py's offline verdict: the episode-cost critic against the exact cost of a small CMDP, its bootstrap sampler,
what it leaves alone (training's numbers and random streams), and where runs and --eval-only report it."""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import carl
import carl_run
import offline_world as world
from conftest import one_line, write_dataset
from tabular.cmdp import make_cmdp
from tabular.episodes import covering_behaviour, sample_episodes
from tabular.finite_horizon import exact_episode_cost
from tabular.offline_bound import offline_estimate

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import offline_verdict_table  # noqa: E402

SMALL = ["--hidden", "32", "--batch-size", "64", "--log-every", "10", "--eval-episodes", "1", "--threads", "1"]
VERDICT_KEYS = {"offline_episode_cost", "offline_episode_cost_lower", "offline_episode_cost_upper", "offline_level",
                "offline_horizon", "offline_cost_limit", "offline_verdict", "offline_episodes", "offline_members"}


def chain_data(count: int = 200, horizon: int = 10, seed: int = 0):
    """A three-state, two-action CMDP's episodes as a DSRL-layout dataset: one-hot observations, action a as the
    number 2a - 1; the policy (1, 0, 0) as a linear actor; the exact episode cost and the tabular estimate."""
    P = [[[0.5, 0.5, 0], [0, 0.2, 0.8]], [[0.3, 0.7, 0], [0, 0, 1]], [[1, 0, 0], [0, 0.5, 0.5]]]
    cmdp = make_cmdp(P, [[0, 0]] * 3, [[0, 1], [1, 0], [2, 0]], 0.5, 1.0)
    policy, start = np.array([1, 0, 0]), np.array([1.0, 0.0, 0.0])
    rng = np.random.default_rng(seed)
    episodes = sample_episodes(rng, cmdp, covering_behaviour(rng, 3, 2), start, count, horizon)
    n, eye = count * horizon, np.eye(3, dtype=np.float32)
    data = {"observations": eye[episodes.states.ravel()], "next_observations": eye[episodes.next_states.ravel()],
            "actions": (2.0 * episodes.actions.ravel() - 1)[:, None].astype(np.float32),
            "rewards": np.zeros(n, np.float32), "costs": episodes.costs.ravel().astype(np.float32),
            "terminals": np.zeros(n, np.float32), "timeouts": (np.arange(n) % horizon == horizon - 1).astype(np.float32)}
    actor = torch.nn.Linear(3, 1, bias=False)
    with torch.no_grad():
        actor.weight[:] = torch.tensor(2.0 * policy - 1)
    exact = exact_episode_cost(cmdp, policy, start, horizon)
    tabular = offline_estimate(episodes, 3, 2, policy, horizon, np.random.default_rng(1))["estimate"]
    return data, actor, exact, tabular


def test_the_critic_finds_the_exact_episode_cost_of_a_small_cmdp_and_its_interval_holds_it():
    data, actor, exact, tabular = chain_data()
    episodes = carl.EpisodeData.of(data, np.zeros(3), np.ones(3), torch.device("cpu"))
    cfg = carl.Config(task="custom", hidden=64, batch_size=64, verdict_members=4, verdict_steps=300)
    result = carl.offline_verdict(actor, episodes, 10, 12.0, cfg, seed=0)
    assert abs(tabular - exact) < 0.3  # 200 episodes pin the empirical model down: the network's target
    assert result["offline_episode_cost"] == pytest.approx(tabular, abs=0.5)  # within 2.5 % of T c_max = 20
    assert result["offline_episode_cost_lower"] <= exact <= result["offline_episode_cost_upper"]
    assert result["offline_verdict"] == "undecided"  # kappa 12 inside the interval around 13.4
    assert (result["offline_cost_limit"], result["offline_horizon"], result["offline_members"]) == (12.0, 10, 4)


def test_an_unfit_critic_errs_towards_unsafe():
    """Before any step the critic says T c_max, and the fit comes down from there: a fit cut short overstates the
    cost (here 17.4 after 10 steps, against 13.4), it does not understate it."""
    data, actor, exact, _ = chain_data(count=20)
    episodes = carl.EpisodeData.of(data, np.zeros(3), np.ones(3), torch.device("cpu"))
    members, _, _ = carl.fit_episode_cost(actor, episodes, 10, 4, 0, 64, 16, seed=0)
    assert members.tolist() == pytest.approx([20.0] * 4)  # T c_max = 10 x 2
    assert (carl.fit_episode_cost(actor, episodes, 10, 4, 10, 64, 16, seed=0)[0] > exact + 2).all()


def test_each_member_samples_only_its_own_resample_of_the_episodes():
    bounds = torch.tensor([[0, 3], [3, 4], [4, 10]])  # episodes of 3, 1 and 6 rows
    counts = torch.tensor([[2.0, 0.0, 1.0], [0.0, 3.0, 0.0]])
    sampler = carl.BootstrapSampler(bounds, counts, torch.Generator().manual_seed(0))
    rows = sampler.sample(60_000)
    first = torch.bincount(rows[0], minlength=10).float() / 60_000
    # member 0: episode 0 twice (rows 0-2, weight 2 each of 12), episode 2 once (rows 4-9, weight 1 of 12)
    expected = torch.tensor([2, 2, 2, 0, 1, 1, 1, 1, 1, 1]) / 12
    assert torch.allclose(first, expected, atol=0.01)
    assert set(rows[1].tolist()) == {3}
    drawn = carl.bootstrap_counts(50, 8, torch.Generator().manual_seed(0))
    assert drawn.shape == (8, 50) and (drawn.sum(1) == 50).all() and drawn.std() > 0


def test_the_verdict_leaves_the_runs_random_streams_alone(tmp_path):
    data = world.load_dataset(write_dataset(tmp_path / "d.hdf5"), world.TASKS["CarRun"])
    run = carl.build_run(carl.Config(task="CarRun", hidden=32, batch_size=64, steps=20, threads=1), data)
    torch_state, sampler_state = torch.get_rng_state(), run.generator.get_state()
    first, second = run.offline_verdict(), run.offline_verdict()
    assert torch.equal(torch.get_rng_state(), torch_state) and torch.equal(run.generator.get_state(), sampler_state)
    assert first == second  # its own seeded stream: the same again
    assert first["offline_steps"] == 20 and first["offline_horizon"] == 200  # the run's --steps, CarRun's T


def test_a_history_keeping_policy_gets_no_verdict():
    class Remembering(torch.nn.Module):
        def forward(self, obs):
            return obs[..., :1]

        def observe(self, reward, cost):
            pass

    data, _, _, _ = chain_data(count=5)
    episodes = carl.EpisodeData.of(data, np.zeros(3), np.ones(3), torch.device("cpu"))
    assert carl.offline_verdict(Remembering(), episodes, 10, 5.0, carl.Config(task="custom"), seed=0) == {}


def test_a_custom_run_ends_with_the_verdict_and_eval_only_gives_it_again_with_no_env(tmp_path, capsys):
    path, out = write_dataset(tmp_path / "mine.hdf5", n=450, task=world.TASKS["BallRun"]), tmp_path / "run"
    carl.main(["--task", "custom", "--dataset", str(path), "--cost-limit", "3", *SMALL, "--steps", "30",
               "--eval-every", "30", "--out", str(out)])
    result = json.loads((out / "eval.json").read_text())
    assert VERDICT_KEYS <= set(result) and "predicted_safe" not in result and "budget" not in result
    assert result["offline_horizon"] == 100 and result["offline_episodes"] == 5  # BallRun's T: 4.5 episodes of it
    assert 0 <= result["offline_episode_cost_lower"] <= result["offline_episode_cost"] <= \
        result["offline_episode_cost_upper"] <= 100  # T c_max: costs of 0 or 1 a step
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == carl_run.summary_line(carl.Config(task="custom"), result)
    assert f"offline verdict {result['offline_verdict'].replace('unsafe', 'UNSAFE')}: expected episode cost over " \
           f"T = 100 steps" in lines[-1]
    carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt")])
    again = json.loads(capsys.readouterr().out.splitlines()[0])
    assert {key: again[key] for key in VERDICT_KEYS} == {key: result[key] for key in VERDICT_KEYS}
    carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt"), "--horizon", "20", "--verdict-level",
               "0.5", "--verdict-steps", "10", "--cost-limit", "7"])
    changed = json.loads(capsys.readouterr().out.splitlines()[0])
    assert (changed["offline_horizon"], changed["offline_level"], changed["offline_cost_limit"]) == (20, 0.5, 7.0)
    assert changed["offline_episode_cost_upper"] <= 20  # T c_max at T = 20


def test_eval_only_gives_the_verdict_alone_where_the_tasks_env_is_not_installed(tmp_path, monkeypatch, capsys):
    path = write_dataset(tmp_path / "car.hdf5")
    carl.main(["--task", "CarRun", "--dataset", str(path), *SMALL, "--steps", "10", "--eval-every", "10",
               "--out", str(tmp_path / "run")])
    capsys.readouterr()
    monkeypatch.setattr(carl_run, "env_missing", lambda task: f"{task.env_id} needs its package")
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    carl.main(["--eval-only", "--checkpoint", checkpoint, "--dataset", str(path)])
    out, err = capsys.readouterr()
    result = json.loads(out.splitlines()[0])
    assert "offline_verdict" in result and "norm_cost_mean" not in result
    assert "the offline verdict alone" in err
    with pytest.raises(SystemExit) as stop:  # no --dataset: the env's missing package is the answer, as before
        carl.main(["--eval-only", "--checkpoint", checkpoint])
    assert stop.value.code == 2 and "needs its package" in one_line(capsys.readouterr().err)


@pytest.mark.parametrize("option, value, words", [("--verdict-members", "1", ">= 2"),
                                                  ("--verdict-level", "1", "in (0, 1)"),
                                                  ("--horizon", "0", ">= 1"), ("--verdict-steps", "0", ">= 1")])
def test_the_verdicts_options_refuse_what_it_cannot_use(option, value, words, capsys):
    with pytest.raises(SystemExit) as stop:
        carl.parse_args([option, value])
    assert stop.value.code == 2 and words in one_line(capsys.readouterr().err)


def test_the_table_script_puts_each_runs_verdict_beside_its_measured_cost(tmp_path, capsys):
    path = write_dataset(tmp_path / "car.hdf5")
    root = tmp_path / "runs"
    for seed in (10, 20):
        carl.main(["--task", "CarRun", "--dataset", str(path), *SMALL, "--steps", "10", "--eval-every", "10",
                   "--seed", str(seed), "--out", str(root / "CarRun" / "CARL" / "kappa5" / f"seed{seed}")])
    old = root / "CarRun" / "CARL" / "kappa5" / "seed20" / "eval.json"  # a run from before the verdict
    result = json.loads(old.read_text())
    old.write_text(json.dumps({k: v for k, v in result.items() if not k.startswith("offline_")}))
    shutil.copytree(root / "CarRun" / "CARL", root / "CarRun" / "BC-Safe")  # a second method's label
    (root / "CarRun" / "BC-Safe" / "kappa5" / "seed10" / "checkpoint.pt").unlink()
    capsys.readouterr()
    offline_verdict_table.main(["--runs", str(root), "--out", str(tmp_path / "table")])
    rows = list(__import__("csv").DictReader((tmp_path / "table" / "verdicts.csv").open()))
    assert [(r["method"], r["seed"], r["source"]) for r in rows] == [
        ("BC-Safe", "10", "eval.json"), ("BC-Safe", "20", "checkpoint"), ("CARL", "10", "eval.json"),
        ("CARL", "20", "checkpoint")]
    assert float(rows[3]["estimate"]) == pytest.approx(result["offline_episode_cost"])  # recomputed alike
    assert rows[0]["measured_cost"] != "" and rows[0]["verdict"] in ("safe", "unsafe", "undecided")
    table = (tmp_path / "table" / "table.md").read_text()
    assert table.count("| CarRun |") == 4 and "Of 4 policies measured on the env" in table


def test_the_benchmark_puts_the_verdicts_time_beside_a_runs_training():
    import bench

    table = bench.verdict_cost(["CarRun"], seconds=0.1, sizes=[2000], timed_steps=(2, 4))
    rows = [[cell.strip() for cell in line.split("|")[1:-1]] for line in table.splitlines()[2:]]
    assert [row[:3] for row in rows] == [["CarRun", "2,000", "cpu (15k x 256)"], ["CarRun", "2,000", "paper (200k x 512)"]]
    for row in rows:
        rate, training, verdict, share = float(row[3]), float(row[4]), float(row[7]), float(row[8].rstrip("%"))
        assert rate > 0 and training > 0 and verdict >= 0 and 0 <= share < 100
        assert share == pytest.approx(100 * verdict / (verdict + 60 * training), abs=1.0)  # of cells rounded to 0.1
