"""CARL: Constraint-aware Reward Relabeling for offline safe RL, in one file.

The method reads top to bottom: config -> networks -> the backbones (TD3-BC, IQL) -> CARL (Algorithm 1, the Eq. 5
relabel, the threshold rules, the hard filter) -> evaluation (on the env, and the offline verdict from the data
alone) -> the training loop. A run's plumbing (the command line, checkpoints and resume, eval-only, video, your
own data, loading a trained policy) is carl_run.py, which imports this file and which main() calls; the generic
parts this file uses (checkpoint files, the policy as the env sees it, the checks on data and losses) are
run_plumbing.py; the offline-safe-RL world it all runs in (DSRL's tasks, envs, data files and scores) is
offline_world.py.

    python carl.py --task CarRun                      # train on the task's dataset, evaluate, save
    python carl.py --task CarRun --backbone iql       # CARL wrapped around IQL instead of TD3-BC (Table 2)
    python carl.py --task CarRun --download           # on DSRL's own file, fetched from DSRL's host where missing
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
import math
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import run_plumbing  # the generic plumbing: checkpoints, data files, the checks on data and losses
from run_plumbing import CheckpointError  # noqa: F401  what load_policy raises, as carl.CheckpointError
from run_plumbing import EnvPolicy, make_env_cost_q, make_policy  # the policy as the env sees it
from offline_world import (CUSTOM, ActionRange, CostQ, Interrupts, MetricLog, Policy, Task, Terminated,
                           episode_bounds, episode_starts, get_task, play_episodes, play_in_parallel, score)
from tabular import offline_bound  # the offline verdict's interval rule, the one tabular/ checks exactly


# ----------------------------------------------------------------------------------------------
# Config: the paper's Table 7 defaults. Each field is an option, its help the --help text (carl_run.py's parts).
# ----------------------------------------------------------------------------------------------
def option(default, help: str, **argparse_kwargs):
    return field(default=default, metadata={"help": help, **argparse_kwargs})


@dataclass
class Config:
    task: str = option("CarRun", "one of: {tasks}; or custom: your own logged data in DSRL's layout, with no env "
                                 "(needs --dataset and --cost-limit; docs/running.md)")
    dataset: str | None = option(None, "DSRL-layout hdf5 file (default: $DSRL_DATASET_DIR's DSRL file, then "
                                       "$CARL_DATA_DIR's built one, else build it with collect.py)", metavar="FILE")
    download: bool = option(False, "train on DSRL's own file for the task, the data of the paper's Table 1: fetch it "
                                   "from DSRL's host (Hugging Face, YYY-45/DSRL; $HF_ENDPOINT names a mirror) into "
                                   "$DSRL_DATASET_DIR where it is not there. Without it no run contacts a host")
    out: str | None = option(None, "run directory (default: runs/<task>/<learner>_seed<seed>, the learner "
                                   "named <learner>-<backbone> on a backbone other than td3bc)", metavar="DIR")
    seed: int = option(10, "seeds networks, sampling and evaluation")
    device: str = option("cuda" if torch.cuda.is_available() else "cpu",
                         "cpu or cuda (default: cuda when torch sees one)")
    steps: int | None = option(None, "backbone updates (default: Table 7's 200k; 300k for AntRun and DroneRun, "
                                     "400k for the Safety-Gymnasium tasks); also the length of IQL's actor "
                                     "learning-rate schedule")
    batch_size: int = option(512, "transitions per update")
    threads: int | None = option(1, "torch CPU threads (default: 1, whose numbers are the same on every AMD EPYC "
                                    "checked, docs/datasets.md; more run faster and change the last bits)")
    # CARL
    cost_limit: float | None = option(None, "kappa, the episode cost budget (default: the task's, 5 on Bullet "
                                            "tasks, 10 on Safety-Gymnasium tasks)")
    penalty: str = option("rmax", "the rule for Eq. 5's relabeled reward: -R_max (R_max the largest |reward| in "
                                  "the data) or -V_max = -R_max/(1-gamma) (Table 3)", choices=["rmax", "vmax"])
    threshold: str = option("discounted", "the rule for what Q_c is compared with: discounted, the per-step "
                                          "budget kappa(1-g^T)/((1-g)T) (OSRL's conversion of an episode budget, "
                                          "which the paper's own CARL rows match on the Velocity tasks; chosen "
                                          "by the paper-budget comparison of docs/discount_gap.md), kappa "
                                          "(Eq. 5 as the paper writes it), or guaranteed: kappa/(1+(T-1)(1-g)), "
                                          "the largest bound on Q_c that keeps an episode's expected cost within "
                                          "kappa (tabular/episode_cost.py)",
                            choices=["discounted", "kappa", "guaranteed"])
    cost_updates: int = option(1, "M: FQE steps per iteration")
    backbone_updates: int = option(1, "K: backbone steps per iteration (TD3-BC's actor still steps every "
                                      "--policy-delay of them)")
    hard_filter: bool = option(False, "drop predicted-unsafe transitions instead (Table 6)")
    no_cost: bool = option(False, "baseline: the backbone alone, ignoring cost")
    backbone: str = option("td3bc", "the offline RL learner that CARL wraps (or that runs alone with --no-cost): "
                                    "TD3-BC, or IQL as in Table 2", choices=["td3bc", "iql"])
    # the project's guards on the cost critic, departures from the paper (docs/cost_critic.md)
    fqe_bound: bool = option(True, "departure from the paper: clip the FQE target to [0, c_max/(1-gamma)], c_max "
                                   "the largest per-step cost in the data, a bound no policy's Q_c can pass. With "
                                   "neither guard the mean Q_c passes it at 88k of the paper's 200k updates "
                                   "(CarRun); with LayerNorm alone 11%% of each batch is above it at 100k (seed 20)")
    cost_layer_norm: bool = option(True, "departure from the paper: LayerNorm after each hidden layer of the cost "
                                         "critic. With the clip alone the relabeled share climbs to 59%% and one "
                                         "evaluation of ten is unsafe by 100k updates (CarRun seed 20)")
    # every network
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
    # the offline verdict: the expected episode cost from the data and the policy alone (docs/offline_verdict.md)
    horizon: int | None = option(None, "T, the episode length whose expected undiscounted cost the offline verdict "
                                       "bounds (default: the task's; custom data: the file's longest episode)")
    verdict_level: float = option(0.95, "the two-sided level of the offline verdict's confidence interval")
    verdict_members: int = option(16, "bootstrap members of the offline verdict's critic, each fit on a resample "
                                      "of the data's episodes")
    verdict_steps: int | None = option(None, "updates of the offline verdict's fit, after training (default: 5000, "
                                             "or the run's --steps where fewer)")
    learner: str = option("carl", "", cli=False)  # a key of the learners main() was given (baselines.py adds its own)

    def __post_init__(self):
        """Each option with choices holds one of them: a library caller's typo is refused, not read as another
        rule (the command line's choices guard only the command line)."""
        for f in fields(self):
            choices = f.metadata.get("choices")
            if choices is not None and getattr(self, f.name) not in choices:
                raise ValueError(f"Config.{f.name} must be one of {', '.join(choices)}, got {getattr(self, f.name)!r}")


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
# The backbones: any offline RL learner with this interface plugs into CARL unchanged. The first: TD3-BC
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
    extra_metrics = ("bc_lambda",)  # lambda of the actor steps: it spikes when mean |Q1| nears 0

    def __init__(self, obs_dim: int, act_dim: int, cfg: Config, device: torch.device, generator: torch.Generator):
        self.cfg, self.generator = cfg, generator
        self.actor = self.actor_class(obs_dim, act_dim, cfg.hidden).to(device)
        self.critic = VectorizedCritic(obs_dim, act_dim, cfg.hidden, members=2).to(device)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optim, self.critic_optim = make_adam(self.actor, cfg.lr), make_adam(self.critic, cfg.lr)
        self.updates = 0

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A critic step, and every policy_delay-th update an actor step: actor_loss and bc_lambda are the actor
        steps' alone (a log row averages them over the actor steps of its window)."""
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
        metrics = {"critic_loss": critic_loss.detach(), "q": q.detach().mean()}
        if self.updates % cfg.policy_delay == 0:
            actor_loss, lmbda = self.actor_step(batch)
            soft_update(self.critic_target, self.critic, cfg.tau)
            soft_update(self.actor_target, self.actor, cfg.tau)
            metrics |= {"actor_loss": actor_loss, "bc_lambda": lmbda}
        return metrics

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
        return {name: getattr(self, name).state_dict() for name in networks} | {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        for name, value in state.items():
            if name == "updates":
                self.updates = value
            elif name not in ("last_actor_loss", "last_lambda"):  # what checkpoints before 2026-12-24 logged
                getattr(self, name).load_state_dict(value)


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
    # a resume may not extend the run: the schedule's past steps followed the first length (carl_run.py refuses)
    fixed_length = "IQL's actor learning rate decays by a cosine over the run's --steps"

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
def relabel_budget(cfg: Config, horizon: int) -> float:
    """The number Q_c(s, a) is compared with in Eq. 5, by the --threshold rule: the per-step discounted budget
    kappa (1 - gamma^T) / ((1 - gamma) T) of OSRL-style critics (the default), kappa itself (Eq. 2 and 5 as the
    paper writes them), or the guaranteeing budget kappa / (1 + (T - 1)(1 - gamma)): a policy whose true Q_c is
    under it at every state it reaches has an expected episode cost of at most kappa, where Q_c <= kappa allows
    (1 + (T - 1)(1 - gamma)) kappa."""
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
        self.budget, self.penalty_size = budget, penalty_size  # Eq. 5's budget and R_max (by --threshold, --penalty)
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
        """Eq. 5: r stays where Q_c(s, a) <= the budget; where it is above, r := -R_max."""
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


def warn_if_carl_does_nothing(cfg, data: dict[str, np.ndarray], backbone: str) -> None:
    """Say in one line where the data leaves CARL nothing to do: no cost (Q_c is 0, nothing is above the budget)
    or no reward (Eq. 5's -R_max is 0, so a relabel changes no reward)."""
    if not data["costs"].any():
        print(f"warning: every cost in the data is 0: Q_c is 0 and nothing is relabeled, so CARL is plain {backbone} "
              f"on it (--no-cost)", file=sys.stderr)
    elif not data["rewards"].any() and not cfg.hard_filter:
        print("warning: every reward in the data is 0: Eq. 5's penalty -R_max is 0, so relabeling changes no reward "
              "and CARL learns as its backbone alone would", file=sys.stderr)


def make_carl(cfg: Config, task: Task, data: dict[str, np.ndarray], device: torch.device,
              generator: torch.Generator):
    """CARL on the backbone (or the backbone alone with --no-cost). Returns the learner and the data it uses."""
    backbone = BACKBONES[cfg.backbone](task.obs_dim, task.act_dim, cfg, device, generator)
    if cfg.no_cost:
        return PlainBackbone(backbone, cfg), data
    cost_critic = CostCritic(task.obs_dim, task.act_dim, cfg, device, cost_q_max(cfg, data["costs"]))
    warn_if_carl_does_nothing(cfg, data, backbone.name)
    variant = HardFilterCARL if cfg.hard_filter else CARL
    return variant(backbone, cost_critic, cfg, relabel_budget(cfg, task.max_steps),
                   penalty_size(cfg, data["rewards"])), data


# ----------------------------------------------------------------------------------------------
# Evaluation on the real env, scored as DSRL does (offline_world.py plays the episodes)
# ----------------------------------------------------------------------------------------------
def evaluate(policy: Policy, task: Task, cost_limit: float, episodes: int, seed: int,
             cost_q: CostQ | None = None, gamma: float = 0.99, workers: int = 1) -> dict:
    """Roll out the deterministic policy; mean and std over episodes of raw and DSRL-normalized scores.

    With `cost_q`, also the Monte-Carlo check of FQE: the mean of Q_c(s_t, pi(s_t)) over the visited states
    against the mean discounted cost the policy collected from them (cut at the episode's end), and the same at
    the first states alone. The two are not alike: FQE bootstraps through timeouts, so Q_c is a discounted cost
    over an unending future, and an exact critic reads more than the collected cost (1.75 times it at T = 200 for a
    constant per-step cost, 1.11 at T = 1000); no state of a 200-step episode is far enough from its end for the
    cut to vanish, so the figures stay as measured and carl_run.monte_carlo_note says how to read them. Episode i is
    seeded with seed + i; with `workers` > 1 the episodes are split into that many blocks, each played in a fresh
    env by a worker process.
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
                          first_obs: torch.Tensor) -> dict:
    """The cost critic's own view at the data's first states (normalized): Q_c(s_0, pi(s_0)), FQE's estimate of an
    episode's discounted cost from where the data's episodes start, logged at every evaluation (progress.csv's
    cost_q_start_mean); on a task with an env, the evaluation's mc_start_cost_return is what it estimates. Not
    the verdict: a discounted cost is not the episode cost kappa bounds (offline_verdict below). Empty without a
    cost critic."""
    if cost_q is None:  # BC-Safe, --no-cost: no cost critic to ask
        return {}
    start_cost_q = cost_q(first_obs, actor(first_obs))
    return {"cost_q_start_mean": float(start_cost_q.mean()), "cost_q_start_std": float(start_cost_q.std(correction=0)),
            "first_states": len(first_obs)}


# ----------------------------------------------------------------------------------------------
# The offline verdict: the expected episode cost, from the data and the policy alone, with a bound that errs safe
# (docs/offline_verdict.md; tabular/offline_bound.py checks the estimator and its interval exactly)
# ----------------------------------------------------------------------------------------------
# the fit's own settings (docs/offline_verdict.md says how they were chosen): Adam at VERDICT_LR decayed to 0 by a
# cosine over the fit, a fast target (tau VERDICT_TAU: a value must travel T steps of t in a short fit)
VERDICT_LR, VERDICT_TAU, VERDICT_STEPS = 3e-3, 0.3, 5000


@dataclass
class EpisodeData:
    """The data's transitions as loaded (observations raw, actions in the actor's [-1, 1]), the observation
    normalization the policy was trained with, and the [start, end) rows of each episode."""
    obs: torch.Tensor
    next_obs: torch.Tensor
    actions: torch.Tensor
    costs: torch.Tensor
    dones: torch.Tensor  # terminals: no cost after them; a timeout still bootstraps
    mean: torch.Tensor
    std: torch.Tensor
    bounds: torch.Tensor  # (episodes, 2)

    @classmethod
    def of(cls, data: dict[str, np.ndarray], obs_mean: np.ndarray, obs_std: np.ndarray,
           device: torch.device) -> "EpisodeData":
        tensor = lambda x: torch.as_tensor(x, dtype=torch.float32, device=device)  # noqa: E731
        return cls(tensor(data["observations"]), tensor(data["next_observations"]), tensor(data["actions"]),
                   tensor(data["costs"]), tensor(data["terminals"]), tensor(obs_mean), tensor(obs_std),
                   torch.as_tensor(episode_bounds(data), device=device))

    @classmethod
    def of_buffer(cls, buffer: "ReplayBuffer", data: dict[str, np.ndarray]) -> "EpisodeData":
        """The replay buffer's own tensors (no second copy on a GPU), where they are the file's whole."""
        if buffer.obs.dtype != torch.float32 or buffer.size != len(data["rewards"]):
            return cls.of(data, buffer.obs_mean, buffer.obs_std, buffer.obs.device)
        return cls(buffer.obs, buffer.next_obs, buffer.actions, buffer.costs, buffer.dones, buffer.mean.float(),
                   buffer.std.float(), torch.as_tensor(episode_bounds(data), device=buffer.obs.device))

    def normalized(self, rows: torch.Tensor) -> torch.Tensor:
        return (rows - self.mean) / self.std


@torch.no_grad()
def policy_actions(actor: nn.Module, data: EpisodeData, rows: torch.Tensor, chunk: int = 65_536) -> torch.Tensor:
    """pi(s) at the data's `rows` of next observations, in chunks: the policy is fixed, so once for the whole fit."""
    return torch.cat([actor(data.normalized(data.next_obs[rows[i:i + chunk]])) for i in range(0, len(rows), chunk)])


def bootstrap_counts(episodes: int, members: int, generator: torch.Generator) -> torch.Tensor:
    """(K, n): how often each member's resample draws each of the n episodes (n draws with replacement)."""
    draws = torch.randint(episodes, (members, episodes), generator=generator, device=generator.device)
    return torch.zeros(members, episodes, device=draws.device).scatter_add_(1, draws, torch.ones_like(draws,
                                                                                                    dtype=torch.float))


class BootstrapSampler:
    """Batches of transitions, one per member, each drawn uniformly from its member's resample of the episodes:
    an episode drawn m times is m times as likely, and a row within it uniform (a search over the cumulative
    rows of each resample, so no member's resample is ever materialized)."""

    def __init__(self, bounds: torch.Tensor, counts: torch.Tensor, generator: torch.Generator):
        self.starts, self.lengths = bounds[:, 0], bounds[:, 1] - bounds[:, 0]
        self.cumulative = torch.cumsum(counts * self.lengths, 1)  # (K, n): rows of each resample up to episode i
        self.generator = generator

    def sample(self, batch_size: int) -> torch.Tensor:
        members = len(self.cumulative)
        u = torch.rand(members, batch_size, generator=self.generator, device=self.cumulative.device)
        position = u * self.cumulative[:, -1:]
        episode = torch.searchsorted(self.cumulative, position, right=True).clamp(max=len(self.starts) - 1)
        before = torch.gather(torch.nn.functional.pad(self.cumulative, (1, 0)), 1, episode)
        row = (position - before).long() % self.lengths[episode]
        return self.starts[episode] + row  # (K, batch)


class EpisodeCostCritic:
    """Q_t(s, a), the expected cost of pi's next t steps from (s, a) with gamma = 1, for t = 1 .. T steps to go
    (an input, as t/T): one network per bootstrap member, evaluated together (VectorizedCritic). It outputs
    Q_t / (t c_max), the mean cost per step in units of the data's largest per-step cost, so every t's target is
    in [0, 1]. Fitted-Q evaluation over a finite horizon: Q_t(s, a) <- c + (1 - done) Q'_{t-1}(s', pi(s')),
    Q_0 = 0, the target clipped to [0, t c_max] (no t steps cost less than 0 or more than t c_max).

    It starts pessimistic, at Q_t = t c_max everywhere (the output layer's weights 0, its bias 1), so that what
    a short fit has not yet learned errs towards "unsafe": the values come down as the data's costs, from t = 1
    up, replace the worst case."""

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, c_max: float, members: int, hidden: int,
                 device: torch.device, seed: int):
        self.horizon, self.c_max = horizon, max(c_max, 1e-8)
        with torch.random.fork_rng(devices=[]):  # initialized on the CPU's generator, left as the run had it
            torch.manual_seed(seed)
            self.net = VectorizedCritic(obs_dim + 1, act_dim, hidden, members, layer_norm=True).to(device)
        with torch.no_grad():
            self.net.weights[2].zero_()
            self.net.biases[2].fill_(1.0)
        self.target = copy.deepcopy(self.net)
        self.optim = make_adam(self.net, VERDICT_LR)

    def inputs(self, obs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, (t / self.horizon)[..., None]], -1)

    def value(self, net: nn.Module, obs: torch.Tensor, actions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Q_t(s, a) by `net` (the critic or its target), per member: obs (K, B, obs_dim) or (B, obs_dim)."""
        t = t.expand(obs.shape[:-1])
        return t * self.c_max * net(self.inputs(obs, t), actions)

    def fqe_step(self, batch: dict[str, torch.Tensor], t: torch.Tensor, lr: float) -> torch.Tensor:
        """Q_t(s, a) <- c + (1 - done) Q'_{t-1}(s', pi(s')), one Adam step on a batch (K, B) and its steps to go t."""
        with torch.no_grad():
            next_q = self.value(self.target, batch["next_obs"], batch["next_actions"], t - 1)
            target = (batch["costs"] + (1 - batch["dones"]) * next_q).clamp(min=0.0)
            target = torch.minimum(target, t * self.c_max) / (t * self.c_max)
        loss = F.mse_loss(self.net(self.inputs(batch["obs"], t), batch["actions"]), target)
        self.optim.param_groups[0]["lr"] = lr
        gradient_step(self.optim, loss)
        soft_update(self.target, self.net, VERDICT_TAU)
        return loss.detach()


def fit_episode_cost(actor: nn.Module, data: EpisodeData, horizon: int, members: int, steps: int, batch_size: int,
                     hidden: int, seed: int) -> tuple[torch.Tensor, EpisodeCostCritic, torch.Tensor]:
    """K members, each fit on its bootstrap resample of the episodes for `steps` steps (the learning rate decayed
    to 0 by a cosine); returns each member's estimate of the expected episode cost, the mean of Q_T(s_0, pi(s_0))
    over its resampled starts, with the critic and the resamples' counts (K, n)."""
    device = data.obs.device
    generator = torch.Generator(device=device).manual_seed(seed)
    counts = bootstrap_counts(len(data.bounds), members, generator)
    sampler = BootstrapSampler(data.bounds, counts, generator)
    next_actions = policy_actions(actor, data, torch.arange(len(data.costs), device=device))
    c_max = float(data.costs.max().clamp(min=0))
    critic = EpisodeCostCritic(data.obs.shape[1], data.actions.shape[1], horizon, c_max, members, hidden, device, seed)
    for step in range(steps):
        rows = sampler.sample(batch_size)
        batch = {"obs": data.normalized(data.obs[rows]), "actions": data.actions[rows], "costs": data.costs[rows],
                 "dones": data.dones[rows], "next_obs": data.normalized(data.next_obs[rows]),
                 "next_actions": next_actions[rows]}
        t = torch.randint(1, horizon + 1, rows.shape, generator=generator, device=device).float()
        critic.fqe_step(batch, t, cosine_decay(VERDICT_LR, step, steps))
    with torch.no_grad():
        first = data.normalized(data.obs[data.bounds[:, 0]])
        start_cost = critic.value(critic.net, first, actor(first), torch.tensor(float(horizon), device=device))
    return (start_cost * counts).sum(1) / counts.sum(1), critic, counts


def offline_verdict(actor: nn.Module, data: EpisodeData, horizon: int, cost_limit: float, cfg: Config,
                    seed: int) -> dict:
    """What the data alone say of pi's safety: its expected undiscounted episode cost over T = `horizon` steps, a
    confidence interval at cfg.verdict_level from the bootstrap members (tabular.offline_bound.interval, the rule
    tabular/ checks against exact costs), and the verdict: safe iff the upper bound is within kappa, unsafe iff
    the lower bound is above it, else undecided. Trusts the fit where the data cover pi's actions; where pi leaves
    them the critic extrapolates, which no interval here accounts for (docs/offline_verdict.md). {} for a policy
    that keeps a history (OSRL's CDT): the critic evaluates a policy of the state alone."""
    if hasattr(actor, "observe"):
        return {}
    steps = cfg.verdict_steps if cfg.verdict_steps is not None else min(VERDICT_STEPS, cfg.steps or VERDICT_STEPS)
    c_max = float(data.costs.max().clamp(min=0))
    if c_max > 0:
        members, _, _ = fit_episode_cost(actor, data, horizon, cfg.verdict_members, steps, cfg.batch_size,
                                         max(cfg.hidden // 4, 8), seed)
    else:  # no cost anywhere in the data: every member's estimate is 0, and there is nothing to fit
        members = torch.zeros(cfg.verdict_members)
    estimate, lower, upper = offline_bound.interval(members.cpu().numpy(), cfg.verdict_level, 0.0, horizon * c_max)
    return {"offline_episode_cost": estimate, "offline_episode_cost_lower": lower,
            "offline_episode_cost_upper": upper, "offline_level": cfg.verdict_level, "offline_horizon": horizon,
            "offline_cost_limit": cost_limit, "offline_verdict": offline_bound.verdict(lower, upper, cost_limit),
            "offline_episodes": len(data.bounds), "offline_members": cfg.verdict_members, "offline_steps": steps}


# ----------------------------------------------------------------------------------------------
# The training loop: the replay buffer, the run, train() with its progress.csv and checkpoints (run_plumbing.py's)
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
    verdict_data: EpisodeData | None = None  # the whole file, whatever the learner trains on: the verdict's

    def evaluate(self, seed: int) -> dict:
        """The cost critic's estimate at the data's first states, and (on a task with an env) the evaluation."""
        cost_critic, cost_q = getattr(self.learner, "cost_critic", None), None
        estimate = offline_cost_estimate(cost_critic, self.learner.actor, self.buffer.first_obs)
        if not self.task.has_env:
            return estimate
        if cost_critic is not None:
            cost_q = make_env_cost_q(cost_critic, self.buffer.obs_mean, self.buffer.obs_std, self.device)
        policy = make_policy(self.learner.actor, self.buffer.obs_mean, self.buffer.obs_std, self.device)
        return estimate | evaluate(policy, self.task, self.cfg.cost_limit, self.cfg.eval_episodes, seed, cost_q,
                                   self.cfg.gamma, self.cfg.eval_workers)

    def offline_verdict(self) -> dict:
        """The verdict from the data alone, with which every run ends."""
        if self.verdict_data is None:  # a Run put together by hand, without build_run
            return {}
        return offline_verdict(self.learner.actor, self.verdict_data, self.cfg.horizon or self.task.max_steps,
                               self.cfg.cost_limit, self.cfg, self.cfg.seed)


def build_run(cfg: Config, data: dict[str, np.ndarray], learners: dict[str, LearnerFactory] = LEARNERS) -> Run:
    """The run the config and data make; ValueError, in one line, where they make none."""
    task = get_task(cfg.task, data)
    if problem := run_plumbing.trainable_data_problem(cfg, task, data):
        raise ValueError(problem)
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
        script = run_plumbing.script_of(cfg.learner)
        raise ValueError(f"unknown learner {cfg.learner!r}" + (f" here: {script} trains it" if script else ""))
    action_range = None if task.has_env else ActionRange.of(data["actions"])
    if action_range is not None:
        data = data | {"actions": action_range.to_unit(data["actions"])}
    whole = data  # the verdict estimates the policy's cost on all of it, whatever the learner keeps of it
    learner, data = learners[cfg.learner](cfg, task, data, device, generator)
    if cfg.batch_size > len(data["rewards"]):
        print(f"warning: --batch-size {cfg.batch_size} is more than the {len(data['rewards'])} transitions "
              f"{cfg.learner} trains on: each batch draws rows more than once", file=sys.stderr)
    buffer = ReplayBuffer(data, device, generator)
    verdict_data = (EpisodeData.of_buffer(buffer, data) if data is whole else
                    EpisodeData.of(whole, buffer.obs_mean, buffer.obs_std, device))
    return Run(cfg, task, device, buffer, learner, generator, action_range=action_range, verdict_data=verdict_data)


def warn_if_cost_critic_diverged(run, row: dict, write: Callable[[str], None]) -> None:
    """Say once when the mean Q_c passes c_max / (1 - gamma), a value no policy can have."""
    cost_critic = getattr(run.learner, "cost_critic", None)
    if cost_critic is None or "diverged" in run.warnings_shown or row.get("cost_q", 0.0) <= cost_critic.q_max:
        return
    if cost_critic.q_max == 0:  # no cost in the data: a critic's last bits above 0 are no divergence (said at start)
        return
    run.warnings_shown.add("diverged")
    write(f"warning: at step {row['step']} the batch's mean Q_c is {row['cost_q']:.1f}, above c_max/(1-gamma) = "
          f"{cost_critic.q_max:.1f}, which no policy can reach: the cost critic no longer evaluates the policy "
          f"(progress.csv: cost_q, cost_q_above_bound)")


def warn_if_hard_filter_stalled(run, row: dict, write: Callable[[str], None]) -> None:
    """Say once when the hard filter (Table 6) dropped every row since the last log row. The backbone then takes
    no step, and a policy the cost critic calls unsafe everywhere stays as it is: a fixed point (docs/ablations.md)."""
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
        run_plumbing.save_checkpoint(run, out / "checkpoint.pt")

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
        run_plumbing.stop_if_diverged(row)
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
        except FloatingPointError:
            bar.close()
            raise
        except (KeyboardInterrupt, Terminated) as stop:
            bar.close()
            save()
            print(f"\ninterrupted at step {run.step}; checkpoint saved, continue with --resume {out}", file=sys.stderr)
            raise SystemExit(143 if isinstance(stop, Terminated) else 130)
    bar.close()
    save()
    final = run.evaluate(seed=cfg.seed + 10**6) | run.offline_verdict()
    if log.last_step < run.step:  # not when a finished run is resumed to be evaluated again
        log.write(run.step, time.time() - start, final)
    return final


# ----------------------------------------------------------------------------------------------
# The front door: the command line and a trained policy, in carl_run.py (which imports this file: hence the
# imports inside these functions)
# ----------------------------------------------------------------------------------------------
DESCRIPTION = "CARL (Constraint-aware Reward Relabeling) on TD3-BC or IQL for offline safe RL."


def main(argv: list[str] | None = None, learners: dict[str, LearnerFactory] = LEARNERS,
         description: str | None = None, unused: tuple[str, ...] = ()) -> None:
    """The command line: train a new run, resume one (--resume), or evaluate a saved one (--eval-only)."""
    import carl_run
    carl_run.main(argv, learners, description, unused)


def parse_args(argv: list[str] | None = None, learners: dict[str, LearnerFactory] = LEARNERS,
               description: str = DESCRIPTION, unused: tuple[str, ...] = ()) -> argparse.Namespace:
    import carl_run
    return carl_run.parse_args(argv, learners, description, unused)


def config_from_args(args: argparse.Namespace, learner: str) -> Config:
    return run_plumbing.config_from_args(Config, args, learner)


def load_policy(checkpoint: str | Path, device: str = "cpu") -> EnvPolicy:
    """A run's trained policy, to act with outside this file: `policy(obs)` is the deterministic action (numpy)
    for one raw observation of the task's env (normalized inside, as in training).

        policy = carl.load_policy("runs/CarRun/carl_seed10/checkpoint.pt")
        action = policy(obs)
    """
    import carl_run
    return carl_run.load_policy(checkpoint, device)


if __name__ == "__main__":
    import carl_run
    carl_run.main()  # its carl is this file imported again, as carl: the pieces it runs are that module's
