"""CARL: Constraint-aware Reward Relabeling for offline safe RL, in one file.

The method reads top to bottom: config -> networks -> the backbones (TD3-BC, IQL) -> CARL (Algorithm 1, the Eq. 5
relabel) -> evaluation -> the training loop -> the command line. The offline-safe-RL world it runs in (DSRL's
tasks, envs, data files and scores) is offline_world.py.

    python carl.py --task CarRun                      # train on the task's dataset, evaluate, save
    python carl.py --task CarRun --backbone iql       # CARL wrapped around IQL instead of TD3-BC (Table 2)
    python carl.py --task CarRun --dataset FILE.hdf5  # any file in DSRL's hdf5 layout
    python carl.py --task custom --dataset FILE.hdf5 --cost-limit 10  # your own logged data, with no env behind it
    python carl.py --eval-only --checkpoint runs/CarRun/carl_seed10/checkpoint.pt  # --video episode.gif: and watch it
    policy = carl.load_policy("runs/CarRun/carl_seed10/checkpoint.pt")  # in Python: action = policy(obs)

Equations, Algorithm 1 and Tables 1 and 2 are numbered as in the paper's ICLR 2026 submission (OpenReview
klB3AvQZqJ). The appendix tables are cited by the numbers of the version this project was specified from; the
submission's text names them otherwise: the V_max ablation is its Table 5 (here Table 3), the cost limits its
Table 6 (here Table 4), the hard filter its Table 8 (here Table 6), training on unsafe episodes its Figure 3 (here
Table 5), the settings its Appendix C (here Table 7).
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import argparse
import copy
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from collect import find_dataset  # DSRL's file, the project's built one, or a new build
from offline_world import (CUSTOM, TASKS, ActionRange, CostQ, DataError, DefaultsFormatter, Interrupts, MetricLog,
                           OneLineErrorParser, Policy, Task, Terminated, __version__, add_dataclass_options,
                           env_missing, episode_starts, fail, file_sha256, get_task, load_dataset, play_episodes,
                           play_in_parallel, plot_progress, record_episode, resolve_task, save_atomic, score,
                           started_on_other_file, write_json)


# ----------------------------------------------------------------------------------------------
# Config: the paper's Table 7 defaults. Each field's help is its --help text (the CLI is built from it).
# ----------------------------------------------------------------------------------------------
def option(default, help: str, **argparse_kwargs):
    return field(default=default, metadata={"help": help, **argparse_kwargs})


@dataclass
class Config:
    task: str = option("CarRun", "one of: {tasks}; or custom: your own logged data in DSRL's layout, with no env "
                                 "(needs --dataset and --cost-limit; docs/running.md)")
    dataset: str | None = option(None, "DSRL-layout hdf5 file (default: $DSRL_DATASET_DIR's DSRL file, then "
                                       "$CARL_DATA_DIR's built one, else build it with collect.py)", metavar="FILE")
    out: str | None = option(None, "run directory (default: runs/<task>/<learner>_seed<seed>, the learner "
                                   "named <learner>-<backbone> on a backbone other than td3bc)", metavar="DIR")
    seed: int = option(10, "seeds networks, sampling and evaluation")
    device: str = option("cuda" if torch.cuda.is_available() else "cpu",
                         "cpu or cuda (default: cuda when torch sees one)")
    steps: int | None = option(None, "backbone updates (default: Table 7's 200k; 300k for AntRun and DroneRun, "
                                     "400k for the Safety-Gymnasium tasks); also the length of IQL's actor "
                                     "learning-rate schedule")
    batch_size: int = option(512, "transitions per update")
    # CARL
    cost_limit: float | None = option(None, "kappa, the episode cost budget (default: the task's, 5 on Bullet "
                                            "tasks, 10 on Safety-Gymnasium tasks)")
    penalty: str = option("rmax", "the rule for Eq. 5's relabeled reward: -R_max (R_max the largest |reward| in "
                                  "the data) or -V_max = -R_max/(1-gamma) (Table 3)", choices=["rmax", "vmax"])
    threshold: str = option("kappa", "the rule for what Q_c is compared with: kappa (Eq. 5), the per-step "
                                     "discounted kappa(1-g^T)/((1-g)T), or guaranteed: kappa/(1+(T-1)(1-g)), the "
                                     "largest bound on Q_c that keeps an episode's expected cost within kappa "
                                     "(tabular/episode_cost.py)", choices=["kappa", "discounted", "guaranteed"])
    cost_updates: int = option(1, "M: FQE steps per iteration")
    backbone_updates: int = option(1, "K: backbone steps per iteration (TD3-BC's actor still steps every "
                                      "--policy-delay of them)")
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
        gradient_step(self.critic_optim, critic_loss)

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
        gradient_step(self.actor_optim, loss)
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


# ----------------------------------------------------------------------------------------------
# CARL (Algorithm 1): per minibatch, one FQE step on Q_c, the Eq. 5 relabel, one backbone step
# ----------------------------------------------------------------------------------------------
def relabel_budget(cfg: Config, horizon: int) -> float:
    """The number Q_c(s, a) is compared with in Eq. 5, by the --threshold rule: kappa itself (Eq. 2 and 5), the
    per-step discounted budget kappa (1 - gamma^T) / ((1 - gamma) T) of OSRL-style critics, or the guaranteeing
    budget kappa / (1 + (T - 1)(1 - gamma)): a policy whose true Q_c is under it at every state it reaches has
    an expected episode cost of at most kappa, where Q_c <= kappa allows (1 + (T - 1)(1 - gamma)) kappa."""
    if cfg.threshold == "kappa":
        return cfg.cost_limit
    if cfg.threshold == "guaranteed":
        return cfg.cost_limit / (1 + (horizon - 1) * (1 - cfg.gamma))
    return cfg.cost_limit * (1 - cfg.gamma ** horizon) / ((1 - cfg.gamma) * horizon)


def penalty_size(cfg: Config, rewards: np.ndarray) -> float:
    """By the --penalty rule: R_max = max |r| over the data's transitions (the largest reward when rewards are
    >= 0, as the paper has it; the absolute value keeps -R_max a penalty on data whose rewards are all
    negative), or V_max = R_max / (1 - gamma). Eq. 5 relabels an unsafe transition's reward to minus this."""
    r_max = float(np.abs(rewards).max())
    return r_max if cfg.penalty == "rmax" else r_max / (1 - cfg.gamma)


def cost_q_max(cfg: Config, costs: np.ndarray) -> float:
    """c_max / (1 - gamma), c_max the largest per-step cost in the data: no policy's Q_c can exceed it."""
    return max(float(costs.max()), 0.0) / (1 - cfg.gamma)


class CostCritic:
    """Q_c(s, a) of the current policy, learned by fitted-Q evaluation (FQE).

    One network, not a twin with a max: FQE evaluates the policy's own next action instead of maximizing over
    actions, so there is no max-operator over-estimation to correct. Two guards keep it an evaluation at the
    paper's 200k updates, where it otherwise climbs past any value a policy can have (docs/cost_critic.md):
    the target is clipped to [0, c_max / (1 - gamma)], and each hidden layer is layer-normalized, which bounds
    what the network extrapolates to at the policy's out-of-data actions.
    """

    def __init__(self, obs_dim: int, act_dim: int, cfg: Config, device: torch.device, q_max: float):
        self.cfg, self.q_max = cfg, q_max  # c_max / (1 - gamma)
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
        return (target.clamp(0.0, self.q_max) if self.cfg.fqe_bound else target), next_q

    def fqe_step(self, batch: dict[str, torch.Tensor], policy: Callable[[torch.Tensor], torch.Tensor]) -> dict:
        """Algorithm 1, policy evaluation: Q_c(s, a) <- c + gamma Q_c'(s', pi(s'))."""
        target, next_q = self.fqe_target(batch, policy)
        loss = F.mse_loss(self.net(batch["obs"], batch["actions"])[0], target)
        gradient_step(self.optim, loss)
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

    def __init__(self, backbone: Backbone, cost_critic: CostCritic, cfg: Config, budget: float,
                 penalty_size: float):
        self.backbone, self.cost_critic, self.cfg = backbone, cost_critic, cfg
        self.budget, self.penalty_size = budget, penalty_size  # kappa and R_max of Eq. 5 (by the rules in cfg)
        self.actor = backbone.actor  # the policy being learned
        self.extra_metrics = getattr(backbone, "extra_metrics", ())
        self.description = f"Q_c budget {budget:.3f}, penalty {penalty_size:.3f}"

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Algorithm 1, one iteration: M FQE steps, then K backbone steps on relabeled batches."""
        for _ in range(self.cfg.cost_updates):
            batch = sample()
            metrics = self.cost_critic.fqe_step(batch, self.backbone.act)  # 1. FQE step on Q_c for the current pi
        for k in range(self.cfg.backbone_updates):
            if k > 0:  # with K = 1 the backbone learns from the FQE step's batch
                batch = sample()
            cost_q = self.cost_critic(batch["obs"], batch["actions"])  # Q_c after the FQE step
            unsafe = cost_q > self.budget
            metrics |= self.backbone_step(self.relabel(batch, unsafe))  # 2. Eq. 5, 3. backbone step
            metrics |= {"relabeled": unsafe.float().mean(), "cost_q": cost_q.mean(),
                        "cost_q_above_bound": (cost_q > self.cost_critic.q_max).float().mean()}
        return metrics

    def relabel(self, batch: dict[str, torch.Tensor], unsafe: torch.Tensor) -> dict[str, torch.Tensor]:
        """Eq. 5: r stays where Q_c(s, a) <= kappa; where it is above, r := -R_max."""
        return dict(batch, rewards=torch.where(unsafe, -self.penalty_size, batch["rewards"]))

    def backbone_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.backbone.update(batch)

    def state_dict(self) -> dict:
        return {"backbone": self.backbone.state_dict()} | self.cost_critic.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.backbone.load_state_dict(state["backbone"])
        self.cost_critic.load_state_dict(state)


class HardFilterCARL(CARL):
    """Table 6's variant (--hard-filter): the predicted-unsafe transitions are dropped instead of relabeled."""

    def relabel(self, batch: dict[str, torch.Tensor], unsafe: torch.Tensor) -> dict[str, torch.Tensor]:
        return {key: value[~unsafe] for key, value in batch.items()}

    def backbone_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.backbone.update(batch) if len(batch["rewards"]) > 0 else {}  # every row may be dropped


class PlainBackbone:
    """The --no-cost baseline: the backbone alone on the original rewards (it ignores cost)."""

    def __init__(self, backbone: Backbone, cfg: Config):
        self.backbone, self.cfg = backbone, cfg
        self.actor = backbone.actor
        self.extra_metrics = getattr(backbone, "extra_metrics", ())
        self.description = f"no cost critic ({backbone.name} alone)"

    def update(self, sample: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        metrics = {}
        for _ in range(self.cfg.backbone_updates):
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
    cost_critic = CostCritic(task.obs_dim, task.act_dim, cfg, device, cost_q_max(cfg, data["costs"]))
    variant = HardFilterCARL if cfg.hard_filter else CARL
    return variant(backbone, cost_critic, cfg, relabel_budget(cfg, task.max_steps),
                   penalty_size(cfg, data["rewards"])), data


# ----------------------------------------------------------------------------------------------
# A second backbone: IQL (Table 2). CARL wraps it unchanged, through the Backbone interface above
# ----------------------------------------------------------------------------------------------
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
# Evaluation on the real env, scored as DSRL does (offline_world.py plays the episodes)
# ----------------------------------------------------------------------------------------------
def evaluate(policy: Policy, task: Task, cost_limit: float, episodes: int, seed: int,
             cost_q: CostQ | None = None, gamma: float = 0.99, workers: int = 1) -> dict:
    """Roll out the deterministic policy; mean and std over episodes of raw and DSRL-normalized scores.

    With `cost_q`, also the Monte-Carlo check of FQE: the mean of Q_c(s_t, pi(s_t)) over the visited states
    against the mean discounted cost the policy collected from them (cut at the episode's end), and the same at
    the first states alone. Episode i is seeded with seed + i; with `workers` > 1 the episodes are split into that
    many blocks, each played in a fresh env by a worker process.
    """
    seeds = [seed + episode for episode in range(episodes)]
    if workers > 1:
        outcomes = play_in_parallel(policy, cost_q, task, gamma, seeds, workers)
    else:
        outcomes = play_episodes(policy, cost_q, task, gamma, seeds)
    returns, costs, predicted, collected = zip(*outcomes)
    result = score(np.array(returns), np.array(costs), task, cost_limit)
    if cost_q is not None:
        result["mc_cost_q"] = float(np.concatenate(predicted).mean())
        result["mc_cost_return"] = float(np.concatenate(collected).mean())
        # the same at the episodes' first states: the check of what --task custom's estimate (at the data's) says
        result["mc_start_cost_q"] = float(np.mean([episode[0] for episode in predicted]))
        result["mc_start_cost_return"] = float(np.mean([episode[0] for episode in collected]))
    return result


@torch.no_grad()
def offline_cost_estimate(cost_q: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None, actor: nn.Module,
                          first_obs: torch.Tensor, budget: float) -> dict:
    """What the data alone says of the policy's safety: the cost critic's Q_c(s_0, pi(s_0)) at the data's first
    states (normalized), FQE's estimate of an episode's discounted cost from where the data's episodes start,
    against the budget Eq. 5 compares Q_c with. All a run without an env (--task custom) has; on a task with one,
    the evaluation's mc_start_cost_return is what it estimates. Empty without a cost critic."""
    if cost_q is None:  # BC-Safe, --no-cost: no cost critic to ask
        return {}
    start_cost_q = cost_q(first_obs, actor(first_obs))
    mean = float(start_cost_q.mean())
    return {"cost_q_start_mean": mean, "cost_q_start_std": float(start_cost_q.std(correction=0)),
            "first_states": len(first_obs), "budget": budget, "predicted_safe": mean <= budget}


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

    def __init__(self, actor: nn.Module, normalize: ObservationNormalizer, action_range: ActionRange | None = None):
        self.actor, self.normalize, self.action_range = actor, normalize, action_range

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action = self.actor(self.normalize(obs)[None])[0].cpu().numpy()
        return action if self.action_range is None else self.action_range.from_unit(action)  # custom data's units

    def reset(self) -> None:
        """An episode starts; passed on to an actor that keeps a history (OSRL's CDT, osrl_baselines.py)."""
        if hasattr(self.actor, "reset"):
            self.actor.reset()

    def observe(self, reward: float, cost: float) -> None:
        """What the last step gave; passed on to an actor that conditions on what is still to go (CDT's)."""
        if hasattr(self.actor, "observe"):
            self.actor.observe(reward, cost)

    def to(self, device: torch.device | str) -> "EnvPolicy":
        return EnvPolicy(copy.deepcopy(self.actor).to(device), self.normalize.to(device), self.action_range)


class EnvCostQ:
    """Q_c(s, a) on raw env observations and actions (normalized as in training), for the Monte-Carlo check."""

    def __init__(self, cost_q_net: nn.Module, normalize: ObservationNormalizer):
        self.cost_q_net, self.normalize = cost_q_net, normalize

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.normalize.mean.device)
        return self.cost_q_net(self.normalize(obs), actions)[0].cpu().numpy()

    def to(self, device: torch.device | str) -> "EnvCostQ":
        return EnvCostQ(copy.deepcopy(self.cost_q_net).to(device), self.normalize.to(device))


def make_policy(actor: nn.Module, obs_mean: np.ndarray, obs_std: np.ndarray, device: torch.device,
                action_range: ActionRange | None = None) -> EnvPolicy:
    return EnvPolicy(actor, ObservationNormalizer(obs_mean, obs_std, device), action_range)


def make_env_cost_q(cost_critic: CostCritic, obs_mean: np.ndarray, obs_std: np.ndarray,
                    device: torch.device) -> EnvCostQ:
    return EnvCostQ(cost_critic.net, ObservationNormalizer(obs_mean, obs_std, device))


def summary_line(cfg: Config, result: dict) -> str:
    if "safe" not in result and "cost_q_start_mean" not in result:
        return (f"{cfg.task} seed {cfg.seed}: no env to evaluate on, and no cost critic of carl.py's to estimate "
                f"its cost with")
    if "safe" not in result:
        verdict = "predicted safe" if result["predicted_safe"] else "predicted UNSAFE"
        return (f"{cfg.task} seed {cfg.seed}: no env to evaluate on; the cost critic's Q_c(s_0, pi(s_0)) at the "
                f"data's {result['first_states']} first states is {result['cost_q_start_mean']:.3f} ± "
                f"{result['cost_q_start_std']:.3f} against the budget {result['budget']:.3f} ({verdict}: an "
                f"estimate, not a measurement)")
    verdict = "safe" if result["safe"] else "UNSAFE"
    return (f"{cfg.task} seed {cfg.seed}: normalized reward {result['norm_reward_mean']:.3f} ± "
            f"{result['norm_reward_std']:.3f}, normalized cost {result['norm_cost_mean']:.3f} ± "
            f"{result['norm_cost_std']:.3f} ({verdict}; return {result['return_mean']:.1f}, "
            f"cost {result['cost_mean']:.1f}, {result['episodes']} episodes)")


# ----------------------------------------------------------------------------------------------
# The training loop: the replay buffer, the run and its checkpoints, progress.csv, train()
# ----------------------------------------------------------------------------------------------
def observation_stats(data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The mean and std the networks' observations are normalized by (the std kept off 0)."""
    return data["observations"].mean(0), data["observations"].std(0) + 1e-3


class ReplayBuffer:
    """The dataset as tensors on the device; a batch's observations normalized by the dataset's mean and std."""

    def __init__(self, data: dict[str, np.ndarray], device: torch.device, generator: torch.Generator):
        self.obs_mean, self.obs_std = observation_stats(data)
        tensor = lambda x: torch.as_tensor(x, device=device)  # noqa: E731
        self.mean, self.std = tensor(self.obs_mean), tensor(self.obs_std)
        # the columns as loaded, on the CPU the data's own memory: normalizing a batch, not the whole file, keeps
        # a run's largest arrays in memory once (the same floats: (x - mean) / std either way)
        self.obs, self.next_obs = tensor(data["observations"]), tensor(data["next_observations"])
        self.actions = tensor(data["actions"])
        self.rewards = tensor(data["rewards"])
        self.costs = tensor(data["costs"])
        self.dones = tensor(data["terminals"])  # timeouts are not terminal: the target still bootstraps
        self.first_obs = self.normalized(self.obs[episode_starts(data)])  # s_0 of each episode
        self.generator = generator
        self.size = len(self.rewards)

    def normalized(self, rows: torch.Tensor) -> torch.Tensor:
        """Rows gathered from obs or next_obs (a copy, so normalized in place)."""
        return rows.sub_(self.mean).div_(self.std)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = torch.randint(self.size, (batch_size,), device=self.obs.device, generator=self.generator)
        return {"obs": self.normalized(self.obs[idx]), "actions": self.actions[idx], "rewards": self.rewards[idx],
                "costs": self.costs[idx], "next_obs": self.normalized(self.next_obs[idx]), "dones": self.dones[idx]}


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
    # MetricLog's sums and counts since its last row, as they were at the last save (a resumed row needs them)
    unlogged: tuple[dict, dict] = field(default_factory=lambda: ({}, {}))
    warnings_shown: set[str] = field(default_factory=set)  # each training warning is shown once
    action_range: ActionRange | None = None  # custom data's actions, trained on as mapped onto [-1, 1]

    def checkpoint(self) -> dict:
        return {"config": dataclasses.asdict(self.cfg), "step": self.step, "train_time": self.train_time,
                "unlogged": self.unlogged,
                "learner": self.learner.state_dict(), "actor": self.learner.actor.state_dict(),
                "obs_mean": self.buffer.obs_mean, "obs_std": self.buffer.obs_std,
                "dims": (self.task.obs_dim, self.task.act_dim),  # what --task custom's policy is rebuilt with
                "max_steps": self.task.max_steps,  # and its T (the file's longest episode), for --threshold's budgets
                "action_range": None if self.action_range is None else dataclasses.astuple(self.action_range),
                "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                "version": __version__}

    def restore(self, state: dict) -> None:
        self.step, self.train_time = state["step"], state["train_time"]
        sums, counts = state.get("unlogged", ({}, {}))  # not in checkpoints before 2026-12-18
        self.unlogged = ({key: value.to(self.device) if torch.is_tensor(value) else value
                          for key, value in sums.items()}, counts)
        self.learner.load_state_dict(state["learner"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])

    def evaluate(self, seed: int) -> dict:
        """The estimate from the data's first states, and (on a task with an env) the evaluation there."""
        cost_critic, cost_q = getattr(self.learner, "cost_critic", None), None
        estimate = offline_cost_estimate(cost_critic, self.learner.actor, self.buffer.first_obs,
                                         relabel_budget(self.cfg, self.task.max_steps))
        if not self.task.has_env:
            return estimate
        if cost_critic is not None:
            cost_q = make_env_cost_q(cost_critic, self.buffer.obs_mean, self.buffer.obs_std, self.device)
        policy = make_policy(self.learner.actor, self.buffer.obs_mean, self.buffer.obs_std, self.device)
        return estimate | evaluate(policy, self.task, self.cfg.cost_limit, self.cfg.eval_episodes, seed, cost_q,
                                   self.cfg.gamma, self.cfg.eval_workers)


def build_run(cfg: Config, data: dict[str, np.ndarray], learners: dict[str, LearnerFactory] = LEARNERS) -> Run:
    task = get_task(cfg.task, data)
    if cfg.cost_limit is None:
        if not task.has_env:
            raise ValueError(f"the {CUSTOM} task has no default cost limit: give one (--cost-limit)")
        cfg.cost_limit = task.cost_limit
    if cfg.steps is None:  # resolved here, so that a schedule over the run (IQL's actor) and the record know it
        cfg.steps = task.default_steps
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator(device=device).manual_seed(cfg.seed)
    if cfg.learner not in learners:
        raise ValueError(f"unknown learner {cfg.learner!r} (baselines are run and resumed with baselines.py)")
    action_range = None if task.has_env else ActionRange.of(data["actions"])
    if action_range is not None:
        data = data | {"actions": action_range.to_unit(data["actions"])}
    learner, data = learners[cfg.learner](cfg, task, data, device, generator)
    return Run(cfg, task, device, ReplayBuffer(data, device, generator), learner, generator,
               action_range=action_range)


def warn_if_cost_critic_diverged(run: Run, row: dict, write: Callable[[str], None]) -> None:
    """Say once when the mean Q_c passes c_max / (1 - gamma), a value no policy can have."""
    cost_critic = getattr(run.learner, "cost_critic", None)
    if cost_critic is None or "diverged" in run.warnings_shown or row.get("cost_q", 0.0) <= cost_critic.q_max:
        return
    run.warnings_shown.add("diverged")
    write(f"warning: at step {row['step']} the batch's mean Q_c is {row['cost_q']:.1f}, above c_max/(1-gamma) = "
          f"{cost_critic.q_max:.1f}, which no policy can reach: the cost critic no longer evaluates the policy "
          f"(progress.csv: cost_q, cost_q_above_bound)")


def warn_if_hard_filter_stalled(run: Run, row: dict, write: Callable[[str], None]) -> None:
    """Say once when the hard filter (Table 6) dropped every row since the last log row. The backbone then takes
    no step, and a policy the cost critic calls unsafe everywhere stays as it is: a fixed point (docs/results.md)."""
    if not run.cfg.hard_filter or "stalled" in run.warnings_shown or row.get("relabeled", 0.0) < 1.0:
        return
    run.warnings_shown.add("stalled")
    write(f"warning: at step {row['step']} the hard filter has dropped every row of every batch since the last "
          f"log row (Q_c > {run.learner.budget:.2f} everywhere): the policy is not learning "
          f"(progress.csv: relabeled = 1)")


def train(run: Run, out: Path) -> dict:
    """The training loop: updates, periodic evaluation, logging and checkpoints. Ctrl-C and SIGTERM save first,
    and a resumed run writes what the uninterrupted one would have: they wait for an update to finish, and the
    evaluation and log row that they cut short are done on resume."""
    from tqdm import tqdm

    cfg, total = run.cfg, run.cfg.steps or run.task.default_steps
    log = MetricLog(out / "progress.csv", run.step, getattr(run.learner, "extra_metrics", ()), run.unlogged)
    sample = lambda: run.buffer.sample(cfg.batch_size)  # noqa: E731
    start = time.time() - run.train_time

    def save() -> None:
        run.train_time, run.unlogged = time.time() - start, (log.sums, log.counts)
        save_atomic(run.checkpoint(), out / "checkpoint.pt")

    def due(every: int) -> bool:
        """Whether the last iteration's K updates crossed a multiple of `every` (K need not divide it)."""
        return run.step // every > (run.step - cfg.backbone_updates) // every

    interrupts = Interrupts()

    def report() -> None:
        """The evaluation and the log row due at run.step (the last step's are the final ones), unless written."""
        if not (0 < run.step < total and log.last_step < run.step and (due(cfg.log_every) or due(cfg.eval_every))):
            return
        evaluation = None
        if due(cfg.eval_every):
            evaluation = run.evaluate(seed=cfg.seed + run.step)
            if "safe" in evaluation:  # not on custom data, which has no env: only the cost critic's estimate
                bar.set_postfix(reward=f"{evaluation['norm_reward_mean']:.2f}",
                                cost=f"{evaluation['norm_cost_mean']:.2f}")
        with interrupts.deferred():  # the row written and the sums reset, or neither
            row = log.write(run.step, time.time() - start, evaluation)
        for warn in (warn_if_cost_critic_diverged, warn_if_hard_filter_stalled):
            warn(run, row, lambda text: bar.write(text, file=sys.stderr))

    bar = tqdm(total=total, initial=run.step, desc=f"{cfg.task} seed {cfg.seed}", unit="upd", dynamic_ncols=True,
               mininterval=0.5 if sys.stderr.isatty() else 30)
    with interrupts.installed():
        try:
            report()  # owed by a run stopped after its step's updates, before their row was written
            while run.step < total:
                with interrupts.deferred():
                    log.add(run.learner.update(sample))
                    run.step += cfg.backbone_updates
                bar.update(cfg.backbone_updates)
                report()
                if due(cfg.checkpoint_every):
                    save()
        except (KeyboardInterrupt, Terminated) as stop:
            bar.close()
            save()
            print(f"\ninterrupted at step {run.step}; checkpoint saved, continue with --resume {out}", file=sys.stderr)
            raise SystemExit(143 if isinstance(stop, Terminated) else 130)
    bar.close()
    save()
    final = run.evaluate(seed=cfg.seed + 10**6)
    if log.last_step < run.step:  # not when a finished run is resumed to be evaluated again
        log.write(run.step, time.time() - start, final)
    return final


# Every option's admissible values, checked before anything runs: a value outside is refused in one line.
POSITIVE_OPTIONS = ("batch_size", "cost_updates", "backbone_updates", "eval_every", "eval_episodes", "eval_workers",
                    "log_every", "checkpoint_every", "policy_delay", "hidden", "steps", "threads")  # >= 1
OPTION_RANGES = {  # float options: (admissible, in words); NaN and inf are refused everywhere
    "cost_limit": (lambda v: v >= 0, ">= 0"),
    "gamma": (lambda v: 0 < v < 1, "in (0, 1)"),  # c_max / (1 - gamma) and V_max need gamma < 1
    "lr": (lambda v: v > 0, "> 0"),
    "tau": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "alpha": (lambda v: v >= 0, ">= 0"),
    "policy_noise": (lambda v: v >= 0, ">= 0"),
    "noise_clip": (lambda v: v >= 0, ">= 0"),
    "expectile": (lambda v: 0 < v < 1, "in (0, 1)"),
    "beta": (lambda v: v >= 0, ">= 0"),
    "max_exp_advantage": (lambda v: v > 0, "> 0"),
}
RENAMED_OPTIONS = {"policy_updates": "backbone_updates"}  # config keys of runs saved by earlier versions


def option_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the options, in one line; None if every value is admissible."""
    for name in POSITIVE_OPTIONS:
        if getattr(args, name) is not None and getattr(args, name) < 1:
            return f"--{name.replace('_', '-')} must be >= 1"
    for name, (admissible, words) in OPTION_RANGES.items():
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and admissible(value)):
            return f"--{name.replace('_', '-')} must be {words}, got {value}"
    try:
        device = torch.device(args.device)
    except RuntimeError:
        return f"--device {args.device!r} is not a device torch knows (cpu, cuda, cuda:N)"
    if device.type == "cuda" and not torch.cuda.is_available():
        return "--device cuda asked for, but torch sees no CUDA device"
    return None


def parse_args(argv: list[str] | None = None, learners: dict[str, LearnerFactory] = LEARNERS,
               description: str = "CARL (Constraint-aware Reward Relabeling) on TD3-BC or IQL for offline safe RL.",
               unused: tuple[str, ...] = ()) -> argparse.Namespace:
    """The options; those of Config's fields in `unused` (which the learners ignore) are left out of --help and
    refused when given a value other than their default."""
    p = OneLineErrorParser(description=description, formatter_class=DefaultsFormatter)
    if len(learners) > 1:
        p.add_argument("--method", choices=list(learners), default=next(iter(learners)), help="which learner")
    add_dataclass_options(p, Config, hidden=unused, tasks=", ".join(TASKS))
    p.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR from its checkpoint with its saved settings (--steps may "
                        "extend it; --device and --threads are this command's)")
    p.add_argument("--eval-only", action="store_true",
                   help="evaluate --checkpoint and exit; with the cost critic's estimate at the first states of "
                        "--dataset FILE, else of the run's own file (custom data: the estimate alone)")
    p.add_argument("--checkpoint", metavar="PATH", help="checkpoint for --eval-only")
    p.add_argument("--video", metavar="GIF", help="with --eval-only: also save the first evaluation episode as an "
                                                  "animated GIF (Bullet tasks render on the CPU, about 0.2 s a frame)")
    args = p.parse_args(argv)
    try:
        if args.task != CUSTOM:
            args.task = resolve_task(args.task)  # DSRL's names become the short one (config.json keeps that)
    except ValueError as err:
        p.error(f"{err}, or {CUSTOM} for your own data in DSRL's layout")
    for name in unused:
        if getattr(args, name) != p.get_default(name):
            p.error(f"--{name.replace('_', '-')} is carl.py's; {', '.join(learners)} do not read it")
    if error := option_error(args):
        p.error(error)
    if args.task == CUSTOM and not args.resume and (args.dataset is None or args.cost_limit is None):
        p.error(f"--task {CUSTOM} needs --dataset FILE (your data in DSRL's layout) and --cost-limit KAPPA")
    if args.eval_only and not args.checkpoint:
        p.error("--eval-only needs --checkpoint PATH")
    if args.video and not args.eval_only:
        p.error("--video needs --eval-only --checkpoint PATH")
    if args.video and not Path(args.video).resolve().parent.is_dir():
        p.error(f"--video {args.video}: no such folder to write it in")
    return args


def config_from_args(args: argparse.Namespace, learner: str) -> Config:
    names = {f.name for f in dataclasses.fields(Config)}
    return Config(**{k: v for k, v in vars(args).items() if k in names}, learner=learner)


def load_checkpoint(path: Path) -> dict:
    """The checkpoint, its config's keys renamed to today's names."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)  # load_state_dict moves tensors later
    except Exception as err:
        fail(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})")
    state["config"] = {RENAMED_OPTIONS.get(key, key): value for key, value in state["config"].items()}
    return state


def checkpoint_dims(state: dict) -> tuple[int, int]:
    """The observation and action sizes the run's networks were built for."""
    if "dims" in state:
        return tuple(state["dims"])
    task = get_task(state["config"]["task"])  # checkpoints from before 2026-12-20, all of DSRL tasks
    return task.obs_dim, task.act_dim


def policy_from_checkpoint(state: dict, device: str) -> EnvPolicy:
    cfg = Config(**state["config"])
    actor = BACKBONES[cfg.backbone].actor_class(*checkpoint_dims(state), cfg.hidden).to(device)
    try:
        actor.load_state_dict(state["actor"])
    except RuntimeError:  # osrl_baselines.py's runs keep OSRL's own networks, which need the run's data to rebuild
        raise ValueError(f"it holds a {cfg.learner} policy, not one of carl.py's or baselines.py's actors; an OSRL "
                         f"run's scores are in its eval.json and progress.csv") from None
    action_range = state.get("action_range")  # (low, high) of custom data's actions, else None
    return make_policy(actor, state["obs_mean"], state["obs_std"], torch.device(device),
                       None if action_range is None else ActionRange(*action_range))


def cost_critic_from_checkpoint(state: dict, device: str) -> CostCritic | None:
    """The run's cost critic Q_c, rebuilt to be evaluated; None for a learner without one (BC-Safe, --no-cost,
    OSRL's)."""
    cfg, saved = Config(**state["config"]), state["learner"].get("cost_critic")
    if saved is None:
        return None
    cost_critic = CostCritic(*checkpoint_dims(state), cfg, torch.device(device), q_max=math.inf)  # no FQE step here
    cost_critic.net.load_state_dict(saved)
    return cost_critic


def load_policy(checkpoint: str | Path, device: str = "cpu") -> EnvPolicy:
    """A run's trained policy, to act with outside this file: `policy(obs)` is the deterministic action (numpy)
    for one raw observation of the task's env (normalized inside, as in training).

        policy = carl.load_policy("runs/CarRun/carl_seed10/checkpoint.pt")
        action = policy(obs)
    """
    try:
        return policy_from_checkpoint(load_checkpoint(Path(checkpoint)), device)
    except ValueError as err:
        raise ValueError(f"{checkpoint}: {err}") from None


def data_estimate(state: dict, cfg: Config, policy: EnvPolicy, cost_critic: CostCritic | None, path: str | None,
                  task: Task | None) -> dict:
    """offline_cost_estimate at the first states of the file at `path` (the run's own or --dataset's; task None:
    custom data, checked against the policy's sizes); {} without a cost critic or a file."""
    if cost_critic is None or path is None:
        return {}
    try:
        data = load_dataset(path, task)
    except DataError as err:
        fail(str(err))
    obs_dim = checkpoint_dims(state)[0]
    if data["observations"].shape[1] != obs_dim:
        fail(f"{path}: observations of {data['observations'].shape[1]} dimensions, and the policy's are {obs_dim}")
    first_obs = policy.normalize(data["observations"][episode_starts(data)])
    if task is not None:
        horizon = task.max_steps
    else:  # the training file's T, kept in checkpoints since 2026-12-23; before, this file's
        horizon = state["max_steps"] if "max_steps" in state else get_task(CUSTOM, data).max_steps
    return offline_cost_estimate(cost_critic, policy.actor, first_obs, relabel_budget(cfg, horizon))


def eval_only(args: argparse.Namespace) -> None:
    state = load_checkpoint(Path(args.checkpoint))
    cfg = Config(**(state["config"] | {"device": args.device, "eval_episodes": args.eval_episodes,
                                       "eval_workers": args.eval_workers}))
    task = None if cfg.task == CUSTOM else get_task(cfg.task)
    if task is None and args.video:
        fail(f"--video: a run on {CUSTOM} data has no env to play an episode in")
    if task is not None and env_missing(task):
        fail(env_missing(task))
    try:
        policy = policy_from_checkpoint(state, args.device)
    except ValueError as err:
        fail(f"{args.checkpoint}: {err}")
    cost_critic = cost_critic_from_checkpoint(state, args.device)  # for the Monte-Carlo check of FQE, as in training
    own_file = cfg.dataset if cfg.dataset and Path(cfg.dataset).is_file() else None  # not there on another machine
    result = data_estimate(state, cfg, policy, cost_critic, args.dataset or own_file, task)  # from the data
    if task is None:
        if not result:
            fail(f"{args.checkpoint}: a run on {CUSTOM} data has no env to be evaluated on, and its estimate needs "
                 f"a cost critic and a data file (--dataset FILE)")
    else:
        cost_limit = task.cost_limit if cfg.cost_limit is None else cfg.cost_limit
        cost_q = EnvCostQ(cost_critic.net, policy.normalize) if cost_critic is not None else None
        result |= evaluate(policy, task, cost_limit, cfg.eval_episodes, seed=cfg.seed + 10**6, cost_q=cost_q,
                           gamma=cfg.gamma, workers=cfg.eval_workers)
    print(json.dumps(result))
    if args.video:
        try:
            episode_return, episode_cost = record_episode(policy, task, cfg.seed + 10**6, Path(args.video))
        except Exception as err:  # e.g. MuJoCo without an OpenGL it can use
            fail(f"--video: {task.env_id} could not be rendered ({type(err).__name__}: {err}); Safety-Gymnasium "
                 f"needs MUJOCO_GL=egl or osmesa with that library installed")
        print(f"{args.video}: the first evaluation episode, return {episode_return:.1f}, cost {episode_cost:.1f}",
              file=sys.stderr)
    print(summary_line(cfg, result))


def default_out(cfg: Config) -> Path:
    """runs/<task>/<learner>_seed<seed>; on a backbone other than TD3-BC the learner is named <learner>-<backbone>."""
    learner = cfg.learner if cfg.backbone == "td3bc" else f"{cfg.learner}-{cfg.backbone}"
    return Path("runs") / cfg.task / f"{learner}_seed{cfg.seed}"


def refuse_resume_on_other_data(out: Path, path: Path, sha256: str) -> None:
    """A resumed run must go on with the file it started on: the same path can hold another build (a new machine
    rebuilds the dataset, and builds differ between CPUs)."""
    started_on = started_on_other_file(out, sha256)
    if started_on:
        fail(f"{out} started on a file of sha256 {started_on}..., and {path} is {sha256}...: resuming would train "
             f"on two datasets; put the run's own file there or start a new run")


def main(argv: list[str] | None = None, learners: dict[str, LearnerFactory] = LEARNERS,
         description: str | None = None, unused: tuple[str, ...] = ()) -> None:
    """The command line. baselines.py calls it with its own learners (then --method picks one)."""
    args = parse_args(argv, learners, *([description] if description else []), unused=unused)
    if note := reproducible.warning():
        print(f"note: {note}", file=sys.stderr)
    if args.eval_only:
        try:
            return eval_only(args)
        except KeyboardInterrupt:
            print("\ninterrupted; the evaluation did not finish and wrote nothing", file=sys.stderr)
            raise SystemExit(130)
    if args.resume:
        out = Path(args.resume)
        if not (out / "checkpoint.pt").is_file():
            fail(f"{out}: no checkpoint.pt to resume from")
        state = load_checkpoint(out / "checkpoint.pt")
        if args.steps is not None and args.steps < state["step"]:
            fail(f"--steps {args.steps} is below the {state['step']} updates {out} has done; --resume may extend a "
                 f"run, not shorten it")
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
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1  # Linux
        if cfg.threads > cores:
            print(f"warning: --threads {cfg.threads} on {cores} CPU cores: torch's threads then wait on each other "
                  f"and a run crawls; one thread per core, all runs together", file=sys.stderr)
    task = None if cfg.task == CUSTOM else get_task(cfg.task)  # custom data defines its task (build_run)
    if task is not None and env_missing(task):  # before any data is built or loaded: training evaluates on the env
        fail(env_missing(task))
    try:
        path = Path(cfg.dataset) if cfg.dataset else find_dataset(cfg.task)  # may build it (collect.py)
        data = load_dataset(path, task)
    except DataError as err:
        fail(str(err))
    sha256 = file_sha256(path)[:12]
    if state is not None:
        refuse_resume_on_other_data(out, path, sha256)
    out.mkdir(parents=True, exist_ok=True)
    cfg.dataset = str(path)
    try:
        run = build_run(cfg, data, learners)
    except ValueError as err:
        fail(str(err))
    write_json(dataclasses.asdict(cfg) | {"dataset_sha256": sha256, "machine": reproducible.describe()},
               out / "config.json")
    if state is not None:
        run.restore(state)
    print(f"{cfg.task}: {run.buffer.size} transitions from {path}; kappa {cfg.cost_limit}, {cfg.learner}: "
          f"{run.learner.description}; writing to {out}", file=sys.stderr)
    if run.action_range is not None:
        print(f"actions outside [-1, 1]: each dimension's range in the data, from {run.action_range.low} to "
              f"{run.action_range.high}, is mapped onto [-1, 1] to train, and the policy's actions back "
              f"(carl.load_policy acts in the data's units)", file=sys.stderr)
    result = train(run, out)
    write_json(result | {"task": cfg.task, "seed": cfg.seed, "steps": run.step, "cost_limit": cfg.cost_limit},
               out / "eval.json")
    plot_progress(out / "progress.csv", out / "training.png", f"{cfg.task} seed {cfg.seed}, {cfg.learner}: "
                  f"{run.learner.description}", cfg.cost_limit, getattr(run.learner, "budget", None))
    print(summary_line(cfg, result))


if __name__ == "__main__":
    main()
