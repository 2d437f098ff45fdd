"""A run's generic plumbing, which knows nothing of the method: checkpoint files and the checks on resuming from
one, the policy as the env sees it, finding a run's data file, the command line's options from a dataclass, threads,
video, and the checks on data and losses that any learner's run makes.

carl.py (the method) imports it; carl_run.py (the command line, resume, eval-only, load_policy, above carl.py) too.
It imports neither: whatever it needs of a run it reads off the run it is given (cfg, step, learner, buffer, task).
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import argparse
import copy
import dataclasses
import json
import math
import os
import pickle
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from collect import find_dataset  # DSRL's file, the project's built one, or a new build
from offline_world import (ActionRange, DataError, Task, __version__, cached_dataset_path, download_dsrl,
                           dsrl_dataset_path, dsrl_file_url, fail, get_task, load_dataset, record_episode,
                           save_atomic)


# ----------------------------------------------------------------------------------------------
# Which script trains which learner, and the command line's options from a dataclass
# ----------------------------------------------------------------------------------------------
# Which script trains (and resumes) each learner: a run names its learner, and a resume by another script names this
LEARNER_SCRIPTS = {"carl": "carl.py", "bc-safe": "baselines.py", "lagrangian": "baselines.py",
                   **{name: "osrl_baselines.py" for name in ("cpq", "coptidice", "bcql", "bearl", "cdt")}}


def script_of(learner: str) -> str | None:
    """The script that trains the learner; None for a name none of them knows."""
    return LEARNER_SCRIPTS.get(learner)


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def as_option(name: str, value) -> str:
    if isinstance(value, bool):
        return flag(name) if value else f"--no-{name.replace('_', '-')}"
    return f"{flag(name)} {value}"


def same_path(given: str | None, saved: str | None) -> bool:
    return given is not None and saved is not None and Path(given).resolve() == Path(saved).resolve()


def given_options(parser: argparse.ArgumentParser, argv: list[str] | None, dests: list[str]) -> set[str]:
    """The options the command line names, whatever their values (a default given explicitly counts): argparse
    leaves alone what a namespace holds already, but for the options it parses."""
    unset = object()
    parsed = parser.parse_args(argv, namespace=argparse.Namespace(**{dest: unset for dest in dests}))
    return {dest for dest, value in vars(parsed).items() if value is not unset}


def changed_options(args: argparse.Namespace, saved: dict, honoured: tuple[str, ...]) -> list[str]:
    """The options on the command line, but for the `honoured` ones, whose values are not the run's, as text."""
    changed = []
    for name, was in saved.items():
        if name not in args.given or name in honoured:
            continue
        value = getattr(args, name)
        if not (same_path(value, was) if name in ("out", "dataset") else value == was):
            changed.append(f"{as_option(name, value)} (the run's: {was})")
    if "method" in args.given and args.method != saved.get("learner"):
        changed.insert(0, f"--method {args.method} (the run's: {saved.get('learner')})")
    return changed


def config_from_args(config: type, args: argparse.Namespace, learner: str):
    names = {f.name for f in dataclasses.fields(config)}
    return config(**{k: v for k, v in vars(args).items() if k in names}, learner=learner)


def out_problem(out: Path) -> str | None:
    """Why a run cannot be written in the folder `out` (which may not exist yet); None if it can."""
    if out.exists() and not out.is_dir():
        return f"{out} exists and is not a directory"
    folder = out if out.exists() else next(parent for parent in out.absolute().parents if parent.exists())
    if not folder.is_dir():
        return f"{out} cannot be made: {folder} is not a directory"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{out} cannot be written: {folder} is not writable"
    return None


def video_problem(path: Path) -> str | None:
    """Why the GIF cannot be written at `path`, checked before the episode is rendered; None if it can."""
    folder = path.absolute().parent
    if not folder.is_dir():
        return "no such folder to write it in"
    if path.is_dir():
        return "it is a directory"
    if not os.access(folder, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return f"{folder if not path.exists() else path} is not writable"
    return None


# ----------------------------------------------------------------------------------------------
# A run's checks: data the networks cannot learn from, a diverged loss
# ----------------------------------------------------------------------------------------------
# past this, a critic's squared errors near float32's largest number (3.4e38) and its gradients' squares past it
VALUE_LIMIT = 1e15


def trainable_data_problem(cfg, task: Task, data: dict[str, np.ndarray]) -> str | None:
    """Why the networks cannot be trained on the data, in one line; None if they can."""
    where = cfg.dataset or "the data"
    if task.obs_dim == 0 or task.act_dim == 0:
        return f"{where}: {'observations' if task.obs_dim == 0 else 'actions'} have 0 columns: nothing to learn from"
    for key, name in (("rewards", "R_max"), ("costs", "c_max")):
        largest = float(np.abs(data[key]).max())
        if largest / (1 - cfg.gamma) > VALUE_LIMIT:
            return (f"{where}: {key} reach {largest:.3g}, so values up to {name}/(1-gamma) = "
                    f"{largest / (1 - cfg.gamma):.3g}: past {VALUE_LIMIT:g}, float32's squared errors overflow; "
                    f"rescale the {key}")
    return None


def stop_if_diverged(row: dict) -> None:
    """FloatingPointError, in one line, where a loss of the log row is NaN or inf: the run cannot recover."""
    broken = [f"{key} {value}" for key, value in row.items() if "loss" in key and not math.isfinite(value)]
    if broken:
        raise FloatingPointError(f"at step {row['step']} {', '.join(broken)}: training diverged and stops here "
                                 f"(progress.csv has its rows; checkpoint.pt is the last saved before)")


# ----------------------------------------------------------------------------------------------
# Checkpoints and resume
# ----------------------------------------------------------------------------------------------
RENAMED_OPTIONS = {"policy_updates": "backbone_updates"}  # config keys of runs saved by earlier versions


class CheckpointError(DataError, ValueError):
    """A checkpoint or run folder that cannot be used; the message names it and the problem, in one line."""


def checkpoint_of(run) -> dict:
    """Everything a resumed run needs to go on as if it had not stopped, and a saved policy to be rebuilt."""
    return {"config": dataclasses.asdict(run.cfg), "step": run.step, "train_time": run.train_time,
            "unlogged": run.unlogged,
            "learner": run.learner.state_dict(), "actor": run.learner.actor.state_dict(),
            "obs_mean": run.buffer.obs_mean, "obs_std": run.buffer.obs_std,
            "dims": (run.task.obs_dim, run.task.act_dim),  # what --task custom's policy is rebuilt with
            "max_steps": run.task.max_steps,  # and its T (the file's longest episode), for --threshold's budgets
            "action_range": None if run.action_range is None else dataclasses.astuple(run.action_range),
            "generator": run.generator.get_state(), "torch_rng": torch.get_rng_state(),
            "version": __version__}


def save_checkpoint(run, path: Path) -> None:
    save_atomic(checkpoint_of(run), path)


def restore(run, state: dict, path: Path) -> None:
    """The run as checkpoint_of saw it; CheckpointError where the checkpoint does not fit the run."""
    run.step, run.train_time = state["step"], state["train_time"]
    sums, counts = state.get("unlogged", ({}, {}))  # not in checkpoints before 2026-12-18
    run.unlogged = ({key: value.to(run.device) if torch.is_tensor(value) else value
                     for key, value in sums.items()}, counts)
    try:
        run.learner.load_state_dict(state["learner"])
        torch.set_rng_state(state["torch_rng"])
    except (RuntimeError, KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: its networks do not fit the run's config, a damaged checkpoint "
                              f"({type(err).__name__}: {one_line(err)})") from None
    restore_generator(run, state, path)


def restore_generator(run, state: dict, path: Path) -> None:
    """The batch sampler's random stream as saved; a run saved on another kind of device (CUDA's Philox state
    cannot go into a CPU generator, nor the reverse) goes on with a stream seeded by its seed and step."""
    saved, here = state["config"]["device"], run.device
    if torch.device(saved).type == here.type:
        try:
            return run.generator.set_state(state["generator"])
        except (RuntimeError, TypeError) as err:
            raise CheckpointError(f"{path}: its random generator's state is not a {here.type} generator's, a "
                                  f"damaged checkpoint ({one_line(err)})") from None
    seed = int(np.random.SeedSequence([run.cfg.seed, run.step]).generate_state(1)[0])
    run.generator.manual_seed(seed)
    print(f"note: the run was on {saved}, this resume is on {here}: its batches are drawn from a new random stream "
          f"(a {torch.device(saved).type} generator's state does not load into a {here.type} one), so it goes on, "
          f"but not as it would have on {saved}", file=sys.stderr)


def one_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return lines[-1] if lines else type(err).__name__


# what a checkpoint holds besides tensors and plain types: numpy's arrays (observation statistics, action ranges,
# CDT's RNG state); torch.load with weights_only=True refuses every other object, which could run code
SAFE_GLOBALS = [np.zeros(1).__reduce__()[0], np.ndarray, np.dtype] + [
    type(np.dtype(kind)) for kind in (np.float16, np.float32, np.float64, np.int32, np.int64, np.uint8, np.uint32,
                                      np.bool_)]


POLICY_KEYS = ("config", "actor", "obs_mean", "obs_std")


RESUME_KEYS = ("step", "train_time", "learner", "generator", "torch_rng")


def load_checkpoint(path: Path, needs: tuple[str, ...] = POLICY_KEYS) -> dict:
    """The checkpoint, its config's keys renamed to today's names; CheckpointError, in one line, where the file is
    not one of this project's checkpoints or lacks the keys `needs`."""
    if not Path(path).is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            state = torch.load(path, map_location="cpu", weights_only=True)  # load_state_dict moves tensors later
    except pickle.UnpicklingError as err:
        if "global" in str(err).lower():
            raise CheckpointError(f"{path}: holds objects other than tensors, numbers and arrays, which could run "
                                  f"code; not a checkpoint of this project's, and not loaded") from None
        raise CheckpointError(f"{path}: not a readable checkpoint ({one_line(err)})") from None
    except Exception as err:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: {one_line(err)})") from None
    if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
        what = "a dict without a run's config" if isinstance(state, dict) else f"a {type(state).__name__}"
        raise CheckpointError(f"{path}: holds {what}, not a checkpoint of carl.py's, baselines.py's or "
                              f"osrl_baselines.py's")
    missing = [key for key in (*POLICY_KEYS, *needs) if key not in state]
    if missing:
        raise CheckpointError(f"{path}: a damaged checkpoint, without {', '.join(dict.fromkeys(missing))}")
    state["config"] = {RENAMED_OPTIONS.get(key, key): value for key, value in state["config"].items()}
    return state


def saved_config(config: type, state: dict, path: Path, **changes):
    """The checkpoint's config as `config`, with `changes`; CheckpointError where the saved one does not fit."""
    try:
        return config(**(state["config"] | changes))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: its config does not fit this version's ({one_line(err)})") from None


def checkpoint_dims(state: dict) -> tuple[int, int]:
    """The observation and action sizes the run's networks were built for."""
    if "dims" in state:
        return tuple(state["dims"])
    task = get_task(state["config"]["task"])  # checkpoints from before 2026-12-20, all of DSRL tasks
    return task.obs_dim, task.act_dim


def run_record(out: Path) -> dict:
    """The run folder's config.json ({} where there is none); CheckpointError where it is not a run's."""
    path = out / "config.json"
    if not path.is_file():
        return {}
    try:
        record = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: not a run's config.json ({one_line(err)})") from None
    if not isinstance(record, dict):
        raise CheckpointError(f"{path}: holds a {type(record).__name__}, not a run's config")
    return record


def refuse_resume_on_other_data(out: Path, path: Path, sha256: str) -> None:
    """A resumed run must go on with the file it started on: the same path can hold another build (a new machine
    rebuilds the dataset, and builds differ between CPUs)."""
    started_on = run_record(out).get("dataset_sha256")
    if started_on and started_on != sha256:
        fail(f"{out} started on a file of sha256 {started_on}..., and {path} is {sha256}...: resuming would train "
             f"on two datasets; put the run's own file there or start a new run")


# ----------------------------------------------------------------------------------------------
# A trained policy as the env sees it, and watched (--video)
# ----------------------------------------------------------------------------------------------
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


def make_env_cost_q(cost_critic, obs_mean: np.ndarray, obs_std: np.ndarray,
                    device: torch.device) -> EnvCostQ:
    return EnvCostQ(cost_critic.net, ObservationNormalizer(obs_mean, obs_std, device))


def save_video(policy, task: Task, seed: int, path: str) -> None:
    try:
        episode_return, episode_cost = record_episode(policy, task, seed, Path(path))
    except Exception as err:  # e.g. MuJoCo without an OpenGL it can use
        fail(f"--video: {task.env_id} could not be rendered ({type(err).__name__}: {err}); Safety-Gymnasium "
             f"needs MUJOCO_GL=egl or osmesa with that library installed")
    print(f"{path}: the first evaluation episode, return {episode_return:.1f}, cost {episode_cost:.1f}",
          file=sys.stderr)


# ----------------------------------------------------------------------------------------------
# A run's machine and data: threads, and where its file comes from
# ----------------------------------------------------------------------------------------------
def use_threads(threads: int | None) -> None:
    if not threads:
        return
    torch.set_num_threads(threads)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1  # Linux
    if threads > cores:
        print(f"warning: --threads {threads} on {cores} CPU cores: torch's threads then wait on each other "
              f"and a run crawls; one thread per core, all runs together", file=sys.stderr)


DATA_SOURCES = {"dsrl-host": "DSRL's file, downloaded from", "dsrl-file": "DSRL's file, in DSRL's folder",
                "built": "built by collect.py", "user": "the user's own"}  # config.json's dataset_source, in words


def find_data(cfg, task: Task | None) -> tuple[Path, dict, dict]:
    """The run's file (--dataset; else the task's: DSRL's, fetched where --download asks for it and it is not here,
    else the built one, which may be built: collect.py), its arrays, and where it came from (for config.json)."""
    if cfg.dataset:
        path = Path(cfg.dataset)
    elif cfg.download and not dsrl_dataset_path(task).is_file():
        try:
            path = download_dsrl(task)
        except KeyboardInterrupt:
            print("\ninterrupted: the download stopped; the same command goes on from where it stopped",
                  file=sys.stderr)
            raise SystemExit(130)
        return path, load_dataset(path, task), {"dataset_source": "dsrl-host", "dataset_url": dsrl_file_url(task)}
    else:
        path = find_dataset(cfg.task)
    return path, load_dataset(path, task), {"dataset_source": data_source(path, task)}


def data_source(path: Path, task: Task | None) -> str:
    """Where a file found on disk came from, by its place: DSRL's file, collect.py's folder (its default build and
    the ones beside it, such as DSRL's recipe's), or elsewhere (the user's)."""
    if task is not None and path.resolve() == dsrl_dataset_path(task).resolve():
        return "dsrl-file"
    if task is not None and path.resolve().parent == cached_dataset_path(task).resolve().parent:
        return "built"
    return "user"
