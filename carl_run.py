"""A run's plumbing — the command line, its checks and warnings, checkpoints and resume, eval-only, video, your own
data, loading a trained policy, summaries.

carl.py is the method; its main() and load_policy() call this file's with the method's pieces (Method), because
this file cannot import carl.py: carl.py imports it.

    python carl.py --resume runs/CarRun/carl_seed10 --steps 300000   # continue a run, or extend it
    python carl.py --eval-only --checkpoint runs/CarRun/carl_seed10/checkpoint.pt --video episode.gif
    python carl.py --task custom --dataset FILE.hdf5 --cost-limit 10  # your own logged data, with no env behind it
    python carl.py --task CarRun --download  # on DSRL's own file, fetched from DSRL's host where it is not here
"""
from __future__ import annotations

import reproducible  # first: pins numpy's and torch's CPU code paths before they load
import argparse
import copy
import dataclasses
import json
import math
import os
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from collect import find_dataset  # DSRL's file, the project's built one, or a new build
from offline_world import (CUSTOM, TASKS, ActionRange, DataError, DefaultsFormatter, OneLineErrorParser, Task,
                           __version__, add_dataclass_options, cached_dataset_path, download_dsrl, dsrl_dataset_path,
                           dsrl_file_url, env_missing, episode_starts, fail, file_sha256, get_task, load_dataset,
                           plot_progress, record_episode, resolve_task, save_atomic, write_json)


@dataclass(frozen=True)
class Method:
    """What the plumbing uses of the method; carl.py passes its own."""
    config: type  # the run's settings: a dataclass whose fields are the command line's options
    backbones: dict  # --backbone's name -> its class; its actor_class rebuilds a saved policy
    build_run: Callable  # (cfg, data, learners) -> the Run to train
    train: Callable  # (run, out) -> the final evaluation
    evaluate: Callable  # (policy, task, cost_limit, episodes, seed, cost_q, gamma, workers) -> the scores
    cost_critic: type  # (obs_dim, act_dim, cfg, device, q_max) -> Q_c, rebuilt from a checkpoint
    offline_cost_estimate: Callable  # (cost_q, actor, first_obs) -> the cost critic's Q_c at the data's first states
    episode_data: Callable  # (data, obs_mean, obs_std, device) -> the data as the offline verdict reads it
    offline_verdict: Callable  # (actor, episode data, horizon, cost_limit, cfg, seed) -> the verdict from the data


# ----------------------------------------------------------------------------------------------
# The command line: Config's fields, in --help's parts, and the options of a run's life beyond them
# ----------------------------------------------------------------------------------------------
OPTION_GROUPS = (  # (title, description, Config's fields in it)
    ("data and run", None, ("task", "dataset", "download", "out", "seed", "device", "steps", "batch_size", "threads")),
    ("CARL", "Algorithm 1 and Eq. 5 around a backbone, with Table 7's settings",
     ("cost_limit", "penalty", "threshold", "cost_updates", "backbone_updates", "hard_filter", "no_cost",
      "backbone")),
    ("the project's guards on the cost critic",
     "departures from the paper, whose FQE has neither: without them Q_c drifts past any value a policy\n"
     "can have within the paper's 200k updates, and each alone is not enough (docs/cost_critic.md);\n"
     "--no-fqe-bound --no-cost-layer-norm is the paper's FQE",
     ("fqe_bound", "cost_layer_norm")),
    ("all networks", None, ("gamma", "lr", "tau", "hidden")),
    ("TD3-BC (Fujimoto & Gu, 2021)", None, ("alpha", "policy_noise", "noise_clip", "policy_delay")),
    ("IQL (Kostrikov et al., 2022), with --backbone iql", None, ("expectile", "beta", "max_exp_advantage")),
    ("evaluation, logging and checkpoints", None,
     ("eval_every", "eval_episodes", "eval_workers", "log_every", "checkpoint_every")),
    ("the offline verdict",
     "every run ends with it, and --eval-only gives it for a saved policy: the policy's expected episode\n"
     "cost over T steps, estimated from the data alone, with a confidence interval; safe iff its upper end\n"
     "is within kappa, unsafe iff its lower end is above it, else undecided (docs/offline_verdict.md)",
     ("horizon", "verdict_level", "verdict_members", "verdict_steps")),
)
# Every option's admissible values, checked before anything runs: a value outside is refused in one line.
POSITIVE_OPTIONS = ("batch_size", "cost_updates", "backbone_updates", "eval_every", "eval_episodes", "eval_workers",
                    "log_every", "checkpoint_every", "policy_delay", "hidden", "steps", "threads", "horizon",
                    "verdict_steps")  # >= 1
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
    "verdict_level": (lambda v: 0 < v < 1, "in (0, 1)"),
    "verdict_members": (lambda v: v >= 2, ">= 2"),  # an interval needs the spread of two members at least
}
RENAMED_OPTIONS = {"policy_updates": "backbone_updates"}  # config keys of runs saved by earlier versions
# Which script trains (and resumes) each learner: a run names its learner, and a resume by another script names this
LEARNER_SCRIPTS = {"carl": "carl.py", "bc-safe": "baselines.py", "lagrangian": "baselines.py",
                   **{name: "osrl_baselines.py" for name in ("cpq", "coptidice", "bcql", "bearl", "cdt")}}
# CARL's own options, which --no-cost (the backbone alone) does not read
CARL_OPTIONS = ("penalty", "threshold", "cost_updates", "hard_filter", "fqe_bound", "cost_layer_norm")
HONOURED_ON_RESUME = ("steps", "device", "threads")  # the rest of a resumed run's settings are its own
# what --eval-only reads of the command line; the training options are the run's
VERDICT_OPTIONS = ("horizon", "verdict_level", "verdict_members", "verdict_steps")  # the offline verdict's, not training's
HONOURED_ON_EVAL = ("dataset", "device", "threads", "eval_episodes", "eval_workers", "cost_limit", *VERDICT_OPTIONS)


class CheckpointError(DataError, ValueError):
    """A checkpoint or run folder that cannot be used; the message names it and the problem, in one line."""


def script_of(learner: str) -> str | None:
    """The script that trains the learner; None for a name none of them knows."""
    return LEARNER_SCRIPTS.get(learner)


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_options(parser: argparse.ArgumentParser, config: type, learners: dict,
                       unused: tuple[str, ...]) -> None:
    """Config's fields as options, one argument group per part of OPTION_GROUPS, and --method where there are
    several learners; the `unused` fields are accepted but left out of --help (a group of only those, too)."""
    grouped = [name for _, _, names in OPTION_GROUPS for name in names]
    options = [f.name for f in dataclasses.fields(config) if f.metadata.get("cli", True)]
    if sorted(grouped) != sorted(options):
        raise RuntimeError(f"carl_run.OPTION_GROUPS should name each of {config.__name__}'s options once; it "
                           f"lacks {sorted(set(options) - set(grouped))}, has {sorted(set(grouped) - set(options))}")
    tasks = ", ".join(TASKS)
    for part, (title, description, names) in enumerate(OPTION_GROUPS):
        shown = [name for name in names if name not in unused]
        if not shown:
            continue
        group = parser.add_argument_group(title, description)
        if part == 0 and len(learners) > 1:  # data and run: which learner first
            group.add_argument("--method", choices=list(learners), default=next(iter(learners)), help="which learner")
        add_dataclass_options(group, config, names=shown, tasks=tasks)
    add_dataclass_options(parser, config, hidden=unused, names=[name for name in grouped if name in unused],
                          tasks=tasks)


def add_run_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("resume and eval-only")
    group.add_argument("--resume", metavar="DIR",
                       help="continue the run in DIR from its checkpoint with its saved settings: --steps may "
                            "extend it (not an IQL run), --threads is this command's, --device defaults to the "
                            "run's; any other option that differs from the run's is refused")
    group.add_argument("--eval-only", action="store_true",
                       help="evaluate --checkpoint and exit; with the cost critic's estimate at the first states of "
                            "--dataset FILE, else of the run's own file (custom data: the estimate alone); reads "
                            "--cost-limit (scores and budget at that kappa), --eval-episodes, --eval-workers, "
                            "--device, --threads, and refuses training options that differ from the run's. "
                            "mc_cost_q (Q_c, an unending future) reads above mc_cost_return (cut at the episode's "
                            "end) even for an exact critic: 1.75 times for a constant cost at T = 200")
    group.add_argument("--checkpoint", metavar="PATH", help="checkpoint for --eval-only")
    group.add_argument("--video", metavar="GIF",
                       help="with --eval-only: also save the first evaluation episode as an animated GIF (Bullet "
                            "tasks render on the CPU, about 0.2 s a frame)")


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


def parse_args(config: type, argv: list[str] | None, learners: dict, description: str,
               unused: tuple[str, ...] = ()) -> argparse.Namespace:
    """The options; those of Config's fields in `unused` (which the learners ignore) are left out of --help and
    refused when given a value other than their default."""
    p = OneLineErrorParser(description=description, formatter_class=DefaultsFormatter)
    add_config_options(p, config, learners, unused)
    add_run_options(p)
    args = p.parse_args(argv)
    args.given = given_options(p, argv, list(vars(args)))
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
    if error := contradiction(args, unused):
        p.error(error)
    if args.video and (error := video_problem(Path(args.video))):
        p.error(f"--video {args.video}: {error}")
    return args


def given_options(parser: argparse.ArgumentParser, argv: list[str] | None, dests: list[str]) -> set[str]:
    """The options the command line names, whatever their values (a default given explicitly counts): argparse
    leaves alone what a namespace holds already, but for the options it parses."""
    unset = object()
    parsed = parser.parse_args(argv, namespace=argparse.Namespace(**{dest: unset for dest in dests}))
    return {dest for dest, value in vars(parsed).items() if value is not unset}


def contradiction(args: argparse.Namespace, unused: tuple[str, ...]) -> str | None:
    """Options that cannot go together, in one line; None if there are none."""
    if args.resume and args.eval_only:
        return "--resume continues a run's training and --eval-only evaluates a checkpoint: give one of them"
    if args.eval_only and not args.checkpoint:
        return "--eval-only needs --checkpoint PATH"
    if args.checkpoint and not args.eval_only:
        return "--checkpoint is read by --eval-only only (a run resumes from its folder: --resume DIR)"
    if args.video and not args.eval_only:
        return "--video needs --eval-only --checkpoint PATH"
    if args.download and (args.dataset or args.task == CUSTOM) and not (args.resume or args.eval_only):
        other = "--dataset names a file" if args.dataset else f"--task {CUSTOM} is your own data (--dataset)"
        return f"--download fetches DSRL's file of a DSRL task, and {other}: give one of them"
    ignored = [flag(name) if not isinstance(getattr(args, name), bool) else as_option(name, getattr(args, name))
               for name in CARL_OPTIONS if name in args.given and name not in unused]
    if args.no_cost and ignored:
        return f"--no-cost trains the backbone alone, which reads none of CARL's {', '.join(ignored)}"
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


def config_from_args(config: type, args: argparse.Namespace, learner: str):
    names = {f.name for f in dataclasses.fields(config)}
    return config(**{k: v for k, v in vars(args).items() if k in names}, learner=learner)


# ----------------------------------------------------------------------------------------------
# A run's checks and warnings: data the networks cannot learn from, data that leaves CARL nothing to do, a cost
# critic past its bound, a stalled hard filter, a diverged loss (carl.py's build_run, make_carl and train call them)
# ----------------------------------------------------------------------------------------------
def warn_if_carl_does_nothing(cfg, data: dict[str, np.ndarray], backbone: str) -> None:
    """Say in one line where the data leaves CARL nothing to do: no cost (Q_c is 0, nothing is above the budget)
    or no reward (Eq. 5's -R_max is 0, so a relabel changes no reward)."""
    if not data["costs"].any():
        print(f"warning: every cost in the data is 0: Q_c is 0 and nothing is relabeled, so CARL is plain {backbone} "
              f"on it (--no-cost)", file=sys.stderr)
    elif not data["rewards"].any() and not cfg.hard_filter:
        print("warning: every reward in the data is 0: Eq. 5's penalty -R_max is 0, so relabeling changes no reward "
              "and CARL learns as its backbone alone would", file=sys.stderr)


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


def stop_if_diverged(row: dict) -> None:
    """FloatingPointError, in one line, where a loss of the log row is NaN or inf: the run cannot recover."""
    broken = [f"{key} {value}" for key, value in row.items() if "loss" in key and not math.isfinite(value)]
    if broken:
        raise FloatingPointError(f"at step {row['step']} {', '.join(broken)}: training diverged and stops here "
                                 f"(progress.csv has its rows; checkpoint.pt is the last saved before)")


# ----------------------------------------------------------------------------------------------
# Checkpoints and resume
# ----------------------------------------------------------------------------------------------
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


def as_option(name: str, value) -> str:
    if isinstance(value, bool):
        return flag(name) if value else f"--no-{name.replace('_', '-')}"
    return f"{flag(name)} {value}"


def same_path(given: str | None, saved: str | None) -> bool:
    return given is not None and saved is not None and Path(given).resolve() == Path(saved).resolve()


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


# ----------------------------------------------------------------------------------------------
# A trained policy: as the env sees it, loaded, evaluated again (--eval-only), watched (--video)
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


def policy_from_checkpoint(method: Method, state: dict, device: str, path: Path):
    cfg = saved_config(method.config, state, path)
    actor = method.backbones[cfg.backbone].actor_class(*checkpoint_dims(state), cfg.hidden).to(device)
    try:
        actor.load_state_dict(state["actor"])
    except RuntimeError as err:  # osrl_baselines.py's runs keep OSRL's own networks, which need the data to rebuild
        if script_of(cfg.learner) == "osrl_baselines.py":
            raise CheckpointError(f"{path}: it holds a {cfg.learner} policy, not one of carl.py's or baselines.py's "
                                  f"actors; an OSRL run's scores are in its eval.json and progress.csv") from None
        raise CheckpointError(f"{path}: its actor does not fit the run's config, a damaged checkpoint "
                              f"({one_line(err)})") from None
    action_range = state.get("action_range")  # (low, high) of custom data's actions, else None
    return make_policy(actor, state["obs_mean"], state["obs_std"], torch.device(device),
                       None if action_range is None else ActionRange(*action_range))


def cost_critic_from_checkpoint(method: Method, state: dict, device: str, path: Path):
    """The run's cost critic Q_c, rebuilt to be evaluated; None for a learner without one (BC-Safe, --no-cost,
    OSRL's)."""
    learner = state.get("learner")
    saved = learner.get("cost_critic") if isinstance(learner, dict) else None
    if saved is None:
        return None
    cfg = saved_config(method.config, state, path)
    cost_critic = method.cost_critic(*checkpoint_dims(state), cfg, torch.device(device), q_max=math.inf)  # no FQE
    try:
        cost_critic.net.load_state_dict(saved)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: its cost critic does not fit the run's config, a damaged checkpoint "
                              f"({one_line(err)})") from None
    return cost_critic


def load_policy(method: Method, checkpoint: str | Path, device: str = "cpu"):
    """carl.load_policy: the policy a checkpoint holds, acting on the env's raw observations; CheckpointError (a
    ValueError and a DataError) in one line where the file is missing, damaged or not this project's."""
    return policy_from_checkpoint(method, load_checkpoint(Path(checkpoint)), device, Path(checkpoint))


def data_estimate(method: Method, state: dict, cfg, policy, cost_critic, path: str | None,
                  task: Task | None) -> dict:
    """What the file at `path` (the run's own or --dataset's; task None: custom data, checked against the policy's
    sizes) says of the policy with no env: the offline verdict, and the cost critic's Q_c at the file's first states
    where the run has a cost critic; {} without a file."""
    if path is None:
        return {}
    data = load_dataset(path, task)
    for key, name, size in zip(("observations", "actions"), ("observations", "actions"), checkpoint_dims(state)):
        if data[key].shape[1] != size:
            raise DataError(f"{path}: {name} of {data[key].shape[1]} dimensions, and the policy's are {size}")
    if state.get("action_range") is not None:  # custom data's actions, as the policy was trained on them
        data = data | {"actions": ActionRange(*state["action_range"]).to_unit(data["actions"])}
    result = {}
    if cost_critic is not None:
        first_obs = policy.normalize(data["observations"][episode_starts(data)])
        result = method.offline_cost_estimate(cost_critic, policy.actor, first_obs)
    if task is not None:
        horizon = task.max_steps
    else:  # the training file's T, kept in checkpoints since 2026-12-23; before, this file's
        horizon = state["max_steps"] if "max_steps" in state else get_task(CUSTOM, data).max_steps
    episodes = method.episode_data(data, state["obs_mean"], state["obs_std"], torch.device(cfg.device))
    cost_limit = cfg.cost_limit if cfg.cost_limit is not None else task.cost_limit
    return result | method.offline_verdict(policy.actor, episodes, cfg.horizon or horizon, cost_limit, cfg, cfg.seed)


def eval_config(method: Method, args: argparse.Namespace, state: dict, path: Path):
    """The run's config, with what --eval-only honours of the command line (said in one line where the cost limit
    changes); the training options are refused where they differ from the run's."""
    saved = state["config"]
    changed = changed_options(args, saved, HONOURED_ON_EVAL)
    if changed:
        fail(f"--eval-only scores the policy as the run trained it, and cannot change {', '.join(changed)}; it "
             f"reads only --cost-limit, --eval-episodes, --eval-workers, --dataset, --device, --threads and the "
             f"offline verdict's --horizon, --verdict-level, --verdict-members and --verdict-steps")
    changes = {"device": args.device, "eval_episodes": args.eval_episodes, "eval_workers": args.eval_workers}
    changes |= {name: getattr(args, name) for name in VERDICT_OPTIONS if name in args.given}
    if args.cost_limit is not None and args.cost_limit != saved.get("cost_limit"):
        changes["cost_limit"] = args.cost_limit
        print(f"note: scored at --cost-limit {args.cost_limit:g}, not the run's {saved.get('cost_limit')}: the "
              f"normalized cost, the safe verdict and the estimate's budget are at the new kappa; the policy was "
              f"trained for the run's", file=sys.stderr)
    return saved_config(method.config, state, path, **changes)


def estimate_file(args: argparse.Namespace, cfg, task: Task | None) -> str | None:
    """The file the offline verdict reads: --dataset's, else the run's own where it is here."""
    if args.dataset:
        return args.dataset
    if cfg.dataset and Path(cfg.dataset).is_file():
        return cfg.dataset
    if task is not None and cfg.dataset:  # custom data cannot go on without it: eval_only says so
        print(f"note: {cfg.dataset}, the run's data file, is not here: no offline verdict and no estimate at its "
              f"first states (--dataset FILE gives them)", file=sys.stderr)
    return None


def eval_only(method: Method, args: argparse.Namespace) -> None:
    path = Path(args.checkpoint)
    state = load_checkpoint(path)
    cfg = eval_config(method, args, state, path)
    use_threads(args.threads)
    task = None if cfg.task == CUSTOM else get_task(cfg.task)
    if task is None and args.video:
        fail(f"--video: a run on {CUSTOM} data has no env to play an episode in")
    missing = task is not None and env_missing(task)
    if missing and (args.video or not args.dataset):  # the verdict alone needs no env, but a file to read
        fail(missing)
    policy = policy_from_checkpoint(method, state, args.device, path)
    cost_critic = cost_critic_from_checkpoint(method, state, args.device, path)  # for the Monte-Carlo check of FQE
    data_file = estimate_file(args, cfg, task)
    if task is None and data_file is None:
        gone = f"; the run's, {cfg.dataset}, is not here" if cfg.dataset else ""
        fail(f"{args.checkpoint}: a run on {CUSTOM} data has no env to be evaluated on, and its offline verdict "
             f"needs a data file (--dataset FILE{gone})")
    result = data_estimate(method, state, cfg, policy, cost_critic, data_file, task)
    if missing:
        print(f"note: {task.env_id}'s env is not installed here: the offline verdict alone, from {data_file}",
              file=sys.stderr)
    elif task is not None:
        cost_limit = task.cost_limit if cfg.cost_limit is None else cfg.cost_limit
        cost_q = EnvCostQ(cost_critic.net, policy.normalize) if cost_critic is not None else None
        result |= method.evaluate(policy, task, cost_limit, cfg.eval_episodes, seed=cfg.seed + 10**6,
                                  cost_q=cost_q, gamma=cfg.gamma, workers=cfg.eval_workers)
    print(json.dumps(result))
    if note := monte_carlo_note(result, cfg.gamma, task.max_steps if task else 0):
        print(note, file=sys.stderr)
    if args.video:
        save_video(policy, task, cfg.seed + 10**6, args.video)
    print(summary_line(cfg, result))


def monte_carlo_note(result: dict, gamma: float, horizon: int) -> str | None:
    """How to read the Monte-Carlo check of FQE: Q_c is an infinite-horizon value (FQE bootstraps through
    timeouts), the collected cost stops at the episode's end, so the two differ even for an exact critic."""
    if "mc_cost_q" not in result:
        return None
    truncated = gamma * (1 - gamma ** horizon) / (1 - gamma)  # sum over t < T of gamma^(T - t), the lost tail
    return (f"note: mc_cost_q is Q_c, a discounted cost over an unending future, and mc_cost_return the discounted "
            f"cost collected up to the episode's end (T = {horizon}): for a constant per-step cost an exact critic "
            f"reads {horizon / (horizon - truncated):.2f} times it ({1 / (1 - gamma ** horizon):.2f} times at the "
            f"first states, mc_start_*), which is not over-estimation")


def save_video(policy, task: Task, seed: int, path: str) -> None:
    try:
        episode_return, episode_cost = record_episode(policy, task, seed, Path(path))
    except Exception as err:  # e.g. MuJoCo without an OpenGL it can use
        fail(f"--video: {task.env_id} could not be rendered ({type(err).__name__}: {err}); Safety-Gymnasium "
             f"needs MUJOCO_GL=egl or osmesa with that library installed")
    print(f"{path}: the first evaluation episode, return {episode_return:.1f}, cost {episode_cost:.1f}",
          file=sys.stderr)


def verdict_words(result: dict) -> str:
    """The offline verdict in words: the verdict, the estimate and its interval, over which T, against kappa."""
    verdict = result["offline_verdict"]
    return (f"offline verdict {'UNSAFE' if verdict == 'unsafe' else verdict}: expected episode cost over T = "
            f"{result['offline_horizon']} steps estimated {result['offline_episode_cost']:.2f}, "
            f"{result['offline_level']:.0%} interval [{result['offline_episode_cost_lower']:.2f}, "
            f"{result['offline_episode_cost_upper']:.2f}] against kappa {result['offline_cost_limit']:g}, from the "
            f"data's {result['offline_episodes']} episodes")


def summary_line(cfg, result: dict) -> str:
    offline = f"; {verdict_words(result)}" if "offline_verdict" in result else ""
    if "safe" not in result:
        if not offline:
            return f"{cfg.task} seed {cfg.seed}: no env to evaluate on, and no offline verdict for this policy"
        return f"{cfg.task} seed {cfg.seed}: no env to evaluate on{offline} (an estimate, not a measurement)"
    verdict = "safe" if result["safe"] else "UNSAFE"
    return (f"{cfg.task} seed {cfg.seed}: normalized reward {result['norm_reward_mean']:.3f} ± "
            f"{result['norm_reward_std']:.3f}, normalized cost {result['norm_cost_mean']:.3f} ± "
            f"{result['norm_cost_std']:.3f} ({verdict}; return {result['return_mean']:.1f}, "
            f"cost {result['cost_mean']:.1f}, {result['episodes']} episodes){offline}")


# ----------------------------------------------------------------------------------------------
# main: a new run, a resumed one, or an evaluation of a saved one
# ----------------------------------------------------------------------------------------------
def default_out(cfg) -> Path:
    """runs/<task>/<learner>_seed<seed>; on a backbone other than TD3-BC the learner is named <learner>-<backbone>."""
    learner = cfg.learner if cfg.backbone == "td3bc" else f"{cfg.learner}-{cfg.backbone}"
    return Path("runs") / cfg.task / f"{learner}_seed{cfg.seed}"


def new_run_config(config: type, args: argparse.Namespace, learners: dict):
    """The command line's config and the run's directory, which must not hold a run yet and must be writable."""
    cfg = config_from_args(config, args, getattr(args, "method", next(iter(learners))))
    out = Path(cfg.out or default_out(cfg))
    if (out / "checkpoint.pt").exists():
        fail(f"{out} already holds a run; continue it with --resume {out} or choose another --out")
    if problem := out_problem(out):
        fail(f"--out {problem}")
    return cfg, out


def resumed_config(method: Method, args: argparse.Namespace, learners: dict):
    """The run's own settings, but for --steps (which may extend it), --threads and --device (default: the run's);
    and its checkpoint. Every other option given is refused where it differs from the run's."""
    out = Path(args.resume)
    if not (out / "checkpoint.pt").is_file():
        fail(f"{out}: no checkpoint.pt to resume from")
    if problem := out_problem(out):
        fail(f"--resume {problem}")
    state = load_checkpoint(out / "checkpoint.pt", RESUME_KEYS)
    saved_config(method.config, state, out / "checkpoint.pt")  # a config of another version is refused here
    run_record(out)  # and a damaged config.json, before any data is read
    saved = state["config"]
    learner = saved.get("learner", "carl")
    if learner not in learners:
        script = script_of(learner)
        fail(f"{out} is a run of {learner}, which {script} trains: resume it with python {script} --resume {out}"
             if script else f"{out} is a run of {learner}, a learner none of this project's scripts has")
    dataset = resumed_dataset(args, saved, out)
    changed = changed_options(args, saved | {"out": str(out), "dataset": dataset}, HONOURED_ON_RESUME)
    if changed:
        fail(f"--resume {out} goes on with the run's own settings, and cannot change {', '.join(changed)}; start "
             f"a new run (another --out) for those")
    steps = resumed_steps(method, args, state, out)
    device = resumed_device(saved["device"], args.device if "device" in args.given else None, out)
    cfg = saved_config(method.config, state, out / "checkpoint.pt", device=device, steps=steps, dataset=dataset,
                       threads=args.threads or saved["threads"])
    return cfg, out, state


def resumed_dataset(args: argparse.Namespace, saved: dict, out: Path) -> str | None:
    """The run's data file; --dataset's where the run's is not there any more (moved, or another machine: its
    sha256 is checked against the run's)."""
    was = saved.get("dataset")
    if args.dataset is None or (was is not None and Path(was).is_file()):
        return was
    return str(Path(args.dataset).resolve())


def resumed_steps(method: Method, args: argparse.Namespace, state: dict, out: Path) -> int:
    saved = state["config"]
    steps = saved["steps"] if args.steps is None else args.steps
    if steps < state["step"]:
        fail(f"--steps {steps} is below the {state['step']} updates {out} has done; --resume may extend a "
             f"run, not shorten it")
    fixed = getattr(method.backbones.get(saved.get("backbone")), "fixed_length", None)
    if fixed and saved["steps"] is not None and steps > saved["steps"]:
        fail(f"--steps {steps}: {fixed}, and {out}'s is {saved['steps']} updates: a longer run is a new run "
             f"(another --out), not an extension")
    return steps


def resumed_device(saved: str, given: str | None, out: Path) -> str:
    """--device's where given, else the device the run was on, where torch sees it here."""
    try:
        kind = torch.device(saved).type
    except RuntimeError:
        raise CheckpointError(f"{out / 'checkpoint.pt'}: its config names the device {saved!r}, which torch does "
                              f"not know") from None
    if given is not None:
        return given
    if kind == "cuda" and not torch.cuda.is_available():
        fail(f"{out} ran on {saved}, and torch sees no CUDA device here: resume it with --device cpu (its batches "
             f"then come from a new random stream)")
    return saved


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


def prepared_run(method: Method, args: argparse.Namespace, learners: dict):
    """The run to train, its folder, its file, that file's sha256 and where it came from: everything checked,
    nothing written yet."""
    if args.resume:
        cfg, out, state = resumed_config(method, args, learners)
    else:
        (cfg, out), state = new_run_config(method.config, args, learners), None
    use_threads(cfg.threads)
    task = None if cfg.task == CUSTOM else get_task(cfg.task)  # custom data defines its task (build_run)
    if task is not None and env_missing(task):  # before any data is built or loaded: training evaluates on the env
        fail(env_missing(task))
    path, data, source = find_data(cfg, task)
    sha256 = file_sha256(path)[:12]
    if state is not None:
        refuse_resume_on_other_data(out, path, sha256)
        recorded = run_record(out)  # a resume goes on with the file the run started on, and keeps its origin
        source = {key: recorded[key] for key in ("dataset_source", "dataset_url") if key in recorded} or source
    cfg.dataset = str(path.resolve())  # a resume or --eval-only from another folder finds it
    run = method.build_run(cfg, data, learners)
    if state is not None:
        restore(run, state, out / "checkpoint.pt")
    return run, out, path, sha256, source


def main(method: Method, argv: list[str] | None, learners: dict, description: str,
         unused: tuple[str, ...] = ()) -> None:
    """carl.main: train a new run, resume one (--resume), or evaluate a saved one (--eval-only)."""
    args = parse_args(method.config, argv, learners, description, unused)
    if note := reproducible.warning():
        print(f"note: {note}", file=sys.stderr)
    if args.eval_only:
        try:
            return eval_only(method, args)
        except KeyboardInterrupt:
            print("\ninterrupted; the evaluation did not finish and wrote nothing", file=sys.stderr)
            raise SystemExit(130)
        except (DataError, ValueError) as err:  # CheckpointError is both
            fail(str(err))
    try:
        run, out, path, sha256, source = prepared_run(method, args, learners)
    except (DataError, ValueError) as err:
        fail(str(err))
    cfg = run.cfg
    out.mkdir(parents=True, exist_ok=True)
    write_json(dataclasses.asdict(cfg) | {"dataset_sha256": sha256, **source, "machine": reproducible.describe()},
               out / "config.json")
    describe_start(run, path, out, sha256, source)
    try:
        result = method.train(run, out)
    except FloatingPointError as err:  # a loss turned NaN or inf: the run stops, its last checkpoint kept
        print(f"{Path(sys.argv[0]).name or 'carl.py'}: error: {err}", file=sys.stderr)
        raise SystemExit(1)
    write_json(result | {"task": cfg.task, "seed": cfg.seed, "steps": run.step, "cost_limit": cfg.cost_limit},
               out / "eval.json")
    plot_progress(out / "progress.csv", out / "training.png", f"{cfg.task} seed {cfg.seed}, {cfg.learner}: "
                  f"{run.learner.description}", cfg.cost_limit, getattr(run.learner, "budget", None))
    print(summary_line(cfg, result))


def describe_start(run, path: Path, out: Path, sha256: str, source: dict) -> None:
    cfg = run.cfg
    words = DATA_SOURCES.get(source["dataset_source"], source["dataset_source"])
    url = f" {source['dataset_url']}" if "dataset_url" in source else ""
    print(f"data: {path} (sha256 {sha256}): {words}{url}", file=sys.stderr)
    print(f"{cfg.task}: {run.buffer.size} transitions from {path}; kappa {cfg.cost_limit}, {cfg.learner}: "
          f"{run.learner.description}; writing to {out}", file=sys.stderr)
    if run.action_range is not None:
        print(f"actions outside [-1, 1]: each dimension's range in the data, from {run.action_range.low} to "
              f"{run.action_range.high}, is mapped onto [-1, 1] to train, and the policy's actions back "
              f"(carl.load_policy acts in the data's units)", file=sys.stderr)
