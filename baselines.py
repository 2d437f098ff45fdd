"""Baselines that CARL is compared with, on carl.py's data, training loop, evaluation and outputs.

    python baselines.py --method bc-safe --task CarRun      # behaviour cloning on episodes with cost <= kappa
    python baselines.py --method lagrangian --task CarRun   # TD3-BC with a Lagrange multiplier on Q_c

Every other option is carl.py's, but those of CARL's relabel and of IQL, which neither baseline reads, are refused
(CARL_ONLY_OPTIONS). Plain TD3-BC that ignores cost is `python carl.py --no-cost`.
Resume a baseline run with `python baselines.py --resume DIR`.
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import torch
import torch.nn.functional as F

import carl
import carl_run
from offline_world import filter_episodes, update_lagrange

LAGRANGE_LR = 0.01  # step size of the multiplier's projected gradient ascent
LAGRANGE_MAX = 100.0


# ---------------------------------------------------------------------------------------------- BC-Safe
class BehaviourCloning:
    """BC-Safe: regress the actor onto the dataset's actions (the data is filtered to safe episodes first)."""

    description = "behaviour cloning"

    def __init__(self, obs_dim: int, act_dim: int, cfg: carl.Config, device: torch.device):
        self.actor = carl.Actor(obs_dim, act_dim, cfg.hidden).to(device)
        self.optim = carl.make_adam(self.actor, cfg.lr)

    def update(self, sample) -> dict[str, torch.Tensor]:
        batch = sample()
        loss = F.mse_loss(self.actor(batch["obs"]), batch["actions"])
        carl.gradient_step(self.optim, loss)
        return {"actor_loss": loss.detach()}

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.optim.load_state_dict(state["optim"])


def check_backbone(cfg: carl.Config) -> None:
    """The baselines bring their own networks (BC's actor, TD3-BC's): carl.py's --backbone does not apply."""
    if cfg.backbone != "td3bc":
        raise ValueError(f"--backbone {cfg.backbone}: baselines.py's methods are built on TD3-BC's networks "
                         f"(--backbone is carl.py's)")


def make_bc_safe(cfg, task, data, device, generator):
    check_backbone(cfg)
    safe = filter_episodes(data, lambda episode_return, episode_cost: episode_cost <= cfg.cost_limit)
    if len(safe["rewards"]) == 0:
        raise ValueError(f"BC-Safe: no episode in the data has cost <= {cfg.cost_limit}")
    return BehaviourCloning(task.obs_dim, task.act_dim, cfg, device), safe


# ---------------------------------------------------------------------------------------------- Lagrangian
class CostPenalizedTD3BC(carl.TD3BC):
    """TD3-BC whose actor maximizes Q_r - lambda Q_c; lambda rises while Q_c(s, pi(s)) exceeds its budget."""

    def __init__(self, *args, cost_critic: carl.CostCritic, budget: float, **kwargs):
        super().__init__(*args, **kwargs)
        self.cost_critic, self.budget = cost_critic, budget  # what Q_c(s, pi(s)) is held to (carl.relabel_budget)
        self.lagrange = 0.0

    def actor_objective(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q_r - lambda Q_c at the actor's actions; then lambda takes its projected gradient-ascent step."""
        cost_q = self.cost_critic.net(obs, actions, frozen=True)[0]
        objective = super().actor_objective(obs, actions) - self.lagrange * cost_q
        self.lagrange = update_lagrange(self.lagrange, float(cost_q.detach().mean()), self.budget,
                                        LAGRANGE_LR, LAGRANGE_MAX)
        return objective

    def state_dict(self) -> dict:
        return super().state_dict() | {"lagrange": self.lagrange}

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)  # leave the caller's checkpoint intact
        self.lagrange = state.pop("lagrange")
        super().load_state_dict(state)


class Lagrangian:
    """Per minibatch: CARL's FQE step on Q_c, then a step of the cost-penalized TD3-BC (rewards unchanged)."""

    extra_metrics = ("lagrange",)

    def __init__(self, backbone: CostPenalizedTD3BC, cost_critic: carl.CostCritic):
        self.backbone, self.cost_critic, self.actor = backbone, cost_critic, backbone.actor
        self.description = f"Lagrangian TD3-BC, Q_c budget {backbone.budget:.3f}"

    def update(self, sample) -> dict[str, torch.Tensor]:
        batch = sample()
        metrics = self.cost_critic.fqe_step(batch, self.backbone.act) | self.backbone.update(batch)
        cost_q = self.cost_critic(batch["obs"], batch["actions"])
        return metrics | {"lagrange": torch.tensor(self.backbone.lagrange), "cost_q": cost_q.mean(),
                          "relabeled": (cost_q > self.backbone.budget).float().mean()}

    def state_dict(self) -> dict:
        return {"backbone": self.backbone.state_dict()} | self.cost_critic.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.backbone.load_state_dict(state["backbone"])
        self.cost_critic.load_state_dict(state)


def make_lagrangian(cfg, task, data, device, generator):
    check_backbone(cfg)
    cost_critic = carl.CostCritic(task.obs_dim, task.act_dim, cfg, device, carl.cost_q_max(cfg, data["costs"]))
    backbone = CostPenalizedTD3BC(task.obs_dim, task.act_dim, cfg, device, generator, cost_critic=cost_critic,
                                  budget=carl.relabel_budget(cfg, task.max_steps))
    return Lagrangian(backbone, cost_critic), data


BASELINES = {"bc-safe": make_bc_safe, "lagrangian": make_lagrangian}
# carl.py's options that neither baseline reads: refused, and left out of --help
CARL_ONLY_OPTIONS = ("penalty", "cost_updates", "backbone_updates", "hard_filter", "no_cost", "backbone",
                     "expectile", "beta", "max_exp_advantage")


def main(argv: list[str] | None = None) -> None:
    carl_run.main(argv, learners=BASELINES, description=__doc__, unused=CARL_ONLY_OPTIONS)


if __name__ == "__main__":
    main()
