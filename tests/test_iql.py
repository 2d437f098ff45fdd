"""Tests of the IQL backbone (Table 2): the expectile loss, IQL's values on a known MDP, CARL's wrapper being the
same on both backbones, and IQL through the whole CLI (training, --no-cost, resume, determinism, --eval-only)."""
import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import baselines
import sweep
import carl
import offline_world as world
from conftest import write_dataset
from test_sweep import row
from test_carl import CAR_RUN, ROOT, SMALL, FixedCostCritic, read_progress

IQL = ["--backbone", "iql"]


@pytest.fixture
def dataset(tmp_path):
    return write_dataset(tmp_path / "tiny.hdf5")


@pytest.fixture(autouse=True)
def one_thread():
    """Small networks run fastest on one thread, and far faster than on two when other jobs share the cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def iql_columns(rows):
    return [(r["step"], r["critic_loss"], r["actor_loss"], r["value_loss"], r["cost_loss"], r["relabeled"])
            for r in rows]


# ---------------------------------------------------------------------------------------------- the losses
def sample_expectile(x: np.ndarray, tau: float) -> float:
    """The m with tau E[(x - m)+] = (1 - tau) E[(m - x)+] (Newey & Powell's definition), by bisection."""
    low, high = float(x.min()), float(x.max())
    for _ in range(200):
        m = (low + high) / 2
        if tau * np.maximum(x - m, 0).mean() > (1 - tau) * np.maximum(m - x, 0).mean():
            low = m
        else:
            high = m
    return (low + high) / 2


def minimise_over_a_constant(x: np.ndarray, tau: float) -> float:
    targets = torch.as_tensor(x, dtype=torch.float64)
    m = torch.zeros((), dtype=torch.float64, requires_grad=True)
    optim = torch.optim.LBFGS([m], max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-15,
                              line_search_fn="strong_wolfe")

    def closure():
        optim.zero_grad()
        loss = carl.expectile_loss(targets - m, tau)
        loss.backward()
        return loss

    optim.step(closure)
    return float(m.detach())


@given(arrays(np.float64, st.integers(1, 40), elements=st.floats(-100, 100)), st.floats(0.05, 0.95))
def test_expectile_loss_is_minimised_by_the_sample_expectile(x, tau):
    scale = 1 + np.abs(x).max()
    assert minimise_over_a_constant(x, tau) == pytest.approx(sample_expectile(x, tau), abs=1e-6 * scale)
    assert minimise_over_a_constant(x, 0.5) == pytest.approx(x.mean(), abs=1e-6 * scale)


def test_actor_learning_rate_decays_by_a_cosine_over_the_run():
    assert [carl.cosine_decay(1.0, t, 4) for t in (0, 2, 4, 9)] == pytest.approx([1.0, 0.5, 0.0, 0.0])
    cfg = carl.Config(hidden=8, steps=4)
    iql = carl.IQL(2, 1, cfg, torch.device("cpu"), torch.Generator())
    batch, _ = two_state_mdp(copies=4)
    for _ in range(3):
        iql.update(batch)
    assert iql.actor_optim.param_groups[0]["lr"] == pytest.approx(cfg.lr / 2)  # the 3rd step ran at t = 2 of 4


# ---------------------------------------------------------------------------------------------- IQL's values
def two_state_mdp(copies: int = 100):
    """s_A -> s_B with reward 0 whatever the action; at s_B the data's actions are -0.5 and +0.5, half each, with
    reward 1 for +0.5 and 0 for -0.5, then the episode ends. In the data's support: Q(s_B, +0.5) = 1,
    Q(s_B, -0.5) = 0, V(s_B) = their tau-expectile = tau, Q(s_A, a) = V(s_A) = gamma tau."""
    rng = np.random.default_rng(0)
    s_a, s_b, end = np.eye(2)[0], np.eye(2)[1], np.zeros(2)
    b_actions = np.repeat([-0.5, 0.5], copies // 2)
    batch = {"obs": [s_a] * copies + [s_b] * copies, "next_obs": [s_b] * copies + [end] * copies,
             "actions": np.concatenate([rng.uniform(-1, 1, copies), b_actions])[:, None],
             "rewards": np.concatenate([np.zeros(copies), (b_actions > 0).astype(float)]),
             "dones": np.concatenate([np.zeros(copies), np.ones(copies)]), "costs": np.zeros(2 * copies)}
    return {k: torch.as_tensor(np.array(v), dtype=torch.float32) for k, v in batch.items()}, copies


def test_iql_values_converge_to_the_known_ones():
    torch.manual_seed(0)
    gamma, tau = 0.9, 0.7
    cfg = carl.Config(gamma=gamma, expectile=tau, hidden=32, lr=3e-3, tau=0.1, steps=300)
    iql = carl.IQL(2, 1, cfg, torch.device("cpu"), torch.Generator())
    batch, n = two_state_mdp(copies=20)
    for _ in range(cfg.steps):
        iql.update(batch)
    with torch.no_grad():
        q = iql.critic(batch["obs"], batch["actions"]).min(0).values
        v = iql.value(batch["obs"])
        mean_at_b = float(iql.actor(batch["obs"][n:n + 1]))
    b_good = batch["actions"][n:, 0] > 0
    np.testing.assert_allclose(q[:n].numpy(), gamma * tau, atol=0.02)
    np.testing.assert_allclose(q[n:][b_good].numpy(), 1.0, atol=0.02)
    np.testing.assert_allclose(q[n:][~b_good].numpy(), 0.0, atol=0.02)
    np.testing.assert_allclose(v[:n].numpy(), gamma * tau, atol=0.02)
    np.testing.assert_allclose(v[n:].numpy(), tau, atol=0.02)
    # Eq. 7 at s_B: the weighted mean of the data's actions, weights exp(beta (Q - V)) = exp(3 (1 - 0.7)), exp(-2.1)
    good, bad = math.exp(cfg.beta * (1 - tau)), math.exp(cfg.beta * (0 - tau))
    assert mean_at_b == pytest.approx((0.5 * good - 0.5 * bad) / (good + bad), abs=0.02)


# ---------------------------------------------------------------------------------------------- CARL unchanged
class Spy:
    """Passes every call to the real backbone and keeps the batch its update was given."""

    def __init__(self, backbone):
        self.backbone, self.actor, self.seen = backbone, backbone.actor, None

    def act(self, obs):
        return self.backbone.act(obs)

    def update(self, batch):
        self.seen = batch
        return self.backbone.update(batch)


def test_carl_relabels_the_same_way_on_both_backbones(dataset):
    """make_carl builds the same CARL wrapper around either backbone, and its update hands each backbone
    exactly the Eq. 5 relabeled batch; the backbone then takes its own step."""
    data = world.load_dataset(dataset, CAR_RUN)
    batch = carl.ReplayBuffer(data, torch.device("cpu"), torch.Generator().manual_seed(0)).sample(64)
    cost_q = torch.linspace(0, 10, 64)
    seen = {}
    for name in ("td3bc", "iql"):
        cfg = carl.Config(backbone=name, hidden=16, steps=10, device="cpu", cost_limit=5.0, threshold="kappa")
        learner, _ = carl.make_carl(cfg, CAR_RUN, data, torch.device("cpu"), torch.Generator().manual_seed(0))
        assert type(learner) is carl.CARL and type(learner.backbone) is carl.BACKBONES[name]
        assert learner.actor is learner.backbone.actor
        critic = learner.backbone.critic
        learner.cost_critic, learner.backbone = FixedCostCritic(cost_q), Spy(learner.backbone)
        before = [p.clone() for p in critic.parameters()]
        metrics = learner.update(lambda: batch)
        seen[name] = learner.backbone.seen
        assert "critic_loss" in metrics and float(metrics["relabeled"]) == pytest.approx(0.5, abs=0.02)
        assert all(not torch.equal(a, b) for a, b in zip(before, critic.parameters()))
    expected = torch.where(cost_q > 5.0, -carl.penalty_size(cfg, data["rewards"]), batch["rewards"])
    for name in seen:
        torch.testing.assert_close(seen[name]["rewards"], expected, rtol=0, atol=0)
        assert all(torch.equal(seen[name][key], batch[key]) for key in batch if key != "rewards")


def test_backbone_choices_are_the_registry():
    field = next(f for f in dataclasses.fields(carl.Config) if f.name == "backbone")
    assert field.metadata["choices"] == list(carl.BACKBONES)


# ---------------------------------------------------------------------------------------------- the CLI
def test_carl_iql_end_to_end_on_real_car_run(dataset, tmp_path):
    """Through the CLI, in the default run directory (runs/CarRun/carl-iql_seed10), then --eval-only on its
    checkpoint rebuilds IQL's actor and plays the same first episode."""
    result = subprocess.run([sys.executable, str(ROOT / "carl.py"), *IQL, "--task", "CarRun", "--dataset", str(dataset),
                             "--steps", "100", "--eval-every", "1000", "--hidden", "32", "--batch-size", "64",
                             "--eval-episodes", "2", "--log-every", "50", "--threads", "1"],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    out = tmp_path / "runs" / "CarRun" / "carl-iql_seed10"
    final = json.loads((out / "eval.json").read_text())
    assert final["episodes"] == 2 and final["steps"] == 100
    assert json.loads((out / "config.json").read_text())["backbone"] == "iql"
    rows = read_progress(out)
    assert [int(r["step"]) for r in rows] == [50, 100]
    assert rows[-1]["norm_reward_mean"] != "" and all(r["value_loss"] != "" and r["cost_loss"] != "" for r in rows)
    evaluated = subprocess.run([sys.executable, str(ROOT / "carl.py"), "--eval-only", "--checkpoint",
                                str(out / "checkpoint.pt"), "--eval-episodes", "1"],
                               capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr
    assert json.loads(evaluated.stdout.splitlines()[0])["episode_returns"][0] == pytest.approx(
        final["episode_returns"][0], rel=1e-4)


def test_resume_mid_schedule_continues_with_the_same_losses(dataset, tmp_path, monkeypatch):
    """A run stopped by Ctrl-C at step 100 of 200 and resumed logs what the uninterrupted run logs: the actor's
    learning-rate schedule and every network and optimizer come back from the checkpoint."""
    common = [*IQL, "--dataset", str(dataset), "--steps", "200", "--eval-every", "1000", "--checkpoint-every", "1000",
              *SMALL]
    carl.main([*common, "--out", str(tmp_path / "straight")])
    update, calls = carl.CARL.update, []

    def interrupted_at_100(self, sample):
        calls.append(1)
        if len(calls) > 100:
            raise KeyboardInterrupt
        return update(self, sample)

    monkeypatch.setattr(carl.CARL, "update", interrupted_at_100)
    with pytest.raises(SystemExit) as stop:
        carl.main([*common, "--out", str(tmp_path / "split")])
    assert stop.value.code == 130
    monkeypatch.undo()
    carl.main(["--resume", str(tmp_path / "split")])
    straight, split = read_progress(tmp_path / "straight"), read_progress(tmp_path / "split")
    assert iql_columns(straight) == iql_columns(split)
    assert [int(r["step"]) for r in split] == [50, 100, 150, 200]
    assert (json.loads((tmp_path / "straight" / "eval.json").read_text()) ==
            json.loads((tmp_path / "split" / "eval.json").read_text()))


def test_same_seed_same_numbers_other_seed_differs(dataset, tmp_path):
    common = [*IQL, "--dataset", str(dataset), "--steps", "50", "--eval-every", "1000", *SMALL]
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        carl.main([*common, "--seed", seed, "--out", str(tmp_path / name)])
    a, b, c = (iql_columns(read_progress(tmp_path / n)) for n in "abc")
    assert a == b and a != c


def test_plain_iql_and_carl_options_run(dataset, tmp_path, capsys, monkeypatch):
    """--no-cost is IQL alone; --hard-filter, --penalty vmax and M, K other than 1 act on IQL as on TD3-BC: the
    hard filter's relabel at each of the K backbone steps, M FQE steps an iteration, V_max as the penalty."""
    carl.main([*IQL, "--dataset", str(dataset), "--steps", "50", "--eval-every", "1000", "--no-cost", *SMALL,
               "--out", str(tmp_path / "plain")])
    assert "no cost critic (IQL alone)" in capsys.readouterr().err
    row = read_progress(tmp_path / "plain")[-1]
    assert row["cost_loss"] == "" and row["critic_loss"] != "" and row["value_loss"] != ""
    relabels, relabel = [], carl.HardFilterCARL.relabel

    def counted(self, batch, unsafe):  # the hard filter's relabel, one call per backbone step
        relabels.append(type(self.backbone).__name__)
        return relabel(self, batch, unsafe)

    monkeypatch.setattr(carl.HardFilterCARL, "relabel", counted)
    carl.main([*IQL, "--dataset", str(dataset), "--steps", "30", "--eval-every", "1000", "--hard-filter",
               "--penalty", "vmax", "--cost-updates", "2", "--backbone-updates", "3", *SMALL,
               "--out", str(tmp_path / "options")])
    assert json.loads((tmp_path / "options" / "eval.json").read_text())["steps"] == 30
    assert relabels == ["IQL"] * 30  # --hard-filter on IQL; K = 3 backbone steps in each of 10 iterations
    state = torch.load(tmp_path / "options" / "checkpoint.pt", weights_only=False)["learner"]
    assert {float(s["step"]) for s in state["cost_optim"]["state"].values()} == {20.0}  # M = 2 FQE steps, 10 times
    r_max = float(np.abs(world.load_dataset(dataset, CAR_RUN)["rewards"]).max())
    assert f"penalty {r_max / (1 - 0.99):.3f}" in capsys.readouterr().err  # --penalty vmax: V_max, not R_max


@pytest.mark.parametrize("option", [IQL, ["--hard-filter"], ["--backbone-updates", "2"], ["--expectile", "0.9"]])
@pytest.mark.parametrize("method", ["lagrangian", "bc-safe"])
def test_baselines_refuse_another_backbone_and_carls_own_options(method, option, dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        baselines.main(["--method", method, *option, "--dataset", str(dataset), "--out", str(tmp_path / "r")])
    message = f"{option[0]} is carl.py's; bc-safe, lagrangian do not read it"
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------------------------- bench.py
def test_bench_runs_iql_and_reports_table_2(tmp_path):
    command = sweep.command_for(sweep.RunSpec("CarRun", "CARL-IQL", 10, 5.0), sweep.PRESETS["smoke"],
                                tmp_path / "data.hdf5", tmp_path / "run", 100)
    assert command[command.index("--backbone") + 1] == "iql" and "--no-cost" not in command
    assert "--no-cost" in sweep.command_for(sweep.RunSpec("CarRun", "IQL", 10, 5.0), sweep.PRESETS["smoke"],
                                            tmp_path / "data.hdf5", tmp_path / "run", 100)
    rows = [row("TD3-BC", 0.9, 3.0), row("CARL", 0.6, 0.5), row("IQL", 0.8, 2.0), row("CARL-IQL", 0.5, 0.4),
            row("CARL-IQL", 0.7, 0.6, seed=20)]
    lines = sweep.results_table(rows, "note").splitlines()
    assert "| Backbone | Method | CarRun |" in lines
    assert lines[-4:] == ["| TD3-BC | TD3-BC | 0.90 / 3.00 † |", "| TD3-BC | CARL | 0.60 / 0.50 |",
                          "| IQL | IQL | 0.80 / 2.00 † |", "| IQL | CARL-IQL | 0.60 ± 0.10 / 0.50 ± 0.10 |"]
    assert "| Backbone |" not in sweep.results_table(rows[:2], "note")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_iql_update_runs(dataset):
    run = carl.build_run(carl.Config(device="cuda", backbone="iql", hidden=32, batch_size=64),
                         world.load_dataset(dataset, CAR_RUN))
    for _ in range(3):
        metrics = run.learner.update(lambda: run.buffer.sample(64))
    assert all(torch.isfinite(v).all() for v in metrics.values())
