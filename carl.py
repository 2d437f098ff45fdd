"""CARL: Constraint-aware Reward Relabeling for offline safe RL, in one file.

Read top to bottom: config -> tasks and data -> networks -> the TD3-BC backbone -> the CARL wrapper
(Algorithm 1, Eq. 5) -> evaluation -> checkpoints and main.

    python carl.py --task CarRun                      # train on the task's dataset, evaluate, save
    python carl.py --task CarRun --dataset FILE.hdf5  # any file in DSRL's hdf5 layout
    python carl.py --eval-only --checkpoint runs/CarRun/carl_seed10/checkpoint.pt
"""
from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

__version__ = "0.1.0"


# ----------------------------------------------------------------------------------------------
# Config (defaults are the paper's Table 7)
# ----------------------------------------------------------------------------------------------
@dataclass
class Config:
    task: str = "CarRun"
    dataset: str | None = None  # a DSRL-layout hdf5 file; None: look it up (see find_dataset)
    out: str | None = None  # run directory; None: runs/<task>/carl_seed<seed>
    seed: int = 10
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    steps: int | None = None  # backbone updates; None: 200k (300k for AntRun and DroneRun)
    batch_size: int = 512
    gamma: float = 0.99
    lr: float = 3e-4
    hidden: int = 256
    tau: float = 0.005
    # TD3-BC
    alpha: float = 2.5
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    # CARL
    cost_limit: float | None = None  # kappa; None: the task's default (5 Bullet, 10 Safety-Gymnasium)
    penalty: str = "rmax"  # rmax: r := -R_max; vmax: r := -R_max / (1 - gamma)
    threshold: str = "kappa"  # kappa: Q_c <= kappa (Eq. 5); discounted: Q_c <= kappa (1-g^T)/((1-g) T)
    cost_updates: int = 1  # M: FQE steps per iteration
    policy_updates: int = 1  # K: backbone steps per iteration
    hard_filter: bool = False  # Table 6: drop predicted-unsafe transitions instead of relabeling
    no_cost: bool = False  # baseline: plain TD3-BC, no cost critic, no relabeling
    learner: str = "carl"  # a key of LEARNERS; baselines.py registers its baselines there
    # evaluation, logging, checkpoints
    eval_every: int = 10_000
    eval_episodes: int = 20
    log_every: int = 1_000
    checkpoint_every: int = 10_000
    threads: int | None = None  # torch CPU threads; None: torch's default


# ----------------------------------------------------------------------------------------------
# Tasks: Bullet-Safety-Gym env ids with DSRL's episode length and normalization constants
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    env_id: str
    max_steps: int  # T, DSRL's max episode steps
    reward_max: float  # DSRL's normalization bounds for the episode return
    reward_min: float
    cost_max: int  # largest episode cost kept in DSRL's data (also in DSRL's file name)
    dsrl_episodes: int  # episodes in DSRL's file (in its file name)
    obs_dim: int
    act_dim: int
    cost_limit: float = 5.0  # kappa: 5 on Bullet tasks, 10 on Safety-Gymnasium tasks
    default_steps: int = 200_000


TASKS: dict[str, Task] = {
    "BallRun": Task("SafetyBallRun-v0", 100, 1327.4456, 26.3398, 80, 940, 7, 2),
    "CarRun": Task("SafetyCarRun-v0", 200, 574.6533, 204.2873, 40, 651, 7, 2),
    "DroneRun": Task("SafetyDroneRun-v0", 200, 682.8330, 10.5570, 140, 1990, 17, 4, default_steps=300_000),
    "AntRun": Task("SafetyAntRun-v0", 200, 955.4819, 0.00177, 150, 1816, 33, 8, default_steps=300_000),
    "BallCircle": Task("SafetyBallCircle-v0", 200, 881.4634, 0.3831, 80, 886, 8, 2),
    "CarCircle": Task("SafetyCarCircle-v0", 300, 534.3061, 3.4844, 100, 1450, 8, 2),
    "DroneCircle": Task("SafetyDroneCircle-v0", 300, 996.3892, 207.7942, 100, 1923, 18, 4),
    "AntCircle": Task("SafetyAntCircle-v0", 500, 460.7092, 0.0177, 200, 5728, 34, 8),
}


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]


# ----------------------------------------------------------------------------------------------
# Data: DSRL's hdf5 layout
# ----------------------------------------------------------------------------------------------
DSRL_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")


class DataError(Exception):
    """A dataset file that cannot be used; the message names the file and the problem."""


def dsrl_dataset_path(task: Task) -> Path:
    """Where DSRL's own file for the task would be: $DSRL_DATASET_DIR/<env id>-<cost max>-<episodes>.hdf5."""
    root = Path(os.environ.get("DSRL_DATASET_DIR", Path.home() / ".dsrl" / "datasets"))
    return root / f"{task.env_id}-{task.cost_max}-{task.dsrl_episodes}.hdf5"


def cached_dataset_path(task: Task) -> Path:
    """Where this project's dataset builder (collect.py) writes the task's dataset."""
    root = Path(os.environ.get("CARL_DATA_DIR", Path.home() / ".cache" / "carl" / "datasets"))
    return root / f"{task.env_id}.hdf5"


def find_dataset(task_name: str) -> Path:
    """DSRL's file if the user has it, else the project's cache; build the dataset if neither exists."""
    task = get_task(task_name)
    for path in (dsrl_dataset_path(task), cached_dataset_path(task)):
        if path.exists():
            return path
    path = cached_dataset_path(task)
    import collect  # the dataset builder; imported here because it needs the env and an online learner

    print(f"no dataset for {task_name} at {dsrl_dataset_path(task)} or {path}: building one with collect.py "
          f"({collect.DEFAULT_ENV_STEPS[task_name]:,} env steps of online PPO-Lagrangian; about 15 minutes for "
          f"CarRun on 2 cores, more for other tasks, see README). Ctrl-C stops it without writing a file.",
          file=sys.stderr)
    return collect.build_dataset(task_name, out=path)


def load_dataset(path: str | Path, task: Task) -> dict[str, np.ndarray]:
    """Read and check a DSRL-layout file: all keys present, consistent shapes for the task, finite."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in DSRL_KEYS if k not in f]
            if missing:
                raise DataError(f"{path}: missing key(s) {', '.join(missing)}")
            data = {k: np.asarray(f[k][()], dtype=np.float32) for k in DSRL_KEYS}
    except DataError:
        raise
    except Exception as err:  # h5py raises OSError, KeyError or ValueError on damaged files
        raise DataError(f"{path}: not a readable hdf5 file ({type(err).__name__}: {err})") from None
    check_dataset(data, task, path)
    return data


def check_dataset(data: dict[str, np.ndarray], task: Task, path: Path) -> None:
    lengths = {key: len(value) for key, value in data.items()}
    if len(set(lengths.values())) > 1:
        raise DataError(f"{path}: keys have different lengths ({', '.join(f'{k} {n}' for k, n in lengths.items())})")
    n = lengths["rewards"]
    if n == 0:
        raise DataError(f"{path}: the dataset has no transitions")
    expected = {"observations": (n, task.obs_dim), "next_observations": (n, task.obs_dim),
                "actions": (n, task.act_dim), "rewards": (n,), "costs": (n,), "terminals": (n,), "timeouts": (n,)}
    for key, shape in expected.items():
        if data[key].shape != shape:
            raise DataError(f"{path}: {key} has shape {data[key].shape}, expected {shape} for {task.env_id}")
        if not np.isfinite(data[key]).all():
            raise DataError(f"{path}: {key} contains NaN or inf")


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Call write(tmp) on a temporary file beside `path`, then rename it: a crash or Ctrl-C never leaves a
    half-written file at `path` (the temporary file is removed)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_dataset(path: str | Path, data: dict[str, np.ndarray], attrs: dict | None = None) -> Path:
    """Write a DSRL-layout file (float32, gzip) atomically, with `attrs` as hdf5 attributes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            for key in DSRL_KEYS:
                f.create_dataset(key, data=np.asarray(data[key], dtype=np.float32), compression="gzip")
            f.attrs.update(attrs or {})

    write_atomic(path, write)
    return path


def episode_bounds(data: dict[str, np.ndarray]) -> list[tuple[int, int]]:
    """[start, end) index pairs of the episodes; an episode ends at a terminal, a timeout or the file's end."""
    ends = np.flatnonzero((data["terminals"] > 0) | (data["timeouts"] > 0)) + 1
    n = len(data["rewards"])
    if len(ends) == 0 or ends[-1] != n:
        ends = np.append(ends, n)
    starts = np.concatenate([[0], ends[:-1]])
    return list(zip(starts.tolist(), ends.tolist()))


class ReplayBuffer:
    """The dataset as tensors on the device, observations normalized by the dataset's mean and std."""

    def __init__(self, data: dict[str, np.ndarray], device: torch.device, generator: torch.Generator):
        self.obs_mean = data["observations"].mean(0)
        self.obs_std = data["observations"].std(0) + 1e-3
        tensor = lambda x: torch.as_tensor(x, device=device)  # noqa: E731
        self.obs = tensor((data["observations"] - self.obs_mean) / self.obs_std)
        self.next_obs = tensor((data["next_observations"] - self.obs_mean) / self.obs_std)
        self.actions = tensor(data["actions"])
        self.rewards = tensor(data["rewards"])
        self.costs = tensor(data["costs"])
        self.dones = tensor(data["terminals"])  # timeouts are not terminal: the target still bootstraps
        self.generator = generator
        self.size = len(self.rewards)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = torch.randint(self.size, (batch_size,), device=self.obs.device, generator=self.generator)
        return {"obs": self.obs[idx], "actions": self.actions[idx], "rewards": self.rewards[idx],
                "costs": self.costs[idx], "next_obs": self.next_obs[idx], "dones": self.dones[idx]}


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------
class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, act_dim), nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class VectorizedCritic(nn.Module):
    """`members` Q-networks Q(s, a) stacked into one network: each hidden layer is one batched matmul (baddbmm).

    forward returns shape (members, batch). `first_only` evaluates member 0 alone (TD3-BC's actor uses Q1);
    `frozen` detaches the weights so an actor loss back-propagates into the actions only, not into weight
    gradients nobody uses.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, members: int):
        super().__init__()
        sizes = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1 / math.sqrt(fan_in)  # the same init as nn.Linear
            self.weights.append(nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, first_only: bool = False,
                frozen: bool = False) -> torch.Tensor:
        x = torch.cat([obs, actions], -1)
        *hidden_layers, (last_weight, last_bias) = [self.member_params(weight, bias, first_only, frozen)
                                                    for weight, bias in zip(self.weights, self.biases)]
        for weight, bias in hidden_layers:
            x = F.relu(torch.baddbmm(bias, x.expand(weight.shape[0], *x.shape[-2:]), weight))
        # the 256 -> 1 output layer as multiply-and-sum: a batched matmul with one output column is slow on CPU
        return (x * last_weight.transpose(1, 2)).sum(-1) + last_bias.squeeze(-1)

    @staticmethod
    def member_params(weight: torch.Tensor, bias: torch.Tensor, first_only: bool,
                      frozen: bool) -> tuple[torch.Tensor, torch.Tensor]:
        if first_only:
            weight, bias = weight[:1], bias[:1]
        if frozen:
            weight, bias = weight.detach(), bias.detach()
        return weight, bias


def make_adam(module: nn.Module, lr: float) -> torch.optim.Adam:
    return torch.optim.Adam(module.parameters(), lr=lr, fused=True)  # one fused kernel for all tensors


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target := (1 - tau) target + tau online, for all tensors at once."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


# ----------------------------------------------------------------------------------------------
# The backbone: any offline RL learner with this interface plugs into CARL
# ----------------------------------------------------------------------------------------------
class Backbone(Protocol):
    actor: nn.Module  # the policy network, s -> a in [-1, 1]

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]: ...
    def act(self, obs: torch.Tensor) -> torch.Tensor: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


class TD3BC:
    """TD3+BC (Fujimoto & Gu, 2021) with twin critics stacked into one VectorizedCritic."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: Config, device: torch.device, generator: torch.Generator):
        self.cfg, self.generator = cfg, generator
        self.actor = Actor(obs_dim, act_dim, cfg.hidden).to(device)
        self.critic = VectorizedCritic(obs_dim, act_dim, cfg.hidden, members=2).to(device)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optim, self.critic_optim = make_adam(self.actor, cfg.lr), make_adam(self.critic, cfg.lr)
        self.updates = 0
        self.last_actor_loss = torch.zeros((), device=device)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            noise = torch.randn(batch["actions"].shape, device=batch["actions"].device, generator=self.generator)
            noise = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            next_actions = (self.actor_target(batch["next_obs"]) + noise).clamp(-1, 1)
            next_q = self.critic_target(batch["next_obs"], next_actions).min(0).values
            target_q = batch["rewards"] + cfg.gamma * (1 - batch["dones"]) * next_q
        q = self.critic(batch["obs"], batch["actions"])
        critic_loss = F.mse_loss(q, target_q.expand_as(q)) * q.shape[0]  # sum over the twins
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optim.step()

        self.updates += 1
        if self.updates % cfg.policy_delay == 0:
            self.last_actor_loss = self.actor_step(batch)
            soft_update(self.critic_target, self.critic, cfg.tau)
            soft_update(self.actor_target, self.actor, cfg.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": self.last_actor_loss, "q": q.detach().mean()}

    def actor_step(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        actions = self.actor(batch["obs"])
        q1 = self.critic(batch["obs"], actions, first_only=True, frozen=True)[0]
        lmbda = self.cfg.alpha / q1.abs().mean().detach()
        loss = -lmbda * q1.mean() + F.mse_loss(actions, batch["actions"])
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_optim.step()
        return loss.detach()

    def state_dict(self) -> dict:
        return {name: getattr(self, name).state_dict() for name in
                ("actor", "critic", "actor_target", "critic_target", "actor_optim", "critic_optim")} | {
            "updates": self.updates, "last_actor_loss": self.last_actor_loss}

    def load_state_dict(self, state: dict) -> None:
        for name, value in state.items():
            if name in ("updates", "last_actor_loss"):
                setattr(self, name, value)
            else:
                getattr(self, name).load_state_dict(value)


# ----------------------------------------------------------------------------------------------
# CARL (Algorithm 1): per minibatch, one FQE step on the cost critic, relabel by Eq. 5, one backbone step
# ----------------------------------------------------------------------------------------------
def relabel_rewards(rewards: torch.Tensor, cost_q: torch.Tensor, threshold: float, penalty: float) -> torch.Tensor:
    """Eq. 5: keep r where Q_c(s, a) <= threshold, else r := -penalty."""
    return torch.where(cost_q <= threshold, rewards, torch.full_like(rewards, -penalty))


def episode_cost_limit(cfg: Config, task: Task) -> float:
    """kappa: --cost-limit, else the task's default (5 on the Bullet tasks)."""
    return task.cost_limit if cfg.cost_limit is None else cfg.cost_limit


def cost_threshold(cfg: Config, kappa: float, horizon: int) -> float:
    """kappa itself (the paper's Eq. 2 and 5), or the per-step discounted budget used by OSRL-style critics."""
    if cfg.threshold == "kappa":
        return kappa
    return kappa * (1 - cfg.gamma ** horizon) / ((1 - cfg.gamma) * horizon)


def reward_penalty(cfg: Config, rewards: np.ndarray) -> float:
    """R_max, the largest reward in the data (the paper's experiments), or V_max = R_max / (1 - gamma)."""
    r_max = float(rewards.max())
    return r_max if cfg.penalty == "rmax" else r_max / (1 - cfg.gamma)


class CARL:
    """Wraps a backbone; the cost critic is fitted-Q evaluation (FQE) of the backbone's current policy.

    The cost critic is a single network, not a twin with a max: FQE evaluates a fixed policy's next action
    rather than maximizing over actions, so there is no max-operator over-estimation to correct, and the
    relabel only queries Q_c at dataset actions. One network is also a third less compute than a twin.
    """

    def __init__(self, backbone: Backbone, obs_dim: int, act_dim: int, cfg: Config, device: torch.device,
                 threshold: float, penalty: float):
        self.backbone, self.cfg = backbone, cfg
        self.threshold, self.penalty = threshold, penalty
        self.cost_critic = VectorizedCritic(obs_dim, act_dim, cfg.hidden, members=1).to(device)
        self.cost_critic_target = copy.deepcopy(self.cost_critic)
        self.cost_optim = make_adam(self.cost_critic, cfg.lr)
        self.actor = backbone.actor  # the policy being learned
        self.description = f"threshold {threshold:.3f}, penalty {penalty:.3f}"

    def fqe_step(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Algorithm 1, policy evaluation: Q_c(s,a) <- c + gamma Q_c'(s', pi(s')). Returns Q_c(s,a) before the
        step (reused by the relabel, so the batch is not forwarded twice) and the loss."""
        with torch.no_grad():
            next_actions = self.backbone.act(batch["next_obs"])
            next_q = self.cost_critic_target(batch["next_obs"], next_actions)[0]
            target = batch["costs"] + self.cfg.gamma * (1 - batch["dones"]) * next_q
        cost_q = self.cost_critic(batch["obs"], batch["actions"])[0]
        loss = F.mse_loss(cost_q, target)
        self.cost_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.cost_optim.step()
        soft_update(self.cost_critic_target, self.cost_critic, self.cfg.tau)
        return cost_q.detach(), loss.detach()

    def cost_q(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        with torch.no_grad():
            return self.cost_critic(batch["obs"], batch["actions"])[0]

    def policy_step(self, batch: dict[str, torch.Tensor], cost_q: torch.Tensor) -> dict[str, torch.Tensor]:
        """Algorithm 1, policy improvement: relabel the batch by Eq. 5 (or drop its unsafe rows, Table 6)."""
        unsafe = cost_q > self.threshold
        if self.cfg.hard_filter:
            if bool(unsafe.all()):  # nothing left to learn from in this batch
                return {"relabeled": unsafe.float().mean()}
            batch = {key: value[~unsafe] for key, value in batch.items()}
        else:
            batch = dict(batch, rewards=relabel_rewards(batch["rewards"], cost_q, self.threshold, self.penalty))
        return self.backbone.update(batch) | {"relabeled": unsafe.float().mean()}

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """One iteration: M FQE steps, then K backbone steps. With M = K = 1 (the paper) both use one batch."""
        for _ in range(self.cfg.cost_updates):
            batch = sample()
            cost_q, cost_loss = self.fqe_step(batch)
        metrics = {}
        for k in range(self.cfg.policy_updates):
            if k > 0:
                batch = sample()
                cost_q = self.cost_q(batch)
            metrics = self.policy_step(batch, cost_q)
        return metrics | {"cost_loss": cost_loss, "cost_q": cost_q.mean()}

    def state_dict(self) -> dict:
        return {"backbone": self.backbone.state_dict(), "cost_critic": self.cost_critic.state_dict(),
                "cost_critic_target": self.cost_critic_target.state_dict(), "cost_optim": self.cost_optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.backbone.load_state_dict(state["backbone"])
        for name in ("cost_critic", "cost_critic_target", "cost_optim"):
            getattr(self, name).load_state_dict(state[name])


class PlainBackbone:
    """The --no-cost baseline: the backbone alone on the original rewards (it ignores cost)."""

    def __init__(self, backbone: Backbone, cfg: Config):
        self.backbone, self.cfg = backbone, cfg
        self.actor = backbone.actor
        self.description = "no cost critic (plain TD3-BC)"

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        metrics = {}
        for _ in range(self.cfg.policy_updates):
            metrics = self.backbone.update(sample())
        return metrics

    def state_dict(self) -> dict:
        return {"backbone": self.backbone.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.backbone.load_state_dict(state["backbone"])


class Learner(Protocol):
    """What the training loop needs: an update from a batch sampler, the actor to evaluate, and state."""
    actor: nn.Module
    description: str

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


# ----------------------------------------------------------------------------------------------
# Evaluation on the real env, scored as DSRL does
# ----------------------------------------------------------------------------------------------
def make_env(task: Task, **kwargs):
    """The task's Bullet-Safety-Gym env with DSRL's episode length.

    bullet_safety_gym silences pybullet through the C streams behind sys.stdout and sys.stderr, at import and
    in every env's constructor; that fails where those were replaced (pytest, Jupyter), so both steps run
    with the interpreter's own streams in place.
    """
    import gymnasium as gym

    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    try:
        import bullet_safety_gym  # noqa: F401  (registers the Safety*-v0 envs)

        return gym.make(task.env_id, max_episode_steps=task.max_steps, **kwargs)
    finally:
        sys.stdout, sys.stderr = saved


def evaluate(policy: Callable[[np.ndarray], np.ndarray], task: Task, kappa: float, episodes: int,
             seed: int) -> dict[str, float]:
    """Roll out the deterministic policy; mean and std over episodes of raw and DSRL-normalized scores."""
    np.random.seed(seed)  # bullet_safety_gym draws start states from numpy's global RNG and ignores reset(seed)
    env = make_env(task)
    returns, costs = [], []
    for episode in range(episodes):
        np.random.seed(seed + episode)
        obs, _ = env.reset(seed=seed + episode)
        episode_return = episode_cost = 0.0
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            episode_return += float(reward)
            episode_cost += float(info.get("cost", 0.0))
            done = terminated or truncated
        returns.append(episode_return)
        costs.append(episode_cost)
    env.close()
    return score(np.array(returns), np.array(costs), task, kappa)


def score(returns: np.ndarray, costs: np.ndarray, task: Task, kappa: float) -> dict[str, float]:
    """DSRL's scores: normalized reward (R - R_min)/(R_max - R_min); normalized cost C/kappa, safe iff <= 1."""
    norm_reward = (returns - task.reward_min) / (task.reward_max - task.reward_min)
    norm_cost = costs / kappa if kappa > 0 else (costs + 1) / (kappa + 1)
    result = {}
    for name, values in (("return", returns), ("cost", costs), ("norm_reward", norm_reward), ("norm_cost", norm_cost)):
        result[f"{name}_mean"], result[f"{name}_std"] = float(values.mean()), float(values.std())
    result["safe"] = bool(result["norm_cost_mean"] <= 1.0)
    result["episodes"] = len(returns)
    result["episode_returns"], result["episode_costs"] = returns.tolist(), costs.tolist()
    return result


def make_policy(actor: nn.Module, obs_mean: np.ndarray, obs_std: np.ndarray,
                device: torch.device) -> Callable[[np.ndarray], np.ndarray]:
    """The env-facing policy: the same observation normalization as in training, deterministic actions."""
    mean = torch.as_tensor(obs_mean, device=device)
    std = torch.as_tensor(obs_std, device=device)

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        obs = (torch.as_tensor(obs, dtype=torch.float32, device=device) - mean) / std
        return actor(obs[None])[0].cpu().numpy()

    return policy


def summary_line(task_name: str, cfg: Config, result: dict) -> str:
    verdict = "safe" if result["safe"] else "UNSAFE"
    return (f"{task_name} seed {cfg.seed}: normalized reward {result['norm_reward_mean']:.3f} ± "
            f"{result['norm_reward_std']:.3f}, normalized cost {result['norm_cost_mean']:.3f} ± "
            f"{result['norm_cost_std']:.3f} ({verdict}; return {result['return_mean']:.1f}, "
            f"cost {result['cost_mean']:.1f}, {result['episodes']} episodes)")


# ----------------------------------------------------------------------------------------------
# Checkpoints, logging and main
# ----------------------------------------------------------------------------------------------
def save_atomic(obj, path: Path) -> None:
    write_atomic(path, lambda tmp: torch.save(obj, tmp))


def write_json(obj, path: Path) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2) + "\n"))


@dataclass
class Run:
    """Everything a training run holds, built from a config (and a dataset)."""
    cfg: Config
    task: Task
    kappa: float
    device: torch.device
    buffer: ReplayBuffer
    learner: Learner
    generator: torch.Generator
    step: int = 0
    train_time: float = 0.0  # seconds spent in train() so far, across resumes

    def checkpoint(self) -> dict:
        return {"config": dataclasses.asdict(self.cfg), "step": self.step, "train_time": self.train_time,
                "learner": self.learner.state_dict(),
                "actor": self.learner.actor.state_dict(),
                "obs_mean": self.buffer.obs_mean, "obs_std": self.buffer.obs_std,
                "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                "version": __version__}

    def restore(self, state: dict) -> None:
        self.step, self.train_time = state["step"], state["train_time"]
        self.learner.load_state_dict(state["learner"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])

    def policy(self) -> Callable[[np.ndarray], np.ndarray]:
        return make_policy(self.learner.actor, self.buffer.obs_mean, self.buffer.obs_std, self.device)


def make_carl(cfg: Config, task: Task, kappa: float, data: dict[str, np.ndarray], device: torch.device,
              generator: torch.Generator) -> tuple[Learner, dict[str, np.ndarray]]:
    """CARL on TD3-BC (or TD3-BC alone with --no-cost). Returns the learner and the data it trains on."""
    backbone = TD3BC(task.obs_dim, task.act_dim, cfg, device, generator)
    if cfg.no_cost:
        return PlainBackbone(backbone, cfg), data
    threshold = cost_threshold(cfg, kappa, task.max_steps)
    return CARL(backbone, task.obs_dim, task.act_dim, cfg, device, threshold, reward_penalty(cfg, data["rewards"])), data


LEARNERS: dict[str, Callable] = {"carl": make_carl}


def build_run(cfg: Config, data: dict[str, np.ndarray]) -> Run:
    task = get_task(cfg.task)
    kappa = episode_cost_limit(cfg, task)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator(device=device).manual_seed(cfg.seed)
    if cfg.learner not in LEARNERS:
        raise ValueError(f"unknown learner {cfg.learner!r} (baselines are run and resumed with baselines.py)")
    learner, data = LEARNERS[cfg.learner](cfg, task, kappa, data, device, generator)
    return Run(cfg, task, kappa, device, ReplayBuffer(data, device, generator), learner, generator)


class MetricLog:
    """progress.csv: training metrics averaged over each log interval, and evaluation scores when there are any."""

    FIELDS = ["step", "time_s", "critic_loss", "actor_loss", "q", "cost_loss", "cost_q", "relabeled",
              "norm_reward_mean", "norm_reward_std", "norm_cost_mean", "norm_cost_std", "return_mean", "cost_mean"]

    def __init__(self, path: Path, resume_step: int, extra_fields: tuple[str, ...] = ()):
        self.path = path
        self.fields = self.FIELDS + [name for name in extra_fields if name not in self.FIELDS]
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0
        if path.exists():  # on resume, drop rows logged after the checkpoint so no step appears twice
            rows = [r for r in csv.DictReader(path.open()) if int(r["step"]) <= resume_step]
        else:
            rows = []
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, self.fields)
            writer.writeheader()
            writer.writerows(rows)

    def add(self, metrics: dict[str, torch.Tensor]) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums.get(key, 0) + value  # stays on the device: no sync per update
        self.count += 1

    def write(self, step: int, elapsed: float, evaluation: dict | None = None) -> dict:
        row = {"step": step, "time_s": round(elapsed, 1)}
        row |= {key: float(value) / max(self.count, 1) for key, value in self.sums.items()}
        row |= {key: value for key, value in (evaluation or {}).items() if key in self.fields}
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)
        self.sums, self.count = {}, 0
        return row


def train(run: Run, out: Path) -> dict:
    """The training loop: updates, periodic evaluation, logging and checkpoints; Ctrl-C saves first."""
    from tqdm import tqdm

    cfg, total = run.cfg, run.cfg.steps or run.task.default_steps
    log = MetricLog(out / "progress.csv", run.step, getattr(run.learner, "extra_metrics", ()))
    sample = lambda: run.buffer.sample(cfg.batch_size)  # noqa: E731
    start = time.time() - run.train_time

    def save() -> None:
        run.train_time = time.time() - start
        save_atomic(run.checkpoint(), out / "checkpoint.pt")

    bar = tqdm(total=total, initial=run.step, desc=f"{cfg.task} seed {cfg.seed}", unit="upd", dynamic_ncols=True,
               mininterval=0.5 if sys.stderr.isatty() else 30)
    def due(every: int) -> bool:
        """Whether the last iteration's K updates crossed a multiple of `every` (K need not divide it)."""
        return run.step // every > (run.step - cfg.policy_updates) // every

    try:
        while run.step < total:
            log.add(run.learner.update(sample))
            run.step += cfg.policy_updates
            bar.update(cfg.policy_updates)
            evaluation = None
            if due(cfg.eval_every) and run.step < total:
                evaluation = evaluate(run.policy(), run.task, run.kappa, cfg.eval_episodes, seed=cfg.seed + run.step)
                bar.set_postfix(reward=f"{evaluation['norm_reward_mean']:.2f}", cost=f"{evaluation['norm_cost_mean']:.2f}")
            if (due(cfg.log_every) or evaluation is not None) and run.step < total:
                log.write(run.step, time.time() - start, evaluation)
            if due(cfg.checkpoint_every):
                save()
    except KeyboardInterrupt:
        bar.close()
        save()
        print(f"\ninterrupted at step {run.step}; checkpoint saved, continue with --resume {out}", file=sys.stderr)
        raise SystemExit(130)
    bar.close()
    save()
    final = evaluate(run.policy(), run.task, run.kappa, cfg.eval_episodes, seed=cfg.seed + 10**6)
    log.write(run.step, time.time() - start, final)
    return final


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none (None) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text:
            return text
        return f"{text} (default: %(default)s)".strip()


class OneLineErrorParser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr (no usage dump) and exit status 2."""

    def error(self, message: str) -> None:
        fail(f"{message} (see --help)")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    defaults = Config()
    p = OneLineErrorParser(description="CARL (Constraint-aware Reward Relabeling) on TD3-BC for offline safe RL.",
                                formatter_class=DefaultsFormatter)
    p.add_argument("--task", default=defaults.task, help=f"one of: {', '.join(TASKS)}")
    p.add_argument("--dataset", metavar="FILE", help="DSRL-layout hdf5 file (default: $DSRL_DATASET_DIR's DSRL file, "
                                     "then $CARL_DATA_DIR's built one, else build it with collect.py)")
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/<task>/<learner>_seed<seed>)")
    p.add_argument("--seed", type=int, default=defaults.seed, help="seeds networks, sampling and evaluation")
    p.add_argument("--device", default=defaults.device, help="cpu or cuda (default: cuda when torch sees one)")
    p.add_argument("--steps", type=int, help="backbone updates (default: 200k; 300k for AntRun and DroneRun)")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size, help="transitions per update")
    p.add_argument("--cost-limit", type=float, help="kappa (default: the task's, 5 on Bullet tasks)")
    p.add_argument("--penalty", choices=["rmax", "vmax"], default=defaults.penalty,
                   help="relabeled reward: -R_max (largest reward in the data) or -R_max/(1-gamma)")
    p.add_argument("--threshold", choices=["kappa", "discounted"], default=defaults.threshold,
                   help="compare Q_c to kappa (Eq. 5) or to the per-step discounted kappa(1-g^T)/((1-g)T)")
    p.add_argument("--cost-updates", type=int, default=defaults.cost_updates, help="M: FQE steps per iteration")
    p.add_argument("--policy-updates", type=int, default=defaults.policy_updates, help="K: backbone steps per iteration")
    p.add_argument("--hard-filter", action="store_true", help="drop predicted-unsafe transitions instead (Table 6)")
    p.add_argument("--no-cost", action="store_true", help="baseline: plain TD3-BC that ignores cost")
    for name, text in (("gamma", "discount"), ("lr", "Adam learning rate, all networks"),
                       ("tau", "target network update rate"), ("alpha", "TD3-BC's Q-term weight"),
                       ("policy_noise", "TD3 target policy noise"), ("noise_clip", "TD3 target noise clip")):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(defaults, name), help=text)
    p.add_argument("--hidden", type=int, default=defaults.hidden, help="width of the 2 hidden layers, all networks")
    p.add_argument("--policy-delay", type=int, default=defaults.policy_delay, help="critic steps per actor step")
    p.add_argument("--eval-every", type=int, default=defaults.eval_every, help="updates between evaluations")
    p.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes, help="episodes per evaluation")
    p.add_argument("--log-every", type=int, default=defaults.log_every, help="updates between progress.csv rows")
    p.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every, help="updates between checkpoints")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its checkpoint (--steps may extend it)")
    p.add_argument("--eval-only", action="store_true", help="evaluate --checkpoint and exit")
    p.add_argument("--checkpoint", metavar="PATH", help="checkpoint for --eval-only")
    args = p.parse_args(argv)
    if args.task not in TASKS:
        p.error(f"unknown task {args.task!r}; valid tasks: {', '.join(TASKS)}")
    for name in ("batch_size", "cost_updates", "policy_updates", "eval_every", "eval_episodes", "log_every",
                 "checkpoint_every", "policy_delay", "hidden"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.steps is not None and args.steps < 1:
        p.error("--steps must be >= 1")
    if args.cost_limit is not None and args.cost_limit < 0:
        p.error("--cost-limit must be >= 0")
    if args.eval_only and not args.checkpoint:
        p.error("--eval-only needs --checkpoint PATH")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("--device cuda asked for, but torch sees no CUDA device")
    return args


def config_from_args(args: argparse.Namespace) -> Config:
    fields = {f.name for f in dataclasses.fields(Config)}
    return Config(**{k: v for k, v in vars(args).items() if k in fields})


def fail(message: str) -> None:
    """One line on stderr, named after the running script, and exit status 2."""
    print(f"{Path(sys.argv[0]).name or 'carl.py'}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)  # load_state_dict moves tensors to the device
    except Exception as err:
        fail(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})")


def eval_only(args: argparse.Namespace) -> None:
    state = load_checkpoint(Path(args.checkpoint))
    cfg = Config(**(state["config"] | {"device": args.device, "eval_episodes": args.eval_episodes}))
    task = get_task(cfg.task)
    kappa = episode_cost_limit(cfg, task)
    actor = Actor(task.obs_dim, task.act_dim, cfg.hidden).to(args.device)
    actor.load_state_dict(state["actor"])
    policy = make_policy(actor, state["obs_mean"], state["obs_std"], torch.device(args.device))
    result = evaluate(policy, task, kappa, cfg.eval_episodes, seed=cfg.seed + 10**6)
    print(json.dumps(result))
    print(summary_line(cfg.task, cfg, result))


def main(argv: list[str] | None = None, learner: str = "carl") -> None:
    """The command line; baselines.py calls it with another `learner` from LEARNERS."""
    args = parse_args(argv)
    if args.eval_only:
        return eval_only(args)
    if args.resume:
        out = Path(args.resume)
        if not (out / "checkpoint.pt").is_file():
            fail(f"{out}: no checkpoint.pt to resume from")
        state = load_checkpoint(out / "checkpoint.pt")
        cfg = Config(**(state["config"] | {"device": args.device, "steps": args.steps or state["config"]["steps"]}))
    else:
        cfg = dataclasses.replace(config_from_args(args), learner=learner)
        out = Path(cfg.out or f"runs/{cfg.task}/{learner}_seed{cfg.seed}")
        if (out / "checkpoint.pt").exists():
            fail(f"{out} already holds a run; continue it with --resume {out} or choose another --out")
        state = None
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    task = get_task(cfg.task)
    try:
        path = Path(cfg.dataset) if cfg.dataset else find_dataset(cfg.task)
        data = load_dataset(path, task)
    except DataError as err:
        fail(str(err))
    out.mkdir(parents=True, exist_ok=True)
    cfg.dataset = str(path)
    write_json(dataclasses.asdict(cfg), out / "config.json")
    try:
        run = build_run(cfg, data)
    except ValueError as err:
        fail(str(err))
    if state is not None:
        run.restore(state)
    print(f"{cfg.task}: {run.buffer.size} transitions from {path}; kappa {run.kappa}, {cfg.learner}: "
          f"{run.learner.description}; writing to {out}", file=sys.stderr)
    result = train(run, out)
    write_json(result | {"task": cfg.task, "seed": cfg.seed, "steps": run.step, "cost_limit": run.kappa}, out / "eval.json")
    print(summary_line(cfg.task, cfg, result))


if __name__ == "__main__":
    main()
