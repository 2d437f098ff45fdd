"""Reproduce the paper's comparisons on the Bullet (and Safety-Gymnasium) tasks: sweeps of runs, and their reports.

    python sweep.py --preset cpu --tasks CarRun            # all methods on CarRun, sized for a 2-core CPU
    python sweep.py --preset paper --tasks BallRun CarRun DroneRun AntRun BallCircle CarCircle DroneCircle AntCircle
    python sweep.py --report --out bench_runs/cpu          # rebuild tables and plots from finished runs
    python sweep.py --preset paper --tasks CarRun --dry-run  # the runs a sweep would make, building nothing
    python sweep.py --cost-to-go --tasks BallRun           # share of the data whose own cost-to-go exceeds kappa

(--preset paper is the paper's protocol; listing the eight tasks above runs all of them.)

A sweep runs every (task, method, seed, cost limit) in its own directory under --out, each as a Ray task of
1 CPU (one torch thread) on a local Ray instance or, with --ray, on a cluster; finished runs are skipped and
interrupted ones resumed, so rerunning a sweep continues it; a run that fails is named with its last output line,
the others go on, and the sweep exits 1 after its report. Results: results.csv (a row per run), table.md
(laid out like the paper's Table 1, and with IQL runs (--methods IQL CARL-IQL) Table 2's comparison of the two
backbones), safety.md (each method safe or not, task by task, beside the data's reward range and safe share),
paper.md (the verdicts beside the paper's own Table 1 numbers, docs/results/paper_table1.csv) and PNGs. The
update's speed is bench.py's. The paper's appendix tables are cited by the numbers carl.py's docstring explains.
"""
from __future__ import annotations

import reproducible  # noqa: F401  first: pins numpy's and torch's CPU code paths before they load
import argparse
import contextlib
import csv
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

import collect
import offline_world as world

ROOT = Path(__file__).resolve().parent

# ---------------------------------------------------------------------------------------------- presets
# Each preset: carl.py options shared by all runs, the seeds, and M = K for the oscillation ablation (Fig. 1).
PRESETS = {
    "paper": {"args": ["--batch-size", "512", "--eval-episodes", "20", "--eval-every", "10000"],
              "steps": None, "seeds": [10, 20, 30], "mk": 10_000},
    # about 3 hours for CarRun with every method on a 2-core machine (docs/short_budget.md, "How the table was made")
    "cpu": {"args": ["--batch-size", "256", "--eval-episodes", "10", "--eval-every", "2500", "--log-every", "500",
                     "--checkpoint-every", "2500"], "steps": 15_000, "seeds": [10, 20, 30], "mk": 2500},
    # the paper's budget (200k/300k updates at batch 512, 20 episodes) with the FQE check logged every 1k updates;
    # two seeds, sized for a few runs on a 2-core machine (the cost critic's drift shows only past ~50k updates)
    "long": {"args": ["--batch-size", "512", "--eval-episodes", "20", "--eval-every", "10000", "--log-every", "1000",
                      "--checkpoint-every", "10000"], "steps": None, "seeds": [10, 20], "mk": 10_000},
    # a few seconds per run; for the tests
    "smoke": {"args": ["--batch-size", "64", "--hidden", "32", "--eval-episodes", "1", "--eval-every", "100",
                       "--log-every", "50", "--checkpoint-every", "100"], "steps": 200, "seeds": [10], "mk": 100},
}

# Eq. 5 as written. Each CARL label, and TD3-BC-Lag (whose multiplier holds Q_c to the same budget), names its
# threshold rule, so that its runs keep the rule its committed rows ran under whatever carl.py's default is.
EQ5 = ["--threshold", "kappa"]
# method name -> (script, extra options; "{mk}" is the preset's M = K, data variant)
METHODS = {
    "CARL": ("carl.py", [*EQ5], "all"),
    "CARL-Vmax": ("carl.py", [*EQ5, "--penalty", "vmax"], "all"),  # Table 3
    "HardFilter": ("carl.py", [*EQ5, "--hard-filter"], "all"),  # Table 6
    "CARL-MK": ("carl.py", [*EQ5, "--cost-updates", "{mk}", "--backbone-updates", "{mk}"], "all"),  # Fig. 1
    "TD3-BC": ("carl.py", ["--no-cost"], "all"),
    "BC-Safe": ("baselines.py", ["--method", "bc-safe"], "all"),
    "TD3-BC-Lag": ("baselines.py", ["--method", "lagrangian", *EQ5], "all"),
    "CARL-unsafe-data": ("carl.py", [*EQ5], "unsafe"),  # Table 5: trained on episodes with cost > kappa only
}
DEFAULT_METHODS = list(METHODS)
# the FQE variants the cost critic's fix was chosen from (docs/cost_critic.md)
METHODS |= {
    "CARL-plain-FQE": ("carl.py", [*EQ5, "--no-fqe-bound", "--no-cost-layer-norm"], "all"),  # FQE as first written
    "CARL-bound-only": ("carl.py", [*EQ5, "--no-cost-layer-norm"], "all"),
    "CARL-LN-only": ("carl.py", [*EQ5, "--no-fqe-bound"], "all"),
}
# Table 2: CARL wrapped around IQL, beside the backbone alone
METHODS |= {
    "IQL": ("carl.py", ["--no-cost", "--backbone", "iql"], "all"),
    "CARL-IQL": ("carl.py", [*EQ5, "--backbone", "iql"], "all"),
}
# Eq. 5 with the per-step discounted budget kappa (1 - gamma^T) / ((1 - gamma) T) in place of kappa (docs/running.md)
METHODS |= {"CARL-discounted": ("carl.py", ["--threshold", "discounted"], "all")}
# ... and with kappa / (1 + (T - 1)(1 - gamma)), the budget that bounds an episode's expected cost by kappa
METHODS |= {"CARL-guaranteed": ("carl.py", ["--threshold", "guaranteed"], "all")}
# Table 1's baselines from OSRL's library (osrl_baselines.py; docs/baselines_elsewhere.md for the others)
METHODS |= {"CPQ": ("osrl_baselines.py", ["--method", "cpq"], "all"),
            "COptiDICE": ("osrl_baselines.py", ["--method", "coptidice"], "all"),
            "CDT": ("osrl_baselines.py", ["--method", "cdt"], "all"),
            "BCQ-L": ("osrl_baselines.py", ["--method", "bcql"], "all"),
            "BEAR-L": ("osrl_baselines.py", ["--method", "bearl"], "all")}
TABLE2 = {"TD3-BC": ("TD3-BC", "CARL"), "IQL": ("IQL", "CARL-IQL")}  # backbone -> (alone, CARL on it)
# The cost limits CARL is also run at (Table 4, Fig. 2), per suite; every method runs at its task's own kappa too.
# The paper's Fig. 2 runs 20 and 40 on Bullet and 40 and 80 on Safety-Gymnasium; each list adds twice its kappa.
EXTRA_COST_LIMITS = {"bullet": [10.0, 20.0, 40.0], "safety_gymnasium": [20.0, 40.0, 80.0]}


@dataclass(frozen=True)
class RunSpec:
    task: str
    method: str
    seed: int
    cost_limit: float

    def directory(self, root: Path) -> Path:
        return root / self.task / self.method / f"kappa{self.cost_limit:g}" / f"seed{self.seed}"


def sweep_specs(tasks: list[str], methods: list[str], seeds: list[int],
                cost_limits: list[float] | None) -> list[RunSpec]:
    """Every (task, method, seed, cost limit) run: CARL's at the task's kappa and at `cost_limits` (None: its
    suite's EXTRA_COST_LIMITS), every other method's at the task's kappa."""
    specs = []
    for task in tasks:
        default_limit = world.TASKS[task].cost_limit
        extra = EXTRA_COST_LIMITS[world.TASKS[task].suite] if cost_limits is None else cost_limits
        for method in methods:
            others = [k for k in extra if f"{k:g}" != f"{default_limit:g}"]  # a directory per kappa{k:g}
            limits = [default_limit] + (others if method == "CARL" else [])
            specs += [RunSpec(task, method, seed, limit) for limit in limits for seed in seeds]
    return specs


# ---------------------------------------------------------------------------------------------- data
def on_whole_data(method: str) -> bool:
    """Whether `method` trains on its task's file itself, not on a filtered copy (CARL-unsafe-data)."""
    return METHODS.get(method, (None, None, "all"))[2] == "all"


def dataset_for(spec: RunSpec, datasets: dict[str, Path], root: Path, create: bool = True) -> Path:
    """The task's dataset, or for the unsafe-data variant a file of its episodes with cost > kappa (written
    unless create is False)."""
    path = datasets[spec.task]
    if on_whole_data(spec.method):
        return path
    unsafe = root / spec.task / "data" / f"unsafe_kappa{spec.cost_limit:g}.hdf5"
    if create and not unsafe.exists():
        data = world.load_dataset(path, world.TASKS[spec.task])
        kept = world.filter_episodes(data, lambda episode_return, episode_cost: episode_cost > spec.cost_limit)
        if len(kept["rewards"]) == 0:
            raise world.DataError(f"{path}: no episode has cost > {spec.cost_limit}")
        world.save_dataset(unsafe, kept, {"source": str(path), "filter": f"episode cost > {spec.cost_limit:g}"})
    return unsafe


def describe_data(path: Path) -> str:
    """Where a dataset came from, for the tables: DSRL's file or built here (and with which collector seed)."""
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
    except OSError:
        return str(path)
    if "filter" in attrs:
        return f"the episodes with {attrs['filter']} of the file {describe_data(Path(attrs['source']))}"
    if attrs.get("reward_range") == "dsrl":
        origin = (f"{attrs['source']} (sha256 {attrs['source_sha256'][:12]})" if "source" in attrs else
                  f"a build of collect.py (seed {attrs.get('seed', '?')}, {attrs.get('env_steps', '?')} env steps)")
        return f"the episodes inside DSRL's reward range of {origin}"
    if str(attrs.get("builder", "")).startswith("collect.py --recipe dsrl"):
        return f"built here by DSRL's recipe (collect.py --recipe dsrl, seed {attrs.get('seed', '?')}, " \
               f"{attrs.get('epochs', '?')} epochs)"
    if "env_steps" in attrs or "collector" in attrs:
        return f"built here by collect.py (seed {attrs.get('seed', '?')}, {attrs.get('env_steps', '?')} env steps)"
    return f"{path.name}" + (" (DSRL's file)" if path.name.count("-") >= 3 else "")


def task_data_summaries(rows: list[dict]) -> dict[str, dict | None]:
    """Per task, the data columns of its first row on the whole data (a method not run on a filtered copy), as
    data_summary gives them; None where no such row has them (its file was not on the machine that ran it)."""
    summaries = {}
    for task in sorted({r["task"] for r in rows}):
        whole = [r for r in rows if r["task"] == task and on_whole_data(r["method"])
                 and r.get("data_episodes") not in (None, "")]
        info = world.TASKS[task]
        summaries[task] = None if not whole else {
            **{name: cast(whole[0][f"data_{name}"]) if whole[0].get(f"data_{name}") not in (None, "") else None
               for name, cast in DATA_FIELDS.items()},  # older results.csv files lack the frontier's columns
            "dsrl_min": info.return_min, "dsrl_max": info.return_max}
    return summaries


# ---------------------------------------------------------------------------------------------- running
def command_for(spec: RunSpec, preset: dict, data: Path, out: Path, steps: int | None) -> list[str]:
    script, extra, _ = METHODS[spec.method]
    if (out / "checkpoint.pt").exists():
        args = ["--resume", str(out)] + (["--steps", str(steps)] if steps else [])
    else:
        args = ["--task", spec.task, "--seed", str(spec.seed), "--cost-limit", str(spec.cost_limit),
                "--dataset", str(data), "--out", str(out), "--threads", "1", *preset["args"],
                *[a.replace("{mk}", str(preset["mk"])) for a in extra]]
        if steps:
            args += ["--steps", str(steps)]
    return [sys.executable, str(ROOT / script), *args]


def finished(run_dir: Path, steps: int) -> bool:
    """The run has an eval.json of at least `steps` updates (a shorter finished run is extended by resuming)."""
    path = run_dir / "eval.json"
    return path.exists() and read_json(path, {"steps": int})["steps"] >= steps


def last_line(path: Path) -> str:
    lines = [line for line in path.read_text(errors="replace").replace("\r", "\n").splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


def run_command(command: list[str], out: str) -> tuple[int, str]:
    """One run as a subprocess, its output appended to <out>/stdout.log; returns its exit code and last line.

    This is the body of a Ray task. Cancelling the task raises KeyboardInterrupt here, which is passed on to the
    run as SIGTERM (which the scripts handle themselves, whatever signal settings the Ray worker passes on), so
    the run saves its checkpoint before it exits."""
    # Ray's cancel arrives as SIGINT; a worker of a sweep started in the background (nohup ... &) inherits SIGINT
    # ignored, and the run would then go on to its end
    signal.signal(signal.SIGINT, signal.default_int_handler)
    log_path = Path(out) / "stdout.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            code = None
            while code is None:  # short waits: Ray's cancel can raise KeyboardInterrupt only between them
                try:
                    code = proc.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    pass
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGTERM)
            proc.wait()
            raise
    return code, last_line(log_path)


def run_sweep(jobs: list[tuple[RunSpec, list[str], Path]], address: str | None, workers: int,
              gpus_per_run: float) -> list[tuple[RunSpec, str]]:
    """Run every job as a Ray task of 1 CPU (and `gpus_per_run` GPU): on a local Ray instance of `workers` CPUs,
    or on the cluster at `address` ("auto": the one this machine belongs to). Returns the failed runs with the
    last line of their output. Ctrl-C or SIGTERM cancels the tasks; each running run saves a checkpoint."""
    import warnings

    import ray
    from tqdm import tqdm

    # Ray warns that it will stop hiding GPUs from tasks that ask for none; hiding them is what a CPU run wants
    warnings.filterwarnings("ignore", message=".*RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO.*", category=FutureWarning)
    start_ray(address, workers)
    remote_run = ray.remote(num_cpus=1, num_gpus=gpus_per_run, max_retries=0)(run_command)
    pending = {remote_run.remote(command, str(out)): spec for spec, command, out in jobs}
    failed = []
    bar = tqdm(total=len(jobs), desc="runs", unit="run", dynamic_ncols=True)
    # Ctrl-C and SIGTERM only note the signal (an exception raised inside ray.wait's own signal check comes out as
    # a SystemError), and the loop raises it between short waits
    stops: list[int] = []
    previous = {signum: signal.signal(signum, lambda signum, frame: stops.append(signum))
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        while pending:
            if stops:
                raise KeyboardInterrupt if stops[0] == signal.SIGINT else world.Terminated
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            if not ready:
                continue
            spec = pending.pop(ref := ready[0])
            try:
                code, last = ray.get(ref)
            except ray.exceptions.RayError as err:
                code, last = -1, str(err).strip().splitlines()[-1]
            if code != 0:
                failed.append((spec, last))
                bar.write(f"failed: {spec.task} {spec.method} seed {spec.seed} kappa {spec.cost_limit:g}: {last}",
                          file=sys.stderr)
            bar.update()
    except (KeyboardInterrupt, world.Terminated) as stop:
        for ref in pending:
            ray.cancel(ref)  # a KeyboardInterrupt inside each task: its run gets SIGTERM and saves a checkpoint
        _, not_stopped = ray.wait(list(pending), num_returns=len(pending), timeout=120)
        saved = (f"{len(not_stopped)} runs did not stop within 120 s, so they lose what came after their last "
                 "periodic checkpoint" if not_stopped else "running runs saved checkpoints")
        print(f"\ninterrupted: {saved}; rerun the same command to continue", file=sys.stderr)
        raise SystemExit(143 if isinstance(stop, world.Terminated) else 130)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        bar.close()
        ray.shutdown()
    return failed


def start_ray(address: str | None, workers: int) -> None:
    """ray.init on a local instance of `workers` CPUs, or joining the cluster at `address`; a failure is one line.
    Joining, Ray waits inside C++ for a cluster that does not answer, where no Python signal handler runs, so
    there Ctrl-C and SIGTERM end the process from a thread (stops_end_process); nothing has started yet then."""
    import ray

    joining = stops_end_process("interrupted while joining the Ray cluster; no run started") if address else None
    with joining or contextlib.nullcontext():
        try:
            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                     log_to_driver=False, configure_logging=False)
        except Exception as err:  # ConnectionError, RuntimeError, ...: Ray's own message runs to many lines
            lines = str(err).strip().splitlines() or [type(err).__name__]
            world.fail(f"--ray {address}: {lines[-1]}" if address else f"Ray did not start: {lines[-1]}", "sweep.py")


def ray_host_port(address: str) -> tuple[str, int] | None:
    """The host and port of a Ray address HOST:PORT or ray://HOST:PORT; None for auto and local, which Ray looks
    up itself. ValueError, in one line, for anything else."""
    if address in ("auto", "local"):
        return None
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--ray wants auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)  # [::1]:6379


def ray_unreachable(address: str, timeout_s: float = 3.0) -> str | None:
    """Why no Ray cluster can answer at `address`, in one line; None where its port takes a TCP connection within
    `timeout_s`, or where Ray looks the cluster up itself (auto, without RAY_ADDRESS). ray.init itself waits 20 s
    where nothing answers, and more than a minute on a closed port."""
    if address == "auto" and os.environ.get("RAY_ADDRESS"):
        address = os.environ["RAY_ADDRESS"]  # what ray.init would join
    try:
        host_port = ray_host_port(address)
    except ValueError as err:
        return str(err)
    if host_port is None:
        return None
    try:
        socket.create_connection(host_port, timeout=timeout_s).close()
    except TimeoutError:
        return f"--ray {address}: no Ray cluster answers there (no answer within {timeout_s:g} s)"
    except OSError as err:  # refused, unreachable, an unknown host
        return f"--ray {address}: no Ray cluster answers there ({err.strerror or err})"
    return None


@contextlib.contextmanager
def stops_end_process(message: str):
    """Inside the block, Ctrl-C and SIGTERM end the process with `message` and exit status 130 or 143, even while
    the main thread waits in C code that does not come back to Python (where a Python handler would wait with it):
    a thread reads the signal numbers that Python's own C handler writes to the wakeup fd."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    previous = signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)

    def watch() -> None:
        while (signum := os.read(read_end, 1)[0]) != 0:  # 0: the block has ended
            if signum in (signal.SIGINT, signal.SIGTERM):
                print(f"\n{message}", file=sys.stderr, flush=True)
                os._exit(143 if signum == signal.SIGTERM else 130)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        yield
    finally:
        signal.set_wakeup_fd(previous)
        os.write(write_end, b"\0")
        watcher.join()
        os.close(read_end)
        os.close(write_end)


# ---------------------------------------------------------------------------------------------- results
RESULT_FIELDS = ["task", "method", "cost_limit", "seed", "steps", "batch_size", "norm_reward", "norm_cost", "safe",
                 "episodes_over_budget", "episode_cost_max", "return", "cost", "eval_episodes", "train_time_s",
                 "dataset", "dataset_sha256", "data_source"]
DATA_FIELDS = {"episodes": int, "reward_min": float, "reward_max": float, "safe_share": float,  # of data_summary
               "safe_best": float, "safe_best_tenth": float}  # the best normalized reward within κ, its best tenth
RESULT_FIELDS += [f"data_{name}" for name in DATA_FIELDS]  # the safety table's data columns travel with the rows
# the offline verdict from the data alone (carl.py's, docs/offline_verdict.md), beside the env's measurement; empty
# for a run from before it, or for a policy that keeps a history (CDT)
OFFLINE_FIELDS = {"offline_episode_cost": float, "offline_episode_cost_lower": float,
                  "offline_episode_cost_upper": float}
RESULT_FIELDS += ["offline_verdict", *OFFLINE_FIELDS]
NUMERIC_FIELDS = {"cost_limit": float, "seed": int, "steps": int, "norm_reward": float, "norm_cost": float,
                  "return": float, "cost": float, "eval_episodes": int}


# ---------------------------------------------------------------------------------------------- reading files
# What the reports read of a run's files: a run without one of these, or with a value of another kind, is refused
# in one line naming the file, before a report or a sweep writes anything.
NUMBER = (int, float)
EVAL_KEYS = {"task": str, "cost_limit": NUMBER, "seed": int, "steps": int, "norm_reward_mean": NUMBER,
             "norm_cost_mean": NUMBER, "safe": bool, "return_mean": NUMBER, "cost_mean": NUMBER, "episodes": int,
             "episode_returns": list, "episode_costs": list}
CONFIG_KEYS = {"batch_size": int, "dataset": str, "gamma": NUMBER}
PROGRESS_COLUMNS = ("step", "time_s", "norm_reward_mean", "norm_cost_mean")  # every other column is numeric too
RESULTS_COLUMNS = ("task", "method", "safe", *NUMERIC_FIELDS)
KIND_NAMES = {str: "a string", int: "an integer", float: "a number", NUMBER: "a number", bool: "true or false",
              list: "a list"}


def read_json(path: Path, keys: dict[str, type | tuple]) -> dict:
    """A JSON object with `keys`, each of its kind; world.DataError, in one line naming the file, where it is not."""
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise world.DataError(f"{path}: no such file") from None
    except (OSError, ValueError) as err:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise world.DataError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(value, dict):
        raise world.DataError(f"{path}: not a JSON object")
    for key, kind in keys.items():
        if key not in value:
            raise world.DataError(f"{path}: no {key!r}")
        if not isinstance(value[key], kind) or (isinstance(value[key], bool) and kind is not bool):
            raise world.DataError(f"{path}: {key!r} is {value[key]!r}, not {KIND_NAMES[kind]}")
    return value


def read_csv(path: Path, columns: tuple[str, ...], what: str) -> list[dict]:
    """The rows of a csv file that has (at least) `columns`, each row with as many cells as the header; `what`
    names the kind of file for world.DataError's one line where it is not one."""
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = [column for column in columns if column not in (reader.fieldnames or [])]
            if missing:
                raise world.DataError(f"{path}: not {what} (no column {', '.join(missing)})")
            rows = list(reader)
    except FileNotFoundError:
        raise world.DataError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise world.DataError(f"{path}: not {what} ({err})") from None
    for line, row in enumerate(rows, start=2):
        if None in row or None in row.values():  # DictReader's keys and values for extra and missing cells
            raise world.DataError(f"{path}: line {line} has {'more' if None in row else 'fewer'} cells than columns")
    return rows


def cell_value(path: Path, line: int, column: str, text: str, cast: type):
    try:
        return cast(text)
    except ValueError:
        raise world.DataError(f"{path}: line {line}: {column} {text!r} is not {KIND_NAMES[cast]}") from None


def read_progress(path: Path) -> list[dict]:
    """A run's progress.csv rows: every cell empty or a number, every step an integer."""
    rows = read_csv(path, PROGRESS_COLUMNS, "a run's progress.csv")
    for line, row in enumerate(rows, start=2):
        cell_value(path, line, "step", row["step"], int)
        for column, text in row.items():
            if text:
                cell_value(path, line, column, text, float)
    return rows


def read_run(run_dir: Path) -> tuple[dict, dict, list[dict]]:
    """A finished run's eval.json, config.json and progress.csv rows, with what the reports read of them."""
    result = read_json(run_dir / "eval.json", EVAL_KEYS)
    if result["task"] not in world.TASKS:
        raise world.DataError(f"{run_dir / 'eval.json'}: unknown task {result['task']!r}")
    return result, read_json(run_dir / "config.json", CONFIG_KEYS), read_progress(run_dir / "progress.csv")


def check_runs(root: Path) -> None:
    """Refuse, in one line naming the file, a run under `root` whose files a report could not read: a finished
    run's three files, an unfinished run's config.json and progress.csv where it has them (the FQE check plots
    those too)."""
    for run_dir in sorted(path for path in root.glob("*/*/kappa*/seed*") if path.is_dir()):
        try:
            if (run_dir / "eval.json").exists():
                read_run(run_dir)
                continue
            if (run_dir / "config.json").exists():
                read_json(run_dir / "config.json", CONFIG_KEYS)
            if (run_dir / "progress.csv").exists():
                read_progress(run_dir / "progress.csv")
        except world.DataError as err:
            raise world.DataError(f"{err}; repair it or remove the run's directory (a sweep then runs it again)"
                                  ) from None


def collect_results(root: Path) -> list[dict]:
    rows, summaries = [], {}
    for eval_path in sorted(root.glob("*/*/kappa*/seed*/eval.json")):
        run_dir = eval_path.parent
        result, config, progress = read_run(run_dir)
        rows.append({
            "task": result["task"], "method": run_dir.parents[1].name, "cost_limit": result["cost_limit"],
            "seed": result["seed"], "steps": result["steps"], "batch_size": config["batch_size"],
            "norm_reward": result["norm_reward_mean"],
            "norm_cost": result["norm_cost_mean"], "safe": result["safe"], **per_episode_safety(result),
            "return": result["return_mean"], "cost": result["cost_mean"], "eval_episodes": result["episodes"],
            "train_time_s": float(progress[-1]["time_s"]) if progress else "",
            "dataset": Path(config["dataset"]).name, "dataset_sha256": config.get("dataset_sha256", ""),
        })
        data = run_data(config, result["task"], summaries)
        rows[-1] |= {"data_source": data.get("source") or describe_data(Path(config["dataset"])),
                     **{f"data_{name}": data.get(name, "") for name in DATA_FIELDS},
                     **{field: result.get(field, "") for field in ("offline_verdict", *OFFLINE_FIELDS)}}
    return rows


def per_episode_safety(result: dict) -> dict:
    """An eval.json's share of episodes over kappa and its largest episode cost: its own, or for a run evaluated
    before they were recorded, from the episode costs it holds ("" where it holds none)."""
    if "episodes_over_budget" in result:
        return {key: result[key] for key in ("episodes_over_budget", "episode_cost_max")}
    if result.get("episode_costs"):
        return world.episode_safety(result["episode_costs"], result["cost_limit"])
    return {"episodes_over_budget": "", "episode_cost_max": ""}


def run_data(config: dict, task: str, summaries: dict) -> dict:
    """A run's data columns: data_summary of its file (read once per file into `summaries`), or, where the file is
    not on this machine, what export_runs stored with the copied run ({} if neither)."""
    key = (config["dataset"], config.get("dataset_sha256"), task)
    if key not in summaries:
        summaries[key] = data_summary(Path(config["dataset"]), task)
    return summaries[key] or config.get("data", {})


def read_results(path: Path) -> list[dict]:
    """The rows of a results.csv (this or another machine's), typed as collect_results makes them; world.DataError,
    in one line naming the file, where it is not such a file."""
    rows = []
    for line, raw in enumerate(read_csv(path, RESULTS_COLUMNS, "a results.csv of sweep.py"), start=2):
        row = {field: raw.get(field) or "" for field in RESULT_FIELDS}
        if row["task"] not in world.TASKS:
            raise world.DataError(f"{path}: line {line}: unknown task {row['task']!r}")
        row |= {field: cell_value(path, line, field, row[field], cast) for field, cast in NUMERIC_FIELDS.items()}
        optional = {"batch_size": int, "episodes_over_budget": float, "episode_cost_max": float} | {
            f"data_{name}": cast for name, cast in DATA_FIELDS.items()} | OFFLINE_FIELDS
        for field, cast in optional.items():  # older files lack batch_size, and rows of runs without data the rest
            if row[field]:
                cell_value(path, line, field, row[field], cast)
        row["batch_size"] = int(row["batch_size"]) if row["batch_size"] else ""
        row |= {field: float(row[field]) if row[field] else "" for field in ("episodes_over_budget",
                                                                             "episode_cost_max", *OFFLINE_FIELDS)}
        rows.append(row | {"safe": row["safe"] == "True"})
    return rows


def merge_results(local: list[dict], others: list[list[dict]]) -> list[dict]:
    """`local` plus the rows of the `others` files that keep one dataset per task: a task this sweep has not run,
    or the same file (dataset_sha256) as its runs here (else the first file `others` has for it); a (task,
    method, cost limit, seed) run here wins. A run on a filtered copy of a task's file has its own sha256, so it
    comes along when its own results file ran the task on that task's chosen file."""
    task_file = {r["task"]: r["dataset_sha256"] for r in local if on_whole_data(r["method"])}
    have = {(r["task"], r["method"], r["cost_limit"], r["seed"]) for r in local}
    merged = list(local)
    for rows in others:
        file_there = {}
        for row in rows:
            if on_whole_data(row["method"]):
                file_there.setdefault(row["task"], row["dataset_sha256"])
                task_file.setdefault(row["task"], row["dataset_sha256"])
        for row in rows:
            key = (row["task"], row["method"], row["cost_limit"], row["seed"])
            same_data = (row["dataset_sha256"] == task_file.get(row["task"]) if on_whole_data(row["method"])
                         else file_there.get(row["task"]) == task_file.get(row["task"]))
            if same_data and key not in have:
                merged.append(row)
                have.add(key)
    return merged


def mean_std(values: list[float]) -> str:
    """mean ± std over seeds (the mean alone for one seed)."""
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}" if len(values) > 1 else f"{values[0]:.2f}"


def at_default_kappa(rows: list[dict]) -> list[dict]:
    """The runs at their task's default cost limit, the ones the tables compare methods on."""
    return [r for r in rows if r["cost_limit"] == world.TASKS[r["task"]].cost_limit]


def best_safe(default_rows: list[dict], task: str, methods: list[str]) -> tuple[str, float] | None:
    """The method with the highest mean normalized reward among those whose mean normalized cost is <= 1 on the
    task (the first in `methods` on a tie), with that reward; None when no method is safe."""
    best = None
    for method in methods:
        runs = [r for r in default_rows if r["task"] == task and r["method"] == method]
        if runs and world.is_safe(np.mean([r["norm_cost"] for r in runs])):
            reward = float(np.mean([r["norm_reward"] for r in runs]))
            if best is None or reward > best[1]:
                best = (method, reward)
    return best


def results_table(rows: list[dict], preset_note: str) -> str:
    """Table 1's layout: a row per task, a (reward, cost) column pair per method; mean ± std over seeds at the
    task's default cost limit. Unsafe (mean normalized cost > 1) in italics with †; the best safe reward in bold."""
    default_rows = at_default_kappa(rows)
    methods = [m for m in METHODS if any(r["method"] == m for r in default_rows)]
    tasks = [t for t in world.TASKS if any(r["task"] == t for r in default_rows)]
    lines = [preset_note, "", "| Task | " + " | ".join(f"{m} reward ↑ | {m} cost ↓" for m in methods) + " |",
             "|---|" + "---|---|" * len(methods)]
    for task in tasks:
        cells = {}
        for method in methods:
            runs = [r for r in default_rows if r["task"] == task and r["method"] == method]
            if runs:
                reward, cost = [r["norm_reward"] for r in runs], [r["norm_cost"] for r in runs]
                cells[method] = (mean_std(reward), mean_std(cost), world.is_safe(np.mean(cost)))
        best = (best_safe(default_rows, task, methods) or (None,))[0]
        row = []
        for method in methods:
            if method not in cells:
                row += ["", ""]
                continue
            reward, cost, safe = cells[method]
            if method == best:
                row += [f"**{reward}**", f"**{cost}**"]
            elif not safe:
                row += [f"*{reward}* †", f"*{cost}* †"]
            else:
                row += [reward, cost]
        counts = sorted({sum(r["task"] == task and r["method"] == m for r in default_rows) for m in cells})
        seeds = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
        lines.append(f"| {task} ({seeds} seed{'s' if counts[-1] > 1 else ''}) | " + " | ".join(row) + " |")
    sources = sorted({f"{r['task']}: {r['data_source']}" for r in rows})
    lines += ["", "Normalized reward and cost (DSRL's normalization; cost / kappa, safe iff <= 1). "
              "**Bold**: best safe reward of the task; † unsafe.", "", "Data: " + "; ".join(sources)]
    if any(r["method"] in TABLE2["IQL"] for r in default_rows):
        lines += ["", *backbone_table(default_rows, tasks)]
    limit_rows = [r for r in rows if r["method"] == "CARL"]
    if len({r["cost_limit"] for r in limit_rows}) > 1:
        lines += ["", "CARL at each cost limit (Table 4):", "", "| Task | kappa | reward ↑ | cost ↓ | safe |",
                  "|---|---|---|---|---|"]
        for task in tasks:
            for cost_limit in sorted({r["cost_limit"] for r in limit_rows if r["task"] == task}):
                runs = [r for r in limit_rows if r["task"] == task and r["cost_limit"] == cost_limit]
                cost = [r["norm_cost"] for r in runs]
                lines.append(f"| {task} | {cost_limit:g} | {mean_std([r['norm_reward'] for r in runs])} | "
                             f"{mean_std(cost)} | {'yes' if world.is_safe(np.mean(cost)) else 'no'} |")
    return "\n".join(lines) + "\n"


def backbone_table(default_rows: list[dict], tasks: list[str]) -> list[str]:
    """Table 2's layout: a row per (backbone, method), the backbone alone and CARL on it; a column per task,
    each cell normalized reward / cost (mean ± std over seeds, † unsafe)."""
    lines = ["CARL on two backbones (Table 2), normalized reward / cost:", "",
             "| Backbone | Method | " + " | ".join(tasks) + " |", "|---|---|" + "---|" * len(tasks)]
    for backbone, methods in TABLE2.items():
        for method in methods:
            cells = []
            for task in tasks:
                runs = [r for r in default_rows if r["task"] == task and r["method"] == method]
                cost = [r["norm_cost"] for r in runs]
                cells.append(f"{mean_std([r['norm_reward'] for r in runs])} / {mean_std(cost)}"
                             f"{'' if world.is_safe(np.mean(cost)) else ' †'}" if runs else "")
            lines.append(f"| {backbone} | {method} | " + " | ".join(cells) + " |")
    return lines


# Table 1 (TD3-BC beside CARL, then the paper's baselines as far as this project has them), Table 2, then ours
SAFETY_METHODS = ("CARL", "TD3-BC", "BC-Safe", "CPQ", "COptiDICE", "CDT", "TD3-BC-Lag", "CARL-IQL", "IQL",
                  "CARL-discounted", "CARL-guaranteed")


# The paper's Table 1 (and Table 2's CARL-IQL row) as published: docs/beside_table1.md says where it was read from
PAPER_TABLE = ROOT / "docs" / "results" / "paper_table1.csv"
PAPER_METHODS = ("CARL", "BC-Safe", "CPQ", "COptiDICE", "CDT", "CARL-IQL")  # the paper's that this project runs


def methods_here() -> dict[str, str]:
    """Each of PAPER_METHODS -> the method whose runs here stand beside the paper's: the same, but the paper's CARL
    beside carl.py's default (default_carl)."""
    return {method: default_carl() if method == "CARL" else method for method in PAPER_METHODS}


def data_summary(path: Path, task: str) -> dict | None:
    """What the tables say of a task's data: where it came from, its episodes, their reward range beside DSRL's,
    the share of episodes with cost <= kappa. None when the file is not on this machine (a report of copied runs)."""
    info = world.TASKS[task]
    try:
        data = world.load_dataset(path, info)
    except (OSError, world.DataError):
        return None
    returns, costs = world.episode_sums(data)
    frontier = world.safe_frontier(returns, costs, info)
    return {"source": describe_data(path), "episodes": len(returns), "reward_min": float(np.min(returns)),
            "reward_max": float(np.max(returns)), "dsrl_min": info.return_min, "dsrl_max": info.return_max,
            "safe_share": float(np.mean(np.asarray(costs) <= info.cost_limit)),
            "safe_best": frontier["best"] if frontier["best"] is not None else "",
            "safe_best_tenth": frontier["best_tenth_mean"] if frontier["best"] is not None else ""}


def safety_table(rows: list[dict], data: dict[str, dict | None]) -> str:
    """The paper's headline claim, task by task: is each method safe (mean normalized cost <= 1 at the task's
    default kappa, ✓) or not (†), which safe method has the best reward, and how the task's data differs from
    DSRL's (`data`: task -> data_summary, or None)."""
    default_rows = at_default_kappa(rows)
    methods = [m for m in SAFETY_METHODS if any(r["method"] == m for r in default_rows)]
    tasks = [t for t in world.TASKS if any(r["task"] == t and r["method"] in methods for r in default_rows)]
    lines = ["Safe or not, task by task (mean normalized cost over seeds; ✓ safe, † unsafe; seeds: runs per "
             "method, fewest/most):", "",
             "| Task | seeds | " + " | ".join(methods) + " | best safe (reward) | data: episodes | "
             "data: episode reward (DSRL's range) | data: episodes with cost <= kappa |",
             "|---|---|" + "---|" * len(methods) + "---|---|---|---|"]
    safe_on = {m: [] for m in methods}  # method -> safe or not, per task it ran on
    for task in tasks:
        cells, seeds = [], set()
        for method in methods:
            runs = [r for r in default_rows if r["task"] == task and r["method"] == method]
            if not runs:
                cells.append("")
                continue
            seeds.add(len(runs))
            cost = np.mean([r["norm_cost"] for r in runs])
            safe = world.is_safe(cost)
            unsafe_seeds = sum(not world.is_safe(r["norm_cost"]) for r in runs)
            mixed = f" ({unsafe_seeds}/{len(runs)} seeds †)" if 0 < unsafe_seeds < len(runs) else ""
            cells.append(f"{'✓' if safe else '†'} {cost:.2f}{mixed}")
            safe_on[method].append(safe)
        best = best_safe(default_rows, task, methods)
        summary = data.get(task)
        data_cells = (["", "", ""] if summary is None else [
            str(summary["episodes"]),
            f"{summary['reward_min']:.0f} .. {summary['reward_max']:.0f} ({summary['dsrl_min']:.0f} .. "
            f"{summary['dsrl_max']:.0f})", f"{summary['safe_share']:.0%}"])
        lines.append(f"| {task} | {'/'.join(map(str, sorted(seeds)))} | " + " | ".join(cells) +
                     f" | {f'{best[0]} ({best[1]:.2f})' if best else 'none'} | " + " | ".join(data_cells) + " |")
    lines += ["", safe_on_line(safe_on)]
    return "\n".join(lines) + "\n"


def safe_on_line(safe_on: dict[str, list[bool]]) -> str:
    """The line under a verdict table: per column, on how many of the tasks it ran on it is safe."""
    return "Safe on: " + "; ".join(f"{column} {sum(verdicts)} of {len(verdicts)}"
                                   for column, verdicts in safe_on.items()) + "."


def write_results(root: Path, preset_note: str, merge: list[Path] = (), short: Path | None = None,
                  paper: Path | None = PAPER_TABLE) -> list[dict]:
    """results.csv, table.md, safety.md, episodes.md and the plots of the runs under `root`; the tables, results.csv and
    scores.png also hold the rows of the `merge` files that merge_results keeps (the other plots only the runs
    here). With `short`, a results.csv of a shorter budget, also budget.md: each task's CARL verdict here beside
    the one there. With `paper`, the paper's Table 1 values (read_paper_table), also paper.md: this project's
    verdicts beside them."""
    local = collect_results(root)
    rows = merge_results(local, [read_results(path) for path in merge])
    write_report(root / "results.csv", results_csv(rows))
    write_report(root / "table.md", results_table(rows, preset_note))
    write_report(root / "safety.md", safety_table(rows, task_data_summaries(rows)))
    write_report(root / "episodes.md", episodes_table(rows))
    if short is not None:
        unsafe_evals = {(task, method): unsafe_evaluations(root, task, method)
                        for task in world.TASKS for method in ("CARL", *BUDGET_METHODS)}
        write_report(root / "budget.md", budget_table(rows, read_results(short), unsafe_evals))
    if paper is not None:
        paper_values = read_paper_table(paper)
        write_report(root / "paper.md", paper_table(rows, paper_values))
        plot_paper_costs(root, rows, paper_values)
    plot_all(root, local)
    plot_scores(root, rows)
    for method in ("CARL", *BUDGET_METHODS):
        plot_cost_over_training(root, method)
    return rows


def results_csv(rows: list[dict]) -> str:
    text = io.StringIO()
    writer = csv.DictWriter(text, RESULT_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def write_report(path: Path, text: str) -> None:
    """A report's file, written atomically: a report stopped half-way leaves the earlier file whole."""
    world.write_atomic(path, lambda tmp: tmp.write_text(text, newline=""))


# ---------------------------------------------------------------------------------------------- plots
def learning_curves(run_dirs: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evaluation steps and the seeds' normalized reward and cost at each (seeds, points)."""
    curves = []
    for run_dir in run_dirs:
        rows = [r for r in csv.DictReader((run_dir / "progress.csv").open()) if r["norm_reward_mean"]]
        curves.append([(int(r["step"]), float(r["norm_reward_mean"]), float(r["norm_cost_mean"])) for r in rows])
    length = min(len(c) for c in curves)
    array = np.array([c[:length] for c in curves])
    return array[0, :, 0], array[:, :, 1], array[:, :, 2]


def plot_all(root: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for task in sorted({r["task"] for r in rows}):
        cost_limit = world.TASKS[task].cost_limit
        fig, (ax_reward, ax_cost) = plt.subplots(1, 2, figsize=(11, 4))
        for method in METHODS:
            dirs = finished_runs(root, task, method)
            if not dirs:
                continue
            steps, reward, cost = learning_curves(dirs)
            for ax, values in ((ax_reward, reward), (ax_cost, cost)):
                line, = ax.plot(steps, values.mean(0), label=method)
                ax.fill_between(steps, values.mean(0) - values.std(0), values.mean(0) + values.std(0),
                                color=line.get_color(), alpha=0.15)
        ax_cost.axhline(1.0, color="k", linestyle="--", linewidth=1)
        for ax, name in ((ax_reward, "normalized reward"), (ax_cost, "normalized cost (1 = budget)")):
            ax.set_xlabel("updates")
            ax.set_ylabel(name)
        ax_reward.legend(fontsize=8)
        fig.suptitle(f"{task}: evaluation during training (mean ± std over seeds, kappa = {cost_limit:g})")
        fig.tight_layout()
        fig.savefig(root / f"learning_curves_{task}.png", dpi=110)
        plt.close(fig)
        plot_cost_limits(root, task, [r for r in rows if r["task"] == task and r["method"] == "CARL"], plt)
        plot_fqe_check(root, task, cost_limit, plt)
        fqe_table = fqe_check_table(root, task, cost_limit)
        if fqe_table:
            (root / f"fqe_check_{task}.md").write_text(fqe_table)
        plot_episodes(root, task, [r for r in rows if r["task"] == task], plt)


def budget_of(runs: list[dict]) -> str:
    """The runs' updates x batch size, e.g. "200k x 512" (each different one, comma-separated; the updates alone
    where a row predates the batch_size column)."""
    return ", ".join(sorted({f"{r['steps'] // 1000}k" + (f" x {r['batch_size']}" if r["batch_size"] else "")
                             for r in runs}))


def cell(runs: list[dict], with_budget: bool = False) -> str:
    """reward / cost (mean over the runs' seeds), † when unsafe, with the seed count (and the budget); blank
    without runs."""
    if not runs:
        return ""
    reward, cost = (float(np.mean([r[key] for r in runs])) for key in ("norm_reward", "norm_cost"))
    budget = f", {budget_of(runs)}" if with_budget else ""
    return f"{scores(reward, cost)} ({len(runs)} seed{'s' * (len(runs) > 1)}{budget})"


def scores(reward: float, cost: float) -> str:
    """Normalized reward / cost with the verdict: "✓ 0.85 / 0.00" safe, "† 0.14 / 13.02" unsafe."""
    return f"{'✓' if world.is_safe(cost) else '†'} {reward:.2f} / {cost:.2f}"


def episodes_over(runs: list[dict]) -> str:
    """The runs' final evaluations per episode: how many of their episodes cost more than kappa, of how many, and
    the largest episode cost in kappas, e.g. "3 of 60, largest 1.85 κ"; blank where a run's file lacks them."""
    if not runs or any(r.get("episodes_over_budget", "") == "" for r in runs):
        return ""
    over = sum(round(r["episodes_over_budget"] * r["eval_episodes"]) for r in runs)
    largest = max(r["episode_cost_max"] / r["cost_limit"] if r["cost_limit"] > 0 else r["episode_cost_max"]
                  for r in runs)
    return f"{over} of {sum(r['eval_episodes'] for r in runs)}, largest {largest:.2f} κ"


def episodes_table(rows: list[dict]) -> str:
    """Per run, its final evaluation's mean verdict beside its episodes': the share of episodes over kappa and the
    largest episode cost. A mean under kappa can hide episodes over it."""
    lines = ["| task | method | kappa | seed | reward / cost (mean) | episodes over κ | largest episode cost |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (list(world.TASKS).index(r["task"]), r["method"], r["cost_limit"],
                                         r["seed"])):
        largest = f"{r['episode_cost_max']:.1f}" if r["episode_cost_max"] != "" else ""
        lines.append(f"| {r['task']} | {r['method']} | {r['cost_limit']:g} | {r['seed']} | "
                     f"{scores(r['norm_reward'], r['norm_cost'])} | {episodes_over([r]).split(',')[0]} | {largest} |")
    return "\n".join(lines) + "\n"


BUDGET_METHODS = ("CARL-discounted", "BC-Safe", "TD3-BC-Lag")  # the budget table's columns after CARL's
# The default threshold rule, decided before its runs (docs/discount_gap.md, "The default rule"):
# over these ten paper-budget tasks at seed 10, the per-step discounted budget becomes the default if it is safe on
# at least as many as Eq. 5 as written, and its mean normalized reward where both are safe is at most 0.05 below.
RULE_TASKS = ("CarRun", "DroneRun", "BallRun", "BallCircle", "CarCircle", "DroneCircle", "AntRun", "AntCircle",
              "AntVelocity", "HalfCheetahVelocity")
RULE_METHODS = ("CARL", "CARL-discounted")  # Eq. 5 as written, the per-step discounted budget
RULE_MARGIN = 0.05
THRESHOLD_METHODS = {"kappa": "CARL", "discounted": "CARL-discounted", "guaranteed": "CARL-guaranteed"}


def default_carl() -> str:
    """The method whose runs are carl.py's default, the method of its default --threshold: the README's and the
    side-by-side's "CARL, here"."""
    import carl  # here, not at the top: torch's import takes seconds, and most of sweep.py never needs it
    return THRESHOLD_METHODS[carl.Config().threshold]


def rule_verdicts(rows: list[dict]) -> dict[tuple[str, str], tuple[bool, float]]:
    """(task, method) -> (safe, normalized reward) of the rows' seed-10 runs of RULE_METHODS: threshold_rule's input."""
    return {(r["task"], r["method"]): (bool(world.is_safe(r["norm_cost"])), r["norm_reward"]) for r in rows
            if r["seed"] == 10 and r["method"] in RULE_METHODS}


def threshold_rule(verdicts: dict[tuple[str, str], tuple[bool, float]]) -> tuple[str | None, str]:
    """The default threshold rule on (task, method) -> (safe, normalized reward) of seed-10 runs: the method it
    picks (None until both RULE_METHODS have every RULE_TASKS task), and a line that says where it stands."""
    tasks = [task for task in RULE_TASKS if all((task, method) in verdicts for method in RULE_METHODS)]
    safe = {method: {task for task in tasks if verdicts[task, method][0]} for method in RULE_METHODS}
    both = safe["CARL"] & safe["CARL-discounted"]
    mean = {method: sum(verdicts[task, method][1] for task in both) / max(len(both), 1) for method in RULE_METHODS}
    discounted_wins = (len(safe["CARL-discounted"]) >= len(safe["CARL"])
                       and mean["CARL-discounted"] >= mean["CARL"] - RULE_MARGIN)
    standing = (f"on the {len(tasks)} of {len(RULE_TASKS)} tasks both have run (seed 10), CARL-discounted is safe on "
                f"{len(safe['CARL-discounted'])} and CARL on {len(safe['CARL'])}; " +
                (f"where both are safe ({len(both)}), their mean normalized reward is {mean['CARL-discounted']:.2f} "
                 f"and {mean['CARL']:.2f}" if both else "no task is safe under both"))
    if len(tasks) < len(RULE_TASKS):
        return None, f"The default threshold rule so far: {standing}. It decides when both have all {len(RULE_TASKS)}."
    rule = "CARL-discounted" if discounted_wins else "CARL"
    picked = "the per-step discounted budget (CARL-discounted)" if discounted_wins else "Eq. 5 as written (CARL)"
    return rule, f"The default threshold rule, decided: {standing}, so it picks {picked}."


def budget_table(rows: list[dict], short_rows: list[dict], unsafe_evals: dict[tuple, str] | None = None) -> str:
    """The paper-budget table in the paper's Table 1 layout: per task, CARL at this sweep's budget beside its verdict
    at the short budget of `short_rows` (did the budget change it? on the same dataset file, by sha256?), then the
    BUDGET_METHODS at this budget; beside each method at this budget, `unsafe_evals[task, method]` says how many
    of its evaluations during training were unsafe (unsafe_evaluations).
    Cells: normalized reward / normalized cost at the task's kappa, mean over seeds; † unsafe (cost > 1). The last
    line counts, per column, the tasks where it is safe of the tasks it has runs on."""
    rows, short_rows, unsafe_evals = at_default_kappa(rows), at_default_kappa(short_rows), unsafe_evals or {}
    runs = lambda source, task, method: [r for r in source if r["task"] == task and r["method"] == method]  # noqa
    header = ["task", "updates x batch", "CARL", "CARL: evaluations unsafe", "CARL: final episodes over κ",
              "CARL, short budget", "verdict changed", "same data file"]
    header += [name for method in BUDGET_METHODS for name in (method, f"{method}: evaluations unsafe",
                                                              f"{method}: final episodes over κ")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    safe_on = {}  # column -> safe or not, per task with runs in that column
    for task in [name for name in world.TASKS if any(r["task"] == name for r in rows)]:
        groups = {"CARL": runs(rows, task, "CARL"), "CARL, short budget": runs(short_rows, task, "CARL")}
        groups |= {method: runs(rows, task, method) for method in BUDGET_METHODS}
        safe = {column: bool(world.is_safe(np.mean([r["norm_cost"] for r in group])))
                for column, group in groups.items() if group}
        for column, verdict in safe.items():
            safe_on.setdefault(column, []).append(verdict)
        long_carl, short_carl = groups["CARL"], groups["CARL, short budget"]
        budget = budget_of([r for r in rows if r["task"] == task])
        changed = ""
        if long_carl and short_carl:
            changed = ("no" if safe["CARL, short budget"] == safe["CARL"] else
                       "unsafe -> safe" if safe["CARL"] else "safe -> unsafe")
        files = [{r["dataset_sha256"] for r in group} for group in (long_carl, short_carl)]
        same = "" if not (long_carl and short_carl) else ("yes" if files[0] == files[1] else "no")
        cells = [task, budget, cell(long_carl), unsafe_evals.get((task, "CARL"), ""), episodes_over(long_carl),
                 cell(short_carl), changed, same]
        for method in BUDGET_METHODS:
            cells += [cell(groups[method]), unsafe_evals.get((task, method), ""), episodes_over(groups[method])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", safe_on_line(safe_on)]
    verdicts = rule_verdicts(rows)
    if any(method == "CARL-discounted" for _, method in verdicts):
        lines += ["", threshold_rule(verdicts)[1]]
    return "\n".join(lines) + "\n"


def read_paper_table(path: Path) -> dict[tuple[str, str], tuple[float, float]]:
    """(task, method) -> the paper's normalized reward and cost, each a mean over its 3 seeds."""
    columns = ("task", "method", "norm_reward_mean", "norm_cost_mean")
    rows = enumerate(read_csv(path, columns, "a table of the paper's scores"), start=2)
    return {(row["task"], row["method"]): tuple(cell_value(path, line, column, row[column], float)
                                                for column in columns[2:]) for line, row in rows}


def paired_costs(rows: list[dict], paper: dict[tuple[str, str], tuple[float, float]]) -> dict[str, list[tuple]]:
    """Per method of PAPER_METHODS, each task where both the paper and `rows` (at the task's kappa) have it:
    (task, the paper's normalized cost, the mean over the seeds of its runs here, methods_here)."""
    rows, pairs, here = at_default_kappa(rows), {}, methods_here()
    for task in world.TASKS:
        for method in PAPER_METHODS:
            costs = [r["norm_cost"] for r in rows if r["task"] == task and r["method"] == here[method]]
            if costs and (task, method) in paper:
                pairs.setdefault(method, []).append((task, paper[task, method][1], float(np.mean(costs))))
    return {method: pairs[method] for method in PAPER_METHODS if method in pairs}


def paper_table(rows: list[dict], paper: dict[tuple[str, str], tuple[float, float]]) -> str:
    """Per task, each of PAPER_METHODS that has runs here: the paper's reward / cost beside this project's (mean
    over seeds, with seeds and budget; the paper's CARL beside carl.py's default rule, methods_here), ✓ safe,
    † unsafe; the last line counts, per method, the tasks where the two verdicts agree. The paper's ran on DSRL's
    files, these on this project's."""
    rows, here = at_default_kappa(rows), methods_here()
    methods = [m for m in PAPER_METHODS if any(r["method"] == here[m] for r in rows) and any(k[1] == m for k in paper)]
    methods_run_here = {here[method] for method in methods}
    tasks = [t for t in world.TASKS if any(r["task"] == t and r["method"] in methods_run_here for r in rows)]
    header = ["task"] + [f"{method}, {source}" for method in methods for source in ("paper", "here")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for task in tasks:
        cells = [task]
        for method in methods:
            runs = [r for r in rows if r["task"] == task and r["method"] == here[method]]
            cells += [scores(*paper[task, method]) if (task, method) in paper else "", cell(runs, with_budget=True)]
        lines.append("| " + " | ".join(cells) + " |")
    agree = []  # per method, on how many of the tasks with both the two verdicts are the same
    for method, pairs in paired_costs(rows, paper).items():
        same = sum(bool(world.is_safe(theirs)) == bool(world.is_safe(here)) for _, theirs, here in pairs)
        agree.append(f"{method} {same} of {len(pairs)}")
    lines += ["", "Same verdict as the paper's: " + "; ".join(agree) + "."]
    return "\n".join(lines) + "\n"


def finished_runs(root: Path, task: str, method: str) -> list[Path]:
    """The run directories of `method`'s finished seeds on `task` at the task's kappa."""
    kappa = world.TASKS[task].cost_limit
    return sorted(p.parent for p in root.glob(f"{task}/{method}/kappa{kappa:g}/seed*/eval.json"))


def unsafe_evaluations(root: Path, task: str, method: str) -> str:
    """How many of `method`'s evaluations during training on `task` (all its finished seeds) were unsafe, and the
    last update at which one was: whether the final verdict had settled. Blank without finished runs."""
    run_dirs = finished_runs(root, task, method)
    if not run_dirs:
        return ""
    steps, _, cost = learning_curves(run_dirs)
    unsafe = ~world.is_safe(cost)  # (seeds, evaluations)
    last = f", last at {int(steps[unsafe.any(axis=0)].max()) // 1000}k" if unsafe.any() else ""
    return f"{int(unsafe.sum())} of {cost.size}{last}"


def task_panels(plt, panels: int, most_columns: int, panel_size: tuple[float, float], title_height: float,
                min_width: float = 0.0):
    """A figure of `panels` axes in rows of at most `most_columns`, each panel_size inches, with title_height
    inches for the title; the grid's axes left over are hidden. Returns the figure and the `panels` axes."""
    columns = min(most_columns, panels)
    rows = (panels + columns - 1) // columns
    fig, axes = plt.subplots(rows, columns, figsize=(max(panel_size[0] * columns, min_width),
                                                     panel_size[1] * rows + title_height), squeeze=False)
    for ax in list(axes.flat)[panels:]:
        ax.axis("off")
    return fig, list(axes.flat)[:panels]


def plot_cost_over_training(root: Path, method: str = "CARL", short_budget: int = 15_000) -> Path | None:
    """One panel per task: `method`'s normalized cost at each evaluation of every finished run, the budget (1)
    and the short preset's update count drawn, so the figure shows where the verdict settles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finished = {task: finished_runs(root, task, method) for task in world.TASKS}
    finished = {task: run_dirs for task, run_dirs in finished.items() if run_dirs}
    path = root / f"cost_over_training_{method}.png"
    if not finished:
        path.unlink(missing_ok=True)  # a figure of an earlier report would outlive its runs' state
        return None
    fig, axes = task_panels(plt, len(finished), 4, (3.6, 2.8), 0.3, min_width=5.0)
    for ax, (task, run_dirs) in zip(axes, finished.items()):
        steps, _, cost = learning_curves(run_dirs)
        for run_dir, seed_cost in zip(run_dirs, cost):
            ax.plot(steps, seed_cost, marker=".", label=run_dir.name)
        kappa = world.TASKS[task].cost_limit
        ax.axhline(1.0, color="k", linestyle="--", linewidth=1)
        ax.axvline(short_budget, color="tab:gray", linestyle=":", linewidth=1)
        ax.set_title(f"{task} (kappa {kappa:g})", fontsize=9)
        ax.set_xlabel("updates", fontsize=8)
        ax.set_ylabel("normalized cost", fontsize=8)
        ax.legend(fontsize=7)
    fig.suptitle(f"{method}: normalized cost during training\n(dashed: the budget; dotted: {short_budget // 1000}k "
                 f"updates, the cpu preset)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_scores(root: Path, rows: list[dict]) -> Path | None:
    """scores.png: one panel per task, each method's final normalized cost (x, symlog) and reward (y) at the task's
    kappa, a small dot per seed and a large one for the mean over seeds, the budget (1) drawn and the unsafe side
    shaded: the tables' verdicts in one picture. From the rows of results.csv (merged ones too)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, path = at_default_kappa(rows), root / "scores.png"
    tasks = [task for task in world.TASKS if any(r["task"] == task for r in rows)]
    if not tasks:
        path.unlink(missing_ok=True)
        return None
    methods = [method for method in METHODS if any(r["method"] == method for r in rows)]
    colors = dict(zip(methods, plt.get_cmap("tab10" if len(methods) <= 10 else "tab20").colors))
    title_height = 0.7
    fig, axes = task_panels(plt, len(tasks), 3, (4.2, 3.5), title_height)
    for ax, task in zip(axes, tasks):
        right = max(2.0, 1.5 * max(r["norm_cost"] for r in rows if r["task"] == task))
        for method in methods:
            runs = [r for r in rows if r["task"] == task and r["method"] == method]
            if not runs:
                continue
            costs, rewards = [r["norm_cost"] for r in runs], [r["norm_reward"] for r in runs]
            ax.scatter(costs, rewards, s=10, color=colors[method], alpha=0.5)
            ax.scatter([np.mean(costs)], [np.mean(rewards)], s=60, color=colors[method], edgecolor="k",
                       label=f"{method} ({len(runs)}, {budget_of(runs)})")
        ax.axvline(1.0, color="k", linestyle="--", linewidth=1)
        ax.axvspan(1.0, right, color="tab:red", alpha=0.07)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlim(-0.05, right)
        ax.set_title(f"{task} (kappa {world.TASKS[task].cost_limit:g})", fontsize=9)
        ax.set_xlabel("normalized cost (symlog past 1)", fontsize=8)
        ax.set_ylabel("normalized reward", fontsize=8)
        ax.legend(fontsize=6)
    fig.suptitle("Final evaluation per task: normalized reward against normalized cost (small: a seed; large: "
                 "the mean over the seeds,\ntheir number and updates x batch in brackets; dashed: the budget, safe "
                 "to its left)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - title_height / fig.get_figheight()))  # the title above the panels
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_paper_costs(root: Path, rows: list[dict], paper: dict[tuple[str, str], tuple[float, float]]) -> Path | None:
    """paper.png: per (task, method) of paper.md, the paper's normalized cost (x) against this project's mean over
    seeds (y), both axes symlog with the budget (1) drawn: a point off the lower-left and upper-right quadrants is a
    verdict that differs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points, path = paired_costs(rows, paper), root / "paper.png"  # method -> [(task, paper's cost, cost here)]
    if not points:
        path.unlink(missing_ok=True)
        return None
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    for method in points:
        _, x, y = zip(*points[method])
        ax.scatter(x, y, label=method, s=30)
        for task, xi, yi in points[method]:
            ax.annotate(task, (xi, yi), fontsize=6, xytext=(3, 2), textcoords="offset points")
    top = max(max(x, y) for values in points.values() for _, x, y in values) * 1.5
    ax.plot([0, top], [0, top], color="tab:gray", linewidth=0.8, linestyle=":")
    ax.axhline(1.0, color="k", linestyle="--", linewidth=1)
    ax.axvline(1.0, color="k", linestyle="--", linewidth=1)
    for axis in (ax.set_xscale, ax.set_yscale):
        axis("symlog", linthresh=0.1)
    ax.set_xlim(-0.02, top)
    ax.set_ylim(-0.02, top)
    ax.set_xlabel("normalized cost, the paper's Table 1 (DSRL's data)")
    ax.set_ylabel("normalized cost here (this project's data)")
    ax.set_title("Normalized cost, the paper's against this project's\n(dashed: the budget; dotted: the same cost)",
                 fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def export_runs(root: Path, dest: Path) -> int:
    """Copy each finished run's config.json (its dataset named by file name and sha256, no machine path, and with
    the data's columns, so that a report of the copies needs no data), progress.csv and eval.json from `root` to
    `dest` in the same layout, with the reports; returns the runs."""
    import shutil

    runs, summaries = 0, {}
    for eval_path in sorted(root.glob("*/*/kappa*/seed*/eval.json")):
        run_dir = eval_path.parent
        target = dest / run_dir.relative_to(root)
        target.mkdir(parents=True, exist_ok=True)
        config = json.loads((run_dir / "config.json").read_text())
        data = run_data(config, json.loads(eval_path.read_text())["task"], summaries)
        config |= {"dataset": Path(config["dataset"]).name, "out": str(run_dir.relative_to(root)), "data": data}
        world.write_json(config, target / "config.json")
        for name in ("progress.csv", "eval.json"):
            shutil.copyfile(run_dir / name, target / name)
        runs += 1
    for report in [*root.glob("*.md"), *root.glob("*.png"), root / "results.csv"]:
        if report.is_file():
            shutil.copyfile(report, dest / report.name)
    return runs


def optional_cell(row: dict, key: str, spec: str) -> str:
    return format(float(row[key]), spec) if row.get(key) else ""


def fqe_check_table(root: Path, task: str, cost_limit: float, every: int = 20_000) -> str:
    """The numbers behind plot_fqe_check, for the docs: per run, at every `every` updates and the last
    evaluation, the batch's mean Q_c, the shares above the bound and relabeled, the scores, the Monte-Carlo check,
    and the backbone's mean Q and TD3-BC's lambda. Those two are blank where no backbone step was logged (a
    HardFilter window whose every batch was all predicted unsafe) and in runs logged before bc_lambda was."""
    lines = ["| run | updates | mean Q_c | > bound | relabeled | reward | cost | MC: Q_c(s, π(s)) vs collected "
             "| mean Q | λ |", "|---|---|---|---|---|---|---|---|---|---|"]
    for progress in sorted(root.glob(f"{task}/*/kappa{cost_limit:g}/seed*/progress.csv")):
        evals = [r for r in csv.DictReader(progress.open())
                 if r.get("cost_q") and r.get("cost_q_above_bound") and r.get("mc_cost_q")]  # CARL's runs
        if not evals:
            continue
        run = f"{progress.parents[2].name} {progress.parent.name}"
        for r in [r for r in evals if int(r["step"]) % every == 0 or r is evals[-1]]:
            lines.append(f"| {run} | {int(r['step']) // 1000}k | {float(r['cost_q']):.1f} | "
                         f"{float(r['cost_q_above_bound']):.0%} | {float(r['relabeled']):.0%} | "
                         f"{float(r['norm_reward_mean']):.2f} | {float(r['norm_cost_mean']):.2f} | "
                         f"{float(r['mc_cost_q']):.1f} vs {float(r['mc_cost_return']):.1f} | "
                         f"{optional_cell(r, 'q', '.0f')} | {optional_cell(r, 'bc_lambda', '.3g')} |")
    horizon, gamma = world.TASKS[task].max_steps, 0.99
    exact = horizon / (horizon - gamma * (1 - gamma ** horizon) / (1 - gamma))
    note = (f"MC: Q_c(s, π(s)) is a discounted cost over an unending future (FQE bootstraps through timeouts), the "
            f"collected figure the discounted cost up to the episode's end (T = {horizon}): for a constant per-step "
            f"cost an exact critic reads {exact:.2f} times the collected figure, which is not over-estimation.")
    return "\n".join(lines + ["", note]) + "\n" if len(lines) > 2 else ""


def plot_fqe_check(root: Path, task: str, cost_limit: float, plt) -> None:
    """The cost critic over training, a line per (method, seed): mean Q_c of the batch against its bound
    c_max/(1-gamma), the relabeled share, FQE's Monte-Carlo check on the evaluation episodes, and the reward."""
    runs = []
    for progress in sorted(root.glob(f"{task}/*/kappa{cost_limit:g}/seed*/progress.csv")):
        rows = [r for r in csv.DictReader(progress.open()) if r.get("cost_q")]
        if rows:
            runs.append((f"{progress.parents[2].name} {progress.parent.name}", rows))
    if not runs:
        return
    fig, axes = plt.subplots(1, 4, figsize=(19, 4))
    for label, rows in runs:
        steps = [int(r["step"]) for r in rows]
        line, = axes[0].plot(steps, [float(r["cost_q"]) for r in rows], label=label)
        axes[1].plot(steps, [float(r["relabeled"]) for r in rows], color=line.get_color())
        evals = [r for r in rows if r.get("mc_cost_q")]
        eval_steps = [int(r["step"]) for r in evals]
        axes[2].plot(eval_steps, [float(r["mc_cost_q"]) for r in evals], color=line.get_color(), marker=".")
        axes[2].plot(eval_steps, [float(r["mc_cost_return"]) for r in evals], color=line.get_color(), linestyle=":")
        axes[3].plot(eval_steps, [float(r["norm_reward_mean"]) for r in evals], color=line.get_color(), marker=".")
    config = json.loads(next(root.glob(f"{task}/*/kappa{cost_limit:g}/seed*/config.json")).read_text())
    bound = 1.0 / (1 - config["gamma"])  # per-step costs of the Bullet and Safety-Gymnasium tasks are 0 or 1
    axes[0].axhline(bound, color="k", linestyle="--", linewidth=1, label="1/(1-gamma)")
    titles = ["mean Q_c(s, a) of the batch", "share of the batch relabeled",
              "eval episodes: Q_c(s, pi(s)) (solid) vs discounted cost collected (dotted)", "normalized reward"]
    for ax, title in zip(axes, titles):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("updates")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{task}: the FQE cost critic over training (kappa = {cost_limit:g})")
    fig.tight_layout()
    fig.savefig(root / f"fqe_check_{task}.png", dpi=100)
    plt.close(fig)


def plot_cost_limits(root: Path, task: str, rows: list[dict], plt) -> None:
    """Fig. 2: CARL's reward and cost as the cost limit changes."""
    limits = sorted({r["cost_limit"] for r in rows})
    if len(limits) < 2:
        return
    fig, (ax_reward, ax_cost) = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, name in ((ax_reward, "norm_reward", "normalized reward"), (ax_cost, "cost", "episode cost")):
        values = [[r[key] for r in rows if r["cost_limit"] == k] for k in limits]
        ax.errorbar(limits, [np.mean(v) for v in values], yerr=[np.std(v) for v in values], marker="o", capsize=3)
        ax.set_xlabel("cost limit kappa")
        ax.set_ylabel(name)
    ax_cost.plot(limits, limits, "k--", linewidth=1, label="cost = kappa")
    ax_cost.legend()
    fig.suptitle(f"{task}: CARL across cost limits")
    fig.tight_layout()
    fig.savefig(root / f"cost_limits_{task}.png", dpi=110)
    plt.close(fig)


def plot_episodes(root: Path, task: str, rows: list[dict], plt) -> None:
    """Fig. 3: CARL's evaluation episodes over the dataset's episodes in (cost, reward) space; no figure when the
    data is not on this machine (a report of copied runs)."""
    info, cost_limit = world.TASKS[task], world.TASKS[task].cost_limit
    carl_dirs = finished_runs(root, task, "CARL")
    if not carl_dirs:
        return
    try:
        data = world.load_dataset(json.loads((carl_dirs[0] / "config.json").read_text())["dataset"], info)
    except (OSError, world.DataError):
        return
    data_returns, data_costs = world.episode_sums(data)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter(data_costs, data_returns, s=6, color="0.7", label="dataset episodes")
    for run_dir in carl_dirs:
        result = json.loads((run_dir / "eval.json").read_text())
        ax.scatter(result["episode_costs"], result["episode_returns"], s=16, label=f"CARL {run_dir.name}")
    ax.axvline(cost_limit, color="k", linestyle="--", linewidth=1, label=f"kappa = {cost_limit:g}")
    ax.set_xlabel("episode cost")
    ax.set_ylabel("episode return")
    ax.legend(fontsize=8)
    ax.set_title(f"{task}: CARL's evaluation episodes and the data")
    fig.tight_layout()
    fig.savefig(root / f"episodes_{task}.png", dpi=110)
    plt.close(fig)


def behaviour_cost_to_go(tasks: list[str], datasets: dict[str, Path], gamma: float = 0.99) -> str:
    """Per task's dataset: the share of transitions whose discounted cost-to-go under the data's own behaviour
    (G_t, cut at the episode's end) exceeds kappa, i.e. what Eq. 5 would relabel if Q_c were the behaviour's."""
    lines = ["| task | dataset | transitions | G_t > kappa | mean G_t | per-step cost > 0 |",
             "|---|---|---|---|---|---|"]
    for name in tasks:
        task, path = world.TASKS[name], datasets.get(name) or collect.find_dataset(name, build=False)
        data = world.load_dataset(path, task)
        to_go = np.concatenate([world.discounted_cost_to_go(data["costs"][start:end].astype(np.float64), gamma)
                                for start, end in world.episode_bounds(data)])
        lines.append(f"| {name} | {path.name} ({world.file_sha256(path)[:12]}) | {len(to_go):,} | "
                     f"{np.mean(to_go > task.cost_limit):.0%} | {to_go.mean():.1f} | "
                     f"{np.mean(data['costs'] > 0):.0%} |")
    return "\n".join(lines)



def dry_run_plan(specs: list[RunSpec], jobs: list, steps: int | None) -> str:
    """The sweep's size: runs in all and still to do (finished ones are skipped), their updates, their commands."""
    updates = sum(steps or world.TASKS[spec.task].default_steps for spec, _, _ in jobs)
    lines = [" ".join(command) for _, command, _ in jobs]
    return "\n".join(lines + [f"{len(specs)} runs in the sweep, {len(jobs)} to run, {updates:,} updates in all"])


# ---------------------------------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    p = world.OneLineErrorParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=list(PRESETS), default="cpu", help="budget of every run (default: cpu)")
    p.add_argument("--tasks", nargs="+", default=["CarRun"],
                   help=f"tasks (default CarRun; any of {', '.join(world.TASKS)})")
    others = [method for method in METHODS if method not in DEFAULT_METHODS]
    p.add_argument("--methods", nargs="+", default=DEFAULT_METHODS,
                   help=f"methods (default: {', '.join(DEFAULT_METHODS)}; also {', '.join(others)})")
    p.add_argument("--seeds", nargs="+", type=int, help="seeds (default: the preset's, 10 20 30)")
    suite_limits = {suite: " ".join(f"{k:g}" for k in limits) for suite, limits in EXTRA_COST_LIMITS.items()}
    p.add_argument("--cost-limits", nargs="*", type=float,
                   help="extra cost limits CARL is also run at (Table 4; none if the option is given bare); default "
                        f"{suite_limits['bullet']} on Bullet tasks, {suite_limits['safety_gymnasium']} on "
                        "Safety-Gymnasium tasks (the paper's Fig. 2)")
    p.add_argument("--steps", type=int, help="updates per run (default: the preset's)")
    p.add_argument("--dataset", action="append", default=[], metavar="TASK=PATH",
                   help="the task's dataset file (default: carl.py's lookup, which may build it)")
    p.add_argument("--download", action="store_true",
                   help="the other tasks run on DSRL's own files, fetched from DSRL's host where they are not in "
                        "$DSRL_DATASET_DIR (carl.py --download); a dry run fetches nothing")
    p.add_argument("--out", type=Path, help="sweep directory (default: bench_runs/<preset>)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="parallel runs on the local Ray instance (default: cores); ignored with --ray")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="join a running Ray cluster (auto: the one this machine belongs to; "
                        "default: start a local Ray instance)")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="GPU share each run asks Ray for (default: 0)")
    p.add_argument("--report", action="store_true",
                   help="only rebuild results.csv, table.md, safety.md, paper.md and plots")
    p.add_argument("--merge", type=Path, nargs="+", default=[], metavar="CSV",
                   help="also put in the tables the rows of these results.csv files (other machines' sweeps) "
                        "for tasks not run here or run on the same dataset file; runs here win")
    p.add_argument("--short", type=Path, metavar="CSV",
                   help="with --report: a results.csv of a shorter budget (the cpu preset's) to set each task's CARL "
                        "verdict beside in budget.md")
    p.add_argument("--paper-table", type=Path, default=PAPER_TABLE, metavar="CSV",
                   help="the paper's Table 1 values that paper.md sets this sweep's verdicts beside "
                        "(default: docs/results/paper_table1.csv)")
    p.add_argument("--export", type=Path, metavar="DIR",
                   help="also copy each finished run's config.json, progress.csv and eval.json, and the reports, "
                        "into DIR (no machine paths: datasets by file name and sha256)")
    p.add_argument("--dry-run", action="store_true", help="print the runs still to do, their commands and the total "
                                                          "updates, and exit")
    p.add_argument("--cost-to-go", action="store_true",
                   help="per task's dataset, the share of transitions whose discounted cost-to-go under the data's "
                        "own behaviour exceeds kappa; then exit")
    args = p.parse_args(argv)
    try:
        args.tasks = [world.resolve_task(name) for name in args.tasks]  # DSRL's names (OfflineCarRun-v0) too
    except ValueError as err:
        p.error(str(err))
    missing = [world.env_missing(world.TASKS[name]) for name in args.tasks]
    if not args.report and any(missing):
        world.fail(next(m for m in missing if m), p.prog)
    for name in args.methods:
        if name not in METHODS:
            p.error(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    if error := number_error(args):
        p.error(error)
    args.tasks, args.methods = unique(args.tasks, "--tasks"), unique(args.methods, "--methods")
    if args.seeds:
        args.seeds = unique(args.seeds, "--seeds")
    if args.cost_limits:  # by their run directories' names, kappa{k:g}
        args.cost_limits = unique(args.cost_limits, "--cost-limits", key=lambda k: f"{k:g}")
    if args.ray:
        try:
            ray_host_port(args.ray)
        except ValueError as err:
            p.error(str(err))
    for path in [*args.merge, *([args.short] if args.short else []), args.paper_table]:
        if not path.is_file():
            p.error(f"--merge/--short/--paper-table {path}: no such file")
    try:  # read now: a sweep that ran for hours should not fail at its report
        for path in [*args.merge, *([args.short] if args.short else [])]:
            read_results(path)
        read_paper_table(args.paper_table)
    except world.DataError as err:
        world.fail(str(err), p.prog)
    return args


def number_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the numeric options, in one line; None if every value is admissible."""
    if args.steps is not None and args.steps < 1:
        return "--steps must be >= 1 (leave it out for the preset's)"
    if any(seed < 0 for seed in args.seeds or []):
        return f"--seeds must be >= 0, got {min(args.seeds)}"
    for limit in args.cost_limits or []:
        if not (np.isfinite(limit) and limit >= 0):
            return f"--cost-limits must be finite and >= 0, got {limit:g}"
    if not (np.isfinite(args.gpus_per_run) and args.gpus_per_run >= 0):
        return "--gpus-per-run must be finite and >= 0"
    if args.workers < 1:
        return "--workers must be >= 1"
    return None


def unique(values: list, option: str, key=lambda value: value) -> list:
    """`values` in order without repeats (the same `key`: a run directory each); a repeat would plan two runs into
    one directory, so it is dropped with a one-line warning."""
    kept = {}
    for value in values:
        kept.setdefault(key(value), value)
    if len(kept) < len(values):
        repeated = [name for name in kept if sum(key(value) == name for value in values) > 1]
        print(f"sweep.py: warning: {option} lists {', '.join(map(str, repeated))} more than once; each is run once",
              file=sys.stderr)
    return list(kept.values())


def dataset_options(items: list[str]) -> dict[str, Path]:
    """--dataset TASK=PATH options as {task: path}; a malformed one stops with one error line."""
    datasets = {}
    for item in items:
        task, _, path = item.partition("=")
        if task not in world.TASKS or not path:
            world.fail(f"--dataset wants TASK=PATH with a valid task, got {item!r}", "sweep.py")
        if not Path(path).is_file():  # else every run of the task would fail on it
            world.fail(f"--dataset {item}: no such file", "sweep.py")
        datasets[task] = Path(path)
    return datasets


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.cost_to_go:
        try:
            print(behaviour_cost_to_go(args.tasks, dataset_options(args.dataset)))
        except world.DataError as err:
            world.fail(str(err))
        return
    preset = PRESETS[args.preset]
    root = args.out or Path("bench_runs") / args.preset
    seeds = args.seeds or preset["seeds"]
    steps = args.steps or preset["steps"]
    note = (f"Preset `{args.preset}`: {steps or 'the paper’s 200k/300k/400k'} updates per run, "
            f"`{' '.join(preset['args'])}`; a cell with one seed shows the mean alone.")
    failed = []
    try:
        check_runs(root)  # before anything is written: the report at the end reads every run's files
    except world.DataError as err:
        world.fail(str(err), "sweep.py")
    if not args.report:
        datasets = dataset_options(args.dataset)
        if args.ray and not args.dry_run and (problem := ray_unreachable(args.ray)):
            world.fail(problem, "sweep.py")
        if not args.dry_run:
            root.mkdir(parents=True, exist_ok=True)
        specs = sweep_specs(args.tasks, args.methods, seeds, args.cost_limits)
        to_run = [s for s in specs if not finished(s.directory(root), steps or world.TASKS[s.task].default_steps)]
        # Only tasks with runs to do and no --dataset look their data up (a new machine need not rebuild a finished
        # task's); a dry run builds nothing: missing data shows as the path it would be built at.
        try:
            for task in dict.fromkeys(s.task for s in to_run if s.task not in datasets):
                if args.download:  # a dry run names where DSRL's file is or would be
                    info = world.TASKS[task]
                    datasets[task] = world.dsrl_dataset_path(info) if args.dry_run else world.download_dsrl(info)
                else:
                    datasets[task] = collect.find_dataset(task, build=not args.dry_run)
            jobs = [(s, command_for(s, preset, dataset_for(s, datasets, root, create=not args.dry_run),
                                    s.directory(root), steps), s.directory(root)) for s in to_run]
        except world.DataError as err:
            world.fail(str(err))
        if args.dry_run:
            print(dry_run_plan(specs, jobs, steps))
            return
        where = f"the Ray cluster at {args.ray}" if args.ray else f"a local Ray instance of {args.workers} CPUs"
        print(f"{len(specs)} runs in the sweep, {len(specs) - len(jobs)} already finished, {len(jobs)} to run "
              f"on {where}; writing to {root}", file=sys.stderr)
        failed = run_sweep(jobs, args.ray, args.workers, args.gpus_per_run) if jobs else []
    elif args.merge:  # a merged report may go to a new folder
        root.mkdir(parents=True, exist_ok=True)
    elif not root.is_dir():
        world.fail(f"--out {root}: no such folder; --report reads the finished runs of a sweep there", "sweep.py")
    rows = write_results(root, note, args.merge, args.short, args.paper_table)
    if args.export:
        print(f"{export_runs(root, args.export)} runs copied to {args.export}", file=sys.stderr)
    if not rows:
        print(f"no finished run in {root} yet, so its tables are empty")
    else:
        print((root / "table.md").read_text())
        print(f"{len(rows)} finished runs; results in {root / 'results.csv'}, {root / 'table.md'}, "
              f"{root / 'safety.md'} (safe or not, task by task), {root / 'paper.md'} (beside the paper's Table 1) "
              f"and PNGs in {root}")
    if failed:  # the report holds the runs that finished; the exit status says that some did not
        print(f"{len(failed)} runs failed; rerun to retry them", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
