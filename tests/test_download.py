"""--download: DSRL's own file for a task, fetched from DSRL's host (a Hugging Face dataset repository) into DSRL's
folder, checked before any run uses it, and recorded in config.json. The host here is a stand-in on 127.0.0.1 that
answers as the hub's `resolve` address does (HEAD with ETag and X-Repo-Commit, GET with the bytes); HF_ENDPOINT
points huggingface_hub at it, and nothing else is ever contacted."""
import hashlib
import http.server
import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import baselines
import carl
import collect
import offline_world as world
import run_plumbing
import sweep
from conftest import write_dataset

CAR_RUN = world.TASKS["CarRun"]
NAME = "SafetyCarRun-v0-40-651.hdf5"  # DSRL's name of CarRun's file: 651 episodes
SMALL = ["--hidden", "32", "--batch-size", "64", "--log-every", "10", "--eval-episodes", "1", "--threads", "1",
         "--eval-every", "1000", "--checkpoint-every", "10", "--steps", "20"]
COMMIT = "c0ffee" * 6 + "c0ff"  # the stand-in repository's one commit (40 hex digits)


class Hub(http.server.ThreadingHTTPServer):
    """The hub's /datasets/<repo>/resolve/<revision>/<file> for DSRL's repository, serving `files`, on loopback."""
    daemon_threads = True

    def __init__(self, files: dict[str, bytes]):
        super().__init__(("127.0.0.1", 0), Resolve)
        self.files, self.requests = files, []
        self.url = f"http://127.0.0.1:{self.server_address[1]}"
        threading.Thread(target=self.serve_forever, daemon=True).start()

    def stop(self) -> None:
        self.shutdown()
        self.server_close()


class Resolve(http.server.BaseHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass

    def answer(self, method: str) -> bytes:
        self.server.requests.append((method, self.path))
        prefix, _, name = self.path.rpartition("/")
        body = self.server.files.get(name)
        if not prefix.startswith(f"/datasets/{world.DSRL_REPO}/resolve/") or body is None:
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return b""
        start = int(self.headers.get("Range", "bytes=0-").removeprefix("bytes=").split("-")[0] or 0)
        self.send_response(206 if start else 200)
        self.send_header("ETag", f'"{hashlib.sha256(body).hexdigest()}"')
        self.send_header("X-Repo-Commit", COMMIT)
        self.send_header("Accept-Ranges", "bytes")
        if start:
            self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
        self.send_header("Content-Length", str(len(body) - start))
        self.end_headers()
        return body[start:]

    def do_HEAD(self) -> None:
        self.answer("HEAD")

    def do_GET(self) -> None:
        self.wfile.write(self.answer("GET"))


@pytest.fixture
def point_hub_at(tmp_path, monkeypatch):
    """huggingface_hub pointed at an address on loopback, with its cache, token and telemetry kept off this
    machine's own (its module reads some of these when it is imported, so they are set there too)."""
    import huggingface_hub.constants as constants

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    for name, value in {"HF_HOME": tmp_path / "hf", "HF_HUB_CACHE": tmp_path / "hf" / "hub",
                        "HF_TOKEN_PATH": tmp_path / "hf" / "token", "HF_XET_CACHE": tmp_path / "hf" / "xet"}.items():
        monkeypatch.setenv(name, str(value))
        monkeypatch.setattr(constants, name, str(value))
    monkeypatch.setenv("HF_HUB_DISABLE_TELEMETRY", "1")
    monkeypatch.setattr(constants, "HF_HUB_DISABLE_TELEMETRY", True)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)

    resolve = socket.getaddrinfo  # and a name other than loopback's is never even looked up

    def loopback_only(host, *args, **kwargs):
        if host not in ("127.0.0.1", "localhost"):
            raise OSError(f"the tests contact 127.0.0.1 only, not {host}")
        return resolve(host, *args, **kwargs)
    monkeypatch.setattr(socket, "getaddrinfo", loopback_only)

    def point(url: str) -> None:
        monkeypatch.setenv("HF_ENDPOINT", url)
        monkeypatch.setattr(constants, "ENDPOINT", url)  # as if it were set before huggingface_hub was imported
        monkeypatch.setattr(constants, "HUGGINGFACE_CO_URL_TEMPLATE", url + "/{repo_id}/resolve/{revision}/{filename}")
    return point


@pytest.fixture
def hub(point_hub_at):
    """The stand-in host, serving nothing until a test puts a file in hub.files."""
    server = Hub({})
    point_hub_at(server.url)
    yield server
    server.stop()


def dsrl_layout(tmp_path: Path, episodes: int = 651, steps: int = 3, **override) -> bytes:
    """A file in DSRL's layout for CarRun: `episodes` episodes of `steps` steps (the last ends at a timeout)."""
    n = episodes * steps
    timeouts = (np.arange(n) % steps == steps - 1).astype(float)
    return write_dataset(tmp_path / "served.hdf5", n=n, timeouts=timeouts, **override).read_bytes()


def files_in(folder: Path) -> list[str]:
    """Every path under `folder`, folders too."""
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*"))


def refused_download(main, argv: list[str], capsys) -> str:
    """The error line of a refused run (after a download's own lines and progress bar, the last one)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(argv)
    lines = [line for line in capsys.readouterr().err.replace("\r", "\n").splitlines() if line.strip()]
    assert stop.value.code == 2 and [line for line in lines if ": error: " in line] == lines[-1:], lines
    return lines[-1]


def test_a_download_trains_and_a_second_run_uses_the_file_with_the_host_down(hub, tmp_path, capsys):
    hub.files[NAME] = served = dsrl_layout(tmp_path)
    sha256 = hashlib.sha256(served).hexdigest()
    carl.main(["--task", "CarRun", "--download", *SMALL, "--out", str(tmp_path / "first")])
    dsrl_file = world.dsrl_dataset_path(CAR_RUN)
    assert dsrl_file.name == NAME and dsrl_file.read_bytes() == served
    assert files_in(dsrl_file.parent) == [NAME]  # nothing half-done left beside it
    assert ("GET", f"/datasets/{world.DSRL_REPO}/resolve/{COMMIT}/{NAME}") in hub.requests
    config = json.loads((tmp_path / "first" / "config.json").read_text())
    assert (config["dataset_sha256"], config["dataset_source"]) == (sha256[:12], "dsrl-host")
    assert config["dataset"] == str(dsrl_file.resolve()) and config["download"] is True
    assert config["dataset_url"] == f"{hub.url}/datasets/YYY-45/DSRL/resolve/main/{NAME}"
    err = capsys.readouterr().err
    assert f"data: {dsrl_file} (sha256 {sha256[:12]}): DSRL's file, downloaded from {hub.url}" in err

    hub.stop()  # the file is on disk now: a second run, and a resume of the first, contact no host
    carl.main(["--task", "CarRun", "--download", *SMALL, "--out", str(tmp_path / "second")])
    config = json.loads((tmp_path / "second" / "config.json").read_text())
    assert (config["dataset_sha256"], config["dataset_source"]) == (sha256[:12], "dsrl-file")
    assert "DSRL's file, in DSRL's folder" in capsys.readouterr().err
    carl.main(["--resume", str(tmp_path / "first"), "--steps", "30"])
    assert json.loads((tmp_path / "first" / "config.json").read_text())["dataset_source"] == "dsrl-host"


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("main", [carl.main, baselines.main], ids=["carl.py", "baselines.py"])
def test_a_host_that_cannot_be_reached_is_one_line_naming_the_other_ways_and_nothing_is_built(
        main, point_hub_at, tmp_path, capsys, monkeypatch):
    url = f"http://127.0.0.1:{closed_port()}"
    point_hub_at(url)
    monkeypatch.setattr(collect, "build_dataset", lambda *args, **kwargs: pytest.fail("a build started"))
    monkeypatch.setattr(run_plumbing, "find_dataset", lambda *args, **kwargs: pytest.fail("the data was looked up"))
    started = time.monotonic()
    line = refused_download(main, ["--task", "CarRun", "--download", *SMALL, "--out", str(tmp_path / "run")], capsys)
    assert time.monotonic() - started < 30
    assert f"cannot reach {url} for DSRL's {NAME}" in line
    assert "a built file (python collect.py --task CarRun) or your own (--dataset FILE)" in line
    assert not (tmp_path / "run").exists() and files_in(world.dsrl_dataset_path(CAR_RUN).parent) == []
    assert not world.cached_dataset_path(CAR_RUN).exists()


def truncated(tmp_path: Path) -> bytes:
    whole = dsrl_layout(tmp_path)
    return whole[:len(whole) // 2]


def long_episode(tmp_path: Path) -> bytes:
    """651 episodes, the first of T + 1 = 201 steps."""
    timeouts = np.zeros(201 + 650 * 3)
    timeouts[200] = 1
    timeouts[201 + 2::3] = 1
    return write_dataset(tmp_path / "served.hdf5", n=len(timeouts), timeouts=timeouts).read_bytes()


REFUSED = {
    "truncated": (truncated, "not a readable hdf5 file"),
    "episodes not its name's": (lambda tmp_path: dsrl_layout(tmp_path, episodes=650),
                                "650 episodes, where DSRL's name for the file says 651"),
    "wrong observation width": (lambda tmp_path: dsrl_layout(tmp_path, observations=np.zeros((1953, 8))),
                                "observations has shape (1953, 8), expected (1953, 7) for SafetyCarRun-v0"),
    "an episode longer than T": (long_episode, "an episode of 201 steps, longer than SafetyCarRun-v0's T = 200"),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_a_downloaded_file_that_fails_a_check_is_refused_in_one_line_and_deleted(case, hub, tmp_path, capsys):
    make, problem = REFUSED[case]
    hub.files[NAME] = make(tmp_path)
    line = refused_download(carl.main, ["--task", "CarRun", "--download", *SMALL, "--out", str(tmp_path / "run")],
                            capsys)
    assert problem in line and f"(downloaded from {hub.url}/datasets/YYY-45/DSRL/resolve/main/{NAME}; deleted" in line
    assert files_in(world.dsrl_dataset_path(CAR_RUN).parent) == [] and not (tmp_path / "run").exists()


def test_the_library_call_downloads_once_and_says_when_the_host_lacks_the_file(hub, tmp_path):
    with pytest.raises(world.DataError, match=f"{NAME}: the host answered 404, not the file"):
        world.download_dsrl(CAR_RUN)
    hub.files[NAME] = dsrl_layout(tmp_path)
    path = world.download_dsrl(CAR_RUN)
    assert path == world.dsrl_dataset_path(CAR_RUN) and path.read_bytes() == hub.files[NAME]
    asked = len(hub.requests)
    assert world.download_dsrl(CAR_RUN) == path and len(hub.requests) == asked  # there already: no request


def test_a_sweep_with_download_runs_on_dsrls_files(hub, tmp_path, monkeypatch, capsys):
    hub.files[NAME] = dsrl_layout(tmp_path)
    jobs = []
    monkeypatch.setattr(sweep.collect, "find_dataset", lambda task, build=True: pytest.fail(f"looked up {task}"))
    monkeypatch.setattr(sweep, "run_sweep", lambda todo, *args: jobs.extend(todo) or [])
    sweep.main(["--preset", "smoke", "--methods", "CARL", "--cost-limits", "--download", "--out",
                str(tmp_path / "sweep")])
    assert jobs and all(f"--dataset {world.dsrl_dataset_path(CAR_RUN)} " in " ".join(command) + " "
                        for _, command, _ in jobs)
    assert world.dsrl_dataset_path(CAR_RUN).read_bytes() == hub.files[NAME]


@pytest.mark.parametrize("argv, problem", [
    (["--download", "--dataset", "x.hdf5"], "--download fetches DSRL's file of a DSRL task, and --dataset names a"),
    (["--download", "--task", "custom", "--dataset", "x.hdf5", "--cost-limit", "5"], "--dataset names a file"),
])
def test_download_with_a_file_of_ones_own_is_refused(argv, problem, capsys):
    assert problem in refused_download(carl.main, argv, capsys)


def test_every_task_has_dsrls_file_name_and_the_hubs_address(monkeypatch):
    monkeypatch.delenv("HF_ENDPOINT", raising=False)
    names = {name: world.dsrl_dataset_path(task).name for name, task in world.TASKS.items()}
    assert len(names) == 19 and names["CarCircle2"] == "SafetyCarCircle2Gymnasium-v0-400-940.hdf5"
    assert names["PointCircle2"] == "SafetyPointCircle2Gymnasium-v0-300-895.hdf5"
    assert names["AntCircle"] == "SafetyAntCircle-v0-200-5728.hdf5"
    assert world.dsrl_file_url(CAR_RUN) == f"https://huggingface.co/datasets/YYY-45/DSRL/resolve/main/{NAME}"
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9/")  # a mirror: never contacted here
    assert world.dsrl_file_url(CAR_RUN) == f"http://127.0.0.1:9/datasets/YYY-45/DSRL/resolve/main/{NAME}"


def test_a_file_whose_columns_are_not_numbers_is_refused(tmp_path):
    path = write_dataset(tmp_path / "text.hdf5", n=4, rewards=np.array([b"a", b"b", b"c", b"d"]))
    with pytest.raises(world.DataError, match=r"not arrays of numbers: rewards \(\|S1\)"):
        world.load_dataset(path, CAR_RUN)
