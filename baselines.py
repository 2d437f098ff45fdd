"""Baselines that CARL is compared with, on carl.py's data, training loop, evaluation and outputs.

    python baselines.py --method bc-safe --task CarRun      # behaviour cloning on episodes with cost <= kappa
    python baselines.py --method lagrangian --task CarRun   # TD3-BC with a Lagrange multiplier on Q_c

Every other option is carl.py's (see `python carl.py --help`). Plain TD3-BC that ignores cost is
`python carl.py --no-cost`. Resume a baseline run with `python baselines.py --resume DIR`.
"""
from __future__ import annotations

import sys

import numpy as np
import torch
import torch.nn.functional as F

import carl

LAGRANGE_LR = 0.01  # step size of the multiplier's projected gradient ascent
LAGRANGE_MAX = 100.0


def filter_episodes(data: dict[str, np.ndarray], keep) -> dict[str, np.ndarray]:
    """The transitions of the episodes whose (episode return, episode cost) satisfy keep(return, cost)."""
    rows = [np.arange(start, end) for start, end in carl.episode_bounds(data)
            if keep(float(data["rewards"][start:end].sum()), float(data["costs"][start:end].sum()))]
    index = np.concatenate(rows) if rows else np.zeros(0, dtype=int)
    return {key: value[index] for key, value in data.items()}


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
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        return {"actor_loss": loss.detach()}

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.optim.load_state_dict(state["optim"])


def make_bc_safe(cfg, task, kappa, data, device, generator):
    safe = filter_episodes(data, lambda episode_return, episode_cost: episode_cost <= kappa)
    if len(safe["rewards"]) == 0:
        raise ValueError(f"BC-Safe: no episode in the data has cost <= {kappa}")
    return BehaviourCloning(task.obs_dim, task.act_dim, cfg, device), safe


# ---------------------------------------------------------------------------------------------- Lagrangian
class CostPenalizedTD3BC(carl.TD3BC):
    """TD3-BC whose actor maximizes Q_r - lambda Q_c; lambda rises while Q_c(s, pi(s)) exceeds the threshold."""

    def __init__(self, *args, threshold: float, **kwargs):
        super().__init__(*args, **kwargs)
        self.threshold = threshold
        self.lagrange = torch.zeros((), device=self.last_actor_loss.device)
        self.cost_critic: carl.VectorizedCritic | None = None  # set by LagrangianTD3BC

    def actor_step(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        actions = self.actor(batch["obs"])
        q_reward = self.critic(batch["obs"], actions, first_only=True, frozen=True)[0]
        q_cost = self.cost_critic(batch["obs"], actions, frozen=True)[0]
        objective = q_reward - self.lagrange * q_cost
        scale = self.cfg.alpha / objective.abs().mean().detach()
        loss = -scale * objective.mean() + F.mse_loss(actions, batch["actions"])
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_optim.step()
        violation = q_cost.detach().mean() - self.threshold
        self.lagrange = (self.lagrange + LAGRANGE_LR * violation).clamp(0.0, LAGRANGE_MAX)
        return loss.detach()

    def state_dict(self) -> dict:
        return super().state_dict() | {"lagrange": self.lagrange}

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)  # leave the caller's checkpoint intact
        self.lagrange = state.pop("lagrange")
        super().load_state_dict(state)


class LagrangianTD3BC(carl.CARL):
    """CARL's FQE cost critic, used as a Lagrangian penalty in the actor loss instead of relabeling rewards."""

    extra_metrics = ("lagrange",)

    def __init__(self, backbone: CostPenalizedTD3BC, *args, **kwargs):
        super().__init__(backbone, *args, **kwargs)
        backbone.cost_critic = self.cost_critic
        self.description = f"Lagrangian TD3-BC, threshold {self.threshold:.3f}"

    def policy_step(self, batch, cost_q):
        return self.backbone.update(batch) | {"lagrange": self.backbone.lagrange,
                                               "relabeled": (cost_q > self.threshold).float().mean()}


def make_lagrangian(cfg, task, kappa, data, device, generator):
    threshold = carl.cost_threshold(cfg, kappa, task.max_steps)
    backbone = CostPenalizedTD3BC(task.obs_dim, task.act_dim, cfg, device, generator, threshold=threshold)
    return LagrangianTD3BC(backbone, task.obs_dim, task.act_dim, cfg, device, threshold, penalty=0.0), data


carl.LEARNERS |= {"bc-safe": make_bc_safe, "lagrangian": make_lagrangian}
METHODS = ("bc-safe", "lagrangian")


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    method = "bc-safe"
    if "--method" in argv:
        at = argv.index("--method")
        if at + 1 >= len(argv) or argv[at + 1] not in METHODS:
            carl.fail(f"--method must be one of: {', '.join(METHODS)} (see --help)")
        method = argv[at + 1]
        del argv[at:at + 2]
    elif "--resume" not in argv and any(a in ("-h", "--help") for a in argv):
        print(__doc__)
    carl.main(argv, learner=method)


if __name__ == "__main__":
    main()
