"""A run's plumbing — the command line, checkpoints and resume, eval-only, video, your own data, loading a trained
policy, summaries.

carl.py is the method; its main() and load_policy() call this file's with the method's pieces (Method), because
this file cannot import carl.py: carl.py imports it.

    python carl.py --resume runs/CarRun/carl_seed10 --steps 300000   # continue a run, or extend it
    python carl.py --eval-only --checkpoint runs/CarRun/carl_seed10/checkpoint.pt --video episode.gif
    python carl.py --task custom --dataset FILE.hdf5 --cost-limit 10  # your own logged data, with no env behind it
"""
from __future__ import annotations

import reproducible  # first: pins numpy's and torch's CPU code paths before they load
import argparse
import copy
import dataclasses
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from collect import find_dataset  # DSRL's file, the project's built one, or a new build
from offline_world import (CUSTOM, TASKS, ActionRange, DataError, DefaultsFormatter, OneLineErrorParser, Task,
                           __version__, add_dataclass_options, env_missing, episode_starts, fail, file_sha256,
                           get_task, load_dataset, plot_progress, record_episode, resolve_task, save_atomic,
                           started_on_other_file, write_json)


@dataclass(frozen=True)
class Method:
    """What the plumbing uses of the method; carl.py passes its own."""
    config: type  # the run's settings: a dataclass whose fields are the command line's options
    backbones: dict  # --backbone's name -> its class; its actor_class rebuilds a saved policy
    build_run: Callable  # (cfg, data, learners) -> the Run to train
    train: Callable  # (run, out) -> the final evaluation
    evaluate: Callable  # (policy, task, cost_limit, episodes, seed, cost_q, gamma, workers) -> the scores
    cost_critic: type  # (obs_dim, act_dim, cfg, device, q_max) -> Q_c, rebuilt from a checkpoint
    offline_cost_estimate: Callable  # (cost_q, actor, first_obs, budget) -> what the data says of the policy's cost
    relabel_budget: Callable  # (cfg, horizon) -> the number Eq. 5 compares Q_c with


# ----------------------------------------------------------------------------------------------
# The command line: Config's fields, in --help's parts, and the options of a run's life beyond them
# ----------------------------------------------------------------------------------------------
OPTION_GROUPS = (  # (title, description, Config's fields in it)
    ("data and run", None, ("task", "dataset", "out", "seed", "device", "steps", "batch_size", "threads")),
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
)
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
                       help="continue the run in DIR from its checkpoint with its saved settings (--steps may "
                            "extend it; --device and --threads are this command's)")
    group.add_argument("--eval-only", action="store_true",
                       help="evaluate --checkpoint and exit; with the cost critic's estimate at the first states of "
                            "--dataset FILE, else of the run's own file (custom data: the estimate alone)")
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


def config_from_args(config: type, args: argparse.Namespace, learner: str):
    names = {f.name for f in dataclasses.fields(config)}
    return config(**{k: v for k, v in vars(args).items() if k in names}, learner=learner)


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


def restore(run, state: dict) -> None:
    """The run as checkpoint_of saw it."""
    run.step, run.train_time = state["step"], state["train_time"]
    sums, counts = state.get("unlogged", ({}, {}))  # not in checkpoints before 2026-12-18
    run.unlogged = ({key: value.to(run.device) if torch.is_tensor(value) else value
                     for key, value in sums.items()}, counts)
    run.learner.load_state_dict(state["learner"])
    run.generator.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])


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


def refuse_resume_on_other_data(out: Path, path: Path, sha256: str) -> None:
    """A resumed run must go on with the file it started on: the same path can hold another build (a new machine
    rebuilds the dataset, and builds differ between CPUs)."""
    started_on = started_on_other_file(out, sha256)
    if started_on:
        fail(f"{out} started on a file of sha256 {started_on}..., and {path} is {sha256}...: resuming would train "
             f"on two datasets; put the run's own file there or start a new run")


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


def policy_from_checkpoint(method: Method, state: dict, device: str):
    cfg = method.config(**state["config"])
    actor = method.backbones[cfg.backbone].actor_class(*checkpoint_dims(state), cfg.hidden).to(device)
    try:
        actor.load_state_dict(state["actor"])
    except RuntimeError:  # osrl_baselines.py's runs keep OSRL's own networks, which need the run's data to rebuild
        raise ValueError(f"it holds a {cfg.learner} policy, not one of carl.py's or baselines.py's actors; an OSRL "
                         f"run's scores are in its eval.json and progress.csv") from None
    action_range = state.get("action_range")  # (low, high) of custom data's actions, else None
    return make_policy(actor, state["obs_mean"], state["obs_std"], torch.device(device),
                       None if action_range is None else ActionRange(*action_range))


def cost_critic_from_checkpoint(method: Method, state: dict, device: str):
    """The run's cost critic Q_c, rebuilt to be evaluated; None for a learner without one (BC-Safe, --no-cost,
    OSRL's)."""
    cfg, saved = method.config(**state["config"]), state["learner"].get("cost_critic")
    if saved is None:
        return None
    cost_critic = method.cost_critic(*checkpoint_dims(state), cfg, torch.device(device), q_max=math.inf)  # no FQE
    cost_critic.net.load_state_dict(saved)
    return cost_critic


def load_policy(method: Method, checkpoint: str | Path, device: str = "cpu"):
    """carl.load_policy: the policy a checkpoint holds, acting on the env's raw observations."""
    try:
        return policy_from_checkpoint(method, load_checkpoint(Path(checkpoint)), device)
    except ValueError as err:
        raise ValueError(f"{checkpoint}: {err}") from None


def data_estimate(method: Method, state: dict, cfg, policy, cost_critic, path: str | None,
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
    return method.offline_cost_estimate(cost_critic, policy.actor, first_obs, method.relabel_budget(cfg, horizon))


def eval_only(method: Method, args: argparse.Namespace) -> None:
    state = load_checkpoint(Path(args.checkpoint))
    cfg = method.config(**(state["config"] | {"device": args.device, "eval_episodes": args.eval_episodes,
                                              "eval_workers": args.eval_workers}))
    task = None if cfg.task == CUSTOM else get_task(cfg.task)
    if task is None and args.video:
        fail(f"--video: a run on {CUSTOM} data has no env to play an episode in")
    if task is not None and env_missing(task):
        fail(env_missing(task))
    try:
        policy = policy_from_checkpoint(method, state, args.device)
    except ValueError as err:
        fail(f"{args.checkpoint}: {err}")
    cost_critic = cost_critic_from_checkpoint(method, state, args.device)  # for the Monte-Carlo check of FQE
    own_file = cfg.dataset if cfg.dataset and Path(cfg.dataset).is_file() else None  # not there on another machine
    result = data_estimate(method, state, cfg, policy, cost_critic, args.dataset or own_file, task)
    if task is None:
        if not result:
            fail(f"{args.checkpoint}: a run on {CUSTOM} data has no env to be evaluated on, and its estimate needs "
                 f"a cost critic and a data file (--dataset FILE)")
    else:
        cost_limit = task.cost_limit if cfg.cost_limit is None else cfg.cost_limit
        cost_q = EnvCostQ(cost_critic.net, policy.normalize) if cost_critic is not None else None
        result |= method.evaluate(policy, task, cost_limit, cfg.eval_episodes, seed=cfg.seed + 10**6,
                                  cost_q=cost_q, gamma=cfg.gamma, workers=cfg.eval_workers)
    print(json.dumps(result))
    if args.video:
        save_video(policy, task, cfg.seed + 10**6, args.video)
    print(summary_line(cfg, result))


def save_video(policy, task: Task, seed: int, path: str) -> None:
    try:
        episode_return, episode_cost = record_episode(policy, task, seed, Path(path))
    except Exception as err:  # e.g. MuJoCo without an OpenGL it can use
        fail(f"--video: {task.env_id} could not be rendered ({type(err).__name__}: {err}); Safety-Gymnasium "
             f"needs MUJOCO_GL=egl or osmesa with that library installed")
    print(f"{path}: the first evaluation episode, return {episode_return:.1f}, cost {episode_cost:.1f}",
          file=sys.stderr)


def summary_line(cfg, result: dict) -> str:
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
# main: a new run, a resumed one, or an evaluation of a saved one
# ----------------------------------------------------------------------------------------------
def default_out(cfg) -> Path:
    """runs/<task>/<learner>_seed<seed>; on a backbone other than TD3-BC the learner is named <learner>-<backbone>."""
    learner = cfg.learner if cfg.backbone == "td3bc" else f"{cfg.learner}-{cfg.backbone}"
    return Path("runs") / cfg.task / f"{learner}_seed{cfg.seed}"


def new_run_config(config: type, args: argparse.Namespace, learners: dict):
    """The command line's config and the run's directory, which must not hold a run yet."""
    cfg = config_from_args(config, args, getattr(args, "method", next(iter(learners))))
    out = Path(cfg.out or default_out(cfg))
    if (out / "checkpoint.pt").exists():
        fail(f"{out} already holds a run; continue it with --resume {out} or choose another --out")
    return cfg, out


def resumed_config(config: type, args: argparse.Namespace):
    """The run's own settings, but for where it runs (device, threads) and --steps; and its checkpoint."""
    out = Path(args.resume)
    if not (out / "checkpoint.pt").is_file():
        fail(f"{out}: no checkpoint.pt to resume from")
    state = load_checkpoint(out / "checkpoint.pt")
    if args.steps is not None and args.steps < state["step"]:
        fail(f"--steps {args.steps} is below the {state['step']} updates {out} has done; --resume may extend a "
             f"run, not shorten it")
    saved = state["config"]
    cfg = config(**(saved | {"device": args.device, "steps": args.steps or saved["steps"],
                             "threads": args.threads or saved["threads"]}))
    return cfg, out, state


def use_threads(threads: int | None) -> None:
    if not threads:
        return
    torch.set_num_threads(threads)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1  # Linux
    if threads > cores:
        print(f"warning: --threads {threads} on {cores} CPU cores: torch's threads then wait on each other "
              f"and a run crawls; one thread per core, all runs together", file=sys.stderr)


def find_data(cfg, task: Task | None) -> tuple[Path, dict]:
    """The run's file (--dataset, else the task's, which may be built: collect.py) and its arrays."""
    try:
        path = Path(cfg.dataset) if cfg.dataset else find_dataset(cfg.task)
        return path, load_dataset(path, task)
    except DataError as err:
        fail(str(err))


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
    if args.resume:
        cfg, out, state = resumed_config(method.config, args)
    else:
        (cfg, out), state = new_run_config(method.config, args, learners), None
    use_threads(cfg.threads)
    task = None if cfg.task == CUSTOM else get_task(cfg.task)  # custom data defines its task (build_run)
    if task is not None and env_missing(task):  # before any data is built or loaded: training evaluates on the env
        fail(env_missing(task))
    path, data = find_data(cfg, task)
    sha256 = file_sha256(path)[:12]
    if state is not None:
        refuse_resume_on_other_data(out, path, sha256)
    out.mkdir(parents=True, exist_ok=True)
    cfg.dataset = str(path)
    try:
        run = method.build_run(cfg, data, learners)
    except ValueError as err:
        fail(str(err))
    write_json(dataclasses.asdict(cfg) | {"dataset_sha256": sha256, "machine": reproducible.describe()},
               out / "config.json")
    if state is not None:
        restore(run, state)
    describe_start(run, path, out)
    result = method.train(run, out)
    write_json(result | {"task": cfg.task, "seed": cfg.seed, "steps": run.step, "cost_limit": cfg.cost_limit},
               out / "eval.json")
    plot_progress(out / "progress.csv", out / "training.png", f"{cfg.task} seed {cfg.seed}, {cfg.learner}: "
                  f"{run.learner.description}", cfg.cost_limit, getattr(run.learner, "budget", None))
    print(summary_line(cfg, result))


def describe_start(run, path: Path, out: Path) -> None:
    cfg = run.cfg
    print(f"{cfg.task}: {run.buffer.size} transitions from {path}; kappa {cfg.cost_limit}, {cfg.learner}: "
          f"{run.learner.description}; writing to {out}", file=sys.stderr)
    if run.action_range is not None:
        print(f"actions outside [-1, 1]: each dimension's range in the data, from {run.action_range.low} to "
              f"{run.action_range.high}, is mapped onto [-1, 1] to train, and the policy's actions back "
              f"(carl.load_policy acts in the data's units)", file=sys.stderr)
