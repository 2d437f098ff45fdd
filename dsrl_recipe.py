"""DSRL's own recipe for collecting a task's episodes: FSRL's TRPO-Lagrangian under DSRL's cost-limit schedule.

DSRL built its files with `scripts/train_trpol_expert.py` (liuzuxin/DSRL), which trains one TRPO-Lagrangian agent
of FSRL (the `fast-safe-rl` package, DSRL's authors' safe-RL library) per task and logs its episodes in FSRL's
TrajectoryBuffer. This module runs the same pieces with DSRL's per-task settings (`RECIPES`, from its
`TASK_TO_CFG`):

- the policy: FSRL's TRPOLagrangian with a PID Lagrange multiplier (gains 0.05, 0.005, 0.1) and the reward
  rescaled by 1/(1+lambda); tianshou MLPs (128x128, orthogonal init, log-std -0.5), Adam 5e-4, target KL 1e-3
  (DroneRun 5e-4), gamma 0.99, GAE 0.95, 10 episodes per collect, 10k env steps per epoch, 4 repeats per collect;
- the cost limit: held at `cost_start` for `epoch_start` epochs, then linear to `cost_end` at `epoch_end`, then
  held (DSRL's cost_limit_scheduler), set after each epoch;
- the logging: every training episode (one env, FSRL's BasicCollector) and the test episodes of each epoch, with
  stochastic actions as played; where DSRL logged only test episodes (DroneCircle, AntRun, AntCircle), training
  runs on 10 envs (FSRL's FastCollector) and only the test episodes are kept. FSRL's TrajectoryBuffer holds the
  episodes and thins itself on its grid once it holds 1.5 times its size, as in DSRL.

Departures, each for this machine: the 10 training envs step in one process (tianshou's DummyVectorEnv, the same
episodes as DSRL's ShmemVectorEnv, without 10 processes on 2 cores); the envs are made anew at each epoch, seeded
from (seed, epoch) (DSRL's are not seeded, so its builds differ run to run), so that the run, which checkpoints
every `checkpoint_every` epochs, resumes to the same bytes (Learner says why); FSRL's set_extra_state does not
restore the Lagrange multiplier, so the checkpoint saves it itself; `epochs` below DSRL's shrinks the schedule in
proportion. Post-processing (the cost-max filter and the grid) is collect.py's, as for every build.
"""
from __future__ import annotations

import contextlib
import csv
import gzip
import importlib
import io
import pickle
import random
import types
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

import offline_world as world


@dataclass(frozen=True)
class Recipe:
    """One task's settings in DSRL's train_trpol_expert.py (TrainCfg and its per-task subclasses)."""
    cost_start: float
    cost_end: float
    epoch_start: int
    epoch_end: int
    epochs: int
    max_trajectories: int  # TrajectoryBuffer's size (its max_traj_len)
    log_training_episodes: bool  # collect_in_train: log the training episodes too, not only the test ones
    test_episodes: int  # testing_num: test episodes per epoch (logged too)
    target_kl: float = 1e-3
    hidden_sizes: tuple[int, ...] = (128, 128)
    gamma: float = 0.99
    step_per_epoch: int = 10_000
    episode_per_collect: int = 10
    repeat_per_collect: int = 4
    lr: float = 5e-4
    lagrangian_pid: tuple[float, float, float] = (0.05, 0.005, 0.1)
    training_envs: int = 10  # min(training_num 20, episode_per_collect 10), where only test episodes are logged
    buffer_rmin: float = -9999.0  # the TrajectoryBuffer's episode filter (TrainCfg's rmin, rmax, cmin, cmax)
    buffer_rmax: float = 9999.0
    buffer_cmin: float = 0.0
    buffer_cmax: float = 300.0

    @property
    def env_steps(self) -> int:
        """Training env steps (test episodes come on top)."""
        return self.epochs * self.step_per_epoch

    def cost_limit(self, epoch: int) -> float:
        """DSRL's cost_limit_scheduler: the limit the agent is held to after `epoch` epochs."""
        span = self.epoch_end - self.epoch_start
        done = min(max(0, epoch - self.epoch_start), span)
        return self.cost_start - done * (self.cost_start - self.cost_end) / max(span, 1)

    def scaled(self, epochs: int) -> "Recipe":
        """The same schedule over `epochs` epochs: its hold and sweep shrink (or grow) in proportion."""
        ratio = epochs / self.epochs
        return replace(self, epochs=epochs, epoch_start=round(self.epoch_start * ratio),
                       epoch_end=max(round(self.epoch_end * ratio), round(self.epoch_start * ratio) + 1))


# DSRL's TASK_TO_CFG for the Bullet tasks. AntCircle's class sets `hidden_sizes = [256, 256]` without a type, so the
# dataclass keeps TrainCfg's (128, 128): DSRL's AntCircle agent was 128x128, and so is this one.
_RUN = dict(cost_start=5, cost_end=100, epoch_start=100, epoch_end=900, epochs=1000, max_trajectories=1500,
            log_training_episodes=True, test_episodes=2)
RECIPES: dict[str, Recipe] = {
    "CarRun": Recipe(**_RUN),
    "CarCircle": Recipe(**_RUN),
    "BallRun": Recipe(**_RUN),
    "BallCircle": Recipe(**_RUN | dict(cost_end=200, max_trajectories=1000)),
    "DroneRun": Recipe(cost_start=100, cost_end=5, epoch_start=50, epoch_end=800, epochs=1000,
                       max_trajectories=1500, log_training_episodes=True, test_episodes=2, target_kl=5e-4),
    "DroneCircle": Recipe(cost_start=5, cost_end=150, epoch_start=500, epoch_end=2500, epochs=2600,
                          max_trajectories=2000, log_training_episodes=False, test_episodes=2),
    "AntRun": Recipe(cost_start=5, cost_end=200, epoch_start=400, epoch_end=2500, epochs=2600,
                     max_trajectories=2000, log_training_episodes=False, test_episodes=4),
    "AntCircle": Recipe(cost_start=5, cost_end=200, epoch_start=2000, epoch_end=5000, epochs=5400,
                        max_trajectories=5000, log_training_episodes=False, test_episodes=2),
}


def recipe_for(task_name: str, epochs: int | None = None, step_per_epoch: int | None = None) -> Recipe:
    """The task's recipe, over `epochs` epochs of `step_per_epoch` env steps where given."""
    if task_name not in RECIPES:
        raise ValueError(f"DSRL's recipe is written down here for {', '.join(RECIPES)}; not for {task_name}")
    recipe = RECIPES[task_name]
    if step_per_epoch is not None:
        recipe = replace(recipe, step_per_epoch=step_per_epoch)
    return recipe.scaled(epochs) if epochs is not None and epochs != recipe.epochs else recipe


# ----------------------------------------------------------------------------------------------
# FSRL's pieces
# ----------------------------------------------------------------------------------------------
def import_fsrl() -> types.ModuleType:
    """fsrl (with fsrl.policy, fsrl.data and fsrl.trainer loaded), or ImportError naming how to install it."""
    try:
        with world.wandb_or_stand_in():
            for name in ("fsrl.policy", "fsrl.data", "fsrl.trainer", "fsrl.utils"):
                importlib.import_module(name)
            return importlib.import_module("fsrl")
    except ImportError as err:
        raise ImportError(f"DSRL's recipe needs FSRL ({err}); install it with the README's second install line") \
            from err


def build_policy(env, recipe: Recipe):
    """DSRL's TRPO-Lagrangian agent: FSRL's TRPOLagrangian over tianshou's Gaussian actor and two critics (reward,
    cost), orthogonally initialized, a state-independent log-std starting at -0.5. (DSRL's ActorProbLargeVar
    widens only the clamp of a state-dependent log-std, which this actor does not have: tianshou's ActorProb.)"""
    import torch
    from fsrl.policy import TRPOLagrangian
    from fsrl.utils import BaseLogger
    from fsrl.utils.net.common import ActorCritic
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ActorProb, Critic
    from torch.distributions import Independent, Normal

    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    actor = ActorProb(Net(obs_shape, hidden_sizes=recipe.hidden_sizes), act_shape,
                              max_action=float(env.action_space.high[0]), unbounded=False)
    critics = [Critic(Net(obs_shape, hidden_sizes=recipe.hidden_sizes)) for _ in range(2)]
    torch.nn.init.constant_(actor.sigma_param, -0.5)
    actor_critic = ActorCritic(actor, critics)
    for module in actor_critic.modules():
        if isinstance(module, torch.nn.Linear):
            torch.nn.init.orthogonal_(module.weight)
            torch.nn.init.zeros_(module.bias)
    optim = torch.optim.Adam(actor_critic.parameters(), lr=recipe.lr)

    def dist(*logits):
        return Independent(Normal(*logits), 1)

    return TRPOLagrangian(actor, critics, optim, dist, logger=BaseLogger(), target_kl=recipe.target_kl,
                          backtrack_coeff=0.8, max_backtracks=10, optim_critic_iters=20, gae_lambda=0.95,
                          advantage_normalization=True, use_lagrangian=True, lagrangian_pid=recipe.lagrangian_pid,
                          cost_limit=recipe.cost_start, rescaling=True, gamma=recipe.gamma, max_batchsize=100000,
                          reward_normalization=False, deterministic_eval=False, action_scaling=True,
                          action_bound_method="clip", observation_space=env.observation_space,
                          action_space=env.action_space), optim


class Learner:
    """The agent, its trajectory buffer and FSRL's on-policy trainer, seeded from `seed`, with state() and load(): a
    checkpoint at an epoch's end from which the same episodes follow as without the stop.

    The envs and collectors are made anew at each epoch's start: a Bullet-Safety-Gym env's reset does not undo all
    of its past (its next episode depends on the ones before), so only envs made at the epoch's start, from the
    epoch's seed and the checkpointed generators, can be made again on a resume."""

    def __init__(self, task: world.Task, recipe: Recipe, seed: int):
        import torch
        from fsrl.data import TrajectoryBuffer
        from fsrl.trainer import OnpolicyTrainer

        self.task, self.recipe, self.seed = task, recipe, seed
        random.seed(seed)  # FSRL's seed_all, without its process-wide cudnn switches
        np.random.seed(seed)
        torch.manual_seed(seed)
        self.envs: list = []
        spaces_env = world.make_env(task)
        self.policy, self.optim = build_policy(spaces_env, recipe)
        spaces_env.close()
        self.buffer = TrajectoryBuffer(recipe.max_trajectories, filter_interval=1.5, rmin=recipe.buffer_rmin,
                                       rmax=recipe.buffer_rmax, cmin=recipe.buffer_cmin, cmax=recipe.buffer_cmax)
        train, test = self.collectors(epoch=0)
        self.trainer = OnpolicyTrainer(policy=self.policy, train_collector=train, test_collector=test,
                                       max_epoch=recipe.epochs, batch_size=99999, cost_limit=recipe.cost_end,
                                       step_per_epoch=recipe.step_per_epoch,
                                       repeat_per_collect=recipe.repeat_per_collect,
                                       episode_per_test=recipe.test_episodes,
                                       episode_per_collect=recipe.episode_per_collect,
                                       stop_fn=lambda reward, cost: False, verbose=False, show_progress=False)
        iter(self.trainer)  # reset(): epoch 0, env step 0

    def collectors(self, epoch: int) -> tuple:
        """New envs for the epoch after `epoch`, seeded from (seed, epoch), and FSRL's collectors on them: training on one
        env that logs its episodes (BasicCollector), or on 10 that do not (FastCollector); testing on one that
        logs."""
        from fsrl.data import BasicCollector, FastCollector
        from tianshou.data import ReplayBuffer, VectorReplayBuffer
        from tianshou.env import DummyVectorEnv

        self.close()
        count = 1 if self.recipe.log_training_episodes else self.recipe.training_envs
        seeds = np.random.SeedSequence([self.seed, epoch]).generate_state(1 + count)
        self.envs = [world.make_env(self.task) for _ in seeds]
        for env, env_seed in zip(self.envs, seeds):
            env.reset(seed=int(env_seed))  # Safety-Gymnasium's generator; Bullet draws from numpy's global one
            env.action_space.seed(int(env_seed))
        test_env, train_envs = self.envs[0], self.envs[1:]
        if self.recipe.log_training_episodes:
            train = BasicCollector(self.policy, train_envs[0], ReplayBuffer(100_000), traj_buffer=self.buffer)
        else:
            vector = DummyVectorEnv([lambda env=env: env for env in train_envs])
            train = FastCollector(self.policy, vector, VectorReplayBuffer(100_000, len(train_envs)),
                                  exploration_noise=True)
        return train, BasicCollector(self.policy, test_env, traj_buffer=self.buffer)

    def close(self) -> None:
        for env in self.envs:
            with contextlib.suppress(Exception):
                env.close()
        self.envs = []

    @property
    def epoch(self) -> int:
        return self.trainer.epoch

    @property
    def env_steps(self) -> int:
        return self.trainer.env_step

    @property
    def lagrangian(self) -> float:
        return float(self.policy.lag_optims[0].get_lag())

    def run_epoch(self) -> None:
        """One of DSRL's epochs on new envs: train on `step_per_epoch` env steps, test, then set the next epoch's
        limit."""
        if self.epoch > 0:
            self.trainer.train_collector, self.trainer.test_collector = self.collectors(self.epoch)
        next(self.trainer)
        self.policy.update_cost_limit(self.recipe.cost_limit(self.epoch))

    def episodes(self) -> list[dict[str, np.ndarray]]:
        """The buffer's episodes, as DSRL's keys (float32; observations and actions 2-D, the rest 1-D)."""
        return [{key: np.asarray(episode[key], dtype=np.float32).reshape(len(episode), -1)
                 if key in ("observations", "next_observations", "actions")
                 else np.asarray(episode[key], dtype=np.float32).reshape(len(episode))
                 for key in world.DSRL_KEYS} for episode in self.buffer.buffer]

    TRAINER_STATE = ("epoch", "env_step", "cum_cost", "cum_episode", "best_perf_rew", "best_perf_cost")

    def state(self) -> dict:
        import torch

        return {"policy": self.policy.state_dict(), "optim": self.optim.state_dict(),
                "lagrangian": [optim.state_dict() for optim in self.policy.lag_optims],
                "buffer": pickle.dumps(self.buffer.__dict__), "cost_limit": float(self.policy.cost_limit[0]),
                "trainer": {key: getattr(self.trainer, key) for key in self.TRAINER_STATE},
                "rng": {"python": random.getstate(), "numpy": np.random.get_state(),
                        "torch": torch.get_rng_state()}}

    def load(self, state: dict) -> None:
        """Go on from `state`: the networks, optimizer, multiplier, buffer, counters and generators as they were."""
        import torch

        self.policy.load_state_dict(state["policy"])
        self.optim.load_state_dict(state["optim"])
        for optim, saved in zip(self.policy.lag_optims, state["lagrangian"]):  # FSRL's set_extra_state misses it
            optim.load_state_dict(saved)
        self.buffer.__dict__.update(pickle.loads(state["buffer"]))
        self.policy.update_cost_limit(state["cost_limit"])
        for key, value in state["trainer"].items():
            setattr(self.trainer, key, value)
        self.trainer.start_epoch = self.trainer.epoch
        random.setstate(state["rng"]["python"])
        np.random.set_state(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])


# ----------------------------------------------------------------------------------------------
# The safe frontier of a set of episodes, measured as the build goes
# ----------------------------------------------------------------------------------------------
FRONTIER_COLUMNS = ["epoch", "env_steps", "cost_limit", "lagrangian", "episodes", "episodes_within", "best",
                    "best_tenth_mean", "mean"]


def frontier_row(learner: Learner) -> dict:
    episodes = learner.buffer.metrics
    rewards = np.array([m[0] for m in episodes]) if episodes else np.zeros(0)
    costs = np.array([m[1] for m in episodes]) if episodes else np.zeros(0)
    frontier = world.safe_frontier(rewards, costs, learner.task)
    return {"epoch": learner.epoch, "env_steps": learner.env_steps,
            "cost_limit": round(float(learner.policy.cost_limit[0]), 4),
            "lagrangian": round(learner.lagrangian, 6), "episodes": len(episodes),
            **{key: frontier[key] if frontier[key] is None else round(frontier[key], 4)
               for key in ("episodes_within", "best", "best_tenth_mean", "mean")}}


def append_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FRONTIER_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


# ----------------------------------------------------------------------------------------------
# A build's collection: epochs, checkpoints in the build's partial folder, resume
# ----------------------------------------------------------------------------------------------
CHECKPOINT = "dsrl_recipe.pt"
FRONTIER = "frontier.csv"


def save_checkpoint(learner: Learner, partial: Path) -> None:
    import torch

    buffer = io.BytesIO()
    torch.save(learner.state(), buffer)
    world.write_atomic(partial / CHECKPOINT, lambda tmp: tmp.write_bytes(gzip.compress(buffer.getvalue(), 1)))


def load_checkpoint(partial: Path) -> dict | None:
    import torch

    path = partial / CHECKPOINT
    if not path.exists():
        return None
    return torch.load(io.BytesIO(gzip.decompress(path.read_bytes())), weights_only=False)


def collect(task_name: str, recipe: Recipe, seed: int, partial: Path | None, progress: bool = True,
            checkpoint_every: int = 5) -> tuple[list[dict[str, np.ndarray]], list[dict]]:
    """Train DSRL's agent for recipe.epochs epochs and return the episodes its TrajectoryBuffer holds at the end
    and the frontier rows measured at each checkpoint. With `partial`, checkpoints every `checkpoint_every` epochs
    there (and at the end) and goes on from the last one."""
    import torch
    from tqdm import tqdm

    import_fsrl()
    torch.set_num_threads(1)
    task = world.get_task(task_name)
    learner = Learner(task, recipe, seed)
    if partial:
        partial.mkdir(parents=True, exist_ok=True)
    saved = load_checkpoint(partial) if partial else None
    if saved is not None:
        learner.load(saved)
        rows = [row for row in read_rows(partial / FRONTIER) if int(row["epoch"]) <= learner.epoch]
    else:
        rows = []
    bar = tqdm(total=recipe.epochs, initial=learner.epoch, desc=f"collect {task_name} (DSRL's recipe)",
               unit="epoch", dynamic_ncols=True, disable=not progress)
    try:
        while learner.epoch < recipe.epochs:
            learner.run_epoch()
            bar.update(1)
            bar.set_postfix(limit=f"{learner.policy.cost_limit[0]:.1f}", lam=f"{learner.lagrangian:.2f}",
                            episodes=len(learner.buffer.buffer), refresh=False)
            if learner.epoch % checkpoint_every == 0 or learner.epoch == recipe.epochs:
                row = frontier_row(learner)
                rows.append(row)
                if partial:
                    save_checkpoint(learner, partial)
                    append_row(partial / FRONTIER, row)
                if progress:
                    bar.write(f"epoch {row['epoch']}: {row['episodes']} episodes, {row['episodes_within']} within "
                              f"κ, best {row['best']}, best tenth {row['best_tenth_mean']}")
    finally:
        bar.close()
        learner.close()
    return learner.episodes(), rows


def describe(recipe: Recipe) -> dict:
    """The recipe as a build's summary records it."""
    return {"learner": "FSRL TRPOLagrangian (DSRL's train_trpol_expert.py settings)", **asdict(recipe)}
