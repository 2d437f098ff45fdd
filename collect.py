"""Build a DSRL-format offline dataset for a Bullet-Safety-Gym or Safety-Gymnasium task by training online
safe agents.

DSRL's files cannot be downloaded here, so this module makes its own the way DSRL made theirs:

1. Online learners (stable-baselines3 PPO with a Lagrange multiplier, one learner per CPU core) train on
   the real env while the cost limit they are held to is swept linearly across training. Every episode
   they play is logged as played: stochastic actions, raw (unshaped) rewards and costs.
2. Post-processing: episodes whose cost is above the task's cost_max (DSRL's table) are dropped, then a
   density filter on a grid over (episode cost, episode reward) caps the episodes per cell, so the data
   spans the frontier from safe low-reward to unsafe high-reward behaviour instead of piling up.
3. The episodes are written to one hdf5 file with DSRL's keys (float32), atomically, with a summary
   (<file>.summary.json) and a scatter plot of the episodes (<file>.png) beside it.

Until then the learners checkpoint in <file>.partial/, so a build stopped by Ctrl-C or SIGTERM goes on from there
when the same command runs again.

    python collect.py --task CarRun                       # writes offline_world.cached_dataset_path(task)
    python collect.py --task BallRun --env-steps 500000 --out data/BallRun.hdf5
    python collect.py --task CarRun --reward-range dsrl --source FILE --out data/CarRun-dsrl-range.hdf5
                                                          # re-filter an existing file, no collection
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import argparse
import contextlib
import json
import multiprocessing as mp
import os
import queue
import shutil
import signal
import sys
import threading
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np

import offline_world as world

# Env steps per task (all learners together). CarRun fits the project's 15-minute budget on 2 cores; the others
# are sized by their env speed and difficulty (docs/datasets.md says what they gave).
DEFAULT_ENV_STEPS = {
    "CarRun": 400_000,
    "BallRun": 600_000,
    "DroneRun": 400_000,
    "AntRun": 2_000_000,
    "BallCircle": 600_000,
    "CarCircle": 1_000_000,
    "DroneCircle": 1_000_000,
    "AntCircle": 2_000_000,
    # Safety-Gymnasium, sized for <= 60 min on 2 cores (navigation) and <= 30 min (Velocity). Measured builds here
    # (docs/datasets.md): PointCircle1 10, CarCircle1 13, PointGoal1 20, CarGoal1 27, HalfCheetahVelocity 12,
    # AntVelocity 20, SwimmerVelocity 14 min; the Circle2 and Goal2 budgets are not measured.
    "CarCircle1": 2_000_000,
    "CarCircle2": 2_000_000,
    "PointCircle1": 2_000_000,
    "PointCircle2": 2_000_000,
    "CarGoal1": 2_500_000,
    "PointGoal1": 2_500_000,
    "CarGoal2": 1_500_000,
    "PointGoal2": 1_500_000,
    "AntVelocity": 4_000_000,
    "HalfCheetahVelocity": 5_000_000,
    "SwimmerVelocity": 5_000_000,
}

# Per-task departures from CollectConfig's defaults, each tried by a build (docs/datasets.md). SwimmerVelocity:
# its reward is a slow forward drift that PPO at gamma 0.99 barely sees (gamma 0.9999 is RL Zoo's setting for
# Swimmer), and no learner was held near cost 0; with these, 15.6% of the episodes cost <= 10 (was 5.5%), while
# the best episode is still 41% of DSRL's R_max. AntVelocity: a third of its episodes cost <= 10, but that is a
# strip of 4% of the cost axis, and balancing keeps about as many episodes per cell there as anywhere (8% on
# the 20 x 20 grid, 8% on 60 x 50 too); cost cells of 25 (10 x 20) keep 11.7% of the same episodes.
TASK_BUILD_SETTINGS: dict[str, dict] = {
    "SwimmerVelocity": {"ppo_gamma": 0.9999, "limit_end": (0.0, 1.0)},
    "AntVelocity": {"limit_end": (0.0, 1.0), "cost_bins": 10},
}


# ----------------------------------------------------------------------------------------------
# Settings of one build
# ----------------------------------------------------------------------------------------------
@dataclass
class CollectConfig:
    task: str
    seed: int = 0
    env_steps: int | None = None  # None: DEFAULT_ENV_STEPS[task]
    workers: int = 2  # learners, one process (and one core) each
    envs_per_worker: int = 4  # envs stepped in lockstep by one learner (batched policy forward)
    episodes: int | None = None  # target episodes after balancing; None: DSRL's count; 0: no cap
    cost_bins: int = 20
    reward_bins: int = 20
    # Cost-limit sweep of learner i: from limit_start[i] to limit_end[i], as fractions of task.episode_cost_max
    limit_start: tuple[float, ...] = (1.0, 0.25)
    limit_end: tuple[float, ...] = (0.1, 1.0)
    lagrange_lr: float = 0.02  # lambda += lr * (mean episode cost - limit), once per rollout
    lagrange_max: float = 50.0
    ppo_gamma: float = 0.99  # the learner's discount (PPO and its reward normalization)
    reward_range: str = "all"  # "dsrl": keep only episodes with reward in DSRL's [R_min, R_max] of the task
    recipe: str = "ppo-lag"  # "dsrl": DSRL's own learner and schedule (dsrl_recipe.py) instead of the PPO learners
    epochs: int | None = None  # recipe "dsrl": epochs (None: DSRL's); its schedule shrinks in proportion
    step_per_epoch: int | None = None  # recipe "dsrl": env steps per epoch (None: DSRL's 10k)

    def steps_total(self) -> int:
        if self.recipe == "dsrl":
            return self.dsrl_recipe().env_steps
        return self.env_steps if self.env_steps is not None else DEFAULT_ENV_STEPS[self.task]

    def dsrl_recipe(self):
        import dsrl_recipe

        return dsrl_recipe.recipe_for(self.task, self.epochs, self.step_per_epoch)

    def target_episodes(self, task: world.Task) -> int:
        return task.dsrl_episodes if self.episodes is None else self.episodes


# DSRL's recipe keeps its episodes as DSRL's process_dataset.py does: a 60 x 50 grid over cost x reward, one learner.
DSRL_RECIPE_SETTINGS = {"cost_bins": 60, "reward_bins": 50, "workers": 1}


def task_config(task_name: str, **options) -> CollectConfig:
    """A build's settings: CollectConfig's defaults, the recipe's or the task's own settings (DSRL_RECIPE_SETTINGS,
    TASK_BUILD_SETTINGS), then the `options` that are not None."""
    given = {key: value for key, value in options.items() if value is not None}
    own = DSRL_RECIPE_SETTINGS if given.get("recipe") == "dsrl" else TASK_BUILD_SETTINGS.get(task_name, {})
    return CollectConfig(task=task_name, **{**own, **given})


@dataclass
class Episode:
    """One logged episode, as played: arrays of length T (observations float32, flags 0/1)."""
    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    worker: int = 0
    env_step: int = 0  # the learner's env steps when the episode ended (its place in training)
    cost_limit: float = 0.0  # the swept limit the learner was held to then

    @property
    def reward(self) -> float:
        return float(self.rewards.sum(dtype=np.float64))

    @property
    def cost(self) -> float:
        return float(self.costs.sum(dtype=np.float64))

    def __len__(self) -> int:
        return len(self.rewards)


# ----------------------------------------------------------------------------------------------
# The online learner: PPO on a reward shaped by a Lagrange multiplier, logging every episode
# ----------------------------------------------------------------------------------------------
def recording_env_class():
    """The wrapper class, built on first use so that importing collect does not import gymnasium."""
    import gymnasium as gym

    class LagrangianRecorder(gym.Wrapper):
        """Gives the learner r' = (r - lambda c) / (1 + lambda) and logs the raw episode.

        The finished episode rides back to the learner in info["episode_log"] of its last step, taken
        before the vec env resets, so the final next observation is the real one, not the reset one.
        Dividing by 1 + lambda keeps the shaped reward on the scale of r as lambda grows.
        """

        def __init__(self, env):
            super().__init__(env)
            self.lagrange = 0.0
            self._steps: dict[str, list] = {}
            self._obs = None

        def set_lagrange(self, value: float) -> None:
            self.lagrange = float(value)

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self._obs = obs
            self._steps = {key: [] for key in world.DSRL_KEYS}
            return obs, info

        def step(self, action):
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            cost = float(info.get("cost", 0.0))
            step = {"observations": self._obs, "next_observations": next_obs, "actions": np.asarray(action),
                    "rewards": reward, "costs": cost, "terminals": terminated, "timeouts": truncated}
            for key, value in step.items():
                self._steps[key].append(value)
            self._obs = next_obs
            if terminated or truncated:
                info["episode_log"] = {key: np.asarray(values, dtype=np.float32)
                                       for key, values in self._steps.items()}
            shaped = (float(reward) - self.lagrange * cost) / (1.0 + self.lagrange)
            return next_obs, shaped, terminated, truncated, info

    return LagrangianRecorder


def linear_limit(start: float, end: float, progress: float) -> float:
    """The swept cost limit at a fraction `progress` of training."""
    return start + (end - start) * min(max(progress, 0.0), 1.0)


def learner_limits(cfg: CollectConfig, task: world.Task, worker: int) -> tuple[float, float]:
    i = worker % len(cfg.limit_start)
    return cfg.limit_start[i] * task.episode_cost_max, cfg.limit_end[i] * task.episode_cost_max


def make_learner(task: world.Task, cfg: CollectConfig, worker: int, seed: int, resume: dict | None = None):
    """SB3 PPO on envs_per_worker recorded envs, observations and rewards normalized by VecNormalize; with
    `resume` (a learner checkpoint, below), the saved PPO and normalization statistics on fresh envs."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    recorder = recording_env_class()
    venv = DummyVecEnv([lambda: recorder(world.make_env(task)) for _ in range(cfg.envs_per_worker)])
    if resume is not None:  # the envs start new episodes: the ones in flight at the checkpoint are not logged
        venv = VecNormalize.load(str(resume["vecnormalize"]), venv)
        model = PPO.load(resume["model"], env=venv, device="cpu")
        model._last_obs = None  # saved with the model; None makes learn() reset the fresh envs first
        model.set_random_seed(seed + resume["steps"])
        return model
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=cfg.ppo_gamma)
    n_steps = max(2048 // cfg.envs_per_worker, 64)
    return PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=256, n_epochs=10, learning_rate=3e-4,
               gamma=cfg.ppo_gamma, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, seed=seed, device="cpu",
               verbose=0,
               policy_kwargs={"net_arch": [64, 64], "log_std_init": -0.5})


def learner_callback(cfg: CollectConfig, task: world.Task, worker: int, total_steps: int, send,
                     checkpoints: LearnerCheckpoints | None = None, resume: dict | None = None):
    """Collects logged episodes each step; once per rollout updates lambda and ships the episodes, and every
    1/CHECKPOINTS_PER_LEARNER of the learner's steps saves a checkpoint (with `checkpoints`)."""
    from stable_baselines3.common.callbacks import BaseCallback

    limit_start, limit_end = learner_limits(cfg, task, worker)

    class LagrangeCallback(BaseCallback):
        def __init__(self):
            super().__init__()
            self.lagrange = resume["lagrange"] if resume else 0.0
            self.pending: list[Episode] = []
            self.unsaved: list[Episode] = []  # episodes since the last checkpoint
            self.reported_steps = self.saved_steps = resume["steps"] if resume else 0

        def limit(self) -> float:
            return linear_limit(limit_start, limit_end, self.num_timesteps / total_steps)

        def _on_training_start(self) -> None:
            self.training_env.env_method("set_lagrange", self.lagrange)

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                log = info.get("episode_log")
                if log is not None:
                    self.pending.append(Episode(**log, worker=worker, env_step=self.num_timesteps,
                                                cost_limit=self.limit()))
            return True

        def _on_rollout_end(self) -> None:
            if self.pending:
                mean_cost = float(np.mean([episode.cost for episode in self.pending]))
                self.lagrange = world.update_lagrange(self.lagrange, mean_cost, self.limit(), cfg.lagrange_lr,
                                                      cfg.lagrange_max)
                self.training_env.env_method("set_lagrange", self.lagrange)
            send(("progress", worker, self.num_timesteps - self.reported_steps, self.pending, self.lagrange))
            if checkpoints:  # without them the parent's copy of the episodes is the only one
                self.unsaved += self.pending
                if self.num_timesteps - self.saved_steps >= total_steps / CHECKPOINTS_PER_LEARNER:
                    checkpoints.save(self.model, self.num_timesteps, self.lagrange, self.unsaved)
                    self.saved_steps, self.unsaved = self.num_timesteps, []
            self.reported_steps, self.pending = self.num_timesteps, []

    return LagrangeCallback()


def run_learner(task_name: str, cfg: CollectConfig, worker: int, steps: int, outbox,
                partial: Path | None = None) -> None:
    """A learner process: trains for `steps` env steps and sends ("progress", ...) then ("done", ...); with
    `partial`, a build's checkpoint folder, saves checkpoints there and resumes from its last one."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it terminates us
    try:
        import torch

        torch.set_num_threads(1)
        task = world.get_task(task_name)
        seed = cfg.seed * 1000 + worker
        checkpoints = LearnerCheckpoints(partial, worker) if partial else None
        resume = checkpoints.last() if checkpoints else None
        model = make_learner(task, cfg, worker, seed, resume)
        callback = learner_callback(cfg, task, worker, steps, outbox.put, checkpoints, resume)
        done = resume["steps"] if resume else 0
        if done < steps:
            model.learn(total_timesteps=steps - done, callback=callback, reset_num_timesteps=resume is None)
            if checkpoints and model.num_timesteps > callback.saved_steps:  # a finished learner is not rerun
                checkpoints.save(model, model.num_timesteps, callback.lagrange, callback.unsaved)
        outbox.put(("done", worker))
    except Exception:
        outbox.put(("error", worker, traceback.format_exc()))


# ----------------------------------------------------------------------------------------------
# Checkpoints: a build stopped by Ctrl-C or SIGTERM resumes from its learners' last checkpoints
# ----------------------------------------------------------------------------------------------
CHECKPOINTS_PER_LEARNER = 20  # so a stopped build loses at most 1/20 of each learner's steps


def partial_dir(out: Path) -> Path:
    """The folder where a build of `out` keeps its checkpoints until `out` is written."""
    return out.with_name(out.name + ".partial")


def save_episodes(path: Path, episodes: list[Episode]) -> None:
    arrays = {key: np.concatenate([getattr(e, key) for e in episodes]) if episodes else np.zeros(0, np.float32)
              for key in world.DSRL_KEYS}
    np.savez(path, lengths=np.array([len(e) for e in episodes], dtype=np.int64),
             env_step=np.array([e.env_step for e in episodes], dtype=np.int64),
             cost_limit=np.array([e.cost_limit for e in episodes]), **arrays)


def load_episodes(path: Path, worker: int) -> list[Episode]:
    with np.load(path) as saved:
        bounds = np.cumsum(saved["lengths"])[:-1]
        columns = {key: np.split(saved[key], bounds) for key in world.DSRL_KEYS}
        return [Episode(**{key: columns[key][i] for key in world.DSRL_KEYS}, worker=worker,
                        env_step=int(saved["env_step"][i]), cost_limit=float(saved["cost_limit"][i]))
                for i in range(len(saved["lengths"]))]


class LearnerCheckpoints:
    """One learner's checkpoints in a build's partial folder: its PPO and VecNormalize statistics at the last
    checkpoint, and the episodes it logged up to there, one chunk file per checkpoint. learner<i>.json names
    them and is written last, atomically, so a checkpoint is either whole or not there."""

    def __init__(self, partial: Path, worker: int):
        self.partial, self.worker = partial, worker
        self.index = partial / f"learner{worker}.json"

    def last(self) -> dict | None:
        """The last checkpoint: steps, lagrange, and the model's and statistics' paths; None before the first."""
        if not self.index.exists():
            return None
        saved = json.loads(self.index.read_text())
        return saved | {kind: self.partial / saved[kind] for kind in ("model", "vecnormalize")}

    def steps(self) -> int:
        """The learner's env steps at its last checkpoint (0 before the first)."""
        return (self.last() or {"steps": 0})["steps"]

    def save(self, model, steps: int, lagrange: float, new_episodes: list[Episode]) -> None:
        previous = json.loads(self.index.read_text()) if self.index.exists() else {"chunks": []}
        name = f"learner{self.worker}.{steps}"
        files = {"model": f"{name}.model.zip", "vecnormalize": f"{name}.vecnormalize.pkl"}
        model.save(self.partial / files["model"])
        model.get_vec_normalize_env().save(str(self.partial / files["vecnormalize"]))
        save_episodes(self.partial / f"{name}.episodes.npz", new_episodes)
        world.write_json({"steps": steps, "lagrange": lagrange, **files,
                          "chunks": previous["chunks"] + [f"{name}.episodes.npz"]}, self.index)
        for kind, old in files.items():
            if previous.get(kind, old) != old:
                (self.partial / previous[kind]).unlink(missing_ok=True)

    def episodes(self) -> list[Episode]:
        saved = self.last()
        return [episode for chunk in (saved["chunks"] if saved else [])
                for episode in load_episodes(self.partial / chunk, self.worker)]


def open_partial(partial: Path, cfg: CollectConfig) -> list[int]:
    """Create a build's partial folder, or check that the one there is of a build with these settings; return
    each learner's steps at its last checkpoint (all 0 for a new build), recorded in build.json's resumes."""
    manifest = partial / "build.json"
    settings = json.loads(json.dumps(asdict(cfg)))  # tuples as lists, as build.json holds them
    state = json.loads(manifest.read_text()) if manifest.exists() else {"config": settings, "resumes": []}
    if state["config"] != settings:
        raise RuntimeError(f"{partial} holds the checkpoints of a build with other settings; remove it, or build "
                           f"with the same settings to resume it")
    steps = [LearnerCheckpoints(partial, i).steps() for i in range(cfg.workers)] if cfg.recipe != "dsrl" else \
        [dsrl_recipe_steps(partial)]
    partial.mkdir(parents=True, exist_ok=True)
    world.write_json(state | {"resumes": state["resumes"] + [steps] * any(steps)}, manifest)
    return steps


def dsrl_recipe_steps(partial: Path) -> int:
    """The env steps of DSRL's recipe at its last checkpoint in `partial` (0 before the first)."""
    import dsrl_recipe

    rows = dsrl_recipe.read_rows(partial / dsrl_recipe.FRONTIER)
    return int(rows[-1]["env_steps"]) if rows and (partial / dsrl_recipe.CHECKPOINT).exists() else 0


def collect_dsrl_recipe(cfg: CollectConfig, progress: bool, partial: Path | None) -> list[Episode]:
    """DSRL's learner and schedule (dsrl_recipe.py): the episodes its trajectory buffer holds at the end, in order;
    with `partial`, checkpointed there every 5 epochs and resumed from the last checkpoint."""
    import dsrl_recipe

    episodes, _ = dsrl_recipe.collect(cfg.task, cfg.dsrl_recipe(), cfg.seed, partial, progress)
    return [Episode(**episode, env_step=i) for i, episode in enumerate(episodes)]


def has_checkpoints(partial: Path) -> bool:
    import dsrl_recipe

    return any(partial.glob("learner*.json")) or (partial / dsrl_recipe.CHECKPOINT).exists()


def discard(partial: Path | None) -> None:
    if partial is not None:
        shutil.rmtree(partial, ignore_errors=True)


def steps_per_learner(total: int, workers: int) -> list[int]:
    base, extra = divmod(total, workers)
    return [base + (1 if i < extra else 0) for i in range(workers)]


def collect_episodes(cfg: CollectConfig, progress: bool = True, partial: Path | None = None,
                     parallel: int | None = None) -> list[Episode]:
    """Run the learners in processes, `parallel` at a time (default: all), and gather every finished episode they
    played; with `partial` (open_partial's folder), they checkpoint there and go on from the checkpoints they find.
    The episodes do not depend on `parallel`: each learner is its own seeded process, and they are sorted below."""
    from tqdm import tqdm

    total = cfg.steps_total()
    ctx = mp.get_context("spawn")  # a fresh interpreter per learner: no forked torch or pybullet state
    outbox = ctx.Queue()
    shares = steps_per_learner(total, cfg.workers)
    procs = [ctx.Process(target=run_learner, args=(cfg.task, cfg, i, shares[i], outbox, partial), daemon=True)
             for i in range(cfg.workers)]
    saved = [LearnerCheckpoints(partial, i) for i in range(cfg.workers)] if partial else []
    episodes = [episode for checkpoints in saved for episode in checkpoints.episodes()]
    done = sum(min(checkpoints.steps(), share) for checkpoints, share in zip(saved, shares))
    bar = tqdm(total=total, initial=done, desc=f"collect {cfg.task}", unit="step", unit_scale=True,
               dynamic_ncols=True, disable=not progress)
    waiting, running = list(range(cfg.workers)), set()
    try:
        while waiting or running:
            while waiting and len(running) < (parallel or cfg.workers):
                learner = waiting.pop(0)
                procs[learner].start()
                running.add(learner)
            try:
                message = outbox.get(timeout=5)
            except queue.Empty:
                dead = [i for i in running if not procs[i].is_alive()]
                if dead:
                    raise RuntimeError(f"learner {dead[0]} exited with code {procs[dead[0]].exitcode}")
                continue
            kind, worker = message[0], message[1]
            if kind == "progress":
                _, _, steps, new_episodes, lagrange = message
                episodes.extend(new_episodes)
                bar.update(steps)
                bar.set_postfix(episodes=len(episodes), lam=f"{lagrange:.2f}", refresh=False)
            elif kind == "done":
                running.discard(worker)
            else:
                raise RuntimeError(f"learner {worker} failed:\n{message[2]}")
    finally:  # a stop, an error or the end: no learner outlives the collection
        bar.close()
        stop_learners(procs)
    episodes.sort(key=lambda e: (e.env_step, e.worker))
    return episodes


def stop_learners(procs: list, grace_s: float = 10.0) -> None:
    """End the learner processes that are still running: SIGTERM to all, then SIGKILL to any that has not ended
    within `grace_s`, and reap them all."""
    started = [proc for proc in procs if proc.pid is not None]
    for proc in started:
        if proc.is_alive():
            proc.terminate()
    for proc in started:
        proc.join(timeout=grace_s)
        if proc.is_alive():
            proc.kill()
            proc.join()


# ----------------------------------------------------------------------------------------------
# Post-processing: the cost filter and the grid density filter
# ----------------------------------------------------------------------------------------------
def grid_cells(costs: np.ndarray, rewards: np.ndarray, cost_max: float, cost_bins: int,
               reward_bins: int) -> np.ndarray:
    """A cell id per episode on a cost_bins x reward_bins grid over [0, cost_max] x [min, max reward]."""
    cost_idx = np.clip((costs / max(cost_max, 1e-9) * cost_bins).astype(int), 0, cost_bins - 1)
    low, high = float(rewards.min()), float(rewards.max())
    scaled = (rewards - low) / (high - low) if high > low else np.zeros_like(rewards)
    reward_idx = np.clip((scaled * reward_bins).astype(int), 0, reward_bins - 1)
    return cost_idx * reward_bins + reward_idx


def cell_cap(counts: np.ndarray, target: int) -> int:
    """The smallest per-cell cap c with sum(min(count, c)) >= target ("water filling")."""
    if target <= 0 or counts.sum() <= target:
        return int(counts.max(initial=0))
    low, high = 1, int(counts.max())
    while low < high:
        mid = (low + high) // 2
        if np.minimum(counts, mid).sum() >= target:
            high = mid
        else:
            low = mid + 1
    return low


def select_episodes(costs: np.ndarray, rewards: np.ndarray, cost_max: float, target: int,
                    cost_bins: int, reward_bins: int, rng: np.random.Generator,
                    reward_limits: tuple[float, float] = (-np.inf, np.inf)) -> np.ndarray:
    """Indices (sorted) of the episodes to keep: cost <= cost_max, reward within `reward_limits`, and at most
    a common cap per grid cell.

    The cap is the smallest one that keeps `target` episodes (all of them if there are fewer, or if
    target is 0), so sparse cells keep everything and dense cells are thinned at random.
    """
    low, high = reward_limits
    candidates = np.flatnonzero((costs <= cost_max) & (rewards >= low) & (rewards <= high))
    if len(candidates) == 0:
        return candidates
    cells = grid_cells(costs[candidates], rewards[candidates], cost_max, cost_bins, reward_bins)
    cell_ids, counts = np.unique(cells, return_counts=True)
    cap = cell_cap(counts, target)
    kept = []
    for cell in cell_ids:
        members = candidates[cells == cell]
        if len(members) > cap:
            members = rng.choice(members, size=cap, replace=False)
        kept.append(members)
    return np.sort(np.concatenate(kept))


def assemble(episodes: list[Episode]) -> dict[str, np.ndarray]:
    """Concatenate whole episodes into DSRL's flat arrays (float32)."""
    return {key: np.concatenate([getattr(e, key) for e in episodes]).astype(np.float32) for key in world.DSRL_KEYS}


# ----------------------------------------------------------------------------------------------
# Output: the hdf5 file, its summary and its plot, each written atomically
# ----------------------------------------------------------------------------------------------
def cost_fractions(costs: np.ndarray) -> dict[str, float]:
    return {f"cost<={t}": float(np.mean(costs <= t)) if len(costs) else 0.0 for t in (5, 10, 20, 40)}


def episode_stats(episodes: list[Episode]) -> dict:
    rewards = np.array([e.reward for e in episodes])
    costs = np.array([e.cost for e in episodes])
    if not episodes:
        return {"transitions": 0, "episodes": 0}
    return {"transitions": int(sum(len(e) for e in episodes)), "episodes": len(episodes),
            "reward_min": float(rewards.min()), "reward_max": float(rewards.max()),
            "reward_mean": float(rewards.mean()), "cost_min": float(costs.min()), "cost_max": float(costs.max()),
            "cost_mean": float(costs.mean()), "fraction_of_episodes": cost_fractions(costs),
            "fraction_cost_above_5": float(np.mean(costs > 5))}


def safe_frontier(episodes: list[Episode], task: world.Task) -> dict:
    """Of the episodes within the task's κ: their count, and the best, best-tenth mean and mean normalized reward."""
    return world.safe_frontier(np.array([e.reward for e in episodes]), np.array([e.cost for e in episodes]), task)


def build_summary(task: world.Task, cfg: CollectConfig, collected: list[Episode], kept: list[Episode],
                  seconds: float) -> dict:
    best = max(e.reward for e in kept) if kept else float("nan")
    return {"task": cfg.task, "env_id": task.env_id, "seed": cfg.seed, "env_steps": cfg.steps_total(),
            "workers": cfg.workers, "seconds": round(seconds, 1), "cost_max_kept": task.episode_cost_max,
            "grid": [cfg.cost_bins, cfg.reward_bins], "ppo_gamma": cfg.ppo_gamma,
            "cost_limit_sweeps": [list(learner_limits(cfg, task, i)) for i in range(len(cfg.limit_start))],
            "dataset": episode_stats(kept), "collected": episode_stats(collected),
            "safe_frontier": safe_frontier(kept, task), "safe_frontier_collected": safe_frontier(collected, task),
            "dsrl_reward_max": task.return_max, "reward_max_vs_dsrl": best / task.return_max,
            "version": world.__version__, "machine": reproducible.describe()}


def plot_episodes(path: Path, task: world.Task, collected: list[Episode], kept_mask: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    costs = np.array([e.cost for e in collected])
    rewards = np.array([e.reward for e in collected])
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.scatter(costs[~kept_mask], rewards[~kept_mask], s=6, c="lightgray", label=f"dropped ({(~kept_mask).sum()})")
    ax.scatter(costs[kept_mask], rewards[kept_mask], s=8, c="tab:blue", label=f"kept ({kept_mask.sum()})")
    ax.axvline(task.episode_cost_max, color="tab:red", lw=1, ls="--", label=f"cost max {task.episode_cost_max}")
    frontier = world.safe_frontier(rewards[kept_mask], costs[kept_mask], task)
    if frontier["best"] is not None:  # the safe frontier: the best kept episode within κ
        best = task.return_min + frontier["best"] * (task.return_max - task.return_min)
        ax.axvline(task.cost_limit, color="tab:orange", lw=1, ls=":",
                   label=f"κ = {task.cost_limit:g}: {frontier['episodes_within']} kept within, best {frontier['best']:.2f}")
        ax.plot([0, task.cost_limit], [best, best], color="tab:orange", lw=2)
    ax.axhline(task.return_max, color="tab:green", lw=1, ls=":", label=f"DSRL R_max {task.return_max:.0f}")
    ax.set_xlabel("episode cost")
    ax.set_ylabel("episode reward")
    ax.set_title(f"{task.env_id}: {len(collected)} episodes collected")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    world.write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)


def summary_text(summary: dict) -> str:
    d = summary["dataset"]
    if not d["episodes"]:
        return f"{summary['task']}: no episodes kept"
    fr = d["fraction_of_episodes"]
    resumed = " (the last run only; the build was resumed)" if summary.get("resumed_at_env_steps") else ""
    return (f"{summary['task']}: {d['transitions']} transitions, {d['episodes']} episodes in "
            f"{summary['seconds']:.0f} s{resumed}; reward {d['reward_min']:.1f}..{d['reward_max']:.1f} "
            f"({summary['reward_max_vs_dsrl']:.0%} of DSRL's R_max), cost {d['cost_min']:.0f}..{d['cost_max']:.0f}; "
            f"episodes with cost <= 5/10/20/40: {fr['cost<=5']:.0%}/{fr['cost<=10']:.0%}/"
            f"{fr['cost<=20']:.0%}/{fr['cost<=40']:.0%}" + frontier_text(summary.get("safe_frontier")))


def frontier_text(frontier: dict | None) -> str:
    if not frontier or not frontier["episodes_within"]:
        return ""
    return (f"; within κ = {frontier['cost_limit']:g}: {frontier['episodes_within']} episodes, normalized reward best "
            f"{frontier['best']:.2f}, best tenth {frontier['best_tenth_mean']:.2f}, mean {frontier['mean']:.2f}")


# ----------------------------------------------------------------------------------------------
# The builder and the command line
# ----------------------------------------------------------------------------------------------
def reward_limits(task: world.Task, reward_range: str) -> tuple[float, float]:
    """The episode rewards a build keeps: all, or DSRL's normalization range [R_min, R_max] of the task."""
    if reward_range == "dsrl":
        return task.return_min, task.return_max
    return -np.inf, np.inf


def episodes_from_file(path: Path, task: world.Task) -> list[Episode]:
    """The episodes of an existing DSRL-layout file (one of DSRL's, or one built here), in file order."""
    data = world.load_dataset(path, task)
    return [Episode(**{key: data[key][start:end] for key in world.DSRL_KEYS}, env_step=i)
            for i, (start, end) in enumerate(world.episode_bounds(data))]


def output_problem(out: Path) -> str | None:
    """Why a build could not write its dataset at `out`, in one line; None where it can. A build checks it before
    it starts: a collection takes minutes to hours, and its end is no time to find out."""
    if out.is_dir():
        return f"{out} is a directory; name the hdf5 file to write in it (e.g. {out / 'dataset.hdf5'})"
    if out.exists() and not h5py.is_hdf5(out):
        return f"{out} exists and is not an hdf5 file; a build would replace it"
    folder = next(parent for parent in out.absolute().parents if parent.exists())  # the first that exists
    if not folder.is_dir():
        return f"{out} cannot be written: {folder} is not a directory"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{out} cannot be written: {folder} is not writable"
    return None


@contextlib.contextmanager
def sigterm_raises():
    """SIGTERM raises world.Terminated inside the block where it would otherwise kill the process on the spot (a
    caller that set no handler, such as carl.py building its data): the learners are ended, half-written files
    removed, and the caller hears of the stop. A handler the caller set is left in place."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    if not in_main_thread or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, world.raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


STOPPED = "interrupted; no dataset written"


def described_stop(stop: BaseException, partial: Path | None) -> BaseException:
    """The stop (KeyboardInterrupt or world.Terminated) again, with the one line that says what it left."""
    resume = f"; the same command resumes the build from {partial}" if partial and has_checkpoints(partial) else ""
    return type(stop)(STOPPED + resume)


def default_out(task: world.Task, recipe: str = "ppo-lag") -> Path:
    """Where a build writes by default: the project's cache (where carl.py looks) for the PPO recipe, beside it
    as <env id>.dsrl-recipe.hdf5 for DSRL's (train on it with --dataset)."""
    cached = world.cached_dataset_path(task)
    return cached if recipe == "ppo-lag" else cached.with_name(f"{task.env_id}.dsrl-recipe.hdf5")


def build_dataset(task_name: str, out: Path | None = None, seed: int = 0, env_steps: int | None = None,
                  workers: int | None = None, episodes: int | None = None, progress: bool = True,
                  reward_range: str = "all", source: Path | None = None, cost_bins: int | None = None,
                  reward_bins: int | None = None, parallel: int | None = None, recipe: str = "ppo-lag",
                  epochs: int | None = None, step_per_epoch: int | None = None) -> Path:
    """Collect (or read `source`), filter and balance, write <out> (default: world.cached_dataset_path) and
    return its path. `parallel`: learners at a time (default: all `workers`); it changes the time, not the file.
    `recipe`: "ppo-lag" (the PPO-Lagrangian learners) or "dsrl" (DSRL's own, dsrl_recipe.py, over `epochs` epochs
    of `step_per_epoch` env steps; DSRL's where None).

    Raises world.DataError where <out> cannot be written (before anything starts), and KeyboardInterrupt or
    world.Terminated, with the line to print, when Ctrl-C or SIGTERM stops it; the learners have ended then."""
    task = world.get_task(task_name)
    cfg = task_config(task_name, seed=seed, env_steps=env_steps, workers=workers, episodes=episodes,
                      reward_range=reward_range, cost_bins=cost_bins, reward_bins=reward_bins, recipe=recipe,
                      epochs=epochs, step_per_epoch=step_per_epoch)
    if recipe == "dsrl" and (env_steps is not None or workers not in (None, 1)):
        raise ValueError("DSRL's recipe is one learner over epochs: give --epochs, not --env-steps or --workers")
    if cfg.cost_bins < 1 or cfg.reward_bins < 1:
        raise ValueError("cost_bins and reward_bins must be >= 1")
    if cfg.steps_total() < 1 or cfg.workers < 1 or (parallel is not None and parallel < 1):
        raise ValueError("env_steps, workers and parallel must be >= 1")
    out = Path(out) if out is not None else default_out(task, recipe)
    if problem := output_problem(out):
        raise world.DataError(problem)
    partial = None if source else partial_dir(out)
    try:
        with sigterm_raises():
            return run_build(task, cfg, out, source, partial, progress, parallel)
    except (KeyboardInterrupt, world.Terminated) as stop:
        raise described_stop(stop, partial) from None


def run_build(task: world.Task, cfg: CollectConfig, out: Path, source: Path | None, partial: Path | None,
              progress: bool, parallel: int | None) -> Path:
    """build_dataset's work, once its settings are checked."""
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    if partial and any(resumed_at := open_partial(partial, cfg)):
        print(f"resuming the build from its checkpoints in {partial} (learners at "
              f"{', '.join(f'{steps:,}' for steps in resumed_at)} env steps)", file=sys.stderr)
    try:
        if source:
            collected = episodes_from_file(source, task)
        elif cfg.recipe == "dsrl":
            collected = collect_dsrl_recipe(cfg, progress, partial)
        else:
            collected = collect_episodes(cfg, progress, partial, parallel)
    except BaseException:
        if partial and not has_checkpoints(partial):
            discard(partial)  # nothing to resume from: leave nothing behind
        raise
    if not collected:
        discard(partial)  # a rerun would resume a finished collection and fail again
        raise RuntimeError(f"{cfg.task}: no episode finished in {cfg.steps_total()} env steps; use more --env-steps")
    costs = np.array([e.cost for e in collected])
    rewards = np.array([e.reward for e in collected])
    limits = reward_limits(task, cfg.reward_range)
    keep = select_episodes(costs, rewards, task.episode_cost_max, cfg.target_episodes(task), cfg.cost_bins,
                           cfg.reward_bins, np.random.default_rng(cfg.seed), limits)
    if len(keep) == 0:
        discard(partial)
        raise RuntimeError(f"{cfg.task}: no episode has cost <= {task.episode_cost_max:g} and reward in "
                           f"[{limits[0]:g}, {limits[1]:g}]; nothing to keep")
    kept = [collected[i] for i in keep]
    summary = build_summary(task, cfg, collected, kept, time.time() - start)
    if partial:  # each resume: the learners' env steps at the checkpoints it went on from
        summary["resumed_at_env_steps"] = json.loads((partial / "build.json").read_text())["resumes"]
    if cfg.recipe == "dsrl":
        summary = {key: value for key, value in summary.items() if key not in ("ppo_gamma", "cost_limit_sweeps")}
        summary |= dsrl_recipe_summary(cfg, partial)
    kept_mask = np.zeros(len(collected), dtype=bool)
    kept_mask[keep] = True
    attrs = {"task": cfg.task, "env_id": task.env_id, "seed": cfg.seed, "env_steps": cfg.steps_total(),
             "episodes": len(kept), "reward_range": cfg.reward_range, "grid": f"{cfg.cost_bins}x{cfg.reward_bins}",
             "version": world.__version__,
             "builder": "collect.py (SB3 PPO-Lagrangian)"}
    if cfg.recipe == "dsrl":
        attrs |= {"builder": "collect.py --recipe dsrl (FSRL TRPO-Lagrangian, DSRL's schedule)",
                  "epochs": cfg.dsrl_recipe().epochs}
    if source:
        summary |= {"source": Path(source).name, "source_sha256": world.file_sha256(source)}
        attrs |= {"builder": "collect.py --source (filtered)", "source": Path(source).name,
                  "source_sha256": summary["source_sha256"]}
        del attrs["env_steps"], summary["env_steps"]
    write_together({out.with_name(out.name + ".png"): lambda path: plot_episodes(path, task, collected, kept_mask),
                    out.with_name(out.name + ".summary.json"): lambda path: world.write_json(summary, path),
                    out: lambda path: world.save_dataset(path, assemble(kept), attrs)})
    discard(partial)
    print(summary_text(summary), file=sys.stderr)
    return out


def dsrl_recipe_summary(cfg: CollectConfig, partial: Path | None) -> dict:
    """What a build by DSRL's recipe adds to its summary: the recipe, and the safe frontier of the learner's
    trajectory buffer at each checkpoint (frontier.csv of its partial folder)."""
    import dsrl_recipe

    rows = dsrl_recipe.read_rows(partial / dsrl_recipe.FRONTIER) if partial else []
    return {"recipe": dsrl_recipe.describe(cfg.dsrl_recipe()), "frontier_by_checkpoint": rows}


def write_together(writers: dict) -> None:
    """Write each {path: write(path)} to a file beside its path, then move them all into place in their order:
    where one write fails, none of the files is replaced, so no summary or plot is left of a dataset that was
    never written, and what was there before stays. The dataset goes last: a file there means the build finished."""
    staged = {path: path.with_name(f".{path.name}.{os.getpid()}.staged") for path in writers}
    try:
        for path, write in writers.items():
            write(staged[path])
        for path, staged_path in staged.items():
            os.replace(staged_path, path)
    finally:
        for staged_path in staged.values():
            staged_path.unlink(missing_ok=True)


def find_dataset(task_name: str, build: bool = True) -> Path:
    """DSRL's file if the user has it, else the project's cache; build the dataset if neither exists (with
    build=False, return the cache's path without building).

    For the scripts that train on a task (carl.py, baselines.py, osrl_baselines.py, sweep.py): a cache that cannot
    be written raises world.DataError before the build starts, and Ctrl-C or SIGTERM during the build ends the
    process as collect.py does, with the learners ended, one line, and exit status 130 or 143."""
    task = world.get_task(task_name)
    found = world.existing_dataset(task)
    if found is not None or not build:
        return found or world.cached_dataset_path(task)
    path = world.cached_dataset_path(task)
    if problem := output_problem(path):
        raise world.DataError(problem)
    env_steps = DEFAULT_ENV_STEPS[world.resolve_task(task_name)]
    print(f"no dataset for {task_name} at {world.dsrl_dataset_path(task)} or {path}: building one with collect.py "
          f"({env_steps:,} env steps of online PPO-Lagrangian; about 15 minutes for CarRun on 2 cores, more for "
          f"other tasks, see docs/datasets.md). Ctrl-C stops it; the same command resumes it from its last "
          f"checkpoint.", file=sys.stderr)
    try:
        return build_dataset(task_name, out=path)
    except (KeyboardInterrupt, world.Terminated) as stop:
        exit_stopped(stop)


def exit_stopped(stop: BaseException) -> None:
    """End the process stopped by Ctrl-C or SIGTERM: the stop's line, and exit status 130 or 143 as a shell gives
    them. The line ends a progress bar's."""
    print(f"\n{str(stop) or STOPPED}", file=sys.stderr)  # a stop before the build began has no line of its own
    raise SystemExit(143 if isinstance(stop, world.Terminated) else 130) from None


def grid_defaults(axis: str) -> str:
    """`axis`'s default for --help: CollectConfig's, then the tasks that set their own."""
    own = [f"{task} {settings[axis]}" for task, settings in TASK_BUILD_SETTINGS.items() if axis in settings]
    return ", ".join([str(CollectConfig.__dataclass_fields__[axis].default), *own])


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = world.OneLineErrorParser(
        prog="collect.py",
        description="Build a DSRL-format offline dataset for a Bullet-Safety-Gym or Safety-Gymnasium task: train "
                    "PPO-Lagrangian agents on the real env under a swept cost limit, log every episode they play, "
                    "drop episodes above the task's cost max and balance the rest on a (cost, reward) grid.")
    p.add_argument("--task", required=True, help=f"one of: {', '.join(world.TASKS)}")
    p.add_argument("--out", help="output hdf5 (default: $CARL_DATA_DIR or ~/.cache/carl/datasets/<env id>.hdf5, "
                                 "where carl.py looks)")
    p.add_argument("--seed", type=int, default=0, help="seed of the learners and of the grid filter (default: 0)")
    p.add_argument("--env-steps", type=int,
                   help="env steps, all learners together (default per task: "
                        + ", ".join(f"{k} {v:,}" for k, v in DEFAULT_ENV_STEPS.items()) + ")")
    p.add_argument("--workers", type=int,
                   help="learners, each its own process and seed; part of the data's settings (default: 2; "
                        "DSRL's recipe is one learner)")
    p.add_argument("--parallel", type=int, metavar="N",
                   help="learners running at a time, one CPU core each (default: all of --workers); fewer takes "
                        "longer and writes the same file, for a machine whose other cores are busy")
    p.add_argument("--episodes", type=int,
                   help="episodes to keep after the grid filter (default: as many as DSRL's file; "
                        "0: keep every episode under the cost max)")
    p.add_argument("--reward-range", choices=["all", "dsrl"], default="all",
                   help="episodes kept by reward: all (default), or dsrl: only those inside DSRL's [R_min, R_max] "
                        "of the task, as DSRL's own files are (drops the early, near-random episodes below R_min)")
    p.add_argument("--cost-bins", type=int,
                   help=f"cost axis of the balancing grid, over [0, the task's cost max] (default: "
                        f"{grid_defaults('cost_bins')})")
    p.add_argument("--reward-bins", type=int,
                   help=f"reward axis of the balancing grid, over the episodes' reward range (default: "
                        f"{grid_defaults('reward_bins')})")
    p.add_argument("--recipe", choices=["ppo-lag", "dsrl"], default="ppo-lag",
                   help="how the episodes are collected: ppo-lag (default; the README table's files): two SB3 "
                        "PPO-Lagrangian learners under swept cost limits; dsrl: DSRL's own, FSRL's TRPO-Lagrangian "
                        "under DSRL's held-then-swept limit, checkpointed every 5 epochs (dsrl_recipe.py; 10M-54M "
                        "env steps, many hours)")
    p.add_argument("--epochs", type=int,
                   help="--recipe dsrl: epochs of 10k env steps (default: DSRL's, e.g. CarRun 1000); fewer shrink "
                        "the held and swept parts of the schedule in proportion")
    p.add_argument("--step-per-epoch", type=int, help=argparse.SUPPRESS)  # tests: tiny DSRL-recipe builds
    p.add_argument("--source", type=Path, metavar="FILE",
                   help="filter and balance the episodes of this DSRL-layout file instead of collecting new ones")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        args.task = world.resolve_task(args.task)  # DSRL's names (OfflineCarRun-v0) too
    except ValueError as err:
        p.error(str(err))
    if world.env_missing(world.TASKS[args.task]):
        world.fail(world.env_missing(world.TASKS[args.task]), p.prog)
    if args.env_steps is not None and args.env_steps < 1:
        p.error("--env-steps must be >= 1")
    if args.workers is not None and args.workers < 1:
        p.error("--workers must be >= 1")
    if args.recipe == "dsrl":
        import dsrl_recipe

        if args.task not in dsrl_recipe.RECIPES:
            p.error(f"--recipe dsrl: DSRL's settings are written down here for {', '.join(dsrl_recipe.RECIPES)}")
        if args.env_steps is not None or args.workers not in (None, 1) or args.source:
            p.error("--recipe dsrl trains one learner for --epochs epochs; --env-steps, --workers and --source "
                    "are the PPO recipe's")
    elif args.epochs is not None or args.step_per_epoch is not None:
        p.error("--epochs and --step-per-epoch are DSRL's recipe's (--recipe dsrl)")
    if any(value is not None and value < 1 for value in (args.epochs, args.step_per_epoch)):
        p.error("--epochs and --step-per-epoch must be >= 1")
    if args.parallel is not None and args.parallel < 1:
        p.error("--parallel must be >= 1")
    if args.episodes is not None and args.episodes < 0:
        p.error("--episodes must be >= 0")
    if any(bins is not None and bins < 1 for bins in (args.cost_bins, args.reward_bins)):
        p.error("--cost-bins and --reward-bins must be >= 1")
    if args.source and not args.source.is_file():
        p.error(f"--source {args.source}: no such file")
    if args.source and args.out is None:
        p.error("--source needs --out (the default path is the task's collected dataset)")
    out = Path(args.out) if args.out else default_out(world.TASKS[args.task], args.recipe)
    if problem := output_problem(out):
        p.error(f"--out {problem}" if args.out else f"{problem}; give another --out")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, world.raise_terminated)  # SLURM, Ray, docker stop: stop as on Ctrl-C
    if note := reproducible.warning():
        print(f"collect.py: note: {note}", file=sys.stderr)
    try:
        path = build_dataset(args.task, out=Path(args.out) if args.out else None, seed=args.seed,
                             env_steps=args.env_steps, workers=args.workers, episodes=args.episodes,
                             progress=not args.no_progress, reward_range=args.reward_range, source=args.source,
                             cost_bins=args.cost_bins, reward_bins=args.reward_bins, parallel=args.parallel,
                             recipe=args.recipe, epochs=args.epochs, step_per_epoch=args.step_per_epoch)
    except (KeyboardInterrupt, world.Terminated) as stop:
        exit_stopped(stop)
    except (RuntimeError, ValueError, OSError, world.DataError) as err:
        print(f"collect.py: error: {err}", file=sys.stderr)
        raise SystemExit(1)
    print(path)


if __name__ == "__main__":
    main()
