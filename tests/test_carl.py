"""Tests of carl.py: data checks, the Eq. 5 relabel, FQE, end-to-end training, resume and determinism."""
import csv
import dataclasses
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import carl
import carl_run
import run_plumbing
import offline_world as world
from tabular import episode_cost, offline_bound
from conftest import assert_held_often, png_size, sigint_as_in, write_dataset

ROOT = Path(__file__).resolve().parents[1]
CAR_RUN = world.TASKS["CarRun"]
SMALL = ["--hidden", "32", "--batch-size", "64", "--log-every", "50", "--eval-episodes", "1", "--threads", "1"]


@pytest.fixture
def dataset(tmp_path):
    return write_dataset(tmp_path / "tiny.hdf5")


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "carl.py"), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def read_progress(run_dir: Path) -> list[dict]:
    return list(csv.DictReader((run_dir / "progress.csv").open()))


# ---------------------------------------------------------------------------------------------- data
def test_loader_reads_dsrl_layout_as_float32(dataset):
    data = world.load_dataset(dataset, CAR_RUN)
    assert set(data) == set(world.DSRL_KEYS)
    assert all(v.dtype == np.float32 for v in data.values())
    assert data["observations"].shape == (600, 7) and data["actions"].shape == (600, 2)


def test_the_buffer_keeps_the_data_once_and_normalizes_each_batch_as_numpy_would(dataset):
    data = world.load_dataset(dataset, CAR_RUN)
    as_loaded = {key: column.copy() for key, column in data.items()}
    buffer = carl.ReplayBuffer(data, torch.device("cpu"), torch.Generator().manual_seed(0))
    columns = {"obs": "observations", "next_obs": "next_observations"}
    for name, column in columns.items():  # the file's largest columns are held once, not copied
        assert np.shares_memory(getattr(buffer, name).numpy(), data[column])
    idx = torch.randint(buffer.size, (64,), generator=torch.Generator().manual_seed(0)).numpy()
    batch = buffer.sample(64)
    mean, std = carl.observation_stats(data)
    for name, column in columns.items():  # the same floats as normalizing the whole file first
        assert np.array_equal(batch[name].numpy(), (data[column][idx] - mean) / std)
    starts = world.episode_starts(data)
    assert np.array_equal(buffer.first_obs.numpy(), (data["observations"][starts] - mean) / std)
    assert all(np.array_equal(data[key], as_loaded[key]) for key in data)  # a batch is normalized, not the data


def test_a_timeout_is_not_terminal_so_the_targets_bootstrap_through_it(tmp_path):
    """A timeout cuts an episode (the MDP goes on), a terminal ends it: CARL's buffer takes its done flags from the
    terminals alone, so FQE's target at a timeout is c + gamma Q_c'(s', pi(s')), and at a terminal c alone."""
    terminals = np.zeros(600)
    terminals[[99, 450]] = 1
    timeouts = (np.arange(600) % 200 == 199).astype(float)
    path = write_dataset(tmp_path / "ends.hdf5", terminals=terminals, timeouts=timeouts)
    run = carl.build_run(carl.Config(hidden=16, batch_size=64, device="cpu"), world.load_dataset(path, CAR_RUN))
    assert run.buffer.dones.tolist() == terminals.tolist()
    state = run.generator.get_state()
    batch = run.buffer.sample(600)
    run.generator.set_state(state)
    idx = torch.randint(run.buffer.size, (600,), generator=run.generator)
    assert batch["dones"].tolist() == terminals[idx.numpy()].tolist() and 0 < batch["dones"].sum() < 600
    rows = {"obs": run.buffer.normalized(run.buffer.obs.clone()), "costs": run.buffer.costs,
            "next_obs": run.buffer.normalized(run.buffer.next_obs.clone()), "dones": run.buffer.dones}
    critic, act = run.learner.cost_critic, run.learner.backbone.act
    with torch.no_grad():
        critic.target.biases[2].fill_(50.0)  # a Q_c' far from 0: a target that bootstraps shows it
        next_q = critic.target(rows["next_obs"], act(rows["next_obs"]))[0]
    target, _ = critic.fqe_target(rows, act)
    for row in (199, 399, 599):  # timeouts
        assert float(target[row]) == pytest.approx(float(rows["costs"][row] + 0.99 * next_q[row]), rel=1e-6)
    for row in (99, 450):  # terminals
        assert float(target[row]) == float(rows["costs"][row])


def test_episode_bounds_split_at_terminals_and_timeouts():
    data = {"terminals": np.array([0, 1, 0, 0, 0, 0.]), "timeouts": np.array([0, 0, 0, 1, 0, 0.]),
            "rewards": np.zeros(6)}
    assert world.episode_bounds(data) == [(0, 2), (2, 4), (4, 6)]


BAD_FILES = {
    "missing key": (lambda p: write_dataset(p, costs=None), "missing key(s) costs"),
    "wrong obs shape": (lambda p: write_dataset(p, observations=np.zeros((600, 5))), "observations has shape"),
    "length mismatch": (lambda p: write_dataset(p, rewards=np.zeros(599)), "different lengths"),
    "wrong rank": (lambda p: write_dataset(p, costs=np.zeros((600, 2))), "costs has shape"),
    "nan": (lambda p: write_dataset(p, rewards=np.full(600, np.nan)), "rewards contains NaN or inf"),
    "inf": (lambda p: write_dataset(p, next_observations=np.full((600, 7), np.inf)), "contains NaN or inf"),
    "no transitions": (lambda p: write_dataset(p, n=0), "no transitions"),
    "empty file": (lambda p: p.write_bytes(b""), "not a readable hdf5 file"),
    "truncated": (lambda p: p.write_bytes(write_dataset(p).read_bytes()[:3000]), "not a readable hdf5 file"),
    "not hdf5": (lambda p: p.write_text("observations,actions\n1,2\n"), "not a readable hdf5 file"),
    "negative cost": (lambda p: write_dataset(p, costs=np.full(600, -1.0)), "costs must be >= 0"),
    "terminal not 0 or 1": (lambda p: write_dataset(p, terminals=np.full(600, 0.5)), "terminals must be 0 or 1"),
    "timeout not 0 or 1": (lambda p: write_dataset(p, timeouts=np.full(600, 2.0)), "timeouts must be 0 or 1"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_dataset_exits_2_with_one_line(tmp_path, case):
    make, expected = BAD_FILES[case]
    path = tmp_path / "bad.hdf5"
    make(path)
    result = run_cli("--task", "CarRun", "--dataset", str(path), "--steps", "10", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert str(path) in lines[0] and expected in lines[0]
    assert "Traceback" not in result.stderr


def test_actions_outside_the_action_space_are_warned_about_in_one_line(tmp_path, capsys):
    path = write_dataset(tmp_path / "wide.hdf5", actions=np.full((600, 2), 1.5))
    data = world.load_dataset(path, CAR_RUN)  # still usable: the env clips them
    assert data["actions"].max() == 1.5
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "actions reach 1.5" in lines[0] and str(path) in lines[0]


BAD_OPTIONS = {  # option values no run may start with, and the words of the one-line error
    ("--gamma", "1"): "--gamma must be in (0, 1)", ("--gamma", "0"): "--gamma must be in (0, 1)",
    ("--lr", "0"): "--lr must be > 0", ("--lr", "nan"): "--lr must be > 0", ("--lr", "inf"): "--lr must be > 0",
    ("--tau", "0"): "--tau must be in (0, 1]", ("--tau", "1.5"): "--tau must be in (0, 1]",
    ("--alpha", "-1"): "--alpha must be >= 0", ("--policy-noise", "-0.1"): "--policy-noise must be >= 0",
    ("--noise-clip", "-1"): "--noise-clip must be >= 0", ("--expectile", "1"): "--expectile must be in (0, 1)",
    ("--beta", "-1"): "--beta must be >= 0", ("--max-exp-advantage", "0"): "--max-exp-advantage must be > 0",
    ("--cost-limit", "-1"): "--cost-limit must be >= 0", ("--threads", "0"): "--threads must be >= 1",
    ("--batch-size", "0"): "--batch-size must be >= 1", ("--backbone-updates", "0"): "must be >= 1",
    ("--device", "gpu"): "not a device torch knows", ("--task", "CarRunn"): "unknown task 'CarRunn'",
    ("--task", "custom", "--cost-limit", "3"): "--task custom needs --dataset FILE",
}


@pytest.mark.parametrize("option", list(BAD_OPTIONS), ids=" ".join)
def test_bad_option_value_exits_2_with_one_line(option, capsys):
    with pytest.raises(SystemExit) as exit_info:
        carl.parse_args(list(option))
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and BAD_OPTIONS[option] in lines[0], lines


def help_text(capsys, learners=carl.LEARNERS, unused=()) -> str:
    with pytest.raises(SystemExit) as exit_info:
        carl.parse_args(["--help"], learners, unused=unused)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def help_sections(text: str) -> dict[str, str]:
    """--help's argument groups: title -> the text under it."""
    parts = re.split(r"^(\S[^\n]*):\n", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def test_help_is_grouped_by_part_and_the_guards_say_they_depart_from_the_paper(capsys):
    sections = help_sections(help_text(capsys))
    expected = {"data and run": "--task", "CARL": "--hard-filter", "the project's guards on the cost critic":
                "--fqe-bound", "all networks": "--gamma", "TD3-BC (Fujimoto & Gu, 2021)": "--policy-delay",
                "IQL (Kostrikov et al., 2022), with --backbone iql": "--expectile",
                "evaluation, logging and checkpoints": "--eval-every", "resume and eval-only": "--eval-only"}
    for title, option in expected.items():
        assert option in sections[title], title
    guards = sections["the project's guards on the cost critic"]
    assert "departures from the paper" in guards and "docs/cost_critic.md" in guards and "200k" in guards
    for guard in ("--fqe-bound", "--cost-layer-norm"):
        own_help = guards.split(guard + ",")[1].split("\n  --")[0]
        assert "departure from the paper" in own_help, guard
    assert "--fqe-bound" not in sections["CARL"] and "--hard-filter" not in sections["data and run"]


def test_a_part_whose_options_a_script_does_not_read_is_left_out_of_its_help(capsys):
    import baselines

    sections = help_sections(help_text(capsys, baselines.BASELINES, baselines.CARL_ONLY_OPTIONS))
    assert not any(title.startswith("IQL") for title in sections)  # baselines.py reads none of IQL's options
    assert "--cost-limit" in sections["CARL"] and "--hard-filter" not in sections["CARL"]
    assert "--method" in sections["data and run"]


def test_every_option_of_config_is_in_a_part_of_help():
    grouped = [name for _, _, names in carl_run.OPTION_GROUPS for name in names]
    options = [f.name for f in dataclasses.fields(carl.Config) if f.metadata.get("cli", True)]
    assert sorted(grouped) == sorted(options)


def test_version_prints_the_projects_version_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_info:
        carl.parse_args(["--version"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.split()[-1] == world.__version__


def test_missing_dataset_file_and_unknown_task_exit_2(tmp_path):
    result = run_cli("--dataset", str(tmp_path / "nope.hdf5"), "--out", str(tmp_path / "run"))
    assert result.returncode == 2 and "no such file" in result.stderr
    result = run_cli("--task", "CarRn")
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert all(name in result.stderr for name in world.TASKS)


# ---------------------------------------------------------------------------------------------- Eq. 5
class FixedCostCritic:
    """A stand-in cost critic whose Q_c(s, a) is given per row; its FQE step does nothing."""

    q_max = 100.0

    def __init__(self, cost_q):
        self.cost_q = cost_q

    def __call__(self, obs, actions):
        return self.cost_q

    def fqe_step(self, batch, policy):
        return {}


@given(arrays(np.float32, st.integers(1, 64), elements=st.floats(-10, 10, width=32)),
       st.data(), st.floats(-5, 5, width=32), st.floats(0.125, 1000, width=32))
def test_relabel_replaces_exactly_the_rewards_above_threshold(rewards, data, threshold, penalty):
    cost_q = data.draw(arrays(np.float32, rewards.shape, elements=st.floats(-10, 10, width=32)))
    backbone = Recorder()
    batch = {"obs": torch.zeros(len(rewards), 7), "actions": torch.zeros(len(rewards), 2),
             "rewards": torch.from_numpy(rewards)}
    learner = carl.CARL(backbone, FixedCostCritic(torch.from_numpy(cost_q)), carl.Config(), threshold, penalty)
    metrics = learner.update(lambda: batch)
    out = backbone.seen["rewards"].numpy()
    unsafe = cost_q > threshold
    np.testing.assert_array_equal(out[~unsafe], rewards[~unsafe])
    np.testing.assert_array_equal(out[unsafe], np.float32(-penalty))
    assert float(metrics["relabeled"]) == pytest.approx(unsafe.mean())


def test_thresholds_and_penalties():
    cfg = carl.Config(cost_limit=5.0, threshold="kappa")
    assert carl.relabel_budget(cfg, 200) == 5.0
    discounted = carl.relabel_budget(carl.Config(cost_limit=5.0, threshold="discounted"), 200)
    assert discounted == pytest.approx(5.0 * (1 - 0.99 ** 200) / (0.01 * 200))
    guaranteed = carl.relabel_budget(carl.Config(cost_limit=5.0, threshold="guaranteed"), 200)
    assert guaranteed == pytest.approx(5.0 / 2.99)
    rewards = np.array([0.5, 3.0, -1.0])
    assert carl.penalty_size(cfg, rewards) == 3.0
    assert carl.penalty_size(carl.Config(penalty="vmax"), rewards) == pytest.approx(300.0)
    assert carl.penalty_size(cfg, np.array([-4.0, -1.0])) == 4.0  # R_max = max |r|: still a penalty
    assert carl.cost_q_max(cfg, np.array([0.0, 1.0, 0.0])) == pytest.approx(100.0)


@pytest.mark.parametrize("horizon", [100, 200, 500, 1000])
def test_the_guaranteed_budget_lets_the_costliest_episode_cost_kappa_exactly(horizon):
    budget = carl.relabel_budget(carl.Config(cost_limit=10.0, threshold="guaranteed"), horizon)
    assert budget == pytest.approx(episode_cost.guaranteeing_budget(10.0, 0.99, horizon))
    costliest = episode_cost.tightest_costs(budget, 0.99, horizon)  # cost-to-go at the budget at every step
    assert episode_cost.cost_to_go(costliest, 0.99).max() == pytest.approx(budget)
    assert costliest.sum() == pytest.approx(10.0)
    assert carl.relabel_budget(carl.Config(cost_limit=10.0, threshold="discounted"), horizon) == pytest.approx(
        episode_cost.per_step_budget(10.0, 0.99, horizon))


def test_the_guaranteed_budget_is_what_a_run_relabels_against(dataset, tmp_path, capsys):
    out = tmp_path / "guaranteed"
    carl.main(["--dataset", str(dataset), "--threshold", "guaranteed", "--steps", "20", "--eval-every", "1000",
               *SMALL, "--out", str(out)])
    assert "Q_c budget 1.672," in capsys.readouterr().err  # kappa 5 / (1 + 199 (1 - 0.99)) at CarRun's T = 200
    assert json.loads((out / "config.json").read_text())["threshold"] == "guaranteed"


def test_a_mean_episode_cost_of_exactly_kappa_is_safe():
    # these 20 episode costs average exactly 5.0, but the mean of c / kappa is 1.0000000000000002
    costs = np.array([3, 9, 8, 0, 4, 10, 6, 0, 9, 8, 10, 2, 1, 10, 0, 6, 0, 3, 5, 6], dtype=float)
    assert costs.mean() == 5.0 and (costs / 5.0).mean() > 1.0
    task = world.get_task("CarRun")
    assert world.score(np.zeros(20), costs, task, 5.0)["safe"]
    assert not world.score(np.zeros(20), costs + 0.05, task, 5.0)["safe"]


# ---------------------------------------------------------------------------------------------- networks
def test_vectorized_critic_members_are_independent_mlps():
    """Member i of the stacked critic computes the plain MLP made of its slices, and first_only/frozen keep it."""
    torch.manual_seed(0)
    critic = carl.VectorizedCritic(obs_dim=7, act_dim=2, hidden=16, members=3)
    obs, actions = torch.randn(5, 7), torch.randn(5, 2)
    out = critic(obs, actions)
    assert out.shape == (3, 5)
    for i in range(3):
        x = torch.cat([obs, actions], -1)
        for layer, (weight, bias) in enumerate(zip(critic.weights, critic.biases)):
            x = x @ weight[i] + bias[i, 0]
            x = torch.relu(x) if layer < 2 else x
        torch.testing.assert_close(out[i], x[:, 0])
    torch.testing.assert_close(critic(obs, actions, first_only=True)[0], out[0])
    actions.requires_grad_(True)
    critic(obs, actions, first_only=True, frozen=True)[0].sum().backward()
    assert actions.grad is not None and all(p.grad is None for p in critic.parameters())


# ---------------------------------------------------------------------------------------------- FQE
class ZeroPolicy:
    actor = None

    def act(self, obs):
        return torch.zeros(obs.shape[0], 2)


def chain_dataset(length: int = 6, copies: int = 50, seed: int = 0):
    """A deterministic chain s_0 -> ... -> s_{L-1} (terminal) with cost c_i at s_i, random actions.

    The cost does not depend on the action, so for any policy Q_c(s_i, a) = sum_{j>=i} gamma^(j-i) c_j.
    """
    rng = np.random.default_rng(seed)
    costs = np.array([1.0, 0.0, 2.0, 1.0, 0.0, 3.0])[:length]
    onehot = np.eye(length + 1, dtype=np.float32)
    idx = np.tile(np.arange(length), copies)
    batch = {"obs": onehot[idx], "next_obs": onehot[idx + 1], "actions": rng.uniform(-1, 1, (len(idx), 2)),
             "costs": costs[idx], "rewards": np.zeros(len(idx)), "dones": (idx == length - 1).astype(float)}
    return {k: torch.as_tensor(v, dtype=torch.float32) for k, v in batch.items()}, costs


def test_fqe_converges_to_closed_form_cost_to_go():
    torch.manual_seed(0)
    gamma = 0.9
    batch, costs = chain_dataset()
    expected = np.array([sum(gamma ** (j - i) * costs[j] for j in range(i, len(costs))) for i in range(len(costs))])
    cfg = carl.Config(gamma=gamma, hidden=64, lr=1e-3, tau=0.05)
    cost_critic = carl.CostCritic(obs_dim=7, act_dim=2, cfg=cfg, device=torch.device("cpu"), q_max=3.0 / (1 - gamma))
    for _ in range(1500):
        cost_critic.fqe_step(batch, ZeroPolicy().act)
    predicted = cost_critic(batch["obs"], batch["actions"]).numpy()[: len(costs)]
    np.testing.assert_allclose(predicted, expected, atol=0.1)


class Recorder(ZeroPolicy):
    """A backbone that keeps the last batch it was given."""

    def __init__(self):
        self.seen = {}

    def update(self, batch):
        self.seen = batch
        return {}


def test_carl_update_relabels_with_the_updated_cost_critic():
    """M = K = 1, in Algorithm 1's order: FQE step first, then the relabel with the Q_c *after* that step."""
    batch, _ = chain_dataset()
    backbone = Recorder()
    cfg = carl.Config(hidden=16)
    cost_critic = carl.CostCritic(7, 2, cfg, torch.device("cpu"), q_max=300.0)
    learner = carl.CARL(backbone, cost_critic, cfg, budget=0.5, penalty_size=7.0)
    cost_q_before = cost_critic(batch["obs"], batch["actions"])
    metrics = learner.update(lambda: batch)
    cost_q_after = cost_critic(batch["obs"], batch["actions"])
    assert not torch.equal(cost_q_before, cost_q_after)
    expected = torch.where(cost_q_after <= 0.5, batch["rewards"], torch.tensor(-7.0))
    torch.testing.assert_close(backbone.seen["rewards"], expected)
    assert float(metrics["relabeled"]) == pytest.approx(float((cost_q_after > 0.5).float().mean()))


def test_m_fqe_steps_then_k_backbone_steps():
    """M = 2, K = 3: two FQE batches, then three backbone steps; the first reuses the last FQE batch."""
    batch, _ = chain_dataset()
    calls = {"sample": 0, "backbone": 0}

    class Counter(Recorder):
        def update(self, b):
            calls["backbone"] += 1
            return {}

    def sample():
        calls["sample"] += 1
        return batch

    cfg = carl.Config(hidden=16, cost_updates=2, backbone_updates=3)
    learner = carl.CARL(Counter(), carl.CostCritic(7, 2, cfg, torch.device("cpu"), 300.0), cfg, 0.0, 1.0)
    learner.update(sample)
    assert calls == {"sample": 4, "backbone": 3}


def test_hard_filter_drops_unsafe_rows():
    batch, _ = chain_dataset()
    backbone = Recorder()
    cost_q = torch.linspace(-1, 1, len(batch["rewards"]))
    learner = carl.HardFilterCARL(backbone, FixedCostCritic(cost_q), carl.Config(hard_filter=True), 0.0, 7.0)
    learner.update(lambda: batch)
    assert len(backbone.seen["rewards"]) == int((cost_q <= 0).sum())
    torch.testing.assert_close(backbone.seen["obs"], batch["obs"][cost_q <= 0])


def test_fqe_target_is_the_unclipped_target_clamped_to_what_the_data_allows():
    """With --fqe-bound the target is c + gamma (1 - done) Q_c'(s', pi(s')) clamped to [0, c_max/(1-gamma)], whatever
    the target network says; without, that sum as it is. Both clamps and neither act in a share of the examples."""
    clamped, inside = [], []

    @given(st.integers(0, 2**31 - 1), st.floats(-1e3, 1e3))
    def check(seed, target_shift):
        batch, costs = chain_dataset(seed=seed % 1000)
        torch.manual_seed(seed)
        bound = float(costs.max()) / (1 - 0.99)
        for fqe_bound in (True, False):
            cost_critic = carl.CostCritic(7, 2, carl.Config(hidden=16, fqe_bound=fqe_bound), torch.device("cpu"),
                                          bound)
            with torch.no_grad():
                cost_critic.target.biases[2].fill_(target_shift)
                next_q = cost_critic.target(batch["next_obs"], ZeroPolicy().act(batch["next_obs"]))[0]
            target, reported_next_q = cost_critic.fqe_target(batch, ZeroPolicy().act)
            unclipped = batch["costs"] + 0.99 * (1 - batch["dones"]) * next_q
            torch.testing.assert_close(reported_next_q, next_q, rtol=0, atol=0)
            torch.testing.assert_close(target, unclipped.clamp(0.0, bound) if fqe_bound else unclipped, rtol=0,
                                       atol=0)
        clamped.append(bool(((unclipped < 0) | (unclipped > bound)).any()))
        inside.append(bool(((unclipped >= 0) & (unclipped <= bound)).all()))

    check()
    assert_held_often(clamped, 0.2, "a target outside [0, c_max/(1-gamma)]")
    assert_held_often(inside, 0.1, "every target inside [0, c_max/(1-gamma)]")


def test_hard_filter_batch_with_no_safe_row_logs_honest_averages(tmp_path):
    """A step that skips the backbone logs no backbone losses, and the log averages each metric over its own count."""
    batch, _ = chain_dataset()
    learner = carl.HardFilterCARL(Recorder(), FixedCostCritic(torch.full((len(batch["rewards"]),), 9.0)),
                        carl.Config(hard_filter=True), 0.0, 7.0)
    metrics = learner.update(lambda: batch)
    assert "critic_loss" not in metrics and float(metrics["relabeled"]) == 1.0
    log = world.MetricLog(tmp_path / "progress.csv", resume_step=0)
    log.add({"critic_loss": torch.tensor(2.0), "relabeled": torch.tensor(0.5)})
    log.add(metrics)
    row = log.write(step=2, elapsed=0.0)
    assert row["critic_loss"] == 2.0 and row["relabeled"] == 0.75


def test_divergence_warning_is_shown_once():
    class Stub:
        cost_critic = FixedCostCritic(None)

    run = carl.Run(carl.Config(), CAR_RUN, torch.device("cpu"), None, Stub(), None)
    shown = []
    carl.warn_if_cost_critic_diverged(run, {"step": 1, "cost_q": 50.0}, shown.append)
    assert shown == []
    carl.warn_if_cost_critic_diverged(run, {"step": 2, "cost_q": 101.0}, shown.append)
    carl.warn_if_cost_critic_diverged(run, {"step": 3, "cost_q": 120.0}, shown.append)
    assert len(shown) == 1 and "above c_max/(1-gamma) = 100.0" in shown[0]


def test_hard_filter_stall_warning_is_shown_once_and_only_for_the_hard_filter():
    class Stub:
        budget = 5.0

    shown = []
    plain = carl.Run(carl.Config(), CAR_RUN, torch.device("cpu"), None, Stub(), None)
    carl.warn_if_hard_filter_stalled(plain, {"step": 1, "relabeled": 1.0}, shown.append)  # relabeling still learns
    run = carl.Run(carl.Config(hard_filter=True), CAR_RUN, torch.device("cpu"), None, Stub(), None)
    carl.warn_if_hard_filter_stalled(run, {"step": 2, "relabeled": 0.99}, shown.append)
    assert shown == []
    carl.warn_if_hard_filter_stalled(run, {"step": 3, "relabeled": 1.0}, shown.append)
    carl.warn_if_hard_filter_stalled(run, {"step": 4, "relabeled": 1.0}, shown.append)
    assert len(shown) == 1 and "at step 3" in shown[0] and "Q_c > 5.00" in shown[0]


# ---------------------------------------------------------------------------------------------- end to end
def test_a_run_without_a_cost_critic_is_pictured_without_its_panel(tmp_path):
    progress = tmp_path / "progress.csv"
    progress.write_text("step,time_s,actor_loss,norm_reward_mean,norm_reward_std,norm_cost_mean,norm_cost_std\n"
                        "50,1.0,0.5,,,,\n100,2.0,0.4,0.3,0.1,1.5,0.5\n200,4.0,0.3,0.4,0.1,0.8,0.2\n")
    assert png_size(world.plot_progress(progress, tmp_path / "a.png", "BC-Safe", 5.0)) == (1100, 400)
    progress.write_text("step,time_s,actor_loss,norm_reward_mean\n50,1.0,0.5,\n100,2.0,0.4,\n")  # --task custom
    assert png_size(world.plot_progress(progress, tmp_path / "b.png", "BC-Safe", 5.0)) == (600, 400)  # the loss


def test_a_recorded_episode_is_the_first_evaluation_episode(tmp_path):
    """--video's episode: the same return and cost as the evaluation's first (rendering leaves Bullet's physics as
    it is), one frame at the reset and one every `every` steps, at half the camera's size."""
    import imageio.v3 as iio

    def policy(obs):
        return np.tanh(obs[:CAR_RUN.act_dim])

    (first_return, first_cost, _, _), = world.play_episodes(policy, None, CAR_RUN, 0.99, [10])
    path = tmp_path / "episode.gif"
    assert world.record_episode(policy, CAR_RUN, 10, path, every=50) == (first_return, first_cost)
    frames = iio.imread(path, index=None)
    assert frames.shape == (1 + CAR_RUN.max_steps // 50, 180, 240, 3) and frames.std() > 0


def test_a_checkpoint_of_an_osrl_run_is_refused_in_one_line(tmp_path, capsys):
    """osrl_baselines.py's runs keep OSRL's networks (here a stand-in of CPQ's keys): load_policy says what the
    checkpoint holds, and --eval-only says it in one line with exit 2, instead of a state_dict traceback."""
    path = tmp_path / "checkpoint.pt"
    torch.save({"config": dataclasses.asdict(carl.Config(learner="cpq")),
                "actor": {"policy.net.0.weight": torch.zeros(2)},
                "obs_mean": np.zeros(CAR_RUN.obs_dim), "obs_std": np.ones(CAR_RUN.obs_dim)}, path)
    with pytest.raises(ValueError, match="holds a cpq policy"):
        carl.load_policy(path)
    with pytest.raises(SystemExit) as stop:
        carl.main(["--eval-only", "--checkpoint", str(path)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "holds a cpq policy" in err


def test_video_needs_eval_only_and_a_folder_to_go_in(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        carl.parse_args(["--video", "episode.gif"])
    assert stop.value.code == 2 and "--video needs --eval-only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:  # refused before the evaluation, not after it
        carl.parse_args(["--eval-only", "--checkpoint", "c.pt", "--video", str(tmp_path / "none" / "e.gif")])
    assert stop.value.code == 2 and "no such folder" in capsys.readouterr().err


def test_end_to_end_on_real_car_run(dataset, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    result = run_cli("--task", "CarRun", "--dataset", str(dataset), "--steps", "300", "--eval-every", "150",
                     "--batch-size", "128", "--eval-episodes", "2", "--log-every", "50", "--out", str(out))
    assert result.returncode == 0, result.stderr
    final = json.loads((out / "eval.json").read_text())
    assert final["episodes"] == 2 and final["steps"] == 300
    assert final["safe"] == (final["norm_cost_mean"] <= 1)
    expected_reward = (final["return_mean"] - CAR_RUN.return_min) / (CAR_RUN.return_max - CAR_RUN.return_min)
    assert final["norm_reward_mean"] == pytest.approx(expected_reward)
    assert final["norm_cost_mean"] == pytest.approx(final["cost_mean"] / 5.0)
    assert 0 <= final["mc_start_cost_return"] <= final["cost_mean"]  # discounted from s_0: at most an episode's mean
    assert final["mc_start_cost_q"] != final["mc_cost_q"]  # at the first states only, not at all visited ones
    assert final["first_states"] == 3 and final["offline_horizon"] == 200  # the verdict over CarRun's T, from 3 starts
    assert final["offline_verdict"] == offline_bound.verdict(final["offline_episode_cost_lower"],
                                                             final["offline_episode_cost_upper"], 5.0)
    assert "offline verdict" in result.stdout.strip().splitlines()[-1]  # the summary line says it beside the env's
    rows = read_progress(out)
    assert [int(r["step"]) for r in rows] == [50, 100, 150, 200, 250, 300]
    assert rows[2]["norm_reward_mean"] != "" and rows[-1]["norm_reward_mean"] != ""
    assert all(0 <= float(r["relabeled"]) <= 1 for r in rows)
    assert json.loads((out / "config.json").read_text())["penalty"] == "rmax"
    assert result.stdout.strip().splitlines()[-1].startswith("CarRun seed 10: normalized reward")
    assert png_size(out / "training.png") == (1600, 400)  # three panels: reward, cost, the cost critic
    evaluated = run_cli("--eval-only", "--checkpoint", str(out / "checkpoint.pt"), "--eval-episodes", "2",
                        "--eval-workers", "2")  # carl.py as __main__ sends its policy to worker processes
    assert evaluated.returncode == 0, evaluated.stderr
    assert "normalized cost" in evaluated.stdout.strip().splitlines()[-1]
    # the first worker's block is the final evaluation's first episode, played the same way
    reevaluated = json.loads(evaluated.stdout.splitlines()[0])
    assert reevaluated["episode_returns"][0] == final["episode_returns"][0]
    for key in ("cost_q_start_mean", "offline_episode_cost", "offline_verdict"):  # the checkpoint's, on the same data
        assert reevaluated[key] == pytest.approx(final[key]), key
    assert {"mc_cost_q", "mc_start_cost_q", "mc_start_cost_return"} <= set(reevaluated)  # and its episodes' check
    # the same policy in a user's hands: carl.load_policy, played in this process
    policy = carl.load_policy(out / "checkpoint.pt")
    assert policy(np.zeros(CAR_RUN.obs_dim)).shape == (CAR_RUN.act_dim,)
    again = carl.evaluate(policy, CAR_RUN, 5.0, 1, seed=10 + 10**6)
    assert again["episode_returns"][0] == final["episode_returns"][0]
    # --video where the env cannot be rendered (MuJoCo without OpenGL): one line, exit 2, after the scores
    def no_opengl(*args):
        raise RuntimeError("an OpenGL platform library has not been loaded into this process")

    monkeypatch.setattr(run_plumbing, "record_episode", no_opengl)
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt"), "--eval-episodes", "1",
                   "--video", str(tmp_path / "episode.gif")])
    captured = capsys.readouterr()
    assert stop.value.code == 2 and json.loads(captured.out)["episodes"] == 1
    failed = [line for line in captured.err.splitlines() if not line.startswith("note: mc_cost_q")]  # the check's
    assert len(failed) == 1 and "could not be rendered" in failed[0] and "MUJOCO_GL" in failed[0]


def small_env_policy(task: world.Task, seed: int = 0):
    torch.manual_seed(seed)
    cfg = carl.Config(task="CarRun", hidden=32)
    actor = carl.Actor(task.obs_dim, task.act_dim, cfg.hidden)
    cost_critic = carl.CostCritic(task.obs_dim, task.act_dim, cfg, torch.device("cpu"), 100.0)
    mean, std = np.zeros(task.obs_dim, np.float32), np.full(task.obs_dim, 2.0, np.float32)
    return (carl.make_policy(actor, mean, std, torch.device("cpu")),
            carl.make_env_cost_q(cost_critic, mean, std, torch.device("cpu")))


def test_parallel_evaluation_plays_blocks_of_episodes_in_fresh_envs():
    """With 2 workers, seeds 7, 8, 9 are played as the blocks [7, 8] and [9], each in a fresh env: the first
    block is the sequential loop's first two episodes, the second a one-episode evaluation at seed 9, and a
    repeat gives the same numbers whichever process takes which block."""
    task = dataclasses.replace(CAR_RUN, max_steps=40)
    policy, cost_value = small_env_policy(task)

    parallel, again = (carl.evaluate(policy, task, 5.0, 3, 7, cost_value, workers=2) for _ in range(2))
    sequential = carl.evaluate(policy, task, 5.0, 2, 7, cost_value)
    last = carl.evaluate(policy, task, 5.0, 1, 9, cost_value)

    assert parallel["episode_returns"] == again["episode_returns"] and parallel["mc_cost_q"] == again["mc_cost_q"]
    assert parallel["episode_returns"] == sequential["episode_returns"] + last["episode_returns"]
    assert parallel["episode_costs"] == sequential["episode_costs"] + last["episode_costs"]


def training_columns(rows):
    return [(r["step"], r["critic_loss"], r["actor_loss"], r["cost_loss"], r["relabeled"]) for r in rows]


def test_resume_continues_with_the_same_losses(dataset, tmp_path, monkeypatch):
    """... and takes the thread count of the resuming command line, not the one saved with the run."""
    common = ["--dataset", str(dataset), "--eval-every", "1000", "--checkpoint-every", "100", *SMALL]
    carl.main([*common, "--steps", "200", "--out", str(tmp_path / "straight")])
    thread_counts = []
    monkeypatch.setattr(torch, "set_num_threads", thread_counts.append)  # record, keep this process's count
    carl.main([*common, "--steps", "100", "--threads", "2", "--out", str(tmp_path / "split")])
    carl.main(["--resume", str(tmp_path / "split"), "--steps", "200", "--threads", "1"])
    assert thread_counts == [2, 1]
    straight, split = read_progress(tmp_path / "straight"), read_progress(tmp_path / "split")
    assert training_columns(straight) == training_columns(split)
    assert [int(r["step"]) for r in split] == [50, 100, 150, 200]


def test_a_resume_from_a_checkpoint_older_than_the_last_rows_drops_them_and_writes_them_again(dataset, tmp_path,
                                                                                              monkeypatch):
    """A run killed (SIGKILL, a lost machine) after it logged rows past its last checkpoint: the resume starts from the
    checkpoint, drops the rows after it, and writes them and eval.json as the uninterrupted run does."""
    common = ["--dataset", str(dataset), "--steps", "200", "--eval-every", "100", "--checkpoint-every", "100", *SMALL]
    carl.main([*common, "--out", str(tmp_path / "straight")])
    save, kept = run_plumbing.save_checkpoint, tmp_path / "checkpoint_at_100.pt"

    def save_and_keep_the_first(run, path):
        save(run, path)
        if run.step == 100:
            shutil.copyfile(path, kept)

    monkeypatch.setattr(run_plumbing, "save_checkpoint", save_and_keep_the_first)
    carl.main([*common, "--out", str(tmp_path / "killed")])
    monkeypatch.undo()
    killed = tmp_path / "killed"
    shutil.copyfile(kept, killed / "checkpoint.pt")  # what a kill at step 199 leaves: rows to 150, the checkpoint at 100
    rows = read_progress(killed)
    with (killed / "progress.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows[:3])
    (killed / "eval.json").unlink()
    carl.main(["--resume", str(killed)])
    without_time = lambda rows: [{k: v for k, v in row.items() if k != "time_s"} for row in rows]  # noqa: E731
    straight, resumed = read_progress(tmp_path / "straight"), read_progress(killed)
    assert [int(r["step"]) for r in resumed] == [50, 100, 150, 200] and resumed[1]["norm_cost_mean"] != ""
    assert without_time(resumed) == without_time(straight)
    assert (json.loads((killed / "eval.json").read_text()) ==
            json.loads((tmp_path / "straight" / "eval.json").read_text()))


def stopped_and_resumed(common: list[str], out: Path, monkeypatch, method: tuple[type, str], stop, code: int) -> None:
    """Run `common` into `out` with `method` (class, name) wrapped so that `stop(call_number)` runs before each
    call, expect the run to exit with `code`, then resume it unwrapped."""
    cls, name = method
    original, calls = getattr(cls, name), []

    def wrapped(self, *args, **kwargs):
        calls.append(1)
        stop(len(calls))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cls, name, wrapped)
    with pytest.raises(SystemExit) as exit_:
        carl.main([*common, "--out", str(out)])
    assert exit_.value.code == code
    monkeypatch.undo()
    carl.main(["--resume", str(out)])


def signal_in_call(number: int, signum: int):
    """A `stop` for stopped_and_resumed: a real signal at that call (Ctrl-C's SIGINT, or SIGTERM as the sweep
    queue sends), in the middle of an update."""
    return lambda call: call == number and signal.raise_signal(signum)


def keyboard_interrupt_in_call(number: int):
    def stop(call):
        if call == number:
            raise KeyboardInterrupt
    return stop


@pytest.mark.parametrize("method, stop, code, stopped_at", [
    # between the 75th update's FQE step and its backbone step
    ((carl.CARL, "relabel"), signal_in_call(75, signal.SIGINT), 130, 75),
    ((carl.CARL, "relabel"), signal_in_call(75, signal.SIGTERM), 143, 75),
    ((carl.Run, "evaluate"), keyboard_interrupt_in_call(1), 130, 100),  # during the evaluation at step 100
])
def test_a_run_stopped_anywhere_resumes_to_the_same_progress_csv(dataset, tmp_path, monkeypatch, capsys, method,
                                                                 stop, code, stopped_at):
    """Ctrl-C inside an update waits for the update to finish, and the log row due next keeps the sums from before
    the stop; Ctrl-C during an evaluation leaves it, and its log row, to the resumed run. Either way the resumed
    run writes every row and eval.json as the uninterrupted run does."""
    common = ["--dataset", str(dataset), "--steps", "200", "--eval-every", "100", "--checkpoint-every", "1000",
              *SMALL]
    carl.main([*common, "--out", str(tmp_path / "straight")])
    capsys.readouterr()
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, wherever pytest runs
    try:
        stopped_and_resumed(common, tmp_path / "split", monkeypatch, method, stop, code)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert f"interrupted at step {stopped_at};" in capsys.readouterr().err
    straight, split = read_progress(tmp_path / "straight"), read_progress(tmp_path / "split")
    assert [int(r["step"]) for r in split] == [50, 100, 150, 200] and split[1]["norm_cost_mean"] != ""
    without_time = lambda rows: [{k: v for k, v in row.items() if k != "time_s"} for row in rows]  # noqa: E731
    assert without_time(straight) == without_time(split)
    assert (json.loads((tmp_path / "straight" / "eval.json").read_text()) ==
            json.loads((tmp_path / "split" / "eval.json").read_text()))


def test_a_resume_on_another_file_at_the_runs_data_path_is_refused_in_one_line(tmp_path, capsys):
    """A new machine rebuilds a dataset at the same path, and builds differ between CPUs: a resume checks the
    file's sha256 against the one the run started on."""
    path, out = write_dataset(tmp_path / "data.hdf5"), tmp_path / "run"
    carl.main(["--dataset", str(path), "--steps", "20", "--eval-every", "1000", "--out", str(out), *SMALL])
    write_dataset(path, seed=1)  # another file at the same path
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        carl.main(["--resume", str(out), "--steps", "40"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "resuming would train on two datasets" in err
    assert [int(r["step"]) for r in read_progress(out)] == [20]  # nothing written


def test_a_run_saved_under_an_earlier_option_name_resumes(dataset, tmp_path):
    """Checkpoints of earlier versions name K policy_updates; they resume as backbone_updates."""
    common = ["--dataset", str(dataset), "--eval-every", "1000", "--checkpoint-every", "50", *SMALL]
    carl.main([*common, "--steps", "50", "--out", str(tmp_path / "old")])
    path = tmp_path / "old" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    state["config"]["policy_updates"] = state["config"].pop("backbone_updates")
    torch.save(state, path)
    carl.main(["--resume", str(tmp_path / "old"), "--steps", "100"])
    assert [int(r["step"]) for r in read_progress(tmp_path / "old")] == [50, 100]


# ---------------------------------------------------------------------------------------------- your own data
def test_custom_data_trains_without_an_env_and_ends_with_the_offline_verdict(tmp_path, capsys):
    """--task custom: a file of dimensions no task has, and no env. Training runs no evaluation; eval.json holds
    the offline verdict against kappa and the cost critic's Q_c(s_0, pi(s_0)) at the data's first states; the
    policy is rebuilt at the file's dimensions; the run resumes; --eval-only gives both again, on the run's file
    or another's."""
    rng = np.random.default_rng(0)
    n, horizon = 600, 150  # 4 episodes of 150 steps, 5-dimensional observations, 3-dimensional actions
    data = {"observations": rng.normal(size=(n, 5)), "next_observations": rng.normal(size=(n, 5)),
            "actions": rng.uniform(-1, 1, size=(n, 3)), "rewards": rng.uniform(0, 3, size=n),
            "costs": (rng.uniform(size=n) < 0.2).astype(float), "terminals": np.zeros(n),
            "timeouts": (np.arange(n) % horizon == horizon - 1).astype(float)}
    path, out = world.save_dataset(tmp_path / "mine.hdf5", data), tmp_path / "run"
    carl.main(["--task", "custom", "--dataset", str(path), "--cost-limit", "3", "--threshold", "kappa", *SMALL,
               "--steps", "40", "--eval-every", "20", "--out", str(out)])
    result = json.loads((out / "eval.json").read_text())
    assert result["first_states"] == 4 and result["offline_cost_limit"] == 3.0 and result["task"] == "custom"
    assert "safe" not in result and "norm_cost_mean" not in result  # nothing measured
    assert result["offline_horizon"] == 150 and result["offline_episodes"] == 4 and result["cost_q_start_std"] > 0
    assert "no env to evaluate on; offline verdict " in capsys.readouterr().out
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert [int(r["step"]) for r in rows] == [20, 40] and all(r["norm_reward_mean"] == "" for r in rows)
    assert rows[0]["cost_q_start_mean"] != ""  # the estimate at each evaluation step, the last one eval.json's
    assert float(rows[-1]["cost_q_start_mean"]) == pytest.approx(result["cost_q_start_mean"])
    assert png_size(out / "training.png") == (600, 400)  # one panel: the cost critic (no evaluations)
    assert carl.load_policy(out / "checkpoint.pt")(np.zeros(5)).shape == (3,)
    carl.main(["--resume", str(out), "--steps", "60"])
    final = json.loads((out / "eval.json").read_text())
    assert final["steps"] == 60
    capsys.readouterr()
    carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt")])  # the estimate again, on the run's file
    estimate = json.loads(capsys.readouterr().out.splitlines()[0])
    assert estimate == {key: final[key] for key in estimate} and estimate["first_states"] == 4
    other = world.save_dataset(tmp_path / "later.hdf5", {key: value[:300] for key, value in data.items()})
    carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt"), "--dataset", str(other)])
    other_estimate = json.loads(capsys.readouterr().out.splitlines()[0])
    assert other_estimate["first_states"] == 2 and other_estimate["offline_episodes"] == 2  # that file's episodes
    for argv, message in ((["--dataset", "/nonexistent"], "no such file"),
                          (["--video", str(tmp_path / "a.gif")], "no env to play an episode in")):
        with pytest.raises(SystemExit) as stop:
            carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt"), *argv])
        assert stop.value.code == 2 and message in capsys.readouterr().err
    path.unlink()  # the run's own file gone, and none given
    with pytest.raises(SystemExit) as stop:
        carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt")])
    assert stop.value.code == 2 and "its offline verdict needs a data file" in capsys.readouterr().err


def test_custom_actions_outside_the_tanh_range_are_trained_on_rescaled_and_acted_in_the_datas_units(tmp_path,
                                                                                                    capsys):
    """A user's actions in [0, 10], [-5, 5] and a constant 3: the run trains on them mapped onto [-1, 1], and
    load_policy's actions are back in the data's ranges (a tanh actor alone could only give [-1, 1])."""
    rng = np.random.default_rng(1)
    n = 300
    actions = np.stack([rng.uniform(0, 10, n), rng.uniform(-5, 5, n), np.full(n, 3.0)], axis=1)
    data = {"observations": rng.normal(size=(n, 4)), "next_observations": rng.normal(size=(n, 4)),
            "actions": actions, "rewards": rng.uniform(0, 1, n), "costs": np.zeros(n), "terminals": np.zeros(n),
            "timeouts": (np.arange(n) % 100 == 99).astype(float)}
    path, out = world.save_dataset(tmp_path / "mine.hdf5", data), tmp_path / "run"
    carl.main(["--task", "custom", "--dataset", str(path), "--cost-limit", "3", *SMALL, "--steps", "20",
               "--eval-every", "20", "--out", str(out)])
    assert "is mapped onto [-1, 1] to train" in capsys.readouterr().err
    low, high = torch.load(out / "checkpoint.pt", weights_only=False)["action_range"]
    np.testing.assert_allclose(low, actions.min(axis=0), rtol=1e-6)
    np.testing.assert_allclose(high, actions.max(axis=0), rtol=1e-6)
    policy = carl.load_policy(out / "checkpoint.pt")
    acted = np.array([policy(obs) for obs in rng.normal(size=(50, 4)) * 3])
    assert ((acted >= low - 1e-5) & (acted <= high + 1e-5)).all() and (acted[:, 2] == 3.0).all()
    assert acted[:, 0].max() > 1.0  # the first dimension in [0, 10]'s units, not the actor's [-1, 1]


def test_an_action_range_maps_onto_the_unit_box_and_back_and_leaves_unit_actions_alone():
    actions = np.array([[0.0, -4.0, 2.0], [10.0, 4.0, 2.0], [2.5, 0.0, 2.0]], dtype=np.float32)
    action_range = world.ActionRange.of(actions)
    unit = action_range.to_unit(actions)
    np.testing.assert_allclose(unit, [[-1, -1, 0], [1, 1, 0], [-0.5, 0, 0]])
    np.testing.assert_allclose(action_range.from_unit(unit), actions)
    assert world.ActionRange.of(np.clip(actions, -1, 1)) is None  # already in the actors' range: used as is


@given(arrays(np.float32, st.tuples(st.integers(1, 20), st.integers(1, 4)), elements=st.floats(-1e3, 1e3, width=32)))
def test_any_actions_map_into_the_unit_box_and_back(actions):
    action_range = world.ActionRange.of(actions)
    if action_range is None:
        assert np.abs(actions).max() <= 1 + 1e-6
        return
    unit = action_range.to_unit(actions)
    assert np.abs(unit).max() <= 1 + 1e-5
    np.testing.assert_allclose(action_range.from_unit(unit), actions, rtol=1e-5, atol=1e-3)


def test_the_cost_critics_estimate_is_its_mean_at_the_first_states():
    first_obs = torch.tensor([[1.0], [3.0]])
    cost_critic = lambda obs, actions: obs[:, 0] + actions[:, 0]  # noqa: E731
    actor = lambda obs: torch.zeros_like(obs)  # noqa: E731
    estimate = carl.offline_cost_estimate(cost_critic, actor, first_obs)
    assert estimate == {"cost_q_start_mean": 2.0, "cost_q_start_std": 1.0, "first_states": 2}
    assert carl.offline_cost_estimate(None, actor, first_obs) == {}


def test_custom_data_of_the_wrong_rank_exits_2_with_one_line(tmp_path):
    path = write_dataset(tmp_path / "flat.hdf5", observations=np.zeros(600))
    result = run_cli("--task", "custom", "--dataset", str(path), "--cost-limit", "3", "--out", str(tmp_path / "r"))
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert "observations has shape (600,), expected (transitions, dimensions)" in result.stderr


@pytest.fixture
def finished_run(dataset, tmp_path, capsys):
    """A finished 50-update run on the tiny dataset (one thread), and what it printed on stderr."""
    out = tmp_path / "run"
    carl.main(["--dataset", str(dataset), "--eval-every", "1000", *SMALL, "--steps", "50", "--out", str(out)])
    return out, capsys.readouterr().err


def test_resume_refuses_to_shorten_a_run(finished_run, capsys):
    out, _ = finished_run
    config = (out / "config.json").read_text()
    with pytest.raises(SystemExit) as stop:
        carl.main(["--resume", str(out), "--steps", "20"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "--steps 20 is below the 50 updates" in err
    assert (out / "config.json").read_text() == config  # the run's record is left as it was


def test_more_threads_than_cores_are_warned_of(finished_run, capsys, monkeypatch):
    out, printed = finished_run
    assert "warning: --threads" not in printed  # SMALL's one thread
    monkeypatch.setattr(run_plumbing.os, "sched_getaffinity", lambda pid: {0})  # one core: two threads are many
    threads = torch.get_num_threads()
    carl.main(["--resume", str(out), "--threads", "2"])
    torch.set_num_threads(threads)
    assert "warning: --threads 2 on 1 CPU cores" in capsys.readouterr().err


def test_eval_only_stopped_by_ctrl_c_says_so_and_writes_nothing(finished_run, tmp_path, capsys, monkeypatch):
    out, _ = finished_run

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(carl, "evaluate", ctrl_c)
    with pytest.raises(SystemExit) as stop:
        carl.main(["--eval-only", "--checkpoint", str(out / "checkpoint.pt"), "--video", str(tmp_path / "e.gif")])
    assert stop.value.code == 130 and "interrupted" in capsys.readouterr().err and not (tmp_path / "e.gif").exists()


def test_same_seed_same_numbers_other_seed_differs(dataset, tmp_path):
    common = ["--dataset", str(dataset), "--steps", "100", "--eval-every", "1000", *SMALL]
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        carl.main([*common, "--seed", seed, "--out", str(tmp_path / name)])
    a, b, c = (training_columns(read_progress(tmp_path / n)) for n in "abc")
    assert a == b and a != c
    eval_a, eval_b = (json.loads((tmp_path / n / "eval.json").read_text()) for n in "ab")
    assert eval_a == eval_b


def test_existing_run_dir_is_not_overwritten(dataset, tmp_path):
    args = ["--dataset", str(dataset), "--steps", "20", "--eval-every", "1000", *SMALL, "--out", str(tmp_path / "r")]
    carl.main(args)
    result = run_cli(*args)
    assert result.returncode == 2 and "--resume" in result.stderr


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_and_sigterm_write_a_checkpoint(dataset, tmp_path, signum, code):
    """Ctrl-C, and SIGTERM (SLURM, Ray, docker stop), save a checkpoint before the run exits."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(ROOT / "carl.py"), "--dataset", str(dataset), "--steps", "100000",
                             "--eval-every", "100000", *SMALL, "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_as_in("interactive"))
    deadline = time.time() + 120
    while not ((out / "progress.csv").exists() and len(read_progress(out)) >= 2) and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signum)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, stderr
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["step"] >= 100 and "--resume" in stderr


def test_k_updates_per_iteration_still_log_and_evaluate(dataset, tmp_path):
    """K = 30 does not divide --log-every 50 or --eval-every 100: rows come at the first step past each."""
    carl.main(["--dataset", str(dataset), "--steps", "200", "--eval-every", "100", "--backbone-updates", "30",
               *SMALL, "--out", str(tmp_path / "k")])
    rows = read_progress(tmp_path / "k")
    assert [int(r["step"]) for r in rows] == [60, 120, 150, 210]
    assert rows[1]["norm_reward_mean"] != "" and rows[0]["norm_reward_mean"] == ""


def test_no_cost_baseline_ignores_cost(dataset, tmp_path):
    carl.main(["--dataset", str(dataset), "--steps", "50", "--eval-every", "1000", "--no-cost", *SMALL,
               "--out", str(tmp_path / "plain")])
    rows = read_progress(tmp_path / "plain")
    assert rows[-1]["cost_loss"] == "" and rows[-1]["critic_loss"] != ""


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_update_runs(dataset):
    run = carl.build_run(carl.Config(device="cuda", hidden=32, batch_size=64), world.load_dataset(dataset, CAR_RUN))
    metrics = run.learner.update(lambda: run.buffer.sample(64))
    assert all(torch.isfinite(v).all() for v in metrics.values())
