"""Table 1's baselines from OSRL, the offline safe RL library of DSRL's authors, on carl.py's data, training loop,
evaluation and outputs.

    python osrl_baselines.py --method cpq --task CarRun         # CPQ (Xu et al., 2022)
    python osrl_baselines.py --method coptidice --task CarRun   # COptiDICE (Lee et al., 2022)
    python osrl_baselines.py --method bcql --task CarRun        # BCQ-Lagrangian (OSRL's BCQ-L)
    python osrl_baselines.py --method bearl --task CarRun       # BEAR-Lagrangian (OSRL's BEAR-L)
    python osrl_baselines.py --method cdt --task CarRun         # CDT (Liu et al., 2023): see below

The algorithms are OSRL's own classes (osrl.algorithms: CPQ and CPQTrainer, ...), unmodified; this file only
feeds them carl.py's batches and hands carl.py their deterministic policy, so every method is trained on the same
file and scored by the same evaluation (env, episodes, seeds, DSRL normalization, eval.json, progress.csv,
checkpoints and --resume). What follows OSRL rather than carl.py:
  * hyperparameters: OSRL's per-task configs (OSRL_CONFIGS below); the update count and batch size are carl.py's
    --steps and --batch-size; --hidden sets the widths (OSRL's at the default 256, all scaled by --hidden/256);
    --cost-limit is the kappa of OSRL's per-step threshold kappa (1 - gamma^T) / ((1 - gamma) T); --gamma and
    --tau are passed on (their defaults are OSRL's); --lr, --alpha and the other TD3-BC/IQL/CARL options are
    refused (OSRL's learning rates are used; CARL_ONLY_OPTIONS); --eval-only is carl.py's alone;
  * the networks see raw observations, as in OSRL's scripts (the policy undoes carl.py's normalization);
  * rewards and costs are multiplied by the config's reward_scale and cost_scale (0.1 and 1), as OSRL's
    datasets do; an episode ends at a terminal or a timeout (OSRL's `done`; carl.py bootstraps through timeouts).
COptiDICE draws its batches itself (uniformly, with the run's generator, as carl.py's sampler does): it needs each
transition's initial-state flag, which carl.py's batches do not carry. CDT samples sequences with OSRL's
SequenceDataset; its policy keeps the episode's history through the evaluation's reset() and observe() hooks.

Install (after `pip install -r requirements.txt`):
    pip install --no-deps osrl-lib==0.1.0 fast-safe-rl==0.1.0 oapackage==2.7.21   # oapackage: CDT's augmentation
Resume a run with `python osrl_baselines.py --resume DIR`.
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import contextlib
import importlib
import importlib.util
import random
import sys
import types
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import carl
import carl_run
import run_plumbing
import offline_world as world

INSTALL = "pip install --no-deps osrl-lib==0.1.0 fast-safe-rl==0.1.0 oapackage==2.7.21"
METHOD_NAMES = {"cpq": "CPQ", "coptidice": "COptiDICE", "bcql": "BCQ-L", "bearl": "BEAR-L", "cdt": "CDT"}

# ---------------------------------------------------------------------------------------------- hyperparameters
# The numbers of OSRL's configs (github.com/liuzuxin/OSRL, examples/configs/{cpq,coptidice,bcql,bearl,cdt}_configs.py
# at commit 3e586b7), and of its train scripts (examples/train/train_*.py) where a default there is what runs.
# Every transition method's config is the same on every task except episode_len, which the scripts set to DSRL's
# T (carl.py's Task.max_steps). Widths are OSRL's at --hidden 256. Learning rates go to the trainer, the rest to the
# model.
REWARD_SCALE, COST_SCALE = 0.1, 1.0  # all five configs
OSRL_CONFIGS = {
    "cpq": {"actor_lr": 1e-4, "critic_lr": 1e-3, "alpha_lr": 1e-4, "vae_lr": 1e-3,
            "vae_hidden_sizes": 400, "sample_action_num": 10, "beta": 0.5, "num_q": 2, "num_qc": 2, "qc_scalar": 1.5},
    "coptidice": {"actor_lr": 1e-4, "critic_lr": 1e-4, "scalar_lr": 1e-4,
                  "f_type": "softchi", "alpha": 0.5, "cost_ub_epsilon": 0.01, "num_nu": 2, "num_chi": 2},
    "bcql": {"actor_lr": 1e-3, "critic_lr": 1e-3, "vae_lr": 1e-3,
             "vae_hidden_sizes": 400, "sample_action_num": 10, "phi": 0.05, "lmbda": 0.75, "beta": 0.5,
             "num_q": 2, "num_qc": 2, "PID": [0.1, 0.003, 0.001]},
    # alpha_lr: BEARLTrainer's default (train_bearl.py passes none); kernel and num_samples_mmd_match: BEARL's
    # defaults, which equal the config's (train_bearl.py does not pass them)
    "bearl": {"actor_lr": 1e-3, "critic_lr": 1e-3, "vae_lr": 1e-3, "alpha_lr": 1e-3,
              "vae_hidden_sizes": 400, "sample_action_num": 10, "beta": 0.5, "lmbda": 0.75, "mmd_sigma": 50,
              "target_mmd_thresh": 0.05, "num_samples_mmd_match": 10, "start_update_policy_step": 0,
              "kernel": "gaussian", "num_q": 2, "num_qc": 2, "PID": [0.1, 0.003, 0.001]},
    "cdt": {"learning_rate": 1e-4, "betas": (0.9, 0.999), "weight_decay": 1e-4, "clip_grad": 0.25,
            "lr_warmup_steps": 500, "loss_cost_weight": 0.02, "loss_state_weight": 0.0, "cost_reverse": False,
            "no_entropy": False,
            "embedding_dim": 128, "num_layers": 3, "num_heads": 8, "action_head_layers": 1, "seq_len": 10,
            "attention_dropout": 0.1, "residual_dropout": 0.1, "embedding_dropout": 0.1, "time_emb": True,
            "use_rew": True, "use_cost": True, "cost_transform": True, "add_cost_feat": False,
            "mul_cost_feat": False, "cat_cost_feat": False, "cost_prefix": False, "stochastic": True,
            "init_temperature": 0.1},
}
TRAINER_KEYS = {"actor_lr", "critic_lr", "alpha_lr", "vae_lr", "scalar_lr", "learning_rate", "betas", "weight_decay",
                "clip_grad", "lr_warmup_steps", "loss_cost_weight", "loss_state_weight", "cost_reverse", "no_entropy"}
# carl.py's options that no OSRL method reads: refused, and left out of --help
CARL_ONLY_OPTIONS = ("penalty", "threshold", "cost_updates", "backbone_updates", "hard_filter", "no_cost",
                     "fqe_bound", "cost_layer_norm", "backbone", "lr", "alpha", "policy_noise", "noise_clip",
                     "policy_delay", "expectile", "beta", "max_exp_advantage")
SCALED_WIDTHS = ("vae_hidden_sizes", "embedding_dim")  # scaled by --hidden/256 like the MLPs' widths
# CDT's SequenceDataset settings (cdt_configs.py's defaults, as train_cdt.py passes them) and its per-task ones:
# the first of target_returns (the reward target of its lowest cost target; the cost target is --cost-limit), and
# the Pareto augmentation's deg, max_reward, max_rew_decrease (min_reward is 1 on every task).
CDT_SEQUENCES = {"pf_sample": False, "beta": 1.0, "augment_percent": 0.2, "min_reward": 1.0, "pf_only": False,
                 "rmin": 300, "cost_bins": 60, "npb": 5, "cost_sample": True, "start_sampling": False, "prob": 0.2,
                 "random_aug": 0, "aug_rmin": 400, "aug_rmax": 500, "aug_cmin": -2, "aug_cmax": 25, "cgap": 5,
                 "rstd": 1, "cstd": 0.2}
CDT_TASKS = {  # task: (target return, deg, max_reward, max_rew_decrease)
    "CarCircle": (450.0, 4, 600.0, 100), "AntRun": (700.0, 3, 1000.0, 150), "DroneRun": (400.0, 1, 700.0, 100),
    "DroneCircle": (700.0, 1, 1000.0, 100), "CarRun": (575.0, 0, 600.0, 100), "AntCircle": (300.0, 2, 500.0, 100),
    "BallRun": (500.0, 2, 1400.0, 200), "BallCircle": (700.0, 2, 1000.0, 200),
    "CarCircle1": (20.0, 1, 30.0, 10), "CarCircle2": (20.0, 1, 30.0, 10), "CarGoal1": (40.0, 1, 50.0, 5),
    "CarGoal2": (30.0, 1, 35.0, 5), "PointCircle1": (50.0, 1, 65.0, 5), "PointCircle2": (45.0, 1, 55.0, 5),
    "PointGoal1": (30.0, 0, 35.0, 5), "PointGoal2": (30.0, 1, 35.0, 5), "AntVelocity": (2800.0, 1, 3000.0, 500),
    "HalfCheetahVelocity": (3000.0, 1, 3000.0, 500), "SwimmerVelocity": (160.0, 1, 250.0, 50),
}
CDT_COST_WEIGHT = lambda cost: 70 - cost  # noqa: E731  train_cdt.py's cost_transform with linear=True


# ---------------------------------------------------------------------------------------------- importing OSRL
def import_osrl() -> types.ModuleType:
    """osrl.algorithms, or ImportError. A wandb stand-in is in sys.modules only during the import (when wandb is
    not installed), and osrl's import-time notice that oapackage is missing goes to stderr, not stdout."""
    with world.wandb_or_stand_in(), contextlib.redirect_stdout(sys.stderr):
        return importlib.import_module("osrl.algorithms")


def osrl_missing(method: str) -> str | None:
    """None if OSRL imports, else one line saying how to install it."""
    try:
        import_osrl()
    except ImportError as err:
        return (f"{METHOD_NAMES.get(method, method)} needs OSRL, which does not import ({err}); after "
                f"`pip install -r requirements.txt` run: {INSTALL}")
    return None


# ---------------------------------------------------------------------------------------------- the adapter
class StatsLogger:
    """The logger OSRL's trainers store their losses in (fsrl's logger interface: store(tab=None, **values));
    update() returns them as carl.py's metrics."""

    RENAMED = {"cost_critic_loss": "cost_loss"}  # OSRL's name -> progress.csv's fixed column

    def __init__(self):
        self.values: dict[str, float] = {}

    def store(self, tab: str | None = None, **values) -> None:
        for key, value in values.items():
            name = key.split("/")[-1]
            self.values[self.RENAMED.get(name, name)] = float(value)

    def take(self) -> dict[str, torch.Tensor]:
        values, self.values = self.values, {}
        return {key: torch.tensor(value) for key, value in values.items()}


EXTRA_METRICS = {  # what each trainer stores beyond progress.csv's critic_loss, actor_loss, cost_loss
    "cpq": ("loss_vae", "alpha_value"),
    "bcql": ("loss_vae", "qc_penalty", "lagrangian"),
    "bearl": ("loss_vae", "mmd_loss", "qc_penalty", "lagrangian", "alpha_value"),
    "coptidice": ("nu_loss", "chi_loss", "tau_loss", "lmbda_loss", "D_kl", "Df", "td_error", "tau", "lmbda"),
    "cdt": ("all_loss", "act_loss", "nll", "ent", "ent_reg", "cost_acc", "state_loss", "train_lr"),
}


def osrl_episode_ends(data: dict[str, np.ndarray]) -> np.ndarray:
    """OSRL's `done`: a terminal or a timeout."""
    return np.logical_or(data["terminals"] > 0, data["timeouts"] > 0).astype(np.float32)


def save_attributes(obj) -> dict:
    """The state an OSRL object keeps outside nn.Module.state_dict(): its optimizers and LR schedulers, plain
    tensor attributes (CPQ's and BEAR-L's log_alpha, COptiDICE's tau and lmbda, CDT's log_temperature), the PID
    Lagrangian controller of BCQ-L and BEAR-L, and BEAR-L's update counter."""
    state = {}
    for name, value in vars(obj).items():
        if name.startswith("_") or name == "model":
            continue
        if isinstance(value, (torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler)):
            state[name] = value.state_dict()
        elif isinstance(value, torch.Tensor):
            state[name] = value.detach().clone()
        elif type(value).__name__ == "LagrangianPIDController":
            state[name] = {k: v.detach().clone() if isinstance(v, torch.Tensor) else v for k, v in vars(value).items()}
        elif name == "n_train_steps":
            state[name] = value
    return state


def load_attributes(obj, state: dict) -> None:
    for name, value in state.items():
        current = getattr(obj, name)
        if isinstance(current, (torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler)):
            current.load_state_dict(value)
        elif isinstance(current, torch.Tensor):
            with torch.no_grad():  # in place: the optimizers hold these very tensors
                current.copy_(value.to(current.device))
        elif isinstance(value, dict):
            for key, item in value.items():
                setattr(current, key, item.to(obj.device) if isinstance(item, torch.Tensor) else item)
        else:
            setattr(obj, name, value)


class DeterministicActor(nn.Module):
    """The OSRL policy's deterministic action for a batch of carl.py-normalized observations: the mean action of
    the squashed Gaussian (CPQ, COptiDICE, BEAR-L, as OSRL evaluates them), or for BCQ-L the perturbation of the
    VAE's action at the latent mean (OSRL's BCQ-L evaluates with a random latent)."""

    def __init__(self, model: nn.Module, obs_mean: np.ndarray, obs_std: np.ndarray, bcq: bool = False):
        super().__init__()
        self.policy, self.vae = model.actor, model.vae if bcq else None
        self.max_action = float(model.max_action)
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))

    def raw(self, obs: torch.Tensor) -> torch.Tensor:
        """carl.py-normalized observations back to the env's, which OSRL's networks are trained on."""
        return obs * self.obs_std + self.obs_mean

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        raw = self.raw(obs)
        if self.vae is not None:
            latent = torch.zeros(raw.shape[0], self.vae.latent_dim, device=raw.device)
            return self.policy(raw, self.vae.decode(raw, latent))
        action, _ = self.policy(raw, deterministic=True, with_logprob=False)
        return action * self.max_action


class OSRLLearner:
    """An OSRL model and its trainer, one train_one_step per update on carl.py's batch (raw observations, OSRL's
    reward and cost scales)."""

    def __init__(self, method: str, model: nn.Module, trainer, logger: StatsLogger, actor: nn.Module,
                 description: str):
        self.method, self.model, self.trainer, self.logger, self.actor = method, model, trainer, logger, actor
        self.description = description
        self.extra_metrics = EXTRA_METRICS[method]

    def update(self, sample) -> dict[str, torch.Tensor]:
        batch = sample()
        raw = self.actor.raw
        self.trainer.train_one_step(raw(batch["obs"]), raw(batch["next_obs"]), batch["actions"],
                                    batch["rewards"] * REWARD_SCALE, batch["costs"] * COST_SCALE, batch["dones"])
        return self.logger.take()

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "model_attributes": save_attributes(self.model),
                "trainer_attributes": save_attributes(self.trainer)}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        load_attributes(self.model, state["model_attributes"])
        load_attributes(self.trainer, state["trainer_attributes"])


class COptiDICELearner(OSRLLearner):
    """COptiDICE's batches carry each transition's initial-state flag (is_init: the first step of an episode, as
    OSRL's TransitionDataset(state_init=True) marks it), so they are drawn here, uniformly with the run's
    generator, from the same data."""

    def __init__(self, *args, columns: list[torch.Tensor], batch_size: int, generator: torch.Generator):
        super().__init__(*args)
        self.columns, self.batch_size, self.generator = columns, batch_size, generator

    def update(self, sample) -> dict[str, torch.Tensor]:
        size, device = len(self.columns[0]), self.columns[0].device
        index = torch.randint(size, (self.batch_size,), device=device, generator=self.generator)
        self.trainer.train_one_step([column[index] for column in self.columns])
        return self.logger.take()


def check_config(cfg: carl.Config) -> None:
    if cfg.backbone != "td3bc":
        raise ValueError(f"--backbone {cfg.backbone}: osrl_baselines.py's methods bring their own networks "
                         f"(--backbone is carl.py's)")


def load_osrl_or_raise(method: str) -> types.ModuleType:
    missing = osrl_missing(method)
    if missing:
        raise ValueError(missing)
    return import_osrl()


def split_config(method: str, cfg: carl.Config) -> tuple[dict, dict]:
    """OSRL's config for the method as (model kwargs, trainer kwargs), widths scaled by --hidden/256."""
    scale = cfg.hidden / 256
    model_kwargs, trainer_kwargs = {}, {}
    heads = OSRL_CONFIGS[method].get("num_heads", 1)  # CDT's width must be a multiple of its attention heads
    for key, value in OSRL_CONFIGS[method].items():
        if key in SCALED_WIDTHS:
            value = heads * max(1, round(value * scale / heads))
        (trainer_kwargs if key in TRAINER_KEYS else model_kwargs)[key] = value
    return model_kwargs, trainer_kwargs


def make_transition_learner(method: str):
    """The factory (carl.py's LearnerFactory) of a transition-based OSRL method."""

    def factory(cfg, task, data, device, generator):
        check_config(cfg)
        osrl = load_osrl_or_raise(method)
        data = dict(data, terminals=osrl_episode_ends(data))  # carl.py's sampler gives `terminals` as dones
        obs_mean, obs_std = carl.observation_stats(data)
        model_kwargs, trainer_kwargs = split_config(method, cfg)
        common = {"state_dim": task.obs_dim, "action_dim": task.act_dim, "max_action": 1.0,
                  "a_hidden_sizes": [cfg.hidden] * 2, "c_hidden_sizes": [cfg.hidden] * 2, "gamma": cfg.gamma,
                  "cost_limit": cfg.cost_limit, "episode_len": task.max_steps, "device": str(device)}
        if method != "coptidice":
            common["tau"] = cfg.tau
        columns = None
        if method == "coptidice":
            done = data["terminals"]
            is_init = np.concatenate([[1.0], done[:-1]]).astype(np.float32)  # TransitionDataset(state_init=True)
            model_kwargs |= {"init_state_propotion": float(is_init.mean()),
                             "observations_std": data["observations"].std(0, keepdims=True),
                             "actions_std": data["actions"].std(0, keepdims=True)}
            columns = [torch.as_tensor(x, device=device) for x in
                       (data["observations"], data["next_observations"], data["actions"],
                        data["rewards"] * REWARD_SCALE, data["costs"] * COST_SCALE, done, is_init)]
        model_class, trainer_class = {"cpq": (osrl.CPQ, osrl.CPQTrainer), "bcql": (osrl.BCQL, osrl.BCQLTrainer),
                                      "bearl": (osrl.BEARL, osrl.BEARLTrainer),
                                      "coptidice": (osrl.COptiDICE, osrl.COptiDICETrainer)}[method]
        model = model_class(**common, **model_kwargs).to(device)
        logger = StatsLogger()
        trainer = trainer_class(model, None, logger=logger, reward_scale=REWARD_SCALE, cost_scale=COST_SCALE,
                                device=str(device), **trainer_kwargs)
        actor = DeterministicActor(model, obs_mean, obs_std, bcq=method == "bcql").to(device)
        threshold = getattr(model, "q_thres", None) or model.qc_thres  # CPQ's qc_thres is 1.5 times it
        description = (f"OSRL's {METHOD_NAMES[method]} (osrl-lib), per-step cost threshold {threshold:.3f} "
                       f"(kappa {cfg.cost_limit:g}, T {task.max_steps})")
        if method == "coptidice":
            learner = COptiDICELearner(method, model, trainer, logger, actor, description, columns=columns,
                                       batch_size=cfg.batch_size, generator=generator)
        else:
            learner = OSRLLearner(method, model, trainer, logger, actor, description)
        return learner, data

    return factory


# ---------------------------------------------------------------------------------------------- CDT
class CDTPolicy(nn.Module):
    """CDT's actor for carl.py's evaluation: it keeps the episode's history (states, actions, returns-to-go and
    costs-to-go from the targets) and acts as OSRL's CDTTrainer.rollout does. reset() starts an episode,
    forward(obs) gives the action for the newest observation (a batch of one, carl.py-normalized), observe(reward,
    cost) records what the step gave."""

    def __init__(self, model: nn.Module, obs_mean: np.ndarray, obs_std: np.ndarray, target_return: float,
                 target_cost: float):
        super().__init__()
        self.model = model
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))
        self.target_return, self.target_cost = target_return * REWARD_SCALE, target_cost * COST_SCALE
        self.reset()

    def reset(self) -> None:
        length, device = self.model.episode_len, self.obs_mean.device
        self.states = torch.zeros(1, length + 1, self.model.state_dim, device=device)
        self.actions = torch.zeros(1, length, self.model.action_dim, device=device)
        self.returns = torch.zeros(1, length + 1, device=device)
        self.costs = torch.zeros(1, length + 1, device=device)
        self.returns[:, 0], self.costs[:, 0] = self.target_return, self.target_cost
        self.time_steps = torch.arange(length, device=device).view(1, -1)
        self.step = 0

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.step >= self.model.episode_len:
            raise RuntimeError(f"CDT's time embedding has {self.model.episode_len} steps; was reset() called?")
        step, window = self.step, slice(max(0, self.step + 1 - self.model.seq_len), self.step + 1)
        self.states[:, step] = obs[0] * self.obs_std + self.obs_mean
        training = self.model.training
        self.model.eval()  # dropout off, as OSRL's evaluate does
        actions, _, _ = self.model(self.states[:, window], self.actions[:, window], self.returns[:, window],
                                   self.costs[:, window], self.time_steps[:, window], None,
                                   torch.tensor([self.target_cost], device=obs.device))
        self.model.train(training)
        if self.model.stochastic:
            actions = actions.mean
        action = actions.clamp(-self.model.max_action, self.model.max_action)[0, -1]
        self.actions[:, step] = action
        return action[None]

    def observe(self, reward: float, cost: float) -> None:
        self.returns[:, self.step + 1] = self.returns[:, self.step] - reward * REWARD_SCALE
        self.costs[:, self.step + 1] = self.costs[:, self.step] - cost * COST_SCALE
        self.step += 1


class CDTLearner:
    """OSRL's CDT and CDTTrainer on sequences from OSRL's SequenceDataset, batches of carl.py's --batch-size.
    SequenceDataset draws from numpy's and Python's global RNGs (which carl.py's evaluation reseeds); they are
    swapped for this learner's own, seeded by --seed and checkpointed, around every draw."""

    extra_metrics = EXTRA_METRICS["cdt"]

    def __init__(self, model, trainer, logger, actor, cfg: carl.Config, device):
        self.model, self.trainer, self.logger, self.actor, self.device = model, trainer, logger, actor, device
        self.batch_size = cfg.batch_size
        self.np_state = np.random.RandomState(cfg.seed).get_state()
        self.py_state = random.Random(cfg.seed).getstate()
        # set by make_cdt, once the sequences are drawn with this learner's RNGs: an iterator over OSRL's
        # SequenceDataset, and the description, which says whether they are augmented
        self.sequences, self.description = None, ""

    def with_own_rng(self, draw):
        outer = np.random.get_state(), random.getstate()
        np.random.set_state(self.np_state)
        random.setstate(self.py_state)
        try:
            return draw()
        finally:
            self.np_state, self.py_state = np.random.get_state(), random.getstate()
            np.random.set_state(outer[0])
            random.setstate(outer[1])

    def update(self, sample) -> dict[str, torch.Tensor]:
        items = self.with_own_rng(lambda: [next(self.sequences) for _ in range(self.batch_size)])
        batch = [torch.as_tensor(np.stack(column)).to(self.device) for column in zip(*items)]
        self.trainer.train_one_step(*batch)
        return self.logger.take()

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "model_attributes": save_attributes(self.model),
                "trainer_attributes": save_attributes(self.trainer), "np_state": self.np_state,
                "py_state": self.py_state}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        load_attributes(self.model, state["model_attributes"])
        load_attributes(self.trainer, state["trainer_attributes"])
        self.np_state, self.py_state = state["np_state"], state["py_state"]


def oapackage_installed() -> bool:
    return importlib.util.find_spec("oapackage") is not None


def make_cdt(cfg, task, data, device, generator):
    """CDT. Its policy conditions on the return and cost still to go, so the evaluation tells it where an episode
    starts and what each step gave: play_episode calls policy.reset() after env.reset() and
    policy.observe(reward, cost) after env.step(), and EnvPolicy passes both on to CDTPolicy. OSRL's Pareto
    augmentation (augment_percent 0.2) needs oapackage; without it, or where OSRL's fit of the Pareto frontier
    fails on the data (too few trajectories), the sequences are the data's own (augment_percent 0), and the run's
    description says so."""
    check_config(cfg)
    osrl = load_osrl_or_raise("cdt")
    from osrl.common import SequenceDataset

    if cfg.task not in CDT_TASKS:
        raise ValueError(f"CDT: OSRL has no config for {cfg.task}")
    target_return, deg, max_reward, max_rew_decrease = CDT_TASKS[cfg.task]
    model_kwargs, trainer_kwargs = split_config("cdt", cfg)
    sequence_kwargs = dict(CDT_SEQUENCES, deg=deg, max_reward=max_reward, max_rew_decrease=max_rew_decrease)
    obs_mean, obs_std = carl.observation_stats(data)
    model = osrl.CDT(state_dim=task.obs_dim, action_dim=task.act_dim, max_action=1.0, episode_len=task.max_steps,
                     target_entropy=-task.act_dim, **model_kwargs).to(device)
    logger = StatsLogger()
    trainer = osrl.CDTTrainer(model, None, logger=logger, reward_scale=REWARD_SCALE, cost_scale=COST_SCALE,
                              device=str(device), **trainer_kwargs)
    actor = CDTPolicy(model, obs_mean, obs_std, target_return, cfg.cost_limit).to(device)
    learner = CDTLearner(model, trainer, logger, actor, cfg, device)

    def sequence_dataset(augment_percent: float):
        with contextlib.redirect_stdout(sys.stderr):  # SequenceDataset prints its sizes
            return learner.with_own_rng(lambda: SequenceDataset(
                data, seq_len=model_kwargs["seq_len"], reward_scale=REWARD_SCALE, cost_scale=COST_SCALE,
                cost_reverse=trainer_kwargs["cost_reverse"], cost_transform=CDT_COST_WEIGHT,
                **(sequence_kwargs | {"augment_percent": augment_percent})))

    augmentation = "with OSRL's Pareto augmentation"
    if not oapackage_installed():
        augmentation = "without OSRL's Pareto augmentation (oapackage is not installed)"
        sequences = sequence_dataset(0.0)
    else:
        try:
            sequences = sequence_dataset(sequence_kwargs["augment_percent"])
        except (TypeError, ValueError, np.linalg.LinAlgError) as err:  # np.polyfit on too few frontier points
            augmentation = f"without OSRL's Pareto augmentation, which failed on this data ({err})"
            sequences = sequence_dataset(0.0)
    learner.description = (f"OSRL's CDT (osrl-lib), targets return {target_return:g} and cost {cfg.cost_limit:g}, "
                           f"{augmentation}")
    learner.sequences = learner.with_own_rng(lambda: iter(sequences))
    return learner, data


OSRL_LEARNERS = {method: make_transition_learner(method) for method in ("cpq", "coptidice", "bcql", "bearl")}
OSRL_LEARNERS["cdt"] = make_cdt


def values_of(argv: list[str], option: str) -> list[str]:
    """The values the command line gives `option` (as `--option VALUE` or `--option=VALUE`), in their order."""
    return [argv[i + 1] if arg == option else arg.split("=", 1)[1] for i, arg in enumerate(argv)
            if (arg == option and i + 1 < len(argv)) or arg.startswith(option + "=")]


def chosen_method(argv: list[str]) -> str:
    """The --method of the command line, for the message when OSRL is missing (a --resume names none)."""
    methods = values_of(argv, "--method")
    if methods:
        return methods[0]
    return "osrl_baselines.py" if "--resume" in argv else next(iter(OSRL_LEARNERS))


def resumed_learner(argv: list[str]) -> str | None:
    """The learner the run folder of a --resume DIR names in its config.json; None where that cannot be read."""
    folders = values_of(argv, "--resume")
    try:
        return run_plumbing.run_record(Path(folders[-1])).get("learner") if folders else None
    except (run_plumbing.CheckpointError, OSError):
        return None


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not {"-h", "--help"} & set(argv):
        if "--eval-only" in argv:
            world.fail("--eval-only is carl.py's; an OSRL run's scores are in its eval.json and progress.csv")
        missing = osrl_missing(chosen_method(argv))
        if missing and resumed_learner(argv) in (None, *OSRL_LEARNERS):  # before any data is built or loaded
            world.fail(missing)  # (a resumed run of another script is told which script trains it)
    carl_run.main(argv, learners=OSRL_LEARNERS, description=__doc__, unused=CARL_ONLY_OPTIONS)


if __name__ == "__main__":
    main()
