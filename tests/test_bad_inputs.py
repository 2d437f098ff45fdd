"""Bad inputs to collect.py and sweep.py: each gives one line on stderr and a non-zero exit (2 for usage errors), or
a one-line warning where the work goes on; nothing starts that the input did not ask for (no build, no Ray, no
output folder), nothing half-written is left, and nothing there before is lost."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import carl
import collect
import offline_world as world
import sweep
from conftest import files_under, one_line, read_only_folder, sigint_as_in, write_dataset

EXPORTED_RUN = sweep.ROOT / "docs" / "results" / "paper" / "CarRun" / "CARL" / "kappa5" / "seed10"  # a finished run


def closed_port() -> int:
    """A loopback port that nothing listens on: bound to get a free one, then closed."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# ---------------------------------------------------------------------------------------------- collect.py --out
def a_directory(tmp_path: Path, monkeypatch) -> Path:
    (tmp_path / "data").mkdir()
    return tmp_path / "data"


def a_text_file(tmp_path: Path, monkeypatch) -> Path:
    (tmp_path / "notes.txt").write_text("the user's own notes\n")
    return tmp_path / "notes.txt"


def inside_a_file(tmp_path: Path, monkeypatch) -> Path:
    return a_text_file(tmp_path, monkeypatch) / "new" / "data.hdf5"


def in_a_read_only_folder(tmp_path: Path, monkeypatch) -> Path:
    return read_only_folder(tmp_path, monkeypatch) / "data.hdf5"


@pytest.mark.parametrize("make_out, problem", [(a_directory, "is a directory"),
                                               (a_text_file, "exists and is not an hdf5 file"),
                                               (inside_a_file, "notes.txt is not a directory"),
                                               (in_a_read_only_folder, "read-only is not writable")])
def test_an_out_that_cannot_be_written_is_refused_before_a_build_starts(make_out, problem, tmp_path, monkeypatch,
                                                                       capsys):
    out = make_out(tmp_path, monkeypatch)
    before = files_under(tmp_path)
    monkeypatch.setattr(collect, "collect_episodes", lambda *args: pytest.fail("a collection started"))
    with pytest.raises(SystemExit) as stop:
        collect.main(["--task", "CarRun", "--env-steps", "100", "--out", str(out)])
    line = one_line(capsys.readouterr().err)
    assert stop.value.code == 2 and line.startswith(f"collect.py: error: --out {out}") and problem in line
    with pytest.raises(world.DataError, match=problem):  # the library refuses it with the same line
        collect.build_dataset("CarRun", out=out, env_steps=100)
    assert files_under(tmp_path) == before


def test_a_dataset_cache_that_cannot_be_written_is_refused_before_carl_builds_in_it(tmp_path, monkeypatch, capsys):
    """carl.py on a machine without the task's data builds it in the cache; where the cache is a file, it says so in
    one line before the build's notice and before the run's folder is made."""
    (tmp_path / "cache").write_text("not a folder\n")
    monkeypatch.setenv("CARL_DATA_DIR", str(tmp_path / "cache"))
    before = files_under(tmp_path)
    monkeypatch.setattr(collect, "collect_episodes", lambda *args: pytest.fail("a collection started"))
    with pytest.raises(SystemExit) as stop:
        carl.main(["--task", "CarRun", "--out", str(tmp_path / "run")])
    line = one_line(capsys.readouterr().err)
    assert stop.value.code == 2 and f"{tmp_path / 'cache'} is not a directory" in line
    assert files_under(tmp_path) == before


def test_a_failed_write_leaves_no_summary_or_plot_and_keeps_the_earlier_files(tmp_path, monkeypatch, capsys):
    """Where the dataset cannot be written at the end (here: the disk is full), no summary or plot of it is left,
    and the files of the earlier build at --out stay as they were."""
    source = collect.world.save_dataset(tmp_path / "all.hdf5", world.load_dataset(
        write_dataset(tmp_path / "raw.hdf5"), world.TASKS["CarRun"]))
    out = tmp_path / "filtered.hdf5"
    for name, text in (("filtered.hdf5.summary.json", "{}\n"), ("filtered.hdf5.png", "earlier plot")):
        (tmp_path / name).write_text(text)
    before = files_under(tmp_path)

    def disk_full(path, data, attrs=None):
        Path(path).write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(world, "save_dataset", disk_full)
    with pytest.raises(SystemExit) as stop:
        collect.main(["--task", "CarRun", "--source", str(source), "--out", str(out), "--episodes", "0"])
    assert stop.value.code == 1 and "No space left on device" in one_line(capsys.readouterr().err)
    assert files_under(tmp_path) == before


# ---------------------------------------------------------------------------------------------- a stopped build
SLEEPING_LEARNER = '''
import os, signal, time
from pathlib import Path

def run_learner(task_name, cfg, worker, steps, outbox, partial=None):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as collect's own learners
    Path(os.environ["LEARNER_PIDS"], f"learner{worker}").write_text(str(os.getpid()))
    time.sleep(600)
'''

# A script that builds CarRun's data as carl.py does (find_dataset), or calls build_dataset and prints the stop's line
# as a caller would; its learners sleep (collect's own stop the same way, tests/test_collect.py stops a real build)
LIBRARY_BUILD = '''
import sys
sys.path.insert(0, sys.argv[1])
import collect, offline_world as world, sleeping_learner
collect.run_learner = sleeping_learner.run_learner
if sys.argv[2] == "find_dataset":
    collect.find_dataset("CarRun")
try:
    collect.build_dataset("CarRun", out=sys.argv[3], env_steps=1000, progress=False)
except (KeyboardInterrupt, world.Terminated) as stop:
    print(stop, file=sys.stderr)
    sys.exit(143 if isinstance(stop, world.Terminated) else 130)
'''


def child_pids(pid: int) -> set[int]:
    """The processes whose parent is `pid` (Linux's /proc)."""
    children = set()
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            ppid = next(line.split()[1] for line in status.read_text().splitlines() if line.startswith("PPid:"))
        except (OSError, StopIteration):
            continue
        if ppid == str(pid):
            children.add(int(status.parent.name))
    return children


def running(pid: int) -> bool:
    """Whether the process exists and is not a zombie (an ended child that nobody has reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads child processes from /proc")
@pytest.mark.parametrize("entry, signum, code", [("find_dataset", "SIGTERM", 143), ("find_dataset", "SIGINT", 130),
                                                 ("build_dataset", "SIGTERM", 143)])
def test_a_library_build_stopped_ends_its_learners_and_says_so(entry, signum, code, tmp_path, monkeypatch):
    """SIGTERM (or Ctrl-C) to a process building data through collect as a library (carl.py on a new machine) ends
    its learner processes, says in one line that no dataset was written, and exits 143 (130); nothing is left at
    the dataset's place."""
    (tmp_path / "sleeping_learner.py").write_text(SLEEPING_LEARNER)
    (tmp_path / "pids").mkdir()
    monkeypatch.setenv("LEARNER_PIDS", str(tmp_path / "pids"))
    monkeypatch.setenv("CARL_DATA_DIR", str(tmp_path / "data"))
    out, log = tmp_path / "data" / "b.hdf5", tmp_path / "stderr.log"
    with log.open("w") as stderr:  # a file, not a pipe: learners left running would hold a pipe open
        proc = subprocess.Popen([sys.executable, "-c", LIBRARY_BUILD, str(tmp_path), entry, str(out)],
                                cwd=sweep.ROOT, stdout=subprocess.DEVNULL, stderr=stderr,
                                preexec_fn=sigint_as_in("interactive"))
    children = set()
    try:
        learner_files = [tmp_path / "pids" / f"learner{i}" for i in (0, 1)]
        deadline = time.time() + 120
        while not all(path.exists() for path in learner_files) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        learners = {int(path.read_text()) for path in learner_files if path.exists()}
        children = child_pids(proc.pid)
        proc.send_signal(getattr(signal, signum))
        proc.wait(timeout=60)
        err = log.read_text()
        assert proc.returncode == code and len(learners) == 2 and learners <= children, err
        assert err.strip().splitlines()[-1] == "interrupted; no dataset written" and "Traceback" not in err
        deadline = time.time() + 30  # multiprocessing's resource tracker ends once its pipe to the build closes
        while any(map(running, children)) and time.time() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in children if running(pid)]
        assert [path for path in (tmp_path / "data").rglob("*") if path.is_file()] == []
    finally:  # a failed check leaves none of the processes it started behind
        for pid in [proc.pid, *children]:
            if running(pid):
                os.kill(pid, signal.SIGKILL)


# ---------------------------------------------------------------------------------------------- sweep.py arguments
@pytest.fixture
def no_work(monkeypatch):
    """A refused sweep looks up no data and starts no Ray."""
    monkeypatch.setattr(sweep.collect, "find_dataset", lambda task, build=True: pytest.fail(f"looked up {task}"))
    monkeypatch.setattr(sweep, "run_sweep", lambda *args: pytest.fail("the sweep started"))
    monkeypatch.setattr(sweep, "start_ray", lambda *args: pytest.fail("Ray started"))


@pytest.mark.parametrize("argv, problem", [
    (["--cost-limits", "-3"], "--cost-limits must be finite and >= 0, got -3"),
    (["--cost-limits", "10", "nan"], "--cost-limits must be finite and >= 0, got nan"),
    (["--cost-limits", "inf"], "--cost-limits must be finite and >= 0, got inf"),
    (["--steps", "0"], "--steps must be >= 1"),
    (["--steps", "-5"], "--steps must be >= 1"),
    (["--seeds", "10", "-1"], "--seeds must be >= 0, got -1"),
    (["--gpus-per-run", "nan"], "--gpus-per-run must be finite and >= 0"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--ray", "head-node"], "--ray wants auto, HOST:PORT or ray://HOST:PORT"),
    (["--ray", "127.0.0.1:port"], "--ray wants auto, HOST:PORT or ray://HOST:PORT"),
    (["--dataset", "CarRun=/no/such.hdf5"], "--dataset CarRun=/no/such.hdf5: no such file"),
    (["--dataset", "CarWalk=data.hdf5"], "--dataset wants TASK=PATH with a valid task, got 'CarWalk=data.hdf5'"),
])
def test_a_bad_sweep_option_is_one_line_and_starts_nothing(argv, problem, tmp_path, no_work, capsys):
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--preset", "smoke", "--methods", "CARL", "--out", str(tmp_path / "sweep"), *argv])
    assert stop.value.code == 2 and problem in one_line(capsys.readouterr().err)
    assert not (tmp_path / "sweep").exists()


@pytest.mark.parametrize("argv, repeated, runs", [
    (["--seeds", "10", "20", "10"], "--seeds lists 10 more than once", 2),
    (["--tasks", "CarRun", "OfflineCarRun-v0"], "--tasks lists CarRun more than once", 1),
    (["--methods", "CARL", "CARL"], "--methods lists CARL more than once", 1),
    (["--cost-limits", "10", "10.0", "20"], "--cost-limits lists 10 more than once", 3),
])
def test_a_repeated_sweep_value_is_planned_once_with_a_warning(argv, repeated, runs, tmp_path, capsys):
    dataset = write_dataset(tmp_path / "tiny.hdf5")
    argv = ["--preset", "smoke", "--methods", "CARL", "--cost-limits", "--dataset", f"CarRun={dataset}", *argv]
    sweep.main([*argv, "--out", str(tmp_path / "sweep"), "--dry-run"])
    out, err = capsys.readouterr()
    assert repeated in one_line(err) and "warning" in err
    *commands, total = out.strip().splitlines()
    assert total.startswith(f"{runs} runs in the sweep, {runs} to run")
    run_dirs = [command.split(" --out ")[1].split()[0] for command in commands]
    assert len(run_dirs) == len(set(run_dirs)) == runs  # one run per directory


def binary_file(path: Path) -> Path:
    path.write_bytes(bytes(range(256)) * 4)
    return path


def csv_file(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def results_file(path: Path, **cells) -> Path:
    """A results.csv of one CarRun row, with `cells` replacing its values."""
    row = {field: "" for field in sweep.RESULT_FIELDS} | {
        "task": "CarRun", "method": "CARL", "cost_limit": "5.0", "seed": "10", "steps": "100", "norm_reward": "0.5",
        "norm_cost": "0.4", "safe": "True", "return": "1.0", "cost": "2.0", "eval_episodes": "1"} | cells
    return csv_file(path, ",".join(row) + "\n" + ",".join(row.values()) + "\n")


@pytest.mark.parametrize("option, make_file, problem", [
    ("--merge", lambda path: csv_file(path, "name,score\nCARL,0.5\n"), "not a results.csv of sweep.py (no column"),
    ("--merge", lambda path: csv_file(path, ""), "not a results.csv of sweep.py (no column"),
    ("--merge", binary_file, "not a results.csv of sweep.py"),
    ("--merge", lambda path: results_file(path, seed="ten"), "line 2: seed 'ten' is not an integer"),
    ("--merge", lambda path: results_file(path, task="CarWalk"), "line 2: unknown task 'CarWalk'"),
    ("--merge", lambda path: results_file(path, data_episodes="many"), "line 2: data_episodes 'many' is not"),
    ("--short", lambda path: results_file(path, norm_cost=""), "line 2: norm_cost '' is not a number"),
    ("--paper-table", lambda path: csv_file(path, "task,method\nCarRun,CARL\n"), "no column norm_reward_mean"),
    ("--paper-table", lambda path: csv_file(path, "task,method,norm_reward_mean,norm_cost_mean\nCarRun,CARL,0.9\n"),
     "line 2 has fewer cells than columns"),
])
@pytest.mark.parametrize("mode", ["report", "sweep"])
def test_a_file_that_is_not_a_results_file_is_one_line_naming_it(option, make_file, problem, mode, tmp_path, no_work,
                                                                 capsys):
    path = make_file(tmp_path / "other.csv")
    dataset = write_dataset(tmp_path / "tiny.hdf5")
    argv = ["--report"] if mode == "report" else ["--preset", "smoke", "--dataset", f"CarRun={dataset}"]
    with pytest.raises(SystemExit) as stop:
        sweep.main([*argv, "--methods", "CARL", "--out", str(tmp_path / "sweep"), option, str(path)])
    line = one_line(capsys.readouterr().err)
    assert stop.value.code == 2 and str(path) in line and problem in line
    assert not (tmp_path / "sweep").exists()


def truncated(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:40])


def without(key: str):
    def remove(path: Path) -> None:
        saved = json.loads(path.read_text())
        del saved[key]
        path.write_text(json.dumps(saved))
    return remove


def progress_without_columns(path: Path) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(",".join(line.split(",")[:2]) for line in lines) + "\n")


def progress_with_a_word(path: Path) -> None:
    lines = path.read_text().splitlines()
    lines[2] = "lots" + lines[2][lines[2].index(","):]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("name, damage, problem", [
    ("eval.json", truncated, "eval.json: not valid JSON"),
    ("eval.json", without("norm_cost_mean"), "eval.json: no 'norm_cost_mean'"),
    ("eval.json", lambda path: path.write_text('{"steps": "many"}'), "eval.json: no 'task'"),
    ("config.json", truncated, "config.json: not valid JSON"),
    ("config.json", without("dataset"), "config.json: no 'dataset'"),
    ("config.json", lambda path: path.write_text("[]"), "config.json: not a JSON object"),
    ("progress.csv", progress_without_columns, "progress.csv: not a run's progress.csv (no column norm_reward_mean"),
    ("progress.csv", progress_with_a_word, "progress.csv: line 3: step 'lots' is not an integer"),
    ("progress.csv", Path.unlink, "progress.csv: no such file"),
])
@pytest.mark.parametrize("mode", ["report", "sweep"])
def test_a_damaged_run_is_one_line_naming_its_file_and_the_reports_stay(name, damage, problem, mode, tmp_path,
                                                                       no_work, capsys):
    """--report (or a sweep, whose report would fail after hours) over a run with a damaged file: one line naming the
    file, and the earlier reports are not touched."""
    root = tmp_path / "sweep"
    run = root / EXPORTED_RUN.relative_to(EXPORTED_RUN.parents[3])
    shutil.copytree(EXPORTED_RUN, run)
    (root / "results.csv").write_text("the earlier report\n")
    damage(run / name)
    dataset = write_dataset(tmp_path / "tiny.hdf5")
    before = files_under(tmp_path)
    argv = ["--report"] if mode == "report" else ["--preset", "smoke", "--methods", "CARL", "--dataset",
                                                  f"CarRun={dataset}"]
    with pytest.raises(SystemExit) as stop:
        sweep.main([*argv, "--out", str(root)])
    line = one_line(capsys.readouterr().err)
    assert stop.value.code == 2 and str(run) in line and problem in line
    assert files_under(tmp_path) == before


def test_an_unfinished_runs_damaged_config_is_named_too(tmp_path, capsys):
    """The FQE check plots unfinished runs too, so their config.json and progress.csv are read by a report."""
    run = tmp_path / "sweep" / "CarRun" / "CARL" / "kappa5" / "seed20"
    run.mkdir(parents=True)
    (run / "config.json").write_text('{"batch_size": 256')
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--report", "--out", str(tmp_path / "sweep")])
    assert stop.value.code == 2 and f"{run / 'config.json'}: not valid JSON" in one_line(capsys.readouterr().err)


# ---------------------------------------------------------------------------------------------- sweep.py --ray
@pytest.mark.parametrize("address", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}", "auto"])
def test_a_ray_address_where_nothing_answers_is_one_line_before_anything_starts(address, tmp_path, monkeypatch,
                                                                                no_work, capsys):
    """Only loopback: a port bound to get a free one and closed again; "auto" joins RAY_ADDRESS, set to it."""
    port = closed_port()
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    dataset = write_dataset(tmp_path / "tiny.hdf5")
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--preset", "smoke", "--methods", "CARL", "--dataset", f"CarRun={dataset}", "--out",
                    str(tmp_path / "sweep"), "--ray", address.format(port=port)])
    line = one_line(capsys.readouterr().err)
    assert stop.value.code == 2 and f"127.0.0.1:{port}: no Ray cluster answers there" in line
    assert not (tmp_path / "sweep").exists()


def test_the_ray_probe_passes_a_loopback_port_that_takes_connections():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        assert sweep.ray_unreachable(f"127.0.0.1:{server.getsockname()[1]}") is None
    assert sweep.ray_unreachable("local") is None  # Ray starts its own instance: nothing to probe


WAIT_THAT_IGNORES_SIGNALS = '''
import signal, sys, threading
import sweep
for signum in (signal.SIGINT, signal.SIGTERM):  # handlers that do nothing, as Ray's cannot run inside its C++ wait
    signal.signal(signum, lambda signum, frame: None)
with sweep.stops_end_process("interrupted while joining the Ray cluster; no run started"):
    print("waiting", flush=True)
    threading.Event().wait()
'''


@pytest.mark.parametrize("signum, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_stop_ends_a_wait_that_python_handlers_cannot_end(signum, code):
    """While sweep.py joins a Ray cluster, Ctrl-C and SIGTERM end it even where the wait does not come back to
    Python (here a handler that does nothing stands for one that cannot run)."""
    proc = subprocess.Popen([sys.executable, "-c", WAIT_THAT_IGNORES_SIGNALS], cwd=sweep.ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=sigint_as_in("interactive"))
    assert proc.stdout.readline() == "waiting\n"
    proc.send_signal(getattr(signal, signum))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code
    assert one_line(err) == "interrupted while joining the Ray cluster; no run started"


PAPER_BUDGET = Path(__file__).resolve().parents[1] / "scripts" / "paper_budget.py"
PATH_OPTIONS = [  # every option that takes a path, with the script's own parse_args and arguments it needs besides
    (carl.parse_args, ["--task", "CarRun"], option) for option in ("--dataset", "--out", "--resume", "--checkpoint",
                                                                   "--video")
] + [(collect.parse_args, ["--task", "CarRun"], option) for option in ("--out", "--source")] + [
    (sweep.parse_args, [], option) for option in ("--out", "--merge", "--short", "--paper-table", "--export")]


@pytest.mark.parametrize("parse, needed, option", PATH_OPTIONS,
                         ids=[f"{parse.__module__}{option}" for parse, _, option in PATH_OPTIONS])
@pytest.mark.parametrize("blank", ["", "  "])
def test_a_blank_path_is_refused_not_taken_as_not_given(parse, needed, option, blank, capsys):
    for argv in ([*needed, option, blank], [*needed, f"{option}={blank}"]):
        with pytest.raises(SystemExit) as stop:
            parse(argv)
        assert stop.value.code == 2
        assert f"{option} was given an empty value" in one_line(capsys.readouterr().err)


def test_the_queues_folders_refuse_a_blank_path_too(capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("paper_budget", PAPER_BUDGET)
    queue = sys.modules.setdefault("paper_budget", importlib.util.module_from_spec(spec))  # dataclasses look it up
    spec.loader.exec_module(queue)
    for option in ("--paper-out", "--osrl-out", "--sg-out", "--range-out", "--recipe-out", "--carry"):
        with pytest.raises(SystemExit):
            queue.parse_args([option, ""])
        assert f"{option} was given an empty value" in one_line(capsys.readouterr().err)


def test_a_blank_value_is_refused_for_any_option_but_a_value_that_is_not_blank_is_not(capsys):
    parser = world.OneLineErrorParser(prog="t")
    parser.add_argument("--name")
    parser.add_argument("--flag", action="store_true")
    assert parser.parse_args(["--name", " x ", "--flag"]).name == " x "
    with pytest.raises(SystemExit):
        parser.parse_args(["--flag", "--name", "\t"])
    assert "--name was given an empty value" in one_line(capsys.readouterr().err)
