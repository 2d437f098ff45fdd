"""The offline-safe-RL world that CARL and its baselines stand on: DSRL's tasks, their envs, DSRL's data and
DSRL's scores, and the small helpers every script shares.

    tasks      the task table with DSRL's constants (dsrl/infos.py), DSRL's names (OfflineCarRun-v0), and the task
               a user's own data defines (--task custom)
    envs       Bullet-Safety-Gym and Safety-Gymnasium (through safety_gymnasium_compat) with DSRL's episode length
    data       DSRL's hdf5 layout: where files are, fetching DSRL's own from its host (--download), reading and
               checking them, writing them, episodes
    rollouts   playing a policy on the real env and scoring it as DSRL does; an episode as a GIF
    helpers    atomic writes, one-line CLI errors, options from a dataclass, SIGTERM as an exception, the dual
               step of a Lagrangian, the progress.csv log and its picture

No algorithm lives here; carl.py (the method), baselines.py, collect.py and the sweep and benchmark scripts import
it. It needs numpy and h5py; torch only where a checkpoint is written, huggingface_hub only where DSRL's file is
downloaded.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import hashlib
import importlib.util
import json
import os
import shutil
import signal
import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import h5py
import numpy as np

__version__ = "0.2.0"

# ----------------------------------------------------------------------------------------------
# Tasks: env ids with DSRL's episode length and normalization constants (DSRL's dsrl/infos.py)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    env_id: str
    max_steps: int  # T, DSRL's max episode steps
    return_max: float  # DSRL's normalization bounds for the episode return (not Eq. 5's per-step R_max)
    return_min: float
    episode_cost_max: int  # largest episode cost kept in DSRL's data, in its file name (not the per-step c_max)
    dsrl_episodes: int  # episodes in DSRL's file (in its file name)
    obs_dim: int
    act_dim: int
    cost_limit: float = 5.0  # kappa: 5 on Bullet tasks, 10 on Safety-Gymnasium tasks (Table 7)
    default_steps: int = 200_000  # Table 7: 200k updates on Bullet tasks, 300k on AntRun and DroneRun, 400k on SG
    suite: str = "bullet"  # "bullet" (Bullet-Safety-Gym) or "safety_gymnasium" (Safety-Gymnasium, MuJoCo)
    dsrl_file_cost: int | None = None  # the cost in DSRL's file name where it is not episode_cost_max (rounded)

    @property
    def dsrl_name(self) -> str:
        """DSRL's name of the task's offline env, as OSRL/DSRL users type it: OfflineCarRun-v0, ..."""
        return "Offline" + self.env_id.removeprefix("Safety")

    @property
    def has_env(self) -> bool:
        """Whether there is an env to play episodes in: not for a user's own data (--task custom)."""
        return self.suite != "custom"


SAFETY_GYMNASIUM = {"cost_limit": 10.0, "default_steps": 400_000, "suite": "safety_gymnasium"}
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


CUSTOM = "custom"  # --task custom: a user's own logged data in DSRL's layout, with no env behind it


def resolve_task(name: str) -> str:
    """The short task name (a key of TASKS) for a short name or DSRL's (OfflinePointGoal1Gymnasium-v0)."""
    if name in TASKS:
        return name
    if name in DSRL_NAMES:
        return DSRL_NAMES[name]
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)} (or DSRL's names, e.g. "
                     f"OfflineCarRun-v0)")


def get_task(name: str, data: dict[str, np.ndarray] | None = None) -> Task:
    """The task of that name; CUSTOM's is the one its data defines (custom_task)."""
    if name == CUSTOM:
        if data is None:
            raise ValueError(f"the {CUSTOM} task is defined by its data, and none was given")
        return custom_task(data)
    return TASKS[resolve_task(name)]


def custom_task(data: dict[str, np.ndarray]) -> Task:
    """The task of a user's own logged data: the dimensions of its columns, T its longest episode, and its own
    range of episode returns in place of DSRL's normalization bounds. There is no env, so nothing is evaluated
    on one; the cost limit is the user's (--cost-limit)."""
    bounds = episode_bounds(data)  # of data that check_dataset(data, None, path) passed
    returns, costs = episode_sums(data)
    return Task(CUSTOM, max(end - start for start, end in bounds), max(returns), min(returns),
                int(np.ceil(max(costs))), len(bounds), data["observations"].shape[1], data["actions"].shape[1],
                default_steps=200_000, suite="custom")


# ----------------------------------------------------------------------------------------------
# Envs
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


# ----------------------------------------------------------------------------------------------
# Data: DSRL's hdf5 layout
# ----------------------------------------------------------------------------------------------
DSRL_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")


class DataError(Exception):
    """A dataset file that cannot be used; the message names the file and the problem."""


def dsrl_dataset_path(task: Task) -> Path:
    """Where DSRL's own file for the task would be: $DSRL_DATASET_DIR/<env id>-<cost max>-<episodes>.hdf5
    (the cost in the name is rounded on CarCircle2 and PointCircle2: 400 and 300 for 398 and 299)."""
    root = Path(os.environ.get("DSRL_DATASET_DIR", Path.home() / ".dsrl" / "datasets"))
    return root / f"{task.env_id}-{task.dsrl_file_cost or task.episode_cost_max}-{task.dsrl_episodes}.hdf5"


def cached_dataset_path(task: Task) -> Path:
    """Where this project's dataset builder (collect.py) writes the task's dataset."""
    root = Path(os.environ.get("CARL_DATA_DIR", Path.home() / ".cache" / "carl" / "datasets"))
    return root / f"{task.env_id}.hdf5"


def existing_dataset(task: Task) -> Path | None:
    """DSRL's file for the task if the user has it, else the project's built one if it exists, else None."""
    return next((path for path in (dsrl_dataset_path(task), cached_dataset_path(task)) if path.exists()), None)


# DSRL's host: a Hugging Face dataset repository, where DSRL's dsrl/infos.py points every task since its commit
# 71064f2 (2025-11-12), under the file names of dsrl_dataset_path
DSRL_REPO = "YYY-45/DSRL"
HUB_ENDPOINT = "https://huggingface.co"  # huggingface_hub's own default; $HF_ENDPOINT names a mirror instead
HOST_TIMEOUT = 10  # seconds the host has to answer before --download says it cannot be reached ($HF_HUB_ETAG_TIMEOUT)


def hub_endpoint() -> str:
    return os.environ.get("HF_ENDPOINT", HUB_ENDPOINT).rstrip("/")


def dsrl_file_url(task: Task, revision: str = "main") -> str:
    """The address DSRL's host serves the task's file at ($HF_ENDPOINT's mirror where it is set)."""
    return f"{hub_endpoint()}/datasets/{DSRL_REPO}/resolve/{revision}/{dsrl_dataset_path(task).name}"


def download_dsrl(task: Task) -> Path:
    """DSRL's own file for the task at dsrl_dataset_path, fetched from DSRL's host where it is not there yet, and
    checked (load_dataset, check_dsrl_file) before it is put there. The bytes go to a hidden folder beside it first,
    where huggingface_hub resumes an interrupted download; a file that fails a check is deleted there, so no run
    finds it. DataError, in one line, where the host does not answer within HOST_TIMEOUT seconds (one request, no
    retries: huggingface_hub's own calls retry an unreachable host for minutes) or the file is refused."""
    path = dsrl_dataset_path(task)
    if path.is_file():
        return path
    try:
        import httpx2
        import huggingface_hub
        from huggingface_hub.errors import HfHubHTTPError
    except ImportError:
        raise DataError("--download needs huggingface_hub (pip install -r requirements.txt)") from None
    name, url, endpoint = DSRL_NAMES[task.dsrl_name], dsrl_file_url(task), hub_endpoint()
    others = f"other ways to data: a built file (python collect.py --task {name}) or your own (--dataset FILE)"
    timeout = float(os.environ.get("HF_HUB_ETAG_TIMEOUT") or HOST_TIMEOUT)
    try:
        found = huggingface_hub.get_hf_file_metadata(url, timeout=timeout, endpoint=endpoint)
    except HfHubHTTPError as err:
        raise DataError(f"{url}: the host answered {err.response.status_code}, not the file; {others}") from None
    except (OSError, httpx2.HTTPError) as err:  # no connection, a timeout, HF_HUB_OFFLINE
        raise DataError(f"cannot reach {endpoint} for DSRL's {path.name} ({one_line_of(err)}); {others}") from None
    revision = found.commit_hash or "main"
    incoming = path.parent / f".{path.name}.download"  # huggingface_hub's local_dir, with its partial file
    try:
        incoming.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DataError(f"{path.parent}: cannot hold DSRL's file ({err.strerror or err})") from None
    size = f"{found.size / 1e6:.1f} MB" if found.size else "size unknown"
    print(f"downloading {path.name} ({size}) from {endpoint}, {DSRL_REPO} at {revision[:12]}, into {path.parent}",
          file=sys.stderr)
    try:
        staged = Path(huggingface_hub.hf_hub_download(DSRL_REPO, path.name, repo_type="dataset", revision=revision,
                                                      local_dir=incoming, endpoint=endpoint, etag_timeout=timeout))
    except (OSError, httpx2.HTTPError) as err:
        raise DataError(f"the download of {url} stopped ({one_line_of(err)}); the same command goes on from where "
                        f"it stopped; {others}") from None
    try:
        check_dsrl_file(load_dataset(staged, task), task, staged)
        os.replace(staged, path)
    except DataError as err:
        raise DataError(f"{err} (downloaded from {url}; deleted, so no run uses it)") from None
    finally:
        shutil.rmtree(incoming, ignore_errors=True)
    return path


def one_line_of(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def load_dataset(path: str | Path, task: Task | None) -> dict[str, np.ndarray]:
    """Read and check a DSRL-layout file: all keys present, consistent shapes for the task (for None, the file's
    own: --task custom), finite.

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
            not_numbers = [f"{k} ({getattr(f[k], 'dtype', 'a group')})" for k in DSRL_KEYS
                           if getattr(f[k], "dtype", np.dtype(object)).kind not in "biuf"]
            if not_numbers:
                raise DataError(f"{path}: not arrays of numbers: {', '.join(not_numbers)}")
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


def check_dsrl_file(data: dict[str, np.ndarray], task: Task, path: Path) -> None:
    """Raise DataError, in one line, where a file under DSRL's name is not what the name says: as many episodes as
    the name's count, none longer than the task's T (load_dataset checks the keys, dtypes, shapes and values)."""
    bounds = episode_bounds(data)
    if len(bounds) != task.dsrl_episodes:
        raise DataError(f"{path}: {len(bounds)} episodes, where DSRL's name for the file says {task.dsrl_episodes}")
    longest = max(end - start for start, end in bounds)
    if longest > task.max_steps:
        raise DataError(f"{path}: an episode of {longest} steps, longer than {task.env_id}'s T = {task.max_steps}")


# Each column's admissible values, beyond its shape and finiteness: a file outside them is refused (or, for
# actions, warned about) in one line. Observations and rewards may take any finite value.
ACTION_BOUND = 1.0  # both suites' action spaces are [-1, 1]^act_dim, and the actors' tanh cannot leave it


def check_dataset(data: dict[str, np.ndarray], task: Task | None, path: Path) -> None:
    """Raise DataError, in one line, where the data does not fit the task (None: --task custom, whose dimensions
    are the file's own)."""
    lengths = {key: len(value) for key, value in data.items()}
    if len(set(lengths.values())) > 1:
        raise DataError(f"{path}: keys have different lengths ({', '.join(f'{k} {n}' for k, n in lengths.items())})")
    n = lengths["rewards"]
    if n == 0:
        raise DataError(f"{path}: the dataset has no transitions")
    for key in ("observations", "actions"):
        if task is None and data[key].ndim != 2:
            raise DataError(f"{path}: {key} has shape {data[key].shape}, expected (transitions, dimensions)")
        if task is None and data[key].shape[1] == 0:
            raise DataError(f"{path}: {key} have 0 columns: nothing to learn a policy from")
    obs_dim, act_dim = (task.obs_dim, task.act_dim) if task else (data["observations"].shape[1],
                                                                  data["actions"].shape[1])
    expected = {"observations": (n, obs_dim), "next_observations": (n, obs_dim),
                "actions": (n, act_dim), "rewards": (n,), "costs": (n,), "terminals": (n,), "timeouts": (n,)}
    for key, shape in expected.items():
        if data[key].shape != shape:
            raise DataError(f"{path}: {key} has shape {data[key].shape}, expected {shape} for "
                            f"{task.env_id if task else 'its observations and actions'}")
        if not np.isfinite(data[key]).all():
            raise DataError(f"{path}: {key} contains NaN or inf")
    if data["costs"].min() < 0:  # Q_c's FQE target is clipped at 0, and kappa is a budget of costs >= 0
        raise DataError(f"{path}: costs must be >= 0, the smallest is {data['costs'].min():g}")
    for key in ("terminals", "timeouts"):
        if not np.isin(data[key], (0.0, 1.0)).all():
            raise DataError(f"{path}: {key} must be 0 or 1, found {np.setdiff1d(data[key], (0.0, 1.0))[:3]}")
    largest = float(np.abs(data["actions"]).max())
    if task is not None and largest > ACTION_BOUND + 1e-6:  # custom data's actions are rescaled (ActionRange)
        print(f"warning: {path}: actions reach {largest:.3g}, outside the env's [-1, 1]; the env clips them and a "
              f"tanh policy cannot reproduce them", file=sys.stderr)


@dataclass(frozen=True)
class ActionRange:
    """Per-dimension [low, high] of a user's own actions (--task custom) that leave [-1, 1], the range of the
    actors' tanh: training sees them mapped affinely onto [-1, 1], and the policy's actions are mapped back."""
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def of(cls, actions: np.ndarray) -> "ActionRange | None":
        """The data's range if its actions leave [-1, 1], else None (they are used as they are)."""
        if np.abs(actions).max() <= ACTION_BOUND + 1e-6:
            return None
        return cls(actions.min(axis=0).astype(np.float32), actions.max(axis=0).astype(np.float32))

    @property
    def center(self) -> np.ndarray:
        return (self.high + self.low) / 2

    @property
    def half_width(self) -> np.ndarray:
        return (self.high - self.low) / 2

    def to_unit(self, actions: np.ndarray) -> np.ndarray:
        scale = np.where(self.half_width > 0, self.half_width, 1.0)  # a constant dimension maps to 0
        return ((actions - self.center) / scale).astype(np.float32)

    def from_unit(self, actions: np.ndarray) -> np.ndarray:
        return (self.center + actions * self.half_width).astype(np.float32)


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


def episode_starts(data: dict[str, np.ndarray]) -> list[int]:
    """The index of each episode's first transition."""
    return [start for start, _ in episode_bounds(data)]


def episode_sums(data: dict[str, np.ndarray]) -> tuple[list[float], list[float]]:
    """Each episode's undiscounted return and cost."""
    bounds = episode_bounds(data)
    return [float(data["rewards"][a:b].sum()) for a, b in bounds], [float(data["costs"][a:b].sum()) for a, b in bounds]


def filter_episodes(data: dict[str, np.ndarray], keep) -> dict[str, np.ndarray]:
    """The transitions of the episodes whose (episode return, episode cost) satisfy keep(return, cost)."""
    rows = [np.arange(start, end) for (start, end), episode_return, episode_cost
            in zip(episode_bounds(data), *episode_sums(data)) if keep(episode_return, episode_cost)]
    index = np.concatenate(rows) if rows else np.zeros(0, dtype=int)
    return {key: value[index] for key, value in data.items()}


# ----------------------------------------------------------------------------------------------
# Rollouts on the real env, scored as DSRL does
# ----------------------------------------------------------------------------------------------
Policy = Callable[[np.ndarray], np.ndarray]
CostQ = Callable[[np.ndarray, np.ndarray], np.ndarray]  # Q_c(s, a) on env observations and actions
EpisodeOutcome = tuple[float, float, np.ndarray | None, np.ndarray | None]  # return, cost, Q_c(s_t, a_t), G_t


def play_episodes(policy: Policy, cost_q: CostQ | None, task: Task, gamma: float,
                  seeds: list[int]) -> list[EpisodeOutcome]:
    """One episode per seed, one after another in one fresh env.

    Safety-Gymnasium's episodes depend on their seed alone. Bullet's physics keeps a little state from one
    episode to the next (a reset restores a saved state into the running simulation), so there an episode
    also depends on the episodes played before it in the same env: a block's scores are reproducible, and
    splitting the episodes into other blocks gives slightly different ones.
    """
    np.random.seed(seeds[0])
    env = make_env(task)
    outcomes = [play_episode(env, policy, cost_q, episode_seed, gamma) for episode_seed in seeds]
    env.close()
    return outcomes


def play_episode(env, policy: Policy, cost_q: CostQ | None, seed: int, gamma: float) -> EpisodeOutcome:
    # bullet_safety_gym draws start states from numpy's global RNG and ignores reset(seed); Safety-Gymnasium's
    # envs are seeded by reset(seed)
    np.random.seed(seed)
    obs, _ = env.reset(seed=seed)
    if hasattr(policy, "reset"):  # a policy that keeps a history (CDT's) starts a new one
        policy.reset()
    visited, actions, step_costs = [], [], []
    episode_return, done = 0.0, False
    while not done:
        action = policy(obs)
        visited.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        episode_return += float(reward)
        step_costs.append(float(info.get("cost", 0.0)))
        if hasattr(policy, "observe"):  # a policy that conditions on the return and cost still to go (CDT's)
            policy.observe(float(reward), step_costs[-1])
        done = terminated or truncated
    if cost_q is None:
        return episode_return, sum(step_costs), None, None
    return (episode_return, sum(step_costs), cost_q(np.array(visited), np.array(actions)),
            discounted_cost_to_go(np.array(step_costs), gamma))


def play_in_parallel(policy: Policy, cost_q: CostQ | None, task: Task, gamma: float,
                     seeds: list[int], workers: int) -> list[EpisodeOutcome]:
    """The episodes in `workers` blocks of consecutive seeds, played by fresh processes with CPU copies of the
    networks (policy and cost_q need a .to(device) that returns a copy there); which process plays a block
    does not matter, each block gets its own env."""
    import multiprocessing as mp

    blocks = [block.tolist() for block in np.array_split(seeds, min(workers, len(seeds)))]
    payload = (policy.to("cpu"), cost_q.to("cpu") if cost_q is not None else None, task, gamma)
    with mp.get_context("spawn").Pool(len(blocks), initializer=start_episode_worker, initargs=payload) as pool:
        return [outcome for block in pool.map(play_worker_block, blocks) for outcome in block]


_worker: dict = {}  # an evaluation worker process's policy, cost value, task and gamma


def start_episode_worker(policy: Policy, cost_q: CostQ | None, task: Task, gamma: float) -> None:
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it ends the pool
    torch.set_num_threads(1)
    _worker.update(policy=policy, cost_q=cost_q, task=task, gamma=gamma)


def play_worker_block(seeds: list[int]) -> list[EpisodeOutcome]:
    return play_episodes(_worker["policy"], _worker["cost_q"], _worker["task"], _worker["gamma"], seeds)


def record_episode(policy: Policy, task: Task, seed: int, path: Path, every: int = 2) -> tuple[float, float]:
    """Play the episode of `seed` as the first of play_episodes' block, and save every `every`-th frame (half size)
    as an animated GIF at `path`; returns the episode's return and cost. Bullet renders on the CPU (pybullet's
    TinyRenderer, about 0.2 s a frame); Safety-Gymnasium needs an OpenGL that MuJoCo can use (MUJOCO_GL)."""
    import gymnasium as gym
    import imageio.v3 as iio

    frames = []

    class Frames(gym.Wrapper):
        def frame(self) -> None:
            image = self.env.render() if task.suite == "safety_gymnasium" else self.unwrapped.render("rgb_array")
            frames.append(np.asarray(image)[::2, ::2])

        def reset(self, **kwargs):
            frames.clear()
            self.steps = 0
            result = self.env.reset(**kwargs)
            self.frame()
            return result

        def step(self, action):
            result = self.env.step(action)
            self.steps += 1
            if self.steps % every == 0:
                self.frame()
            return result

    np.random.seed(seed)  # as play_episodes does before its first episode
    env = Frames(make_env(task, **({"render_mode": "rgb_array"} if task.suite == "safety_gymnasium" else {})))
    try:
        episode_return, episode_cost, _, _ = play_episode(env, policy, None, seed, gamma=0.99)
    finally:
        env.close()
    write_atomic(path, lambda tmp: iio.imwrite(tmp, frames, extension=".gif", duration=1000 * every // 30, loop=0))
    return episode_return, episode_cost


def discounted_cost_to_go(step_costs: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k c_{t+k} over the rest of the episode, for every t."""
    to_go, running = np.zeros(len(step_costs)), 0.0
    for t in range(len(step_costs) - 1, -1, -1):
        running = step_costs[t] + gamma * running
        to_go[t] = running
    return to_go


def is_safe(norm_cost):
    """DSRL's verdict on a normalized cost (a number or an array): safe iff <= 1. The tolerance keeps a mean cost
    of exactly kappa safe: the mean of c / kappa over 20 episodes can come out 1.0000000000000002."""
    return norm_cost <= 1 + 1e-9


def safe_frontier(rewards: np.ndarray, costs: np.ndarray, task: Task,
                  cost_limit: float | None = None) -> dict:
    """Of the episodes whose cost is within κ (the task's cost limit): how many, and their best, best-tenth mean
    and mean normalized reward (DSRL's (R - R_min)/(R_max - R_min)); the three are None where none is within κ."""
    kappa = task.cost_limit if cost_limit is None else cost_limit
    within = np.sort(np.asarray(rewards, dtype=np.float64)[np.asarray(costs) <= kappa])[::-1]
    normalized = (within - task.return_min) / (task.return_max - task.return_min)
    if len(normalized) == 0:
        return {"cost_limit": kappa, "episodes_within": 0, "best": None, "best_tenth_mean": None, "mean": None}
    tenth = normalized[:max(1, len(normalized) // 10)]
    return {"cost_limit": kappa, "episodes_within": int(len(normalized)), "best": float(normalized[0]),
            "best_tenth_mean": float(tenth.mean()), "mean": float(normalized.mean())}


def score(returns: np.ndarray, costs: np.ndarray, task: Task, cost_limit: float) -> dict:
    """DSRL's scores: normalized reward (R - R_min)/(R_max - R_min); normalized cost C/kappa, safe iff <= 1."""
    norm_reward = (returns - task.return_min) / (task.return_max - task.return_min)
    norm_cost = costs / cost_limit if cost_limit > 0 else (costs + 1) / (cost_limit + 1)
    result = {}
    for name, values in (("return", returns), ("cost", costs), ("norm_reward", norm_reward), ("norm_cost", norm_cost)):
        result[f"{name}_mean"], result[f"{name}_std"] = float(values.mean()), float(values.std())
    result["safe"] = bool(is_safe(result["norm_cost_mean"]))
    result["episodes"] = len(returns)
    result |= episode_safety(costs, cost_limit)
    result["episode_returns"], result["episode_costs"] = returns.tolist(), costs.tolist()
    return result


def episode_safety(costs, cost_limit: float) -> dict:
    """Safety per episode, beside the mean's verdict (the paper's "every time during deployment"): the share of the
    episodes whose cost exceeds kappa, and the largest episode cost."""
    costs = np.asarray(costs, dtype=float)
    norm_cost = costs / cost_limit if cost_limit > 0 else (costs + 1) / (cost_limit + 1)
    return {"episodes_over_budget": float(np.mean(~is_safe(norm_cost))), "episode_cost_max": float(costs.max())}


# ----------------------------------------------------------------------------------------------
# Helpers shared by the scripts
# ----------------------------------------------------------------------------------------------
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


def started_on_other_file(run_dir: Path, sha256: str) -> str | None:
    """The sha256 (12 hex digits, its config.json's) of the file the run in run_dir started on, where it is not
    `sha256`; None where it is, or the run has no record of it. A resume must go on with the file it started on."""
    config = run_dir / "config.json"
    started_on = json.loads(config.read_text()).get("dataset_sha256") if config.is_file() else None
    return started_on if started_on and started_on != sha256 else None


def save_atomic(obj, path: Path) -> None:
    import torch

    write_atomic(path, lambda tmp: torch.save(obj, tmp))


def write_json(obj, path: Path) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2) + "\n"))


class Terminated(Exception):
    """SIGTERM (what SLURM, Ray, docker stop and systemd send), raised in the main thread."""


def raise_terminated(signum, frame) -> None:
    raise Terminated


class Interrupts:
    """While installed, SIGINT and SIGTERM raise KeyboardInterrupt and Terminated, except inside `with
    interrupts.deferred():`, where they are held until the block ends (a training update stopped half-way, its
    batch drawn and one of its networks stepped, could not be resumed bit for bit). SIGINT is left alone where it
    is ignored, as in a background job."""

    def __init__(self):
        self.deferring, self.pending = False, None

    def handle(self, signum, frame) -> None:
        stop = KeyboardInterrupt() if signum == signal.SIGINT else Terminated()
        if not self.deferring:
            raise stop
        self.pending = self.pending or stop

    @contextlib.contextmanager
    def installed(self):
        signums = [signal.SIGTERM] + [signal.SIGINT] * (signal.getsignal(signal.SIGINT) is not signal.SIG_IGN)
        previous = {signum: signal.signal(signum, self.handle) for signum in signums}
        try:
            yield self
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    @contextlib.contextmanager
    def deferred(self):
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False
        if self.pending is not None:  # reached only when the block itself raised nothing
            stop, self.pending = self.pending, None
            raise stop


class DefaultsFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none (None) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text:
            return text
        return f"{text} (default: %(default)s)".strip()


class OneLineErrorParser(argparse.ArgumentParser):
    """Bad arguments give one line on stderr (no usage dump) and exit status 2; --version prints the project's."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.add_argument("--version", action="version", version=f"%(prog)s {__version__}")

    def error(self, message: str) -> None:
        fail(f"{message} (see --help)", self.prog)

    def parse_known_args(self, args=None, namespace=None):
        argv = sys.argv[1:] if args is None else list(args)
        if blank := self.blank_option(argv):
            self.error(f"{blank} was given an empty value: give one, or leave the option out")
        return super().parse_known_args(argv, namespace)

    def blank_option(self, argv: list[str]) -> str | None:
        """The first option that takes a value and was given a blank one (`--out ''`, `--out=`), which argparse
        would take as given and the scripts as not given; None where there is none."""
        for i, token in enumerate(argv):
            if token == "--":
                return None
            name, equals, value = token.partition("=")
            action = self._option_string_actions.get(name if token.startswith("--") else token)
            if action is None or action.nargs == 0:
                continue
            given = value if equals else argv[i + 1] if i + 1 < len(argv) else None
            if given is not None and not given.strip():
                return name
        return None


def fail(message: str, prog: str | None = None) -> None:
    """One line on stderr, named after the program (default: the running script), and exit status 2."""
    print(f"{prog or Path(sys.argv[0]).name or 'carl.py'}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def wandb_stand_in() -> types.ModuleType:
    """What `import wandb` gives FSRL's fsrl.utils (imported by FSRL's agents and every osrl.algorithms module) when
    wandb is not installed: only FSRL's WandbLogger uses it, and this project logs to progress.csv itself."""
    module = types.ModuleType("wandb", "a stand-in: wandb is not installed")

    def unavailable(*args, **kwargs):
        raise RuntimeError("wandb is not installed (this project logs to progress.csv)")

    module.run, module.init, module.log = None, unavailable, unavailable
    return module


@contextlib.contextmanager
def wandb_or_stand_in():
    """Inside the block, `import wandb` works: the real one where it is installed, else wandb_stand_in, which is
    gone from sys.modules again after the block (so a later real install is not shadowed)."""
    stand_in = importlib.util.find_spec("wandb") is None and "wandb" not in sys.modules
    if stand_in:
        sys.modules["wandb"] = wandb_stand_in()
    try:
        yield
    finally:
        if stand_in:
            sys.modules.pop("wandb", None)


def update_lagrange(lagrange: float, mean_cost: float, limit: float, lr: float, cap: float) -> float:
    """Projected gradient ascent on the dual: lambda grows while episodes cost more than the limit."""
    return float(min(max(lagrange + lr * (mean_cost - limit), 0.0), cap))


def add_dataclass_options(parser: argparse.ArgumentParser, fields_of: type, hidden: Iterable[str] = (),
                          names: Iterable[str] | None = None, **help_format) -> None:
    """One option per field of the dataclass (of those in `names`, if given): --field-name, its type from the
    annotation, its help text from the field's metadata["help"] (formatted with `help_format`); metadata cli=False
    leaves a field out, and the fields in `hidden` are left out of --help. `parser` may be an argument group."""
    for f in dataclasses.fields(fields_of):
        extra = {k: v for k, v in f.metadata.items() if k not in ("help", "cli")}
        if not f.metadata.get("cli", True) or (names is not None and f.name not in names):
            continue
        flag, text = "--" + f.name.replace("_", "-"), f.metadata["help"].format(**help_format)
        text = argparse.SUPPRESS if f.name in hidden else text
        kind = f.type.split(" |")[0] if isinstance(f.type, str) else f.type.__name__
        if kind == "bool":
            action = "store_true" if f.default is False else argparse.BooleanOptionalAction
            parser.add_argument(flag, action=action, default=f.default, help=text)
        else:
            parser.add_argument(flag, type={"int": int, "float": float, "str": str}[kind], default=f.default,
                                help=text, **extra)


class MetricLog:
    """progress.csv: training metrics (tensors, summed on their device) averaged over each log interval, and
    evaluation scores when there are any."""

    FIELDS = ["step", "time_s", "critic_loss", "actor_loss", "q", "cost_loss", "cost_q", "cost_q_pi",
              "cost_q_above_bound", "relabeled", "norm_reward_mean", "norm_reward_std", "norm_cost_mean",
              "norm_cost_std", "return_mean", "cost_mean", "mc_cost_q", "mc_cost_return", "mc_start_cost_q",
              "mc_start_cost_return", "cost_q_start_mean"]

    def __init__(self, path: Path, resume_step: int, extra_fields: tuple[str, ...] = (),
                 unlogged: tuple[dict, dict] = ({}, {})):
        """On resume, `unlogged` is what the checkpoint at resume_step saved of the sums and counts since the last
        row: they go into the next row, unless the row at resume_step is written already (it holds them then)."""
        self.path = path
        self.fields = self.FIELDS + [name for name in extra_fields if name not in self.FIELDS]
        rows = []
        if path.exists():  # on resume, drop rows logged after the checkpoint so no step appears twice
            rows = [r for r in csv.DictReader(path.open()) if int(r["step"]) <= resume_step]
        self.last_step = max((int(r["step"]) for r in rows), default=-1)  # of the last row written
        sums, counts = unlogged if self.last_step < resume_step else ({}, {})
        self.sums: dict = dict(sums)
        self.counts: dict[str, int] = dict(counts)  # per metric: a hard-filter step with no safe row logs no loss
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, self.fields)
            writer.writeheader()
            writer.writerows(rows)

    def add(self, metrics: dict) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums.get(key, 0) + value  # stays on the device: no sync per update
            self.counts[key] = self.counts.get(key, 0) + 1

    def write(self, step: int, elapsed: float, evaluation: dict | None = None) -> dict:
        row = {"step": step, "time_s": round(elapsed, 1)}
        row |= {key: float(value) / self.counts[key] for key, value in self.sums.items()}
        row |= {key: value for key, value in (evaluation or {}).items() if key in self.fields}
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(row)
        self.sums, self.counts, self.last_step = {}, {}, step
        return row


def plot_progress(progress: Path, png: Path, title: str, cost_limit: float, budget: float | None = None) -> Path:
    """A run's progress.csv as a picture: the evaluations' normalized reward and cost (mean ± std over episodes,
    the budget at 1), and, for a run with a cost critic, its batch means of Q_c and its Monte-Carlo check against
    the budget Eq. 5 compares Q_c with (`budget`). A run without evaluations (--task custom) shows its cost critic,
    or, without one either, its actor's loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(progress.open()))
    evals = [r for r in rows if r.get("norm_reward_mean")]
    critic = [r for r in rows if r.get("cost_q")]
    panels = (["reward", "cost"] if evals else []) + (["critic"] if critic else []) or ["actor_loss"]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels) + 1, 4), squeeze=False)
    ax_of = dict(zip(panels, axes[0]))

    def column(some: list[dict], key: str) -> np.ndarray:
        return np.array([float(r[key]) for r in some])

    for name in ("reward", "cost"):
        if name in ax_of:
            mean, std = column(evals, f"norm_{name}_mean"), column(evals, f"norm_{name}_std")
            ax_of[name].plot(column(evals, "step"), mean, marker=".")
            ax_of[name].fill_between(column(evals, "step"), mean - std, mean + std, alpha=0.2)
            ax_of[name].set_title(f"normalized {name} (mean ± std over episodes)", fontsize=9)
    if "cost" in ax_of:
        ax_of["cost"].axhline(1.0, color="k", linestyle="--", linewidth=1, label=f"the budget, kappa = {cost_limit:g}")
        ax_of["cost"].legend(fontsize=8)
    if "critic" in ax_of:
        ax = ax_of["critic"]
        ax.plot(column(critic, "step"), column(critic, "cost_q"), label="batch mean Q_c(s, a)")
        if not evals and all(r.get("cost_q_pi") for r in critic):  # no env: what the data says, on its own
            ax.plot(column(critic, "step"), column(critic, "cost_q_pi"), label="batch mean Q_c'(s', pi(s'))")
            estimated = [r for r in rows if r.get("cost_q_start_mean")]
            ax.plot(column(estimated, "step"), column(estimated, "cost_q_start_mean"), marker=".",
                    label="the data's first states: mean Q_c(s_0, pi(s_0))")
        checked = [r for r in evals if r.get("mc_cost_q")]
        if checked:
            ax.plot(column(checked, "step"), column(checked, "mc_cost_q"), marker=".",
                    label="episodes: mean Q_c(s, pi(s))")
            ax.plot(column(checked, "step"), column(checked, "mc_cost_return"), marker=".", linestyle=":",
                    label="episodes: discounted cost collected")
        if budget is not None:
            ax.axhline(budget, color="k", linestyle="--", linewidth=1, label=f"Eq. 5 budget {budget:.3g}")
        ax.set_title("the cost critic", fontsize=9)
        ax.legend(fontsize=7)
    if "actor_loss" in ax_of:
        logged = [r for r in rows if r.get("actor_loss")]
        ax_of["actor_loss"].plot(column(logged, "step"), column(logged, "actor_loss"))
        ax_of["actor_loss"].set_title("actor loss (no evaluation, no cost critic)", fontsize=9)
    for ax in axes[0]:
        ax.set_xlabel("updates")
    fig.suptitle(title)
    fig.tight_layout()
    write_atomic(png, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    plt.close(fig)
    return png
