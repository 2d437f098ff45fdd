"""Tests of scripts/paper_budget.py, the background queue: its order, what it skips, the one build per task, and a
tiny queue end to end on sweep.py's Ray pool."""
import importlib.util
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import collect
import offline_world as world
import sweep
from conftest import write_dataset

SCRIPT = sweep.ROOT / "scripts" / "paper_budget.py"
spec = importlib.util.spec_from_file_location("paper_budget", SCRIPT)
queue = sys.modules["paper_budget"] = importlib.util.module_from_spec(spec)  # dataclasses look their module up
spec.loader.exec_module(queue)


def finish(run_dir, steps, norm_cost=0.0):
    run_dir.mkdir(parents=True)
    (run_dir / "eval.json").write_text(json.dumps({"steps": steps, "norm_reward_mean": 0.5, "norm_cost_mean": norm_cost,
                                                  "safe": norm_cost <= 1}))


def carrun_dataset():
    """A tiny CarRun file where the queue looks for CarRun's data (conftest's empty dataset directory)."""
    path = collect.find_dataset("CarRun", build=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_dataset(path)


def test_jobs_follow_the_stages_once_each_and_skip_finished_runs(tmp_path):
    out = tmp_path / "runs"
    finish(sweep.RunSpec("CarRun", "CPQ", 10, 5.0).directory(out), 15_000)
    finish(sweep.RunSpec("CarRun", "CPQ", 20, 5.0).directory(out), 2_500)  # shorter than the preset: it goes on
    stages = [queue.Stage("cpu", out, ["CarRun"], ["CPQ", "COptiDICE"], [10, 20]),
              queue.Stage("cpu", out, ["BallRun", "CarRun"], ["CPQ"], [20])]
    jobs = queue.jobs_to_run(stages)
    assert [(s.task, s.method, s.seed) for (s, _, _), _ in jobs] == [
        ("CarRun", "CPQ", 20), ("CarRun", "COptiDICE", 10), ("CarRun", "COptiDICE", 20), ("BallRun", "CPQ", 20)]
    (spec, command, run_dir), steps = jobs[-1]
    assert run_dir == spec.directory(out) and steps == 15_000
    assert command[2:5] == ["--build-then-run", "BallRun", "--"] and "--dataset" in command
    assert command[command.index("--dataset") + 1] == str(world.cached_dataset_path(world.TASKS["BallRun"]))


def test_close_tasks_are_those_at_half_to_twice_the_budget(tmp_path):
    for task, norm_cost in [("CarRun", 0.4), ("AntRun", 1.64), ("BallRun", 2.0), ("DroneRun", 2.5)]:
        finish(sweep.RunSpec(task, "CARL", 10, 5.0).directory(tmp_path), 200_000, norm_cost)
    finish(sweep.RunSpec("CarCircle", "CARL", 20, 5.0).directory(tmp_path), 200_000, 1.0)  # seed 20 does not count
    assert queue.close_tasks(tmp_path, "CARL") == ["BallRun", "AntRun"]  # in the queue's task order
    stages = queue.plan(tmp_path, tmp_path / "osrl")
    assert queue.Stage("paper", tmp_path, ["BallRun", "AntRun"], ["CARL"], [20, 30]) in stages
    finish(sweep.RunSpec("DroneRun", "CDT", 10, 5.0).directory(tmp_path / "osrl"), 15_000, 0.7)
    stages = queue.plan(tmp_path, tmp_path / "osrl")
    assert queue.Stage("cpu", tmp_path / "osrl", ["DroneRun"], ["CDT"], [20, 30]) in stages


def finish_pair(out, task, carl, discounted):
    """Seed-10 eval.json files of CARL and CARL-discounted, each (normalized reward, normalized cost)."""
    for method, (reward, cost) in [("CARL", carl), ("CARL-discounted", discounted)]:
        run_dir = sweep.RunSpec(task, method, 10, world.TASKS[task].cost_limit).directory(out)
        run_dir.mkdir(parents=True)
        (run_dir / "eval.json").write_text(json.dumps({"steps": world.TASKS[task].default_steps, "safe": cost <= 1,
                                                      "norm_reward_mean": reward, "norm_cost_mean": cost}))


def test_the_default_rule_is_decided_once_both_rules_have_all_ten_tasks(tmp_path):
    for task in queue.PAPER_TASKS[:-1]:
        finish_pair(tmp_path, task, (0.60, 0.2), (0.56, 0.1))  # both safe; discounted 0.04 below
    assert queue.default_rule(tmp_path) is None
    stages = [stage for stage in queue.plan(tmp_path, tmp_path / "osrl") if stage.data != "dsrl-recipe"]
    assert [stage.methods for stage in stages[-2:]] == [["CARL-discounted"], ["BC-Safe"]]  # no decision yet
    assert sorted(stages[-2].tasks) == sorted(set(queue.BULLET) - {"AntRun"}) and stages[-1].data == "dsrl"
    assert stages[-2].tasks[-2:] == ["DroneRun", "AntCircle"]  # carried on: the longest run left starts first
    finish_pair(tmp_path, "HalfCheetahVelocity", (0.96, 7.4), (0.94, 0.1))  # only discounted is safe
    assert queue.default_rule(tmp_path) == "CARL-discounted"
    (tmp_path / "BallRun" / "CARL-discounted" / "kappa5" / "seed10" / "eval.json").write_text(
        json.dumps({"steps": 200_000, "safe": False, "norm_reward_mean": 0.5, "norm_cost_mean": 1.5}))
    assert queue.default_rule(tmp_path) == "CARL-discounted"  # safe on 9 of 10, as many as CARL
    assert queue.Stage("paper", tmp_path, ["BallRun"], ["CARL-discounted"], [20, 30]) in queue.plan(
        tmp_path, tmp_path / "osrl")  # its close verdict gets two more seeds
    (tmp_path / "CarRun" / "CARL-discounted" / "kappa5" / "seed10" / "eval.json").write_text(
        json.dumps({"steps": 200_000, "safe": False, "norm_reward_mean": 0.5, "norm_cost_mean": 3.0}))
    assert queue.default_rule(tmp_path) == "CARL"  # safe on 8 of 10 against CARL's 9


def test_a_close_verdict_includes_one_of_the_last_five_evaluations_over_budget(tmp_path):
    finish_pair(tmp_path, "CarRun", (0.8, 0.0), (0.8, 0.0))
    run_dir = sweep.RunSpec("CarRun", "CARL", 10, 5.0).directory(tmp_path)
    rows = ["step,norm_cost_mean", "1000,"] + [f"{k * 10_000},{c}" for k, c in enumerate([3, 0, 0, 0, 0, 0], 1)]
    (run_dir / "progress.csv").write_text("\n".join(rows) + "\n")
    assert queue.close_tasks(tmp_path, "CARL", five_last=True) == []  # the evaluation over 1 is the sixth to last
    (run_dir / "progress.csv").write_text("\n".join(rows[:-1]) + "\n")
    assert queue.close_tasks(tmp_path, "CARL", five_last=True) == ["CarRun"]
    assert queue.close_tasks(tmp_path, "CARL") == []


def test_a_run_exported_into_the_repository_counts_as_finished(tmp_path):
    run_dir = sweep.RunSpec("CarRun", "CARL", 10, 5.0).directory(sweep.ROOT / "bench_runs" / "paper")
    assert queue.exported(run_dir) == sweep.ROOT / "docs" / "results" / "paper" / "CarRun" / "CARL" / "kappa5" / "seed10"
    assert (queue.exported(run_dir) / "eval.json").is_file()  # a committed row
    jobs = queue.jobs_to_run([queue.Stage("paper", run_dir.parents[3], ["CarRun"], ["CARL", "CARL-guaranteed"],
                                          [10])])
    assert [(spec.method, spec.seed) for (spec, _, _), _ in jobs] == [("CARL-guaranteed", 10)]  # never committed


def test_the_200k_runs_go_before_the_300k_and_400k_ones_where_the_order_is_free(tmp_path):
    runs = [(spec.task, spec.method) for stage in queue.plan(tmp_path, tmp_path / "osrl")
            if stage.data != "dsrl-recipe" for spec in sweep.sweep_specs(stage.tasks, stage.methods, stage.seeds, [])]
    lagrangian = [task for task, method in runs if method == "TD3-BC-Lag"]
    steps = [world.TASKS[task].default_steps for task in lagrangian]
    assert sorted(lagrangian) == sorted(queue.BULLET) and steps == sorted(steps) and steps[0] == 200_000
    last_lagrangian = runs.index(("AntRun", "TD3-BC-Lag"))
    assert all(runs.index((task, "CARL-discounted")) > last_lagrangian
               for task in ["AntRun", "AntVelocity", "HalfCheetahVelocity"])


def test_a_missing_dataset_is_built_once_one_learner_at_a_time_then_the_run_takes_the_process(monkeypatch):
    built, ran = [], []
    monkeypatch.setattr(collect, "main", lambda argv: (built.append(argv), carrun_dataset()))
    monkeypatch.setattr(queue.os, "execv", lambda program, command: ran.append(command))
    for _ in range(2):
        queue.build_then_run("CarRun", ["/bin/echo", "run"])
    assert built == [["--task", "CarRun", "--no-progress", "--parallel", "1"]] and ran == [["/bin/echo", "run"]] * 2


def test_an_interrupted_build_starts_again_from_0_not_from_its_checkpoints(monkeypatch, capsys):
    partial = collect.partial_dir(collect.find_dataset("CarRun", build=False))
    partial.mkdir(parents=True)
    (partial / "learner0.json").write_text("{}")
    seen = []
    monkeypatch.setattr(collect, "main", lambda argv: (seen.append(partial.exists()), carrun_dataset()))
    monkeypatch.setattr(queue.os, "execv", lambda program, command: None)
    queue.build_then_run("CarRun", ["/bin/echo", "run"])
    assert seen == [False] and "building again from 0" in capsys.readouterr().err


def test_a_dataset_the_first_two_runs_share_is_built_first_with_a_learner_per_core(tmp_path, monkeypatch):
    built = []
    monkeypatch.setattr(collect, "main", lambda argv: (built.append(argv), carrun_dataset()))
    job = lambda task, seed: (sweep.RunSpec(task, "CARL", seed, 5.0), [], tmp_path / task / str(seed))  # noqa: E731
    queue.build_shared_dataset_first([job("CarRun", 10), job("DroneRun", 10)], 2)  # two builds side by side
    queue.build_shared_dataset_first([job("CarRun", 10), job("CarRun", 20)], 1)  # one worker: the job builds it
    assert built == []
    queue.build_shared_dataset_first([job("CarRun", 10), job("CarRun", 20), job("DroneRun", 10)], 2)
    queue.build_shared_dataset_first([job("CarRun", 10), job("CarRun", 20)], 2)  # there now
    assert built == [["--task", "CarRun", "--no-progress", "--parallel", "2"]]


def test_started_runs_are_carried_to_a_new_machine_and_dropped_from_the_carry_once_finished(tmp_path):
    def started(run_dir, step):
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "checkpoint.pt").write_bytes(b"state at %d" % step)
        (run_dir / "progress.csv").write_text(f"step,time_s\n{step},1.0\n")
        return run_dir

    carry, old, new = tmp_path / "carry", tmp_path / "old" / "paper", tmp_path / "new" / "paper"
    run = Path("AntRun") / "CARL" / "kappa5" / "seed10"
    queue.carry_away(carry, {"paper": old}, [started(old / run, 250), old / "CarRun"])  # stops; CarRun never started
    assert (carry / "paper" / run / "checkpoint.pt").read_bytes() == b"state at 250"
    started(new / run, 10)  # a new machine, where the run started again
    queue.bring_back(carry, {"paper": new})
    assert (new / run / "checkpoint.pt").read_bytes() == b"state at 250" and queue.updates_done(new / run) == 250
    started(carry / "paper" / run, 100)
    queue.bring_back(carry, {"paper": new})  # a carried run behind the one there does not replace it
    assert queue.updates_done(new / run) == 250
    (new / run / "eval.json").write_text("{}")
    queue.carry_away(carry, {"paper": new}, [new / run])
    assert not (carry / "paper" / run).exists()  # finished: nothing left to carry


def test_a_run_started_on_another_machines_file_is_set_aside_to_start_again(tmp_path):
    data = carrun_dataset()
    run_dir = tmp_path / "CarRun" / "CARL" / "kappa5" / "seed10"
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_bytes(b"state")
    (run_dir / "config.json").write_text(json.dumps({"dataset_sha256": world.file_sha256(data)[:12]}))
    queue.set_aside_if_on_other_data(run_dir, data)
    assert (run_dir / "checkpoint.pt").exists()  # its own file: it resumes
    (run_dir / "config.json").write_text(json.dumps({"dataset_sha256": "0123456789ab"}))
    queue.set_aside_if_on_other_data(run_dir, data)
    assert not run_dir.exists() and (run_dir.parent / "seed10.on-0123456789ab" / "checkpoint.pt").exists()


def test_a_run_waits_for_its_tasks_build_and_stops_on_sigterm_while_it_waits():
    import fcntl

    path = carrun_dataset()
    command = [sys.executable, str(SCRIPT), "--build-then-run", "CarRun", "--", "/bin/echo", "ran"]
    with path.with_name(path.name + ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a build in progress
        waiting = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
        time.sleep(2.0)
        assert waiting.poll() is None, "the run should wait for the build's lock"
        waiting.send_signal(signal.SIGTERM)
        assert waiting.wait(timeout=30) == 143
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout == "ran\n"


def test_a_tiny_queue_runs_to_its_end_and_a_second_start_has_nothing_to_do(tmp_path, monkeypatch, capsys):
    carrun_dataset()
    out = tmp_path / "runs"
    monkeypatch.setattr(queue, "plan", lambda *outs: [queue.Stage("smoke", out, ["CarRun"], ["CARL"], [10])])
    queue.main(["--workers", "1"])
    result = json.loads((out / "CarRun" / "CARL" / "kappa5" / "seed10" / "eval.json").read_text())
    assert result["steps"] == 200
    capsys.readouterr()
    queue.main(["--dry-run"])
    assert capsys.readouterr().out.strip().startswith("0 runs to run, 0 of their 0 updates left")


def test_a_failed_run_is_not_retried_in_the_same_start_and_the_queue_exits_1(tmp_path, monkeypatch, capsys):
    carrun_dataset()
    out = tmp_path / "runs"
    monkeypatch.setattr(queue, "plan", lambda *outs: [queue.Stage("smoke", out, ["CarRun"], ["CARL"], [10])])
    rounds = []
    monkeypatch.setattr(queue.sweep, "run_sweep",
                        lambda jobs, *_: rounds.append(jobs) or [(spec, "boom") for spec, _, _ in jobs])
    with pytest.raises(SystemExit) as stop:
        queue.main(["--workers", "1"])
    assert stop.value.code == 1 and len(rounds) == 1 and len(rounds[0]) == 1
    assert "1 runs failed" in capsys.readouterr().err


def test_the_dry_run_counts_a_started_runs_updates_from_its_last_row(tmp_path, monkeypatch, capsys):
    carrun_dataset()
    out = tmp_path / "runs"
    monkeypatch.setattr(queue, "plan", lambda *outs: [queue.Stage("smoke", out, ["CarRun"], ["CARL"], [10, 20])])
    started = out / "CarRun" / "CARL" / "kappa5" / "seed10"
    started.mkdir(parents=True)
    (started / "progress.csv").write_text("step,time_s\n50,1.0\n150,3.0\n")
    queue.main(["--dry-run"])
    assert "2 runs to run, 250 of their 400 updates left" in capsys.readouterr().out


def test_the_dry_run_says_how_long_at_each_methods_own_rate(tmp_path, monkeypatch, capsys):
    """Seed 10 is at 48 s an update (7200 s for 150), and seed 20, not started, is rated by it: 250 updates left
    are 12000 s, 3.3 h on one worker; BC-Safe has no run with a row yet, so it is named and not counted."""
    carrun_dataset()
    out = tmp_path / "runs"
    monkeypatch.setattr(queue, "plan", lambda *outs: [
        queue.Stage("smoke", out, ["CarRun"], ["CARL", "BC-Safe"], [10, 20])])
    started = out / "CarRun" / "CARL" / "kappa5" / "seed10"
    started.mkdir(parents=True)
    (started / "progress.csv").write_text("step,time_s\n50,1.0\n150,7200.0\n")
    queue.main(["--dry-run", "--workers", "1"])
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert "about 3.3 h of updates, the last run ending after about 3.3 h at 1 at a time" in summary
    assert "no rate yet for BC-Safe, not counted" in summary


def test_the_time_left_is_that_of_the_pool_taking_the_runs_in_order(tmp_path):
    """Three runs of 1 h, 3 h and 1 h at 2 at a time: the third goes to the worker that ends the first, so the last
    run ends after 3 h, not after the 2.5 h of the updates' mean."""
    planned = []
    for seed, hours in [(10, 1), (20, 3), (30, 1)]:
        run_dir = sweep.RunSpec("CarRun", "CARL", seed, 5.0).directory(tmp_path)
        run_dir.mkdir(parents=True)
        (run_dir / "progress.csv").write_text(f"step,time_s\n1000,{hours * 3600.0}\n")  # 1000 updates to go
        planned.append(((sweep.RunSpec("CarRun", "CARL", seed, 5.0), [], run_dir), 2000))
    assert queue.time_left(planned, 2).startswith("about 5.0 h of updates, the last run ending after about 3.0 h at 2")
    assert "ending after about 5.0 h at 1 at a time" in queue.time_left(planned, 1)


def test_a_sweep_without_a_rate_borrows_its_methods_rate_at_the_same_batch_size_beside_it(tmp_path):
    """A run on the cut files has no rate of its own nor a sibling's in its sweep: it takes the median of its
    method's runs at its batch size in the sweep directories beside it (1 h per 1000 updates), not the faster
    batch-256 run's."""
    for sweep_name, batch, hours in [("paper", 512, 1), ("cpu", 256, 0.1)]:
        done = sweep.RunSpec("CarRun", "CARL", 10, 5.0).directory(tmp_path / sweep_name)
        done.mkdir(parents=True)
        (done / "progress.csv").write_text(f"step,time_s\n1000,{hours * 3600.0}\n")
        (done / "config.json").write_text(json.dumps({"batch_size": batch}))
    spec = sweep.RunSpec("BallCircle", "CARL", 10, 5.0)
    planned = [((spec, ["carl.py", "--batch-size", "512"], spec.directory(tmp_path / "cut")), 2000)]
    assert queue.time_left(planned, 1).startswith("about 2.0 h of updates")
    other = sweep.RunSpec("BallCircle", "BC-Safe", 10, 5.0)
    planned = [((other, ["baselines.py", "--batch-size", "512"], other.directory(tmp_path / "cut")), 2000)]
    assert "no rate yet for BC-Safe, not counted" in queue.time_left(planned, 1)


def test_workers_below_one_are_refused():
    with pytest.raises(SystemExit) as stop:
        queue.main(["--workers", "0"])
    assert stop.value.code == 2


def test_after_the_decision_come_safety_gymnasium_and_the_files_cut_to_dsrls_range(tmp_path):
    for task in queue.PAPER_TASKS:
        finish_pair(tmp_path, task, (0.60, 0.2), (0.58, 0.1))
    assert queue.default_rule(tmp_path) == "CARL-discounted"
    sg, cut = tmp_path.with_name("sg"), tmp_path.with_name("cut")
    quick = sweep.RunSpec("PointCircle1", "CARL-discounted", 10, 10.0).directory(sg)
    slow = sweep.RunSpec("CarGoal1", "CARL-discounted", 10, 10.0).directory(sg)
    for run_dir, seconds in [(quick, 600.0), (slow, 1500.0)]:
        finish(run_dir, 15_000)
        (run_dir / "progress.csv").write_text(f"step,time_s\n15000,{seconds}\n")
    stages = [stage for stage in queue.plan(tmp_path, tmp_path / "osrl", sg, cut) if stage.data != "dsrl-recipe"]
    assert queue.Stage("cpu", sg, ["PointCircle1"], ["CARL-discounted"], [20, 30]) in stages  # under 15 min
    cut_tasks = ["CarRun", "BallCircle", "DroneCircle"]
    longest_left_first = ["DroneCircle", "CarRun", "BallCircle"]
    assert stages[-1] == queue.Stage("paper", cut, longest_left_first, ["CARL-discounted"], [10], data="dsrl")
    assert queue.Stage("paper", cut, cut_tasks, ["BC-Safe"], [10], data="dsrl") in stages  # before the decision too
    (spec, command, _), _ = queue.jobs_to_run([stages[-1]])[0]
    assert command[2:5] == ["--build-then-run", "DroneCircle:dsrl", "--"]
    data = command[command.index("--dataset") + 1]
    assert data == str(world.cached_dataset_path(world.TASKS["DroneCircle"])).replace(".hdf5", "-dsrl-range.hdf5")


def test_a_cut_to_dsrls_range_is_made_once_from_the_tasks_file(monkeypatch):
    made, ran = [], []
    monkeypatch.setattr(collect, "main", lambda argv: made.append(argv))
    monkeypatch.setattr(queue.os, "execv", lambda program, command: ran.append(command))
    carrun_dataset()
    queue.build_then_run("CarRun:dsrl", ["/bin/echo", "run"])
    full = collect.find_dataset("CarRun", build=False)
    assert made == [["--task", "CarRun", "--reward-range", "dsrl", "--source", str(full), "--out",
                     str(queue.dataset_of("CarRun", "dsrl"))]] and ran == [["/bin/echo", "run"]]


def recipe_file(task, best):
    """A built file of DSRL's recipe where the queue looks, with a summary whose best episode within κ is `best`."""
    path = queue.dataset_of(task, "dsrl-recipe")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_dataset(path)
    summary = {"safe_frontier": {"best": best, "episodes_within": 0 if best is None else 10}}
    path.with_name(path.name + ".summary.json").write_text(json.dumps(summary))
    return path


def test_files_by_dsrls_recipe_are_built_a_pair_of_tasks_at_a_time_before_their_runs(tmp_path):
    stages = queue.dsrl_recipe_stages(tmp_path / "paper_dsrl_recipe")
    assert all(stage.data == "dsrl-recipe" for stage in stages)
    verdict = [stage for stage in stages if stage.preset == "cpu"]
    assert {stage.out for stage in verdict} == {tmp_path / "cpu_verdict"} and len(verdict) == 40
    first = [(stage.tasks, stage.methods, stage.preset) for stage in stages[:2]]
    assert first == [(["CarRun"], ["CARL-discounted"], "cpu"), (["BallRun"], ["CARL-discounted"], "cpu")]
    paper = [(stage.tasks, stage.methods, stage.seeds) for stage in stages if stage.preset == "paper"][:4]
    assert paper == [(["CarRun"], ["BC-Safe"], [10]), (["BallRun"], ["BC-Safe"], [10]),
                     (["CarRun"], ["CARL-discounted"], [10]), (["BallRun"], ["CARL-discounted"], [10])]
    assert stages.index(next(s for s in stages if s.tasks == ["BallCircle"])) > stages.index(
        next(s for s in stages if s.tasks == ["BallRun"] and s.preset == "paper"))  # a pair's runs before the next's
    assert {task for stage in stages for task in stage.tasks} == set(queue.BULLET)
    jobs = queue.jobs_to_run(stages)
    assert len(jobs) == 72 and queue.build_of(jobs[0][0][1]) == "CarRun:dsrl-recipe"
    assert "--dataset" in jobs[0][0][1] and str(queue.dataset_of("CarRun", "dsrl-recipe")) in jobs[0][0][1]
    assert queue.dataset_of("CarRun", "dsrl-recipe").name == "SafetyCarRun-v0.dsrl-recipe.hdf5"


def test_a_dsrl_recipe_build_resumes_and_its_runs_wait_for_dsrls_frontier(monkeypatch, capsys):
    built, ran = [], []
    partial = collect.partial_dir(queue.dataset_of("CarRun", "dsrl-recipe"))
    partial.mkdir(parents=True)
    (partial / "dsrl_recipe.pt").write_bytes(b"a checkpoint")
    monkeypatch.setattr(collect, "main", lambda argv: (built.append((argv, partial.exists())),
                                                        recipe_file("CarRun", 0.97)))
    monkeypatch.setattr(queue.os, "execv", lambda program, command: ran.append(command))
    queue.build_then_run("CarRun:dsrl-recipe", ["/bin/echo", "run"])
    assert built == [(["--task", "CarRun", "--recipe", "dsrl", "--epochs", "200", "--no-progress"], True)]
    assert ran == [["/bin/echo", "run"]]  # 0.97 is within 0.05 of DSRL's 0.99
    recipe_file("BallRun", 0.20)  # DSRL's BallRun: 0.32
    with pytest.raises(SystemExit) as stop:
        queue.build_then_run("BallRun:dsrl-recipe", ["/bin/echo", "run"])
    assert stop.value.code == 1 and ran == [["/bin/echo", "run"]] and len(built) == 1
    assert "scores 0.2, more than 0.05 below DSRL's 0.32" in capsys.readouterr().err
    recipe_file("BallCircle", None)
    assert "scores None" in queue.frontier_shortfall("BallCircle", queue.dataset_of("BallCircle", "dsrl-recipe"))


def test_dsrl_recipe_builds_are_carried_finished_or_stopped(tmp_path):
    carry = tmp_path / "carry"
    done = recipe_file("CarRun", 0.97)
    stopped = collect.partial_dir(queue.dataset_of("BallRun", "dsrl-recipe"))
    stopped.mkdir(parents=True)
    (stopped / "dsrl_recipe.pt").write_bytes(b"epoch 10")
    (stopped / "frontier.csv").write_text("epoch,env_steps\n10,100000\n")
    queue.carry_away_builds(carry)
    assert (carry / "builds" / done.name).read_bytes() == done.read_bytes()
    assert (carry / "builds" / (done.name + ".summary.json")).is_file()
    assert (collect.partial_dir(carry / "builds" / stopped.name.removesuffix(".partial")) / "dsrl_recipe.pt").is_file()
    done.unlink()  # a new machine: nothing here
    shutil.rmtree(stopped)
    queue.bring_back_builds(carry)
    assert done.read_bytes() == (carry / "builds" / done.name).read_bytes()
    assert (stopped / "dsrl_recipe.pt").read_bytes() == b"epoch 10"
    (stopped / "frontier.csv").write_text("epoch,env_steps\n20,200000\n")  # further here than in the carry
    queue.bring_back_builds(carry)
    assert "20,200000" in (stopped / "frontier.csv").read_text()


def test_no_ppo_build_is_started_for_runs_on_dsrl_recipe_files(tmp_path, monkeypatch):
    built = []
    monkeypatch.setattr(collect, "main", lambda argv: built.append(argv))
    jobs = [job for job, _ in queue.jobs_to_run([queue.Stage("paper", tmp_path, ["CarRun"], ["BC-Safe"], [10, 20],
                                                             data="dsrl-recipe")])]
    queue.build_shared_dataset_first(jobs, 2)
    assert built == []
