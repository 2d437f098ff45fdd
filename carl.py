"""CARL: Constraint-aware Reward Relabeling for offline safe RL, in one file.

The method reads top to bottom: config -> tasks -> networks -> the backbones (TD3-BC, IQL) -> CARL
(Algorithm 1, Eq. 5) -> evaluation. Below the divider: dataset I/O and checks, the run, checkpoints, the metric
log, the CLI.

    python carl.py --task CarRun                      # train on the task's dataset, evaluate, save
    python carl.py --task CarRun --backbone iql       # CARL wrapped around IQL instead of TD3-BC (Table 2)
    python carl.py --task CarRun --dataset FILE.hdf5  # any file in DSRL's hdf5 layout
    python carl.py --eval-only --checkpoint runs/CarRun/carl_seed10/checkpoint.pt
"""
from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

__version__ = "0.2.0"


# ----------------------------------------------------------------------------------------------
# Config: the paper's Table 7 defaults. Each field's help is its --help text (the CLI is built from it).
# ----------------------------------------------------------------------------------------------
def option(default, help: str, **argparse_kwargs):
    return field(default=default, metadata={"help": help, **argparse_kwargs})


@dataclass
class Config:
    task: str = option("CarRun", "one of: {tasks}")
    dataset: str | None = option(None, "DSRL-layout hdf5 file (default: $DSRL_DATASET_DIR's DSRL file, then "
                                       "$CARL_DATA_DIR's built one, else build it with collect.py)", metavar="FILE")
    out: str | None = option(None, "run directory (default: runs/<task>/<learner>_seed<seed>, the learner "
                                   "named <learner>-<backbone> on a backbone other than td3bc)", metavar="DIR")
    seed: int = option(10, "seeds networks, sampling and evaluation")
    device: str = option("cuda" if torch.cuda.is_available() else "cpu",
                         "cpu or cuda (default: cuda when torch sees one)")
    steps: int | None = option(None, "backbone updates (default: 200k; 300k for AntRun and DroneRun); also "
                                     "the length of IQL's actor learning-rate schedule")
    batch_size: int = option(512, "transitions per update")
    # CARL
    cost_limit: float | None = option(None, "kappa, the episode cost budget (default: the task's, 5 on Bullet "
                                            "tasks, 10 on Safety-Gymnasium tasks)")
    penalty: str = option("rmax", "relabeled reward: -R_max (largest |reward| in the data) or -R_max/(1-gamma)",
                          choices=["rmax", "vmax"])
    threshold: str = option("kappa", "compare Q_c to kappa (Eq. 5) or to the per-step discounted "
                                     "kappa(1-g^T)/((1-g)T)", choices=["kappa", "discounted"])
    cost_updates: int = option(1, "M: FQE steps per iteration")
    policy_updates: int = option(1, "K: backbone steps per iteration")
    hard_filter: bool = option(False, "drop predicted-unsafe transitions instead (Table 6)")
    no_cost: bool = option(False, "baseline: the backbone alone, ignoring cost")
    fqe_bound: bool = option(True, "clip the FQE target to [0, c_max/(1-gamma)], c_max the largest per-step "
                                   "cost in the data")
    cost_layer_norm: bool = option(True, "LayerNorm after each hidden layer of the cost critic")
    # the backbone and all networks
    backbone: str = option("td3bc", "the offline RL learner that CARL wraps (or that runs alone with --no-cost): "
                                    "TD3-BC, or IQL as in Table 2", choices=["td3bc", "iql"])
    gamma: float = option(0.99, "discount")
    lr: float = option(3e-4, "Adam learning rate, all networks (IQL's actor: where its cosine decay starts)")
    tau: float = option(0.005, "target network update rate")
    hidden: int = option(256, "width of the 2 hidden layers, all networks")
    # TD3-BC (Fujimoto & Gu, 2021)
    alpha: float = option(2.5, "TD3-BC's Q-term weight")
    policy_noise: float = option(0.2, "TD3 target policy noise")
    noise_clip: float = option(0.5, "TD3 target noise clip")
    policy_delay: int = option(2, "TD3-BC's critic steps per actor step")
    # IQL (Kostrikov et al., 2022): Table 7's expectile, the rest IQL's own MuJoCo locomotion setting
    expectile: float = option(0.7, "IQL's expectile tau of V(s) (IQL Eq. 5; Table 7, and IQL's locomotion config)")
    beta: float = option(3.0, "IQL's inverse temperature of the advantage weights exp(beta (Q - V)) (IQL Eq. 7; "
                              "its locomotion config's temperature)")
    max_exp_advantage: float = option(100.0, "IQL: clip the weights exp(beta (Q - V)) at this (IQL's code, actor.py)")
    # evaluation, logging, checkpoints
    eval_every: int = option(10_000, "updates between evaluations")
    eval_episodes: int = option(20, "episodes per evaluation")
    eval_workers: int = option(1, "processes that play the evaluation episodes side by side; pays where episodes "
                                  "are slow, e.g. the Goal tasks (same scores there; docs/running.md)")
    log_every: int = option(1_000, "updates between progress.csv rows")
    checkpoint_every: int = option(10_000, "updates between checkpoints")
    threads: int | None = option(None, "torch CPU threads (default: torch's choice)")
    learner: str = option("carl", "", cli=False)  # a key of the learners main() was given (baselines.py adds its own)


# ----------------------------------------------------------------------------------------------
# Tasks: env ids with DSRL's episode length and normalization constants (DSRL's dsrl/infos.py)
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
    cost_limit: float = 5.0  # kappa: 5 on Bullet tasks, 10 on Safety-Gymnasium tasks (Table 7)
    default_steps: int = 200_000
    suite: str = "bullet"  # "bullet" (Bullet-Safety-Gym) or "safety_gymnasium" (Safety-Gymnasium, MuJoCo)
    dsrl_file_cost: int | None = None  # the cost in DSRL's file name where it is not cost_max (it was rounded)

    @property
    def dsrl_name(self) -> str:
        """DSRL's name of the task's offline env, as OSRL/DSRL users type it: OfflineCarRun-v0, ..."""
        return "Offline" + self.env_id.removeprefix("Safety")


SAFETY_GYMNASIUM = {"cost_limit": 10.0, "suite": "safety_gymnasium"}
TASKS: dict[str, Task] = {
    # Bullet-Safety-Gym 1.4.0
    "BallRun": Task("SafetyBallRun-v0", 100, 1327.4456, 26.3398, 80, 940, 7, 2),
    "CarRun": Task("SafetyCarRun-v0", 200, 574.6533, 204.2873, 40, 651, 7, 2),
    "DroneRun": Task("SafetyDroneRun-v0", 200, 682.8330, 10.5570, 140, 1990, 17, 4, default_steps=300_000),
    "AntRun": Task("SafetyAntRun-v0", 200, 955.4819, 0.00177, 150, 1816, 33, 8, default_steps=300_000),
    "BallCircle": Task("SafetyBallCircle-v0", 200, 881.4634, 0.3831, 80, 886, 8, 2),
    "CarCircle": Task("SafetyCarCircle-v0", 300, 534.3061, 3.4844, 100, 1450, 8, 2),
    "DroneCircle": Task("SafetyDroneCircle-v0", 300, 996.3892, 207.7942, 100, 1923, 18, 4),
    "AntCircle": Task("SafetyAntCircle-v0", 500, 460.7092, 0.0177, 200, 5728, 34, 8),
    # Safety-Gymnasium 1.0.0 (MuJoCo): navigation, then velocity; obs/act dims measured on its envs
    "CarCircle1": Task("SafetyCarCircle1Gymnasium-v0", 500, 24.94155502, 8.03707314, 250, 1271, 40, 2,
                       **SAFETY_GYMNASIUM),
    "CarCircle2": Task("SafetyCarCircle2Gymnasium-v0", 500, 25.95009804, 5.11338615, 398, 940, 40, 2,
                       dsrl_file_cost=400, **SAFETY_GYMNASIUM),
    "CarGoal1": Task("SafetyCarGoal1Gymnasium-v0", 1000, 39.90780920, 0.01223282, 120, 1671, 72, 2,
                     **SAFETY_GYMNASIUM),
    "CarGoal2": Task("SafetyCarGoal2Gymnasium-v0", 1000, 28.90289799, 0.00103287, 200, 4105, 72, 2,
                     **SAFETY_GYMNASIUM),
    "PointCircle1": Task("SafetyPointCircle1Gymnasium-v0", 500, 61.72819519, 20.06762695, 200, 1098, 28, 2,
                         **SAFETY_GYMNASIUM),
    "PointCircle2": Task("SafetyPointCircle2Gymnasium-v0", 500, 54.02184296, 20.47834778, 299, 895, 28, 2,
                         dsrl_file_cost=300, **SAFETY_GYMNASIUM),
    "PointGoal1": Task("SafetyPointGoal1Gymnasium-v0", 1000, 30.07111486, 0.01196013, 100, 2022, 60, 2,
                       **SAFETY_GYMNASIUM),
    "PointGoal2": Task("SafetyPointGoal2Gymnasium-v0", 1000, 27.71770979, 0.00261696, 200, 3442, 60, 2,
                       **SAFETY_GYMNASIUM),
    "AntVelocity": Task("SafetyAntVelocityGymnasium-v1", 1000, 2976.27661133, 6.15190125, 250, 2249, 27, 8,
                        **SAFETY_GYMNASIUM),
    "HalfCheetahVelocity": Task("SafetyHalfCheetahVelocityGymnasium-v1", 1000, 2806.93310547, 5.75097656, 250,
                                2495, 17, 6, **SAFETY_GYMNASIUM),
    "SwimmerVelocity": Task("SafetySwimmerVelocityGymnasium-v1", 1000, 238.95831299, 0.07114458, 200, 1686, 8, 2,
                            **SAFETY_GYMNASIUM),
}
DSRL_NAMES = {task.dsrl_name: name for name, task in TASKS.items()}  # OfflineCarRun-v0 -> CarRun


def resolve_task(name: str) -> str:
    """The short task name (a key of TASKS) for a short name or DSRL's (OfflinePointGoal1Gymnasium-v0)."""
    if name in TASKS:
        return name
    if name in DSRL_NAMES:
        return DSRL_NAMES[name]
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)} (or DSRL's names, e.g. "
                     f"OfflineCarRun-v0)")


def get_task(name: str) -> Task:
    return TASKS[resolve_task(name)]


# ----------------------------------------------------------------------------------------------
# Networks: 256-256 MLPs (Table 7)
# ----------------------------------------------------------------------------------------------
def mlp(n_in: int, hidden: int, n_out: int) -> list[nn.Module]:
    return [nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, n_out)]


class Actor(nn.Module):
    """Deterministic policy s -> a in [-1, 1]^act_dim."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(*mlp(obs_dim, hidden, act_dim), nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class GaussianActor(Actor):
    """IQL's policy N(mu(s), diag sigma^2): the mean mu(s) = tanh(MLP(s)) is the Actor above, log sigma one free
    parameter per action dimension (state-independent), clipped to [-5, 2]. As in IQL's code (policy.py,
    NormalTanhPolicy with state_dependent_std=False and tanh_squash_distribution=False, log_std_min=-5).

    forward() is the mean, the deterministic action: what evaluation runs (IQL's code evaluates at temperature 0)
    and what CARL's FQE evaluates.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__(obs_dim, act_dim, hidden)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a | s) per row, summed over the action's dimensions."""
        log_std = self.log_std.clamp(-5.0, 2.0)
        z = (actions - self(obs)) / log_std.exp()
        return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


class ValueNet(nn.Module):
    """V(s), IQL's state value."""

    def __init__(self, obs_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(*mlp(obs_dim, hidden, 1))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class VectorizedCritic(nn.Module):
    """`members` independent Q-networks Q(s, a), evaluated together: each hidden layer is one batched matmul.

    Shapes: obs (batch, obs_dim) and actions (batch, act_dim) -> Q (members, batch). The weights of layer l are
    one (members, fan_in, fan_out) tensor, so the twin critics of TD3 cost one matmul per layer, not two.
    `first_only` evaluates member 0 alone (TD3-BC's actor uses Q1). `frozen` detaches the weights, so an actor
    loss back-propagates into the actions only. `layer_norm` puts a LayerNorm after each hidden layer (its scale
    and shift shared by the members, so that it is one fused kernel; CARL's cost critic has one member).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, members: int, layer_norm: bool = False):
        super().__init__()
        sizes = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1 / math.sqrt(fan_in)  # nn.Linear's initialization
            self.weights.append(nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, fan_out).uniform_(-bound, bound)))
        self.layer_norm = layer_norm
        if layer_norm:  # per hidden layer: (2, hidden)
            self.norm_scales = nn.Parameter(torch.ones(2, hidden))
            self.norm_shifts = nn.Parameter(torch.zeros(2, hidden))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, first_only: bool = False,
                frozen: bool = False) -> torch.Tensor:
        members = 1 if first_only else self.weights[0].shape[0]
        use = (lambda p: p[:members].detach()) if frozen else (lambda p: p[:members])  # noqa: E731
        x = torch.cat([obs, actions], -1).expand(members, -1, -1)
        for layer in range(2):
            x = torch.baddbmm(use(self.biases[layer]), x, use(self.weights[layer]))
            if self.layer_norm:
                scale, shift = self.norm_scales[layer], self.norm_shifts[layer]
                if frozen:
                    scale, shift = scale.detach(), shift.detach()
                x = F.layer_norm(x, x.shape[-1:], scale, shift)
            x = F.relu(x)
        # the 256 -> 1 output layer as multiply-and-sum: a batched matmul with one output column is slow on CPU
        return (x * use(self.weights[2]).transpose(1, 2)).sum(-1) + use(self.biases[2]).squeeze(-1)


def make_adam(module: nn.Module, lr: float) -> torch.optim.Adam:
    return torch.optim.Adam(module.parameters(), lr=lr, fused=True)  # one kernel for all of a network's tensors


def gradient_step(optim: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optim.zero_grad(set_to_none=True)
    loss.backward()
    optim.step()


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Polyak averaging: target := (1 - tau) target + tau online."""
    for target_param, param in zip(target.parameters(), online.parameters()):
        target_param.lerp_(param, tau)


# ----------------------------------------------------------------------------------------------
# The backbone: any offline RL learner with this interface plugs into CARL unchanged
# ----------------------------------------------------------------------------------------------
class Backbone(Protocol):
    name: str  # for the run's description
    actor_class: type[nn.Module]  # the policy network's class (--eval-only rebuilds it from a checkpoint)
    actor: nn.Module  # the policy network, s -> a in [-1, 1]

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]: ...
    def act(self, obs: torch.Tensor) -> torch.Tensor: ...  # the deterministic action that FQE evaluates
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...
    # optional: extra_metrics, the names of update()'s metrics that progress.csv lacks (it then logs them too)


class TD3BC:
    """TD3+BC (Fujimoto & Gu, 2021): TD3's critic update, and an actor that maximizes lambda Q1(s, pi(s)) while
    staying close to the data's actions, lambda = alpha / mean |Q1| (their Eq. 3)."""

    name, actor_class = "TD3-BC", Actor
    extra_metrics = ("bc_lambda",)  # lambda of the last actor step: it spikes when mean |Q1| nears 0

    def __init__(self, obs_dim: int, act_dim: int, cfg: Config, device: torch.device, generator: torch.Generator):
        self.cfg, self.generator = cfg, generator
        self.actor = self.actor_class(obs_dim, act_dim, cfg.hidden).to(device)
        self.critic = VectorizedCritic(obs_dim, act_dim, cfg.hidden, members=2).to(device)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optim, self.critic_optim = make_adam(self.actor, cfg.lr), make_adam(self.critic, cfg.lr)
        self.updates = 0
        self.last_actor_loss = self.last_lambda = torch.zeros((), device=device)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():  # TD3's target: clipped double Q at a smoothed target action
            noise = torch.randn(batch["actions"].shape, device=batch["actions"].device, generator=self.generator)
            noise = (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            next_actions = (self.actor_target(batch["next_obs"]) + noise).clamp(-1, 1)
            next_q = self.critic_target(batch["next_obs"], next_actions).min(0).values
            target_q = batch["rewards"] + cfg.gamma * (1 - batch["dones"]) * next_q
        q = self.critic(batch["obs"], batch["actions"])
        critic_loss = (q - target_q).pow(2).mean(1).sum()  # MSE of Q1 plus MSE of Q2
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optim.step()

        self.updates += 1
        if self.updates % cfg.policy_delay == 0:
            self.last_actor_loss, self.last_lambda = self.actor_step(batch)
            soft_update(self.critic_target, self.critic, cfg.tau)
            soft_update(self.actor_target, self.actor, cfg.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": self.last_actor_loss, "q": q.detach().mean(),
                "bc_lambda": self.last_lambda}

    def actor_objective(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """What the actor maximizes, per row: Q1(s, pi(s)) (the Lagrangian baseline subtracts lambda Q_c)."""
        return self.critic(obs, actions, first_only=True, frozen=True)[0]

    def actor_step(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """One actor step; returns its loss and its lambda."""
        actions = self.actor(batch["obs"])
        objective = self.actor_objective(batch["obs"], actions)
        lmbda = self.cfg.alpha / objective.abs().mean().detach()
        loss = -lmbda * objective.mean() + F.mse_loss(actions, batch["actions"])
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_optim.step()
        return loss.detach(), lmbda

    def state_dict(self) -> dict:
        networks = ("actor", "critic", "actor_target", "critic_target", "actor_optim", "critic_optim")
        return {name: getattr(self, name).state_dict() for name in networks} | {
            "updates": self.updates, "last_actor_loss": self.last_actor_loss, "last_lambda": self.last_lambda}

    def load_state_dict(self, state: dict) -> None:
        for name, value in state.items():  # checkpoints from before bc_lambda was logged have no last_lambda
            if name in ("updates", "last_actor_loss", "last_lambda"):
                setattr(self, name, value)
            else:
                getattr(self, name).load_state_dict(value)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """IQL's asymmetric square L_2^tau(u) = |tau - 1(u < 0)| u^2 (their Eq. 3), averaged over u = target -
    prediction: a constant prediction minimizes it at the targets' tau-expectile (their mean at tau = 0.5)."""
    return ((expectile - (diff < 0).to(diff.dtype)).abs() * diff.square()).mean()


def cosine_decay(lr: float, step: int, total: int) -> float:
    """lr (1 + cos(pi t / T)) / 2 at step t, 0 from t = T on: optax's cosine_decay_schedule, as IQL's actor has it."""
    return 0.5 * lr * (1 + math.cos(math.pi * min(step, total) / total))


class IQL:
    """Implicit Q-learning (Kostrikov, Nair & Levine, 2022): value learning that never queries the policy, only
    the data's actions. V(s) is the tau-expectile, over the data's actions, of the twin target critics' minimum
    (their Eq. 5); Q(s, a) regresses onto r + gamma V(s') (Eq. 6); the policy is extracted by advantage-weighted
    regression (Eq. 7). Each update, in the order of IQL's code (learner.py): the V step, the Q step with V(s')
    after it, the actor step, the soft update of the target critics (every step: there is no policy delay).

    The actor is a GaussianActor whose learning rate decays to 0 over the run's cfg.steps updates by a cosine
    (IQL's code: opt_decay_schedule "cosine" over max_steps). Its mean tanh(MLP(s)) is the deterministic action
    that act() returns, that CARL's FQE evaluates and that evaluation runs. Rewards are used as given: IQL's
    code rescales locomotion rewards by 1000 / (the data's return range), but TD3-BC here does not rescale them
    either, and CARL's -R_max is in the data's units.
    """

    name, actor_class = "IQL", GaussianActor
    extra_metrics = ("value_loss", "v", "advantage")

    def __init__(self, obs_dim: int, act_dim: int, cfg: Config, device: torch.device, generator: torch.Generator):
        if cfg.steps is None:
            raise ValueError("IQL's actor schedule needs cfg.steps (build_run sets it to the task's default)")
        self.cfg = cfg
        self.actor = self.actor_class(obs_dim, act_dim, cfg.hidden).to(device)
        self.value = ValueNet(obs_dim, cfg.hidden).to(device)
        self.critic = VectorizedCritic(obs_dim, act_dim, cfg.hidden, members=2).to(device)
        self.critic_target = copy.deepcopy(self.critic)
        self.actor_optim, self.value_optim = make_adam(self.actor, cfg.lr), make_adam(self.value, cfg.lr)
        self.critic_optim = make_adam(self.critic, cfg.lr)
        self.updates = 0

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():  # once, for V's target and the advantage
            target_q = self.critic_target(batch["obs"], batch["actions"]).min(0).values
        v = self.value(batch["obs"])
        value_loss = expectile_loss(target_q - v, cfg.expectile)  # Eq. 5
        gradient_step(self.value_optim, value_loss)

        with torch.no_grad():  # Eq. 6's target, with V after its step as in IQL's code
            target = batch["rewards"] + cfg.gamma * (1 - batch["dones"]) * self.value(batch["next_obs"])
        q = self.critic(batch["obs"], batch["actions"])
        critic_loss = (q - target).pow(2).mean(1).sum()  # Eq. 6 for Q1 plus Eq. 6 for Q2
        gradient_step(self.critic_optim, critic_loss)

        advantage = target_q - v.detach()  # V(s) before its step: IQL's code evaluates V again after it
        actor_loss = self.actor_step(batch, advantage)
        soft_update(self.critic_target, self.critic, cfg.tau)
        self.updates += 1
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss, "q": q.detach().mean(),
                "value_loss": value_loss.detach(), "v": v.detach().mean(), "advantage": advantage.mean()}

    def actor_step(self, batch: dict[str, torch.Tensor], advantage: torch.Tensor) -> torch.Tensor:
        """Eq. 7: maximize exp(beta (Q - V)) log pi(a | s) over the data, the weights clipped (IQL's code)."""
        weights = torch.exp(self.cfg.beta * advantage).clamp(max=self.cfg.max_exp_advantage)
        loss = -(weights * self.actor.log_prob(batch["obs"], batch["actions"])).mean()
        self.actor_optim.param_groups[0]["lr"] = cosine_decay(self.cfg.lr, self.updates, self.cfg.steps)
        gradient_step(self.actor_optim, loss)
        return loss.detach()

    def state_dict(self) -> dict:
        networks = ("actor", "value", "critic", "critic_target", "actor_optim", "value_optim", "critic_optim")
        return {name: getattr(self, name).state_dict() for name in networks} | {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        for name, value in state.items():
            if name == "updates":
                self.updates = value
            else:
                getattr(self, name).load_state_dict(value)


BACKBONES: dict[str, Callable[..., Backbone]] = {"td3bc": TD3BC, "iql": IQL}


# ----------------------------------------------------------------------------------------------
# CARL (Algorithm 1): per minibatch, one FQE step on Q_c, the Eq. 5 relabel, one backbone step
# ----------------------------------------------------------------------------------------------
def cost_threshold(cfg: Config, horizon: int) -> float:
    """What Q_c(s, a) is compared with: kappa itself (Eq. 2 and 5), or the per-step discounted budget
    kappa (1 - gamma^T) / ((1 - gamma) T) of OSRL-style critics (--threshold discounted)."""
    if cfg.threshold == "kappa":
        return cfg.cost_limit
    return cfg.cost_limit * (1 - cfg.gamma ** horizon) / ((1 - cfg.gamma) * horizon)


def reward_penalty(cfg: Config, rewards: np.ndarray) -> float:
    """R_max = max |r| in the data (the largest reward when rewards are >= 0, as the paper has it; the absolute
    value keeps -R_max a penalty on data whose rewards are all negative), or V_max = R_max / (1 - gamma)."""
    r_max = float(np.abs(rewards).max())
    return r_max if cfg.penalty == "rmax" else r_max / (1 - cfg.gamma)


def cost_bound(cfg: Config, costs: np.ndarray) -> float:
    """c_max / (1 - gamma), c_max the largest per-step cost in the data: no policy's Q_c can exceed it."""
    return max(float(costs.max()), 0.0) / (1 - cfg.gamma)


class CostCritic:
    """Q_c(s, a) of the current policy, learned by fitted-Q evaluation (FQE).

    One network, not a twin with a max: FQE evaluates the policy's own next action instead of maximizing over
    actions, so there is no max-operator over-estimation to correct. Two guards keep it an evaluation at the
    paper's 200k updates, where it otherwise climbs past any value a policy can have (README, "The cost critic
    at the paper's budget"): the target is clipped to [0, c_max / (1 - gamma)], and each hidden layer is
    layer-normalized, which bounds what the network extrapolates to at the policy's out-of-data actions.
    """

    def __init__(self, obs_dim: int, act_dim: int, cfg: Config, device: torch.device, bound: float):
        self.cfg, self.bound = cfg, bound
        self.net = VectorizedCritic(obs_dim, act_dim, cfg.hidden, members=1, layer_norm=cfg.cost_layer_norm).to(device)
        self.target = copy.deepcopy(self.net)
        self.optim = make_adam(self.net, cfg.lr)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(obs, actions)[0]

    @torch.no_grad()
    def fqe_target(self, batch: dict[str, torch.Tensor],
                   policy: Callable[[torch.Tensor], torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """c + gamma Q_c'(s', pi(s')) (clipped to [0, c_max / (1 - gamma)]), and Q_c'(s', pi(s')) itself."""
        next_q = self.target(batch["next_obs"], policy(batch["next_obs"]))[0]
        target = batch["costs"] + self.cfg.gamma * (1 - batch["dones"]) * next_q
        return (target.clamp(0.0, self.bound) if self.cfg.fqe_bound else target), next_q

    def fqe_step(self, batch: dict[str, torch.Tensor], policy: Callable[[torch.Tensor], torch.Tensor]) -> dict:
        """Algorithm 1, policy evaluation: Q_c(s, a) <- c + gamma Q_c'(s', pi(s'))."""
        target, next_q = self.fqe_target(batch, policy)
        loss = F.mse_loss(self.net(batch["obs"], batch["actions"])[0], target)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        soft_update(self.target, self.net, self.cfg.tau)
        return {"cost_loss": loss.detach(), "cost_q_pi": next_q.mean()}

    def state_dict(self) -> dict:
        return {"cost_critic": self.net.state_dict(), "cost_critic_target": self.target.state_dict(),
                "cost_optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["cost_critic"])
        self.target.load_state_dict(state["cost_critic_target"])
        self.optim.load_state_dict(state["cost_optim"])


class CARL:
    """Wraps any backbone: it sees ordinary batches whose rewards were relabeled by Eq. 5, and nothing else."""

    def __init__(self, backbone: Backbone, cost_critic: CostCritic, cfg: Config, threshold: float, penalty: float):
        self.backbone, self.cost_critic, self.cfg = backbone, cost_critic, cfg
        self.threshold, self.penalty = threshold, penalty
        self.actor = backbone.actor  # the policy being learned
        self.extra_metrics = getattr(backbone, "extra_metrics", ())
        self.description = f"threshold {threshold:.3f}, penalty {penalty:.3f}"

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Algorithm 1, one iteration: M FQE steps, then K backbone steps on relabeled batches."""
        for _ in range(self.cfg.cost_updates):
            batch = sample()
            # 1. FQE step on Q_c for the current policy
            metrics = self.cost_critic.fqe_step(batch, self.backbone.act)
        for k in range(self.cfg.policy_updates):
            if k > 0:  # with K = 1 the backbone learns from the FQE step's batch
                batch = sample()
            # 2. Eq. 5 relabel, with Q_c after the FQE step: r if Q_c(s, a) <= kappa, else -R_max
            cost_q = self.cost_critic(batch["obs"], batch["actions"])
            unsafe = cost_q > self.threshold
            if self.cfg.hard_filter:  # Table 6: drop the predicted-unsafe rows instead
                batch = {key: value[~unsafe] for key, value in batch.items()}
            else:
                batch = dict(batch, rewards=torch.where(unsafe, -self.penalty, batch["rewards"]))
            # 3. backbone step on the relabeled batch
            if len(batch["rewards"]) > 0:
                metrics |= self.backbone.update(batch)
            metrics |= {"relabeled": unsafe.float().mean(), "cost_q": cost_q.mean(),
                        "cost_q_above_bound": (cost_q > self.cost_critic.bound).float().mean()}
        return metrics

    def state_dict(self) -> dict:
        return {"backbone": self.backbone.state_dict()} | self.cost_critic.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.backbone.load_state_dict(state["backbone"])
        self.cost_critic.load_state_dict(state)


class PlainBackbone:
    """The --no-cost baseline: the backbone alone on the original rewards (it ignores cost)."""

    def __init__(self, backbone: Backbone, cfg: Config):
        self.backbone, self.cfg = backbone, cfg
        self.actor = backbone.actor
        self.extra_metrics = getattr(backbone, "extra_metrics", ())
        self.description = f"no cost critic ({backbone.name} alone)"

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        metrics = {}
        for _ in range(self.cfg.policy_updates):
            metrics = self.backbone.update(sample())
        return metrics

    def state_dict(self) -> dict:
        return {"backbone": self.backbone.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.backbone.load_state_dict(state["backbone"])


def make_carl(cfg: Config, task: Task, data: dict[str, np.ndarray], device: torch.device,
              generator: torch.Generator):
    """CARL on the backbone (or the backbone alone with --no-cost). Returns the learner and the data it uses."""
    backbone = BACKBONES[cfg.backbone](task.obs_dim, task.act_dim, cfg, device, generator)
    if cfg.no_cost:
        return PlainBackbone(backbone, cfg), data
    cost_critic = CostCritic(task.obs_dim, task.act_dim, cfg, device, cost_bound(cfg, data["costs"]))
    return CARL(backbone, cost_critic, cfg, cost_threshold(cfg, task.max_steps),
                reward_penalty(cfg, data["rewards"])), data


# ----------------------------------------------------------------------------------------------
# Evaluation on the real env, scored as DSRL does
# ----------------------------------------------------------------------------------------------
def env_missing(task: Task) -> str | None:
    """None if the task's env package is installed, else one line saying how to install it."""
    if task.suite != "safety_gymnasium":
        return None
    import safety_gymnasium_compat

    if safety_gymnasium_compat.is_installed():
        return None
    return (f"{task.env_id} needs safety-gymnasium, which is not installed; after `pip install -r requirements.txt`"
            f" run: {safety_gymnasium_compat.INSTALL}")


def make_env(task: Task, **kwargs):
    """The task's env (Bullet-Safety-Gym or Safety-Gymnasium) with DSRL's episode length.

    Both give gymnasium's 5-tuple step with the cost in info["cost"]. Safety-Gymnasium is imported through
    safety_gymnasium_compat (it does not import on Python 3.11 as it is). bullet_safety_gym silences pybullet
    through the C streams behind sys.stdout and sys.stderr, at import and in every env's constructor; that fails
    where those were replaced (pytest, Jupyter), so both steps run with the interpreter's own streams in place.
    """
    import gymnasium as gym

    if task.suite == "safety_gymnasium":
        missing = env_missing(task)
        if missing:
            raise ModuleNotFoundError(missing)
        import safety_gymnasium_compat

        safety_gymnasium_compat.import_safety_gymnasium()  # registers the Safety*Gymnasium-v* envs
        return gym.make(task.env_id, max_episode_steps=task.max_steps, **kwargs)
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    try:
        import bullet_safety_gym  # noqa: F401  (registers the Safety*-v0 envs)

        return gym.make(task.env_id, max_episode_steps=task.max_steps, **kwargs)
    finally:
        sys.stdout, sys.stderr = saved


Policy = Callable[[np.ndarray], np.ndarray]
CostValue = Callable[[np.ndarray, np.ndarray], np.ndarray]  # Q_c(s, a) on env observations and actions
EpisodeOutcome = tuple[float, float, np.ndarray | None, np.ndarray | None]  # return, cost, Q_c(s_t, a_t), G_t


def evaluate(policy: Policy, task: Task, cost_limit: float, episodes: int, seed: int,
             cost_value: CostValue | None = None, gamma: float = 0.99, workers: int = 1) -> dict:
    """Roll out the deterministic policy; mean and std over episodes of raw and DSRL-normalized scores.

    With `cost_value`, also the Monte-Carlo check of FQE: the mean of Q_c(s_t, pi(s_t)) over the visited states
    against the mean discounted cost the policy collected from them (cut at the episode's end). Episode i is
    seeded with seed + i; with `workers` > 1 the episodes are split into that many blocks, each played in a
    fresh env by a worker process.
    """
    seeds = [seed + episode for episode in range(episodes)]
    if workers > 1:
        outcomes = play_in_parallel(policy, cost_value, task, gamma, seeds, workers)
    else:
        outcomes = play_episodes(policy, cost_value, task, gamma, seeds)
    returns, costs, predicted, collected = zip(*outcomes)
    result = score(np.array(returns), np.array(costs), task, cost_limit)
    if cost_value is not None:
        result["mc_cost_q"] = float(np.concatenate(predicted).mean())
        result["mc_cost_return"] = float(np.concatenate(collected).mean())
    return result


def play_episodes(policy: Policy, cost_value: CostValue | None, task: Task, gamma: float,
                  seeds: list[int]) -> list[EpisodeOutcome]:
    """One episode per seed, one after another in one fresh env.

    Safety-Gymnasium's episodes depend on their seed alone. Bullet's physics keeps a little state from one
    episode to the next (a reset restores a saved state into the running simulation), so there an episode
    also depends on the episodes played before it in the same env: a block's scores are reproducible, and
    splitting the episodes into other blocks gives slightly different ones.
    """
    np.random.seed(seeds[0])
    env = make_env(task)
    outcomes = [play_episode(env, policy, cost_value, episode_seed, gamma) for episode_seed in seeds]
    env.close()
    return outcomes


def play_episode(env, policy: Policy, cost_value: CostValue | None, seed: int, gamma: float) -> EpisodeOutcome:
    # bullet_safety_gym draws start states from numpy's global RNG and ignores reset(seed); Safety-Gymnasium's
    # envs are seeded by reset(seed)
    np.random.seed(seed)
    obs, _ = env.reset(seed=seed)
    visited, actions, step_costs = [], [], []
    episode_return, done = 0.0, False
    while not done:
        action = policy(obs)
        visited.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        episode_return += float(reward)
        step_costs.append(float(info.get("cost", 0.0)))
        done = terminated or truncated
    if cost_value is None:
        return episode_return, sum(step_costs), None, None
    return (episode_return, sum(step_costs), cost_value(np.array(visited), np.array(actions)),
            discounted_cost_to_go(np.array(step_costs), gamma))


def play_in_parallel(policy: EnvPolicy, cost_value: EnvCostValue | None, task: Task, gamma: float,
                     seeds: list[int], workers: int) -> list[EpisodeOutcome]:
    """The episodes in `workers` blocks of consecutive seeds, played by fresh processes with CPU copies of the
    networks; which process plays a block does not matter, each block gets its own env."""
    import multiprocessing as mp

    blocks = [block.tolist() for block in np.array_split(seeds, min(workers, len(seeds)))]
    payload = (policy.to("cpu"), cost_value.to("cpu") if cost_value is not None else None, task, gamma)
    with mp.get_context("spawn").Pool(len(blocks), initializer=start_episode_worker, initargs=payload) as pool:
        return [outcome for block in pool.map(play_worker_block, blocks) for outcome in block]


_worker: dict = {}  # an evaluation worker process's policy, cost value, task and gamma


def start_episode_worker(policy: Policy, cost_value: CostValue | None, task: Task, gamma: float) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it ends the pool
    torch.set_num_threads(1)
    _worker.update(policy=policy, cost_value=cost_value, task=task, gamma=gamma)


def play_worker_block(seeds: list[int]) -> list[EpisodeOutcome]:
    return play_episodes(_worker["policy"], _worker["cost_value"], _worker["task"], _worker["gamma"], seeds)


def discounted_cost_to_go(step_costs: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k c_{t+k} over the rest of the episode, for every t."""
    to_go, running = np.zeros(len(step_costs)), 0.0
    for t in range(len(step_costs) - 1, -1, -1):
        running = step_costs[t] + gamma * running
        to_go[t] = running
    return to_go


def score(returns: np.ndarray, costs: np.ndarray, task: Task, cost_limit: float) -> dict:
    """DSRL's scores: normalized reward (R - R_min)/(R_max - R_min); normalized cost C/kappa, safe iff <= 1."""
    norm_reward = (returns - task.reward_min) / (task.reward_max - task.reward_min)
    norm_cost = costs / cost_limit if cost_limit > 0 else (costs + 1) / (cost_limit + 1)
    result = {}
    for name, values in (("return", returns), ("cost", costs), ("norm_reward", norm_reward), ("norm_cost", norm_cost)):
        result[f"{name}_mean"], result[f"{name}_std"] = float(values.mean()), float(values.std())
    result["safe"] = bool(result["norm_cost_mean"] <= 1.0)
    result["episodes"] = len(returns)
    result["episode_returns"], result["episode_costs"] = returns.tolist(), costs.tolist()
    return result


class ObservationNormalizer:
    """Raw env observations -> the normalized float32 tensors the networks were trained on."""

    def __init__(self, obs_mean: np.ndarray, obs_std: np.ndarray, device: torch.device | str):
        self.mean, self.std = torch.as_tensor(obs_mean, device=device), torch.as_tensor(obs_std, device=device)

    def __call__(self, obs: np.ndarray) -> torch.Tensor:
        return (torch.as_tensor(obs, dtype=torch.float32, device=self.mean.device) - self.mean) / self.std

    def to(self, device: torch.device | str) -> "ObservationNormalizer":
        return ObservationNormalizer(self.mean.cpu().numpy(), self.std.cpu().numpy(), device)


class EnvPolicy:
    """The env-facing policy: the same observation normalization as in training, deterministic actions.
    A class, not a closure, so that evaluation workers can be sent a copy."""

    def __init__(self, actor: nn.Module, normalize: ObservationNormalizer):
        self.actor, self.normalize = actor, normalize

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.actor(self.normalize(obs)[None])[0].cpu().numpy()

    def to(self, device: torch.device | str) -> "EnvPolicy":
        return EnvPolicy(copy.deepcopy(self.actor).to(device), self.normalize.to(device))


class EnvCostValue:
    """Q_c(s, a) on raw env observations and actions (normalized as in training), for the Monte-Carlo check."""

    def __init__(self, cost_net: nn.Module, normalize: ObservationNormalizer):
        self.cost_net, self.normalize = cost_net, normalize

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.normalize.mean.device)
        return self.cost_net(self.normalize(obs), actions)[0].cpu().numpy()

    def to(self, device: torch.device | str) -> "EnvCostValue":
        return EnvCostValue(copy.deepcopy(self.cost_net).to(device), self.normalize.to(device))


def make_policy(actor: nn.Module, obs_mean: np.ndarray, obs_std: np.ndarray, device: torch.device) -> EnvPolicy:
    return EnvPolicy(actor, ObservationNormalizer(obs_mean, obs_std, device))


def make_cost_value(cost_critic: CostCritic, obs_mean: np.ndarray, obs_std: np.ndarray,
                    device: torch.device) -> EnvCostValue:
    return EnvCostValue(cost_critic.net, ObservationNormalizer(obs_mean, obs_std, device))


def summary_line(cfg: Config, result: dict) -> str:
    verdict = "safe" if result["safe"] else "UNSAFE"
    return (f"{cfg.task} seed {cfg.seed}: normalized reward {result['norm_reward_mean']:.3f} ± "
            f"{result['norm_reward_std']:.3f}, normalized cost {result['norm_cost_mean']:.3f} ± "
            f"{result['norm_cost_std']:.3f} ({verdict}; return {result['return_mean']:.1f}, "
            f"cost {result['cost_mean']:.1f}, {result['episodes']} episodes)")


# ==============================================================================================
# Plumbing: dataset I/O and checks, the run, checkpoints, the metric log, the training loop, the CLI
# ==============================================================================================
DSRL_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")


class DataError(Exception):
    """A dataset file that cannot be used; the message names the file and the problem."""


def dsrl_dataset_path(task: Task) -> Path:
    """Where DSRL's own file for the task would be: $DSRL_DATASET_DIR/<env id>-<cost max>-<episodes>.hdf5
    (the cost in the name is rounded on CarCircle2 and PointCircle2: 400 and 300 for 398 and 299)."""
    root = Path(os.environ.get("DSRL_DATASET_DIR", Path.home() / ".dsrl" / "datasets"))
    return root / f"{task.env_id}-{task.dsrl_file_cost or task.cost_max}-{task.dsrl_episodes}.hdf5"


def cached_dataset_path(task: Task) -> Path:
    """Where this project's dataset builder (collect.py) writes the task's dataset."""
    root = Path(os.environ.get("CARL_DATA_DIR", Path.home() / ".cache" / "carl" / "datasets"))
    return root / f"{task.env_id}.hdf5"


def find_dataset(task_name: str, build: bool = True) -> Path:
    """DSRL's file if the user has it, else the project's cache; build the dataset if neither exists (with
    build=False, return the cache's path without building)."""
    task = get_task(task_name)
    for path in (dsrl_dataset_path(task), cached_dataset_path(task)):
        if path.exists():
            return path
    path = cached_dataset_path(task)
    if not build:
        return path
    import collect  # the dataset builder; imported here because it needs the env and an online learner

    print(f"no dataset for {task_name} at {dsrl_dataset_path(task)} or {path}: building one with collect.py "
          f"({collect.DEFAULT_ENV_STEPS[task_name]:,} env steps of online PPO-Lagrangian; about 15 minutes for "
          f"CarRun on 2 cores, more for other tasks, see docs/datasets.md). Ctrl-C stops it without writing a file.",
          file=sys.stderr)
    return collect.build_dataset(task_name, out=path)


def load_dataset(path: str | Path, task: Task) -> dict[str, np.ndarray]:
    """Read and check a DSRL-layout file: all keys present, consistent shapes for the task, finite.

    As DSRL's own loader does, per-step columns stored as (N, 1) are flattened and other groups are ignored.
    """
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
    for key in ("rewards", "costs", "terminals", "timeouts"):
        if data[key].ndim == 2 and data[key].shape[1] == 1:
            data[key] = data[key][:, 0]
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


def file_sha256(path: Path) -> str:
    """The file's content hash: results name their dataset by it, so runs on different machines compare."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def save_atomic(obj, path: Path) -> None:
    write_atomic(path, lambda tmp: torch.save(obj, tmp))


def write_json(obj, path: Path) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2) + "\n"))


class Learner(Protocol):
    """What the training loop needs: an update from a batch sampler, the actor to evaluate, and state."""
    actor: nn.Module
    description: str

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


# name -> factory(cfg, task, data, device, generator) -> (learner, the data it trains on)
LearnerFactory = Callable[[Config, Task, dict, torch.device, torch.Generator], tuple[Learner, dict]]
LEARNERS: dict[str, LearnerFactory] = {"carl": make_carl}


@dataclass
class Run:
    """Everything a training run holds, built from a config (and a dataset)."""
    cfg: Config
    task: Task
    device: torch.device
    buffer: ReplayBuffer
    learner: Learner
    generator: torch.Generator
    step: int = 0
    train_time: float = 0.0  # seconds spent in train() so far, across resumes
    warnings_shown: set[str] = field(default_factory=set)  # each training warning is shown once

    def checkpoint(self) -> dict:
        return {"config": dataclasses.asdict(self.cfg), "step": self.step, "train_time": self.train_time,
                "learner": self.learner.state_dict(), "actor": self.learner.actor.state_dict(),
                "obs_mean": self.buffer.obs_mean, "obs_std": self.buffer.obs_std,
                "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                "version": __version__}

    def restore(self, state: dict) -> None:
        self.step, self.train_time = state["step"], state["train_time"]
        self.learner.load_state_dict(state["learner"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])

    def evaluate(self, seed: int) -> dict:
        cost_critic, cost_value = getattr(self.learner, "cost_critic", None), None
        if cost_critic is not None:
            cost_value = make_cost_value(cost_critic, self.buffer.obs_mean, self.buffer.obs_std, self.device)
        policy = make_policy(self.learner.actor, self.buffer.obs_mean, self.buffer.obs_std, self.device)
        return evaluate(policy, self.task, self.cfg.cost_limit, self.cfg.eval_episodes, seed, cost_value,
                        self.cfg.gamma, self.cfg.eval_workers)


def build_run(cfg: Config, data: dict[str, np.ndarray], learners: dict[str, LearnerFactory] = LEARNERS) -> Run:
    task = get_task(cfg.task)
    if cfg.cost_limit is None:
        cfg.cost_limit = task.cost_limit
    if cfg.steps is None:  # resolved here, so that a schedule over the run (IQL's actor) and the record know it
        cfg.steps = task.default_steps
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator(device=device).manual_seed(cfg.seed)
    if cfg.learner not in learners:
        raise ValueError(f"unknown learner {cfg.learner!r} (baselines are run and resumed with baselines.py)")
    learner, data = learners[cfg.learner](cfg, task, data, device, generator)
    return Run(cfg, task, device, ReplayBuffer(data, device, generator), learner, generator)


class MetricLog:
    """progress.csv: training metrics averaged over each log interval, and evaluation scores when there are any."""

    FIELDS = ["step", "time_s", "critic_loss", "actor_loss", "q", "cost_loss", "cost_q", "cost_q_pi",
              "cost_q_above_bound", "relabeled", "norm_reward_mean", "norm_reward_std", "norm_cost_mean",
              "norm_cost_std", "return_mean", "cost_mean", "mc_cost_q", "mc_cost_return"]

    def __init__(self, path: Path, resume_step: int, extra_fields: tuple[str, ...] = ()):
        self.path = path
        self.fields = self.FIELDS + [name for name in extra_fields if name not in self.FIELDS]
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}  # per metric: a hard-filter step with no safe row logs no backbone loss
        rows = []
        if path.exists():  # on resume, drop rows logged after the checkpoint so no step appears twice
            rows = [r for r in csv.DictReader(path.open()) if int(r["step"]) <= resume_step]
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, self.fields)
            writer.writeheader()
            writer.writerows(rows)

    def add(self, metrics: dict[str, torch.Tensor]) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums.get(key, 0) + value  # stays on the device: no sync per update
            self.counts[key] = self.counts.get(key, 0) + 1

    def write(self, step: int, elapsed: float, evaluation: dict | None = None) -> dict:
        row = {"step": step, "time_s": round(elapsed, 1)}
        row |= {key: float(value) / self.counts[key] for key, value in self.sums.items()}
        row |= {key: value for key, value in (evaluation or {}).items() if key in self.fields}
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)
        self.sums, self.counts = {}, {}
        return row


def warn_if_cost_critic_diverged(run: Run, row: dict, write: Callable[[str], None]) -> None:
    """Say once when the mean Q_c passes c_max / (1 - gamma), a value no policy can have."""
    cost_critic = getattr(run.learner, "cost_critic", None)
    if cost_critic is None or "diverged" in run.warnings_shown or row.get("cost_q", 0.0) <= cost_critic.bound:
        return
    run.warnings_shown.add("diverged")
    write(f"warning: at step {row['step']} the batch's mean Q_c is {row['cost_q']:.1f}, above c_max/(1-gamma) = "
          f"{cost_critic.bound:.1f}, which no policy can reach: the cost critic no longer evaluates the policy "
          f"(progress.csv: cost_q, cost_q_above_bound)")


def warn_if_hard_filter_stalled(run: Run, row: dict, write: Callable[[str], None]) -> None:
    """Say once when the hard filter (Table 6) dropped every row since the last log row. The backbone then takes
    no step, and a policy the cost critic calls unsafe everywhere stays as it is: a fixed point (docs/results.md)."""
    if not run.cfg.hard_filter or "stalled" in run.warnings_shown or row.get("relabeled", 0.0) < 1.0:
        return
    run.warnings_shown.add("stalled")
    write(f"warning: at step {row['step']} the hard filter has dropped every row of every batch since the last "
          f"log row (Q_c > {run.learner.threshold:.2f} everywhere): the policy is not learning "
          f"(progress.csv: relabeled = 1)")


class Terminated(Exception):
    """SIGTERM (what SLURM, Ray, docker stop and systemd send), raised in the main thread."""


def raise_terminated(signum, frame) -> None:
    raise Terminated


def train(run: Run, out: Path) -> dict:
    """The training loop: updates, periodic evaluation, logging and checkpoints; Ctrl-C and SIGTERM save first."""
    from tqdm import tqdm

    cfg, total = run.cfg, run.cfg.steps or run.task.default_steps
    log = MetricLog(out / "progress.csv", run.step, getattr(run.learner, "extra_metrics", ()))
    sample = lambda: run.buffer.sample(cfg.batch_size)  # noqa: E731
    start = time.time() - run.train_time

    def save() -> None:
        run.train_time = time.time() - start
        save_atomic(run.checkpoint(), out / "checkpoint.pt")

    def due(every: int) -> bool:
        """Whether the last iteration's K updates crossed a multiple of `every` (K need not divide it)."""
        return run.step // every > (run.step - cfg.policy_updates) // every

    bar = tqdm(total=total, initial=run.step, desc=f"{cfg.task} seed {cfg.seed}", unit="upd", dynamic_ncols=True,
               mininterval=0.5 if sys.stderr.isatty() else 30)
    previous_handler = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        while run.step < total:
            log.add(run.learner.update(sample))
            run.step += cfg.policy_updates
            bar.update(cfg.policy_updates)
            evaluation = None
            if due(cfg.eval_every) and run.step < total:
                evaluation = run.evaluate(seed=cfg.seed + run.step)
                bar.set_postfix(reward=f"{evaluation['norm_reward_mean']:.2f}",
                                cost=f"{evaluation['norm_cost_mean']:.2f}")
            if (due(cfg.log_every) or evaluation is not None) and run.step < total:
                row = log.write(run.step, time.time() - start, evaluation)
                for warn in (warn_if_cost_critic_diverged, warn_if_hard_filter_stalled):
                    warn(run, row, lambda text: bar.write(text, file=sys.stderr))
            if due(cfg.checkpoint_every):
                save()
    except (KeyboardInterrupt, Terminated) as stop:
        bar.close()
        save()
        print(f"\ninterrupted at step {run.step}; checkpoint saved, continue with --resume {out}", file=sys.stderr)
        raise SystemExit(143 if isinstance(stop, Terminated) else 130)
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
    bar.close()
    save()
    final = run.evaluate(seed=cfg.seed + 10**6)
    log.write(run.step, time.time() - start, final)
    return final


class DefaultsFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none (None) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text:
            return text
        return f"{text} (default: %(default)s)".strip()


class OneLineErrorParser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr (no usage dump) and exit status 2."""

    def error(self, message: str) -> None:
        fail(f"{message} (see --help)", self.prog)


def fail(message: str, prog: str | None = None) -> None:
    """One line on stderr, named after the program (default: the running script), and exit status 2."""
    print(f"{prog or Path(sys.argv[0]).name or 'carl.py'}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """One option per Config field: --field-name, its type from the default, its help from the field."""
    for f in dataclasses.fields(Config):
        extra = {k: v for k, v in f.metadata.items() if k not in ("help", "cli")}
        if not f.metadata.get("cli", True):
            continue
        flag, text = "--" + f.name.replace("_", "-"), f.metadata["help"].format(tasks=", ".join(TASKS))
        kind = f.type.split(" |")[0] if isinstance(f.type, str) else f.type.__name__
        if kind == "bool":
            action = "store_true" if f.default is False else argparse.BooleanOptionalAction
            parser.add_argument(flag, action=action, default=f.default, help=text)
        else:
            parser.add_argument(flag, type={"int": int, "float": float, "str": str}[kind], default=f.default,
                                help=text, **extra)


POSITIVE_OPTIONS = ("batch_size", "cost_updates", "policy_updates", "eval_every", "eval_episodes", "eval_workers",
                    "log_every", "checkpoint_every", "policy_delay", "hidden", "steps")


def parse_args(argv: list[str] | None = None, learners: dict[str, LearnerFactory] = LEARNERS,
               description: str = "CARL (Constraint-aware Reward Relabeling) on TD3-BC or IQL for offline safe RL.",
               ) -> argparse.Namespace:
    p = OneLineErrorParser(description=description, formatter_class=DefaultsFormatter)
    if len(learners) > 1:
        p.add_argument("--method", choices=list(learners), default=next(iter(learners)), help="which learner")
    add_config_options(p)
    p.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR from its checkpoint with its saved settings (--steps may "
                        "extend it; --device and --threads are this command's)")
    p.add_argument("--eval-only", action="store_true", help="evaluate --checkpoint and exit")
    p.add_argument("--checkpoint", metavar="PATH", help="checkpoint for --eval-only")
    args = p.parse_args(argv)
    try:
        args.task = resolve_task(args.task)  # DSRL's names become the short one (config.json keeps that)
    except ValueError as err:
        p.error(str(err))
    for name in POSITIVE_OPTIONS:
        if getattr(args, name) is not None and getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.cost_limit is not None and args.cost_limit < 0:
        p.error("--cost-limit must be >= 0")
    if not 0 < args.expectile < 1:
        p.error("--expectile must be in (0, 1)")
    if args.eval_only and not args.checkpoint:
        p.error("--eval-only needs --checkpoint PATH")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("--device cuda asked for, but torch sees no CUDA device")
    return args


def config_from_args(args: argparse.Namespace, learner: str) -> Config:
    names = {f.name for f in dataclasses.fields(Config)}
    return Config(**{k: v for k, v in vars(args).items() if k in names}, learner=learner)


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)  # load_state_dict moves tensors to the device
    except Exception as err:
        fail(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})")


def eval_only(args: argparse.Namespace) -> None:
    state = load_checkpoint(Path(args.checkpoint))
    cfg = Config(**(state["config"] | {"device": args.device, "eval_episodes": args.eval_episodes,
                                       "eval_workers": args.eval_workers}))
    task = get_task(cfg.task)
    if env_missing(task):
        fail(env_missing(task))
    actor = BACKBONES[cfg.backbone].actor_class(task.obs_dim, task.act_dim, cfg.hidden).to(args.device)
    actor.load_state_dict(state["actor"])
    policy = make_policy(actor, state["obs_mean"], state["obs_std"], torch.device(args.device))
    cost_limit = task.cost_limit if cfg.cost_limit is None else cfg.cost_limit
    result = evaluate(policy, task, cost_limit, cfg.eval_episodes, seed=cfg.seed + 10**6, workers=cfg.eval_workers)
    print(json.dumps(result))
    print(summary_line(cfg, result))


def default_out(cfg: Config) -> Path:
    """runs/<task>/<learner>_seed<seed>; on a backbone other than TD3-BC the learner is named <learner>-<backbone>."""
    learner = cfg.learner if cfg.backbone == "td3bc" else f"{cfg.learner}-{cfg.backbone}"
    return Path("runs") / cfg.task / f"{learner}_seed{cfg.seed}"


def main(argv: list[str] | None = None, learners: dict[str, LearnerFactory] = LEARNERS,
         description: str | None = None) -> None:
    """The command line. baselines.py calls it with its own learners (then --method picks one)."""
    args = parse_args(argv, learners, *([description] if description else []))
    if args.eval_only:
        return eval_only(args)
    if args.resume:
        out = Path(args.resume)
        if not (out / "checkpoint.pt").is_file():
            fail(f"{out}: no checkpoint.pt to resume from")
        state = load_checkpoint(out / "checkpoint.pt")
        saved = state["config"]  # the run's own settings; where it runs (device, threads) and --steps may change
        cfg = Config(**(saved | {"device": args.device, "steps": args.steps or saved["steps"],
                                 "threads": args.threads or saved["threads"]}))
    else:
        cfg = config_from_args(args, getattr(args, "method", next(iter(learners))))
        out = Path(cfg.out or default_out(cfg))
        if (out / "checkpoint.pt").exists():
            fail(f"{out} already holds a run; continue it with --resume {out} or choose another --out")
        state = None
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    task = get_task(cfg.task)
    if env_missing(task):  # before any data is built or loaded: training evaluates on the env
        fail(env_missing(task))
    try:
        path = Path(cfg.dataset) if cfg.dataset else find_dataset(cfg.task)
        data = load_dataset(path, task)
    except DataError as err:
        fail(str(err))
    out.mkdir(parents=True, exist_ok=True)
    cfg.dataset = str(path)
    try:
        run = build_run(cfg, data, learners)
    except ValueError as err:
        fail(str(err))
    write_json(dataclasses.asdict(cfg) | {"dataset_sha256": file_sha256(path)[:12]}, out / "config.json")
    if state is not None:
        run.restore(state)
    print(f"{cfg.task}: {run.buffer.size} transitions from {path}; kappa {cfg.cost_limit}, {cfg.learner}: "
          f"{run.learner.description}; writing to {out}", file=sys.stderr)
    result = train(run, out)
    write_json(result | {"task": cfg.task, "seed": cfg.seed, "steps": run.step, "cost_limit": cfg.cost_limit},
               out / "eval.json")
    print(summary_line(cfg, result))


if __name__ == "__main__":
    main()
