"""The front door, above carl.py: the command line (carl.py's Config as options, their checks), a new run, a resumed
one (--resume), an evaluation of a saved one (--eval-only, --video), loading a trained policy, the summary line.

It imports carl.py, whose pieces it runs (Config, BACKBONES, build_run, train, evaluate, the cost critic and the
offline verdict), and run_plumbing.py, the generic plumbing that carl.py imports too. carl.main, carl.parse_args and
carl.load_policy call this file's; baselines.py and osrl_baselines.py call its main with their own learners.

    python carl.py --resume runs/CarRun/carl_seed10 --steps 300000   # continue a run, or extend it
    python carl.py --eval-only --checkpoint runs/CarRun/carl_seed10/checkpoint.pt --video episode.gif
    python carl.py --task custom --dataset FILE.hdf5 --cost-limit 10  # your own logged data, with no env behind it
    python carl.py --task CarRun --download  # on DSRL's own file, fetched from DSRL's host where it is not here
"""
from __future__ import annotations

import reproducible  # first: pins numpy's and torch's CPU code paths before they load
import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import torch

import carl
from offline_world import (CUSTOM, TASKS, ActionRange, DataError, DefaultsFormatter, OneLineErrorParser, Task,
                           add_dataclass_options, env_missing, episode_starts, fail, file_sha256, get_task,
                           load_dataset, plot_progress, resolve_task, write_json)
from run_plumbing import (RESUME_KEYS, CheckpointError, EnvCostQ, as_option, changed_options, checkpoint_dims,
                          config_from_args, find_data, flag, given_options, load_checkpoint, make_policy, one_line,
                          out_problem, refuse_resume_on_other_data, restore, run_record, save_video, saved_config,
                          script_of, use_threads, video_problem, DATA_SOURCES)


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
# CARL's own options, which --no-cost (the backbone alone) does not read
CARL_OPTIONS = ("penalty", "threshold", "cost_updates", "hard_filter", "fqe_bound", "cost_layer_norm")
HONOURED_ON_RESUME = ("steps", "device", "threads")  # the rest of a resumed run's settings are its own
# what --eval-only reads of the command line; the training options are the run's
VERDICT_OPTIONS = ("horizon", "verdict_level", "verdict_members", "verdict_steps")  # the offline verdict's, not training's
HONOURED_ON_EVAL = ("dataset", "device", "threads", "eval_episodes", "eval_workers", "cost_limit", *VERDICT_OPTIONS)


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


def parse_args(argv: list[str] | None = None, learners: dict | None = None, description: str | None = None,
               unused: tuple[str, ...] = ()) -> argparse.Namespace:
    """The options; those of Config's fields in `unused` (which the learners ignore) are left out of --help and
    refused when given a value other than their default."""
    learners = carl.LEARNERS if learners is None else learners
    p = OneLineErrorParser(description=description or carl.DESCRIPTION, formatter_class=DefaultsFormatter)
    add_config_options(p, carl.Config, learners, unused)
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


# ----------------------------------------------------------------------------------------------
# A trained policy: loaded, evaluated again (--eval-only)
# ----------------------------------------------------------------------------------------------


def policy_from_checkpoint(state: dict, device: str, path: Path):
    cfg = saved_config(carl.Config, state, path)
    actor = carl.BACKBONES[cfg.backbone].actor_class(*checkpoint_dims(state), cfg.hidden).to(device)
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


def cost_critic_from_checkpoint(state: dict, device: str, path: Path):
    """The run's cost critic Q_c, rebuilt to be evaluated; None for a learner without one (BC-Safe, --no-cost,
    OSRL's)."""
    learner = state.get("learner")
    saved = learner.get("cost_critic") if isinstance(learner, dict) else None
    if saved is None:
        return None
    cfg = saved_config(carl.Config, state, path)
    cost_critic = carl.CostCritic(*checkpoint_dims(state), cfg, torch.device(device), q_max=math.inf)  # no FQE
    try:
        cost_critic.net.load_state_dict(saved)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: its cost critic does not fit the run's config, a damaged checkpoint "
                              f"({one_line(err)})") from None
    return cost_critic


def load_policy(checkpoint: str | Path, device: str = "cpu"):
    """carl.load_policy: the policy a checkpoint holds, acting on the env's raw observations; CheckpointError (a
    ValueError and a DataError) in one line where the file is missing, damaged or not this project's."""
    return policy_from_checkpoint(load_checkpoint(Path(checkpoint)), device, Path(checkpoint))


def data_estimate(state: dict, cfg, policy, cost_critic, path: str | None,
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
        result = carl.offline_cost_estimate(cost_critic, policy.actor, first_obs)
    if task is not None:
        horizon = task.max_steps
    else:  # the training file's T, kept in checkpoints since 2026-12-23; before, this file's
        horizon = state["max_steps"] if "max_steps" in state else get_task(CUSTOM, data).max_steps
    episodes = carl.EpisodeData.of(data, state["obs_mean"], state["obs_std"], torch.device(cfg.device))
    cost_limit = cfg.cost_limit if cfg.cost_limit is not None else task.cost_limit
    return result | carl.offline_verdict(policy.actor, episodes, cfg.horizon or horizon, cost_limit, cfg, cfg.seed)


def eval_config(args: argparse.Namespace, state: dict, path: Path):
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
    return saved_config(carl.Config, state, path, **changes)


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


def eval_only(args: argparse.Namespace) -> None:
    path = Path(args.checkpoint)
    state = load_checkpoint(path)
    cfg = eval_config(args, state, path)
    use_threads(args.threads)
    task = None if cfg.task == CUSTOM else get_task(cfg.task)
    if task is None and args.video:
        fail(f"--video: a run on {CUSTOM} data has no env to play an episode in")
    missing = task is not None and env_missing(task)
    if missing and (args.video or not args.dataset):  # the verdict alone needs no env, but a file to read
        fail(missing)
    policy = policy_from_checkpoint(state, args.device, path)
    cost_critic = cost_critic_from_checkpoint(state, args.device, path)  # for the Monte-Carlo check of FQE
    data_file = estimate_file(args, cfg, task)
    if task is None and data_file is None:
        gone = f"; the run's, {cfg.dataset}, is not here" if cfg.dataset else ""
        fail(f"{args.checkpoint}: a run on {CUSTOM} data has no env to be evaluated on, and its offline verdict "
             f"needs a data file (--dataset FILE{gone})")
    result = data_estimate(state, cfg, policy, cost_critic, data_file, task)
    if missing:
        print(f"note: {task.env_id}'s env is not installed here: the offline verdict alone, from {data_file}",
              file=sys.stderr)
    elif task is not None:
        cost_limit = task.cost_limit if cfg.cost_limit is None else cfg.cost_limit
        cost_q = EnvCostQ(cost_critic.net, policy.normalize) if cost_critic is not None else None
        result |= carl.evaluate(policy, task, cost_limit, cfg.eval_episodes, seed=cfg.seed + 10**6,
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


def new_run_config(args: argparse.Namespace, learners: dict):
    """The command line's config and the run's directory, which must not hold a run yet and must be writable."""
    cfg = config_from_args(carl.Config, args, getattr(args, "method", next(iter(learners))))
    out = Path(cfg.out or default_out(cfg))
    if (out / "checkpoint.pt").exists():
        fail(f"{out} already holds a run; continue it with --resume {out} or choose another --out")
    if problem := out_problem(out):
        fail(f"--out {problem}")
    return cfg, out


def resumed_config(args: argparse.Namespace, learners: dict):
    """The run's own settings, but for --steps (which may extend it), --threads and --device (default: the run's);
    and its checkpoint. Every other option given is refused where it differs from the run's."""
    out = Path(args.resume)
    if not (out / "checkpoint.pt").is_file():
        fail(f"{out}: no checkpoint.pt to resume from")
    if problem := out_problem(out):
        fail(f"--resume {problem}")
    state = load_checkpoint(out / "checkpoint.pt", RESUME_KEYS)
    saved_config(carl.Config, state, out / "checkpoint.pt")  # a config of another version is refused here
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
    steps = resumed_steps(args, state, out)
    device = resumed_device(saved["device"], args.device if "device" in args.given else None, out)
    cfg = saved_config(carl.Config, state, out / "checkpoint.pt", device=device, steps=steps, dataset=dataset,
                       threads=args.threads or saved["threads"])
    return cfg, out, state


def resumed_dataset(args: argparse.Namespace, saved: dict, out: Path) -> str | None:
    """The run's data file; --dataset's where the run's is not there any more (moved, or another machine: its
    sha256 is checked against the run's)."""
    was = saved.get("dataset")
    if args.dataset is None or (was is not None and Path(was).is_file()):
        return was
    return str(Path(args.dataset).resolve())


def resumed_steps(args: argparse.Namespace, state: dict, out: Path) -> int:
    saved = state["config"]
    steps = saved["steps"] if args.steps is None else args.steps
    if steps < state["step"]:
        fail(f"--steps {steps} is below the {state['step']} updates {out} has done; --resume may extend a "
             f"run, not shorten it")
    fixed = getattr(carl.BACKBONES.get(saved.get("backbone")), "fixed_length", None)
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


def prepared_run(args: argparse.Namespace, learners: dict):
    """The run to train, its folder, its file, that file's sha256 and where it came from: everything checked,
    nothing written yet."""
    if args.resume:
        cfg, out, state = resumed_config(args, learners)
    else:
        (cfg, out), state = new_run_config(args, learners), None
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
    run = carl.build_run(cfg, data, learners)
    if state is not None:
        restore(run, state, out / "checkpoint.pt")
    return run, out, path, sha256, source


def main(argv: list[str] | None = None, learners: dict | None = None, description: str | None = None,
         unused: tuple[str, ...] = ()) -> None:
    """Train a new run, resume one (--resume), or evaluate a saved one (--eval-only). baselines.py and
    osrl_baselines.py call it with their own learners (then --method picks one) and the options of carl.Config that
    those do not read (`unused`: refused, and left out of --help)."""
    learners = carl.LEARNERS if learners is None else learners
    args = parse_args(argv, learners, description, unused)
    if note := reproducible.warning():
        print(f"note: {note}", file=sys.stderr)
    if args.eval_only:
        try:
            return eval_only(args)
        except KeyboardInterrupt:
            print("\ninterrupted; the evaluation did not finish and wrote nothing", file=sys.stderr)
            raise SystemExit(130)
        except (DataError, ValueError) as err:  # CheckpointError is both
            fail(str(err))
    try:
        run, out, path, sha256, source = prepared_run(args, learners)
    except (DataError, ValueError) as err:
        fail(str(err))
    cfg = run.cfg
    out.mkdir(parents=True, exist_ok=True)
    write_json(dataclasses.asdict(cfg) | {"dataset_sha256": sha256, **source, "machine": reproducible.describe()},
               out / "config.json")
    describe_start(run, path, out, sha256, source)
    try:
        result = carl.train(run, out)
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
