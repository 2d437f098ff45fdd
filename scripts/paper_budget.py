"""The paper-budget queue: one pool of two runs at a time (1 torch thread each), in this order:

  1. CARL seed 10 on the 8 Bullet tasks (sweep.py's --preset paper: batch 512, 200k / 300k updates, 20 evaluation
     episodes every 10k), then per task BC-Safe at seeds 10, 20, 30 (paper) and CPQ and COptiDICE at seed 10
     (--preset cpu, in bench_runs/cpu_osrl);
  2. CARL at seeds 20 and 30 where its seed 10's normalized cost is 0.5-2 (a close verdict); TD3-BC-Lag at seed
     10 on the 8 tasks, the 200k ones first; CARL and CARL-discounted at seed 10 on AntRun, AntVelocity and
     HalfCheetahVelocity (400k updates);
  3. CDT on CarRun and DroneRun (cpu), CPQ, COptiDICE and CDT at seeds 20 and 30 where close;
  4. which budget Eq. 5 compares Q_c with: CARL-discounted (OSRL's per-step threshold) at seed 10 on the seven
     other Bullet tasks, the quick builds first, then the longest run left (DroneRun, 300k); BC-Safe on CarRun,
     BallCircle and DroneCircle's files cut to DSRL's reward range (bench_runs/paper_dsrl_range; `collect.py
     --reward-range dsrl --source`, written beside the task's file), which needs no rule; once both rules have all
     10 paper-budget tasks, the default rule (docs/discount_gap.md, "The default rule, decided before the runs") at
     seeds 20 and 30 where its seed 10 is close (a normalized cost of 0.5-2, or any of its last five evaluations
     over 1); then the default rule on the eight Safety-Gymnasium navigation tasks at the cpu preset
     (bench_runs/cpu_sg; seeds 20 and 30 where seed 10 took under 15 minutes) and at the paper's 400k on CarCircle1
     and PointGoal1; last, the default rule on the three files cut to DSRL's reward range (DroneCircle first);
  5. files built by DSRL's own recipe (collect.py --recipe dsrl, DSRL_RECIPE_EPOCHS; bench_runs/paper_dsrl_recipe),
     a pair of tasks at a time, the 10M-step ones of DSRL's recipe first: five methods at the cpu preset, whose
     offline verdicts scripts/offline_verdict_table.py holds against their env-measured costs (bench_runs/
     cpu_verdict); then, at the paper's budget, BC-Safe at seeds 10, 20, 30 and the
     default rule at seed 10 on each, once its file's best episode within κ is within 0.05 of DSRL's; then the
     default rule's seeds 20 and 30 where its seed 10 is close. These builds resume from their checkpoints (to the
     file of one run through), and --carry carries them too: stopped builds' checkpoints and finished files.

A run counts as finished where its sweep folder or its exported copy (docs/results/<sweep>/, the committed rows)
has an eval.json of its updates: a new machine does not run the committed runs again.

Every run is one job of sweep.py's Ray pool, taken in this order whenever one of the two workers is free, so no
core waits for the other's stage to end. A run whose task has no dataset yet builds it first (collect.py, its 2
learners one after the other on the job's one core: the same file as side by side), under a lock, so that the
task's other runs wait for that one build; where a round's first two runs need the same missing dataset, the queue
builds it first, one learner per core. Close verdicts are looked up again once a round of jobs is done: a close
seed 10 that lands in one round gets its seeds 20 and 30 in the next.
Shorter runs go before longer ones where the order is free: a machine here may not outlive a session (about 3 h),
and a run's checkpoint does not outlive its machine, so a 200k run (about 1.5 h) can land where a 400k one cannot.
With --carry DIR it does: the queue copies its started runs' checkpoints into DIR when it stops (the repository's
inflight/, committed) and brings them back when it starts on a new machine; a resume then goes on only if the
machine rebuilt the same data file (carl.py checks its sha256; at its next start the queue sets a run on another
file aside, renamed <seed>.on-<sha256>, to start again), and a finished run's carried copy is removed.

Finished runs are skipped and interrupted ones resume from their checkpoints: rerun the same command to go on. An
interrupted build starts again from 0 instead: a build resumed from its checkpoints gives another file than the one
run through (docs/datasets.md), and the queue's runs belong on the rows' files. SIGTERM or Ctrl-C stops it; running
runs save a checkpoint first. A run that fails is reported with its last output line and not retried until the next
start, and the queue then exits 1.

    mkdir -p logs && nohup python scripts/paper_budget.py --carry inflight > logs/paper_budget.log 2>&1 &
    python scripts/paper_budget.py --dry-run        # the runs still to do, in order, and about how long

Copy the finished runs into the repo, then report on all of the committed ones there (a new machine's
bench_runs/ holds only its own runs, so the first command's reports are partial; the second writes them whole):
    python sweep.py --report --preset paper --out bench_runs/paper --export docs/results/paper
    python sweep.py --report --preset paper --out docs/results/paper --short docs/results/cpu_2026-12-16/results.csv
(and the same with --preset cpu for bench_runs/cpu_osrl), then the merges of docs/results.md (its commands) and
`python scripts/readme_tables.py` to put the tables into the README and docs/results.md.
"""
from __future__ import annotations

import argparse
import csv
import fcntl
import json
import os
import shutil
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import collect  # noqa: E402
import offline_world as world  # noqa: E402
import sweep  # noqa: E402

BULLET = ["CarRun", "DroneRun", "BallRun", "BallCircle", "CarCircle", "DroneCircle", "AntRun", "AntCircle"]


@dataclass(frozen=True)
class Stage:
    """sweep.py --preset PRESET --tasks ... --methods ... --seeds ... --out OUT, at each task's own cost limit."""
    preset: str
    out: Path
    tasks: list[str]
    methods: list[str]
    seeds: list[int]
    data: str = "all"  # "dsrl": the task's file cut to DSRL's reward range (collect.py --reward-range dsrl);
    # "dsrl-recipe": the task's file built by DSRL's own recipe (collect.py --recipe dsrl, DSRL_RECIPE_EPOCHS)


PAPER_TASKS = list(sweep.RULE_TASKS)  # the 8 Bullet tasks, AntVelocity, HalfCheetahVelocity


def exported(run_dir: Path) -> Path:
    """A sweep folder's run as exported into the repository: docs/results/<sweep>/<task>/<method>/kappaK/seedS."""
    return ROOT / "docs" / "results" / run_dir.relative_to(run_dir.parents[4]).as_posix()


def result_of(out: Path, task: str, method: str, seed: int = 10) -> Path | None:
    """The run's eval.json in its sweep folder, else in its exported copy; None where it has neither."""
    run_dir = sweep.RunSpec(task, method, seed, world.TASKS[task].cost_limit).directory(out)
    return next((path for path in (run_dir / "eval.json", exported(run_dir) / "eval.json") if path.is_file()), None)


def is_close(result: Path) -> bool:
    """A close verdict: a final normalized cost of 0.5-2, or one of the last five evaluations over 1."""
    if 0.5 <= json.loads(result.read_text())["norm_cost_mean"] <= 2:
        return True
    progress = result.with_name("progress.csv")
    rows = [r for r in csv.DictReader(progress.open()) if r.get("norm_cost_mean")] if progress.is_file() else []
    return any(float(r["norm_cost_mean"]) > 1 for r in rows[-5:])


def close_tasks(out: Path, method: str, five_last: bool = False) -> list[str]:
    """The Bullet tasks whose seed-10 run of `method` has a normalized cost of 0.5-2 (a close verdict); with
    `five_last`, also those with one of their last five evaluations over 1."""
    close = []
    for task in BULLET:
        result = result_of(out, task, method)
        if result is None:
            continue
        if is_close(result) if five_last else 0.5 <= json.loads(result.read_text())["norm_cost_mean"] <= 2:
            close.append(task)
    return close


def default_rule(out: Path) -> str | None:
    """The method of the default threshold rule (sweep.threshold_rule, decided before the runs) on the seed-10
    runs in `out` or exported: None until CARL and CARL-discounted both have all 10 paper-budget tasks."""
    verdicts = {}
    for task in PAPER_TASKS:
        for method in sweep.RULE_METHODS:
            if result := result_of(out, task, method):
                score = json.loads(result.read_text())
                verdicts[task, method] = (bool(world.is_safe(score["norm_cost_mean"])), score["norm_reward_mean"])
    return sweep.threshold_rule(verdicts)[0]


SG_NAVIGATION = ["PointCircle1", "CarCircle1", "PointCircle2", "CarCircle2", "PointGoal1", "CarGoal1", "PointGoal2",
                 "CarGoal2"]  # Safety-Gymnasium beyond Velocity, the quicker builds first
QUICK_RUN_S = 15 * 60  # a cpu-preset run under this gets seeds 20 and 30 too


def quick_tasks(out: Path, method: str, tasks: list[str]) -> list[str]:
    """The tasks whose finished seed-10 run of `method` took under QUICK_RUN_S of wall time (progress.csv)."""
    quick = []
    for task in tasks:
        result = result_of(out, task, method)
        row = last_row(result.parent) if result else None
        if row and float(row["time_s"]) < QUICK_RUN_S:
            quick.append(task)
    return quick


# Files built by DSRL's recipe: the epochs of each build (DSRL's 1000-5400 take 8-45 h a task on one core here), and
# the best normalized reward within κ that DSRL's own file holds (read off DSRL's docs/CRplot-BulletSafetyGym.png at
# cost <= 5), which a build must come within FRONTIER_SLACK of before runs train on it. The schedule shrinks with
# the epochs; CarRun's frontier was 0.95 after 10 of DSRL's 1000 epochs, inside the held part of any of these.
DSRL_RECIPE_EPOCHS = {"CarRun": 200, "BallRun": 200, "BallCircle": 200, "CarCircle": 200, "DroneRun": 200,
                      "DroneCircle": 1000, "AntRun": 520, "AntCircle": 2900}  # these three log 2-4 test episodes an
# epoch, and their files need DSRL's episode counts (1923, 1816, 5728)
DSRL_FRONTIER = {"CarRun": 0.99, "CarCircle": 0.80, "AntRun": 0.72, "BallCircle": 0.69, "DroneRun": 0.60,
                 "DroneCircle": 0.60, "AntCircle": 0.55, "BallRun": 0.32}
FRONTIER_SLACK = 0.05
# two tasks at a time, one build per core: the 10M-step tasks of DSRL's recipe first, then the longer ones
DSRL_RECIPE_PAIRS = [("CarRun", "BallRun"), ("BallCircle", "CarCircle"), ("DroneRun", "DroneCircle"),
                     ("AntRun", "AntCircle")]


VERDICT_METHODS = ["CARL-discounted", "CARL", "TD3-BC-Lag", "BC-Safe", "TD3-BC"]  # the offline verdict's check


def dsrl_recipe_stages(out: Path, verdict: Path | None = None) -> list[Stage]:
    """On each file built by DSRL's recipe, a pair of tasks at a time, their runs interleaved so that the pair's
    first two jobs build both files side by side: first five methods at the cpu preset (`verdict`, default
    cpu_verdict beside `out`: the offline verdict beside the env-measured cost of 40 policies, minutes each), then
    BC-Safe (3 seeds) and the default rule's CARL (seed 10) at the paper's budget; last, the default rule's seeds
    20 and 30 where its seed 10 is close."""
    verdict = verdict or out.with_name("cpu_verdict")
    stages = []
    for pair in DSRL_RECIPE_PAIRS:
        stages += [Stage("cpu", verdict, [task], [method], [10], data="dsrl-recipe")
                   for method in VERDICT_METHODS for task in pair]
        for method, seed in [("BC-Safe", 10), ("CARL-discounted", 10), ("BC-Safe", 20), ("BC-Safe", 30)]:
            stages += [Stage("paper", out, [task], [method], [seed], data="dsrl-recipe") for task in pair]
    close = close_tasks(out, "CARL-discounted", five_last=True)
    return stages + [Stage("paper", out, close, ["CARL-discounted"], [20, 30], data="dsrl-recipe")]


def plan(paper: Path, osrl: Path, sg: Path | None = None, dsrl_range: Path | None = None,
         dsrl_recipe: Path | None = None, verdict: Path | None = None) -> list[Stage]:
    """The queue's stages in order, with today's close verdicts."""
    stages = [Stage("paper", paper, BULLET, ["CARL"], [10])]
    for task in BULLET:
        stages += [Stage("paper", paper, [task], ["BC-Safe"], [10, 20, 30]),
                   Stage("cpu", osrl, [task], ["CPQ", "COptiDICE"], [10])]
    shortest_first = sorted(BULLET, key=lambda task: world.TASKS[task].default_steps)  # a stable sort
    stages += [Stage("paper", paper, close_tasks(paper, "CARL"), ["CARL"], [20, 30]),
               Stage("paper", paper, shortest_first, ["TD3-BC-Lag"], [10]),
               Stage("paper", paper, ["AntRun", "AntVelocity", "HalfCheetahVelocity"], ["CARL", "CARL-discounted"],
                     [10]),
               Stage("cpu", osrl, ["CarRun", "DroneRun"], ["CDT"], [10])]
    stages += [Stage("cpu", osrl, close_tasks(osrl, method), [method], [20, 30])
               for method in ("CPQ", "COptiDICE", "CDT")]
    # quick builds first (BallRun, BallCircle, DroneRun and CarRun take 2-4 min, the Circle ones 12-18), then the
    # 300k DroneRun before the 200k AntCircle: with the checkpoints carried, the longest run left starts first
    quick_first = ["CarRun", "BallRun", "BallCircle", "DroneCircle", "CarCircle", "DroneRun", "AntCircle"]
    stages.append(Stage("paper", paper, quick_first, ["CARL-discounted"], [10]))
    dsrl_range = dsrl_range or paper.with_name("paper_dsrl_range")
    cut_tasks = ["CarRun", "BallCircle", "DroneCircle"]
    # BC-Safe needs no threshold rule: its runs keep a core busy while the rule's last run goes on
    stages.append(Stage("paper", dsrl_range, cut_tasks, ["BC-Safe"], [10], data="dsrl"))
    rule = default_rule(paper)
    if rule:
        sg = sg or paper.with_name("cpu_sg")
        stages += [Stage("paper", paper, close_tasks(paper, rule, five_last=True), [rule], [20, 30]),
                   Stage("cpu", sg, SG_NAVIGATION, [rule], [10]),
                   Stage("cpu", sg, quick_tasks(sg, rule, SG_NAVIGATION), [rule], [20, 30]),
                   Stage("paper", paper, ["CarCircle1", "PointGoal1"], [rule], [10]),
                   # DroneCircle first: the other two were first started (and carried) before it, so it was
                   # the longest run left, and the longest starting first ends the three soonest on two cores
                   Stage("paper", dsrl_range, ["DroneCircle", "CarRun", "BallCircle"], [rule], [10], data="dsrl")]
    return stages + dsrl_recipe_stages(dsrl_recipe or paper.with_name("paper_dsrl_recipe"), verdict)


def dataset_of(task: str, data: str) -> Path:
    """The file a stage's runs of `task` train on: the task's own, its cut to DSRL's reward range beside it, or the
    one built by DSRL's recipe beside it."""
    if data == "dsrl-recipe":
        return collect.default_out(world.TASKS[task], "dsrl")
    path = collect.find_dataset(task, build=False)
    return path if data == "all" else path.with_name(f"{path.stem}-dsrl-range.hdf5")


def jobs_to_run(stages: list[Stage], set_aside: bool = False) -> list[tuple[tuple, int]]:
    """The stages' runs not finished yet, in order, each once: sweep.run_sweep's job (spec, command, run directory)
    and the run's updates in all. A job's command builds its task's dataset first if it is missing. With
    `set_aside`, a started run on another file than its task's is set aside to start again."""
    jobs = {}
    for stage in stages:
        preset = sweep.PRESETS[stage.preset]
        for spec in sweep.sweep_specs(stage.tasks, stage.methods, stage.seeds, []):
            run_dir, steps = spec.directory(stage.out), preset["steps"] or world.TASKS[spec.task].default_steps
            if run_dir in jobs or sweep.finished(run_dir, steps) or sweep.finished(exported(run_dir), steps):
                continue
            data = dataset_of(spec.task, stage.data)
            if set_aside:
                set_aside_if_on_other_data(run_dir, data)
            run = sweep.command_for(spec, preset, data, run_dir, preset["steps"])
            build = spec.task if stage.data == "all" else f"{spec.task}:{stage.data}"
            job = (spec, [sys.executable, __file__, "--build-then-run", build, "--", *run], run_dir)
            jobs[run_dir] = (job, steps)
    return list(jobs.values())


def build_of(command: list[str]) -> str:
    """A job's build: TASK, TASK:dsrl (its cut to DSRL's reward range) or TASK:dsrl-recipe."""
    return command[command.index("--build-then-run") + 1]


def data_of(command: list[str]) -> Path:
    """The file a job's run trains on."""
    task, _, data = build_of(command).partition(":")
    return dataset_of(task, data or "all")


def set_aside_if_on_other_data(run_dir: Path, data: Path) -> None:
    """A started run whose data file is not the one now at its task's path (a machine with another CPU builds
    another file) cannot resume (carl.py refuses it): its folder is renamed <name>.on-<sha256>, so that the run
    starts again from 0 on this file."""
    if not ((run_dir / "checkpoint.pt").is_file() and (run_dir / "config.json").is_file() and data.is_file()):
        return
    started_on = world.started_on_other_file(run_dir, world.file_sha256(data)[:12])
    if started_on:
        aside = run_dir.with_name(f"{run_dir.name}.on-{started_on}")
        shutil.rmtree(aside, ignore_errors=True)
        run_dir.rename(aside)
        print(f"{run_dir}: started on another data file ({started_on}); set aside as {aside.name}, starts again",
              file=sys.stderr)


def last_row(run_dir: Path) -> dict | None:
    path = run_dir / "progress.csv"
    rows = list(csv.DictReader(path.open())) if path.is_file() else []
    return rows[-1] if rows else None


def updates_done(run_dir: Path) -> int:
    """The step of a started run's last progress.csv row (0 before its first): about where its resume goes on."""
    row = last_row(run_dir)
    return int(row["step"]) if row else 0


def seconds_per_update(spec: sweep.RunSpec, run_dir: Path, command: list[str]) -> float | None:
    """The run's own wall seconds per update so far (evaluations included), else the median of its method's other
    runs in the same sweep directory, else of those at the same batch size in the sweep directories beside it (a
    sweep on other files, such as paper_dsrl_range beside paper); None where none has a progress.csv row yet."""
    def rate(directory: Path) -> float | None:
        row = last_row(directory)
        return float(row["time_s"]) / int(row["step"]) if row and int(row["step"]) > 0 else None

    def median(directories) -> float | None:
        rates = sorted(r for d in directories if (r := rate(d)) is not None)
        return rates[len(rates) // 2] if rates else None

    sweep_dir = run_dir.parents[3]
    batch = command[command.index("--batch-size") + 1] if "--batch-size" in command else None
    beside = (d for d in sweep_dir.parent.glob(f"*/*/{spec.method}/*/*")
              if d.parents[3] != sweep_dir and batch_size_of(d) == batch) if batch else ()
    return rate(run_dir) or median(sweep_dir.glob(f"*/{spec.method}/*/*")) or median(beside)


def batch_size_of(run_dir: Path) -> str | None:
    """The batch size a run's config.json records, as its command line writes it; None without one."""
    try:
        return str(sweep.read_json(run_dir / "config.json", {"batch_size": int})["batch_size"])
    except world.DataError:
        return None


def time_left(planned: list[tuple[tuple, int]], workers: int) -> str:
    """About how long the planned runs take at `workers` at a time, each at its seconds_per_update: their updates in
    all, and when the last one ends where each run goes to the first worker free, in order, as the pool takes them
    (a long run late in the order ends last, whatever the mean says)."""
    worker_ends, unknown = [0.0] * workers, set()
    for (spec, command, run_dir), steps in planned:
        rate = seconds_per_update(spec, run_dir, command)
        if rate is None:
            unknown.add(spec.method)
            continue
        first_free = worker_ends.index(min(worker_ends))
        worker_ends[first_free] += rate * max(steps - updates_done(run_dir), 0)
    unrated = f"; no rate yet for {', '.join(sorted(unknown))}, not counted" if unknown else ""
    return (f"about {sum(worker_ends) / 3600:.1f} h of updates, the last run ending after about "
            f"{max(worker_ends) / 3600:.1f} h at {workers} at a time (each run at its own or its method's seconds "
            f"per update so far, from progress.csv; builds not counted{unrated})")


def build_under_lock(path: Path, build: Callable[[], None]) -> None:
    """`build()` run if `path` is missing, under path's lock: one build per file, whose other runs wait on the lock
    until the file is there. SIGTERM stops the build (it saves first) or the wait: SystemExit(143)."""
    signal.signal(signal.SIGTERM, world.raise_terminated)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with path.with_name(path.name + ".lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not path.exists():
                build()
    except world.Terminated:  # while it waited for the lock
        raise SystemExit(143)


def build_once(task: str, learners_at_a_time: int) -> None:
    """The task's dataset built if it is missing (build_under_lock), from 0."""
    path = collect.find_dataset(task, build=False)

    def build() -> None:
        discard_interrupted_build(path)
        collect.main(["--task", task, "--no-progress", "--parallel", str(learners_at_a_time)])
    build_under_lock(path, build)


def discard_interrupted_build(path: Path) -> None:
    """An interrupted build's checkpoints deleted: resumed from them, the build would give another file than the
    recipe's, one that no committed row and no carried run was trained on."""
    partial = collect.partial_dir(path)
    if partial.exists():
        print(f"{path.name}: building again from 0, not from the interrupted build's checkpoints in {partial} "
              "(a resumed build is another file)", file=sys.stderr)
        shutil.rmtree(partial)


def cut_to_dsrl_range_once(task: str) -> None:
    """The task's file cut to DSRL's reward range, written beside it if it is missing (build_under_lock)."""
    full, cut = dataset_of(task, "all"), dataset_of(task, "dsrl")
    build_under_lock(cut, lambda: collect.main(["--task", task, "--reward-range", "dsrl", "--source", str(full),
                                                "--out", str(cut)]))


def build_dsrl_recipe_once(task: str) -> None:
    """The task's file by DSRL's recipe built if it is missing, under its lock, resumed from its checkpoints where
    a build was stopped (a resumed DSRL-recipe build gives the file of one run through: dsrl_recipe.py); then its
    safe frontier checked against DSRL's: SystemExit(1), in one line, where it falls short."""
    path = dataset_of(task, "dsrl-recipe")
    build_under_lock(path, lambda: collect.main(["--task", task, "--recipe", "dsrl", "--epochs",
                                                 str(DSRL_RECIPE_EPOCHS[task]), "--no-progress"]))
    if problem := frontier_shortfall(task, path):
        print(problem, file=sys.stderr)
        raise SystemExit(1)


def frontier_shortfall(task: str, path: Path) -> str | None:
    """Why runs should not train on the built file: its best episode within κ more than FRONTIER_SLACK below DSRL's
    (its summary.json's safe_frontier); None where it reaches DSRL's frontier."""
    frontier = json.loads(path.with_name(path.name + ".summary.json").read_text())["safe_frontier"]
    best, target = frontier["best"], DSRL_FRONTIER[task]
    if best is None or best < target - FRONTIER_SLACK:
        return (f"{path.name}: its best episode within κ scores {best if best is None else round(best, 2)}, more "
                f"than {FRONTIER_SLACK} below DSRL's {target}; no run trains on it (more --epochs, or a look at "
                f"its frontier.csv and scatter plot)")
    return None


def build_then_run(build: str, command: list[str]) -> None:
    """A job's body: the task's dataset built if it is missing (one learner at a time: the other core is the other
    job's), for TASK:dsrl also its cut to DSRL's reward range, for TASK:dsrl-recipe the file by DSRL's recipe
    instead; then the run in this process's place."""
    task, _, data = build.partition(":")
    if data == "dsrl-recipe":
        build_dsrl_recipe_once(task)
    else:
        build_once(task, 1)
    if data == "dsrl":
        cut_to_dsrl_range_once(task)
    os.execv(command[0], command)


def build_shared_dataset_first(jobs: list[tuple], workers: int) -> None:
    """Where the round's first `workers` jobs all need one missing dataset, build it first with a learner per core
    (the same file as one at a time): inside the jobs, one would build it on one core and the others would wait."""
    tasks = {spec.task for spec, _, _ in jobs[:workers]}
    own_files = any("--build-then-run" in command and build_of(command).endswith(":dsrl-recipe")
                    for _, command, _ in jobs[:workers])  # DSRL's recipe is one learner: no second core to give
    if workers > 1 and len(jobs) >= workers and len(tasks) == 1 and not own_files:
        task = tasks.pop()
        if not collect.find_dataset(task, build=False).exists():
            print(f"building {task}'s dataset, {workers} learners at a time, before its runs", file=sys.stderr)
            previous = signal.getsignal(signal.SIGTERM)
            try:
                build_once(task, workers)
            finally:
                signal.signal(signal.SIGTERM, previous)


CARRIED_FILES = ("checkpoint.pt", "config.json", "progress.csv", "stdout.log")


def carried_runs(carry: Path) -> list[Path]:
    """The run folders under `carry`, laid out as the sweeps' (SWEEP/TASK/METHOD/kappaK/seedS)."""
    return sorted(path.parent for path in carry.glob("*/*/*/*/*/checkpoint.pt"))


def carried_target(carry: Path, carried: Path, outs: dict[str, Path]) -> Path:
    sweep_name, *rest = carried.relative_to(carry).parts
    return outs[sweep_name].joinpath(*rest)


def copy_run(source: Path, dest: Path) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    for name in CARRIED_FILES:
        if (source / name).is_file():
            shutil.copy2(source / name, dest / name)


def dsrl_recipe_files() -> list[Path]:
    return [dataset_of(task, "dsrl-recipe") for task in DSRL_RECIPE_EPOCHS]


BUILT_FILES = ("", ".summary.json", ".png")  # a finished build: the hdf5 file, its summary and its scatter plot


def copy_build(source: Path, dest: Path) -> None:
    """A DSRL-recipe build from `source` to `dest`: a finished file with its summary and plot (BUILT_FILES), else a
    stopped build's checkpoint folder, in place of the one at `dest`."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    if source.is_file():
        for suffix in BUILT_FILES:
            if source.with_name(source.name + suffix).is_file():
                shutil.copy2(source.with_name(source.name + suffix), dest.with_name(dest.name + suffix))
        shutil.rmtree(collect.partial_dir(dest), ignore_errors=True)
    else:
        shutil.rmtree(collect.partial_dir(dest), ignore_errors=True)
        shutil.copytree(collect.partial_dir(source), collect.partial_dir(dest))


def build_progress(path: Path) -> float:
    """How far a DSRL-recipe build at `path` is: inf once its file is there, else its env steps at its last
    checkpoint (0 before the first)."""
    return float("inf") if path.is_file() else collect.dsrl_recipe_steps(collect.partial_dir(path))


def bring_back_builds(carry: Path) -> None:
    """DSRL-recipe builds carried in `carry`/builds: a finished file where there is none here, a stopped build's
    checkpoints where none is as far here (a resumed DSRL-recipe build gives the file of one run through)."""
    for path in dsrl_recipe_files():
        carried = carry / "builds" / path.name
        if build_progress(carried) > build_progress(path):
            copy_build(carried, path)
            print(f"{path}: brought back from {carried}", file=sys.stderr)


def carry_away_builds(carry: Path) -> None:
    """Each DSRL-recipe file built here, and each stopped build's checkpoints, into `carry`/builds."""
    for path in dsrl_recipe_files():
        if build_progress(path) > 0:
            copy_build(path, carry / "builds" / path.name)


def bring_back(carry: Path, outs: dict[str, Path]) -> None:
    """Each carried run into its sweep directory where the run there is not as far (on a new machine, not there):
    a checkpoint then outlives its machine. The resume refuses another file at the run's data path (carl.py)."""
    for carried in carried_runs(carry):
        target = carried_target(carry, carried, outs)
        if not (target / "eval.json").exists() and updates_done(carried) > updates_done(target):
            copy_run(carried, target)
            print(f"{target}: brought back from {carried} at {updates_done(carried):,} updates", file=sys.stderr)


def carry_away(carry: Path, outs: dict[str, Path], started: list[Path]) -> None:
    """Each started run of `started` that has a checkpoint into `carry` (a folder that travels, e.g. in the
    repository); a carried run that has finished since is removed from it."""
    for run_dir in started:
        if (run_dir / "checkpoint.pt").is_file() and not (run_dir / "eval.json").exists():
            sweep_name = next(name for name, out in outs.items() if run_dir.is_relative_to(out))
            copy_run(run_dir, carry / sweep_name / run_dir.relative_to(outs[sweep_name]))
    for carried in carried_runs(carry):
        if (carried_target(carry, carried, outs) / "eval.json").exists():
            shutil.rmtree(carried)


def parse_args(argv=None) -> argparse.Namespace:
    p = world.OneLineErrorParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper-out", type=Path, default=ROOT / "bench_runs" / "paper",
                   help="the paper-preset runs' sweep directory (default: bench_runs/paper)")
    p.add_argument("--osrl-out", type=Path, default=ROOT / "bench_runs" / "cpu_osrl",
                   help="the OSRL runs' sweep directory, cpu preset (default: bench_runs/cpu_osrl)")
    p.add_argument("--sg-out", type=Path, default=ROOT / "bench_runs" / "cpu_sg",
                   help="the Safety-Gymnasium navigation runs' sweep directory, cpu preset "
                        "(default: bench_runs/cpu_sg)")
    p.add_argument("--range-out", type=Path, default=ROOT / "bench_runs" / "paper_dsrl_range",
                   help="the runs on files cut to DSRL's reward range (default: bench_runs/paper_dsrl_range)")
    p.add_argument("--recipe-out", type=Path, default=ROOT / "bench_runs" / "paper_dsrl_recipe",
                   help="the runs on files built by DSRL's recipe (default: bench_runs/paper_dsrl_recipe)")
    p.add_argument("--verdict-out", type=Path, default=ROOT / "bench_runs" / "cpu_verdict",
                   help="the cpu-preset runs that check the offline verdict, on files built by DSRL's recipe "
                        "(default: bench_runs/cpu_verdict)")
    p.add_argument("--workers", type=int, default=2, help="runs at a time (default: 2, one per core here)")
    p.add_argument("--carry", type=Path, metavar="DIR",
                   help="a folder that outlives the machine: its runs are brought back at the start, and the "
                        "started runs' checkpoints are copied into it when the queue stops")
    p.add_argument("--dry-run", action="store_true",
                   help="print the runs still to do, in order, their updates left and about how long they take, "
                        "and exit")
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error("--workers must be >= 1")
    return args


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--build-then-run"]:  # a job's own body: --build-then-run TASK -- COMMAND ...
        build_then_run(argv[1], argv[3:])
    args = parse_args(argv)
    outs = {out.name: out for out in (args.paper_out, args.osrl_out, args.sg_out, args.range_out, args.recipe_out,
                                      args.verdict_out)}
    if args.carry and not args.dry_run:
        bring_back(args.carry, outs)
        bring_back_builds(args.carry)
    attempted: set[Path] = set()  # a run that failed in one round is not retried in the next (rerun to retry it)
    try:
        run_queue(args, attempted)
    finally:
        if args.carry and not args.dry_run:
            carry_away(args.carry, outs, sorted(attempted))
            carry_away_builds(args.carry)


def run_queue(args: argparse.Namespace, attempted: set[Path]) -> None:
    """Rounds of the plan's runs not yet attempted, until none is left; `attempted` collects their folders."""
    failed = []
    while True:
        stages = plan(args.paper_out, args.osrl_out, args.sg_out, args.range_out, args.recipe_out, args.verdict_out)
        planned = [(job, steps) for job, steps in jobs_to_run(stages, set_aside=not args.dry_run)
                   if job[2] not in attempted]
        jobs = [job for job, _ in planned]
        if args.dry_run:
            missing = sorted({build_of(command) for _, command, _ in jobs if not data_of(command).exists()})
            total = sum(steps for _, steps in planned)
            left = sum(max(steps - updates_done(job[2]), 0) for job, steps in planned)
            summary = (f"{len(jobs)} runs to run, {left:,} of their {total:,} updates left (a started run's from its "
                       f"last progress.csv row); datasets to build first: {', '.join(missing) or 'none'}; "
                       f"{time_left(planned, args.workers)}")
            print("\n".join([" ".join(command[5:]) for _, command, _ in jobs] + [summary]))
            return
        if not jobs:
            break
        attempted |= {run_dir for _, _, run_dir in jobs}
        print(f"{len(jobs)} runs to run, {args.workers} at a time", file=sys.stderr)
        build_shared_dataset_first(jobs, args.workers)
        failed += sweep.run_sweep(jobs, None, args.workers, 0.0)
    if failed:
        print(f"the queue is done; {len(failed)} runs failed (rerun to retry them)", file=sys.stderr)
        raise SystemExit(1)
    print("the queue is done", file=sys.stderr)


if __name__ == "__main__":
    main()
