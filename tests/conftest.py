"""Shared test settings: hypothesis runs derandomized with bounded examples so CI is repeatable."""
import reproducible  # noqa: F401  first, as in every script: the CPU pins before numpy and torch load

import os
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

import offline_world as world

settings.register_profile(
    "ci", derandomize=True, max_examples=60, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


ROOT = Path(__file__).resolve().parents[1]
NOT_THE_TESTS = {".git", ".venv", "__pycache__", ".hypothesis", ".pytest_cache"}  # tools' own caches


def repository_files() -> set[Path]:
    """Every path in the repository but version control's, the virtualenv's and the tools' caches."""
    found, stack = set(), [ROOT]
    while stack:
        for path in stack.pop().iterdir():
            if path.name not in NOT_THE_TESTS:
                found.add(path.relative_to(ROOT))
                if path.is_dir() and not path.is_symlink():
                    stack.append(path)
    return found


# CI sets CARL_TEST_NO_SKIPS=1 (.ci/run): there a skip fails, so that an optional dependency that is missing or does
# not import (OSRL, Safety-Gymnasium, oapackage) fails the run instead of passing it quietly. These skips stay skips
# there too, being about the machine, not the install: the CUDA tests on a machine without a GPU (and the one test of
# a machine without CUDA on one with it), the test that needs Linux's /proc, and the one for a machine without wandb.
NO_SKIPS = "CARL_TEST_NO_SKIPS"
MACHINE_SKIPS = ("needs a CUDA device", "a machine without CUDA", "reads child processes from /proc",
                 "wandb is installed")


def skip_reason(report) -> str:
    longrepr = report.longrepr
    return longrepr[2] if isinstance(longrepr, tuple) else str(longrepr)


def skip_fails(report) -> bool:
    """Whether this report is a skip that CARL_TEST_NO_SKIPS turns into a failure."""
    if not (report.skipped and os.environ.get(NO_SKIPS) == "1") or hasattr(report, "wasxfail"):
        return False
    return not any(reason in skip_reason(report) for reason in MACHINE_SKIPS)


def as_failure(report) -> None:
    reason = skip_reason(report).removeprefix("Skipped: ")
    report.outcome, report.longrepr = "failed", f"skipped, and {NO_SKIPS}=1 fails a skip: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    report = (yield).get_result()
    if skip_fails(report):
        as_failure(report)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    report = (yield).get_result()
    if skip_fails(report):  # a module that skips as a whole
        as_failure(report)


def pytest_sessionstart(session):
    session.config.repository_before = repository_files()


def pytest_sessionfinish(session, exitstatus):
    """Tests write only under their tmp paths: a file the suite left in the repository fails the run."""
    left = sorted(repository_files() - session.config.repository_before)
    if left:
        print(f"\nthe tests left files in the repository: {', '.join(map(str, left[:10]))}", flush=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(autouse=True)
def empty_dataset_directories(tmp_path_factory, monkeypatch):
    """Every test sees empty dataset directories, so none reads the user's data or leaves a build in it (a sweep
    test once built CarRun's default dataset, 4 min of every CI run on a fresh machine)."""
    root = tmp_path_factory.mktemp("datasets")
    monkeypatch.setenv("CARL_DATA_DIR", str(root / "carl"))
    monkeypatch.setenv("DSRL_DATASET_DIR", str(root / "dsrl"))


def assert_held_often(held: list[bool], share: float, condition: str) -> None:
    """A conditional property asserts nothing where its condition fails: it must have held in at least `share` of
    the examples hypothesis ran (one bool each in `held`), or the property was barely tested."""
    assert held and sum(held) >= share * len(held), (
        f"{condition} held in {sum(held)} of {len(held)} examples, fewer than {share:.0%}")


def write_dataset(path: Path, n: int = 600, seed: int = 0, task: world.Task = world.TASKS["CarRun"],
                  **override) -> Path:
    """A tiny random file in DSRL's layout; `override` replaces or (with None) deletes keys."""
    rng = np.random.default_rng(seed)
    data = {
        "observations": rng.normal(size=(n, task.obs_dim)), "next_observations": rng.normal(size=(n, task.obs_dim)),
        "actions": rng.uniform(-1, 1, size=(n, task.act_dim)), "rewards": rng.uniform(0, 3, size=n),
        "costs": (rng.uniform(size=n) < 0.2).astype(float), "terminals": np.zeros(n),
        "timeouts": (np.arange(n) % task.max_steps == task.max_steps - 1).astype(float),
    }
    data |= override
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f[key] = value
    return path


def png_size(path: Path) -> tuple[int, int]:
    """A PNG's width and height, from its IHDR chunk."""
    header = path.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(header[16:20], "big"), int.from_bytes(header[20:24], "big")


def sigint_as_in(shell: str):
    """A Popen preexec_fn giving the child SIGINT's disposition in an interactive shell (Ctrl-C reaches it) or as
    a background job (`cmd &` starts it with SIGINT ignored), whatever the test runner itself inherited."""
    disposition = signal.SIG_DFL if shell == "interactive" else signal.SIG_IGN
    return lambda: signal.signal(signal.SIGINT, disposition)


def one_line(err: str) -> str:
    """The one line a refused command wrote to stderr (fails if it wrote more or none)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def files_under(root: Path) -> dict[str, bytes | None]:
    """Every path under `root` with its bytes (None for a folder): what a refused command must leave as it was."""
    return {str(path.relative_to(root)): path.read_bytes() if path.is_file() else None
            for path in sorted(root.rglob("*"))}


def read_only_folder(tmp_path: Path, monkeypatch) -> Path:
    """A folder without write permission; root may write there anyway, so the checks are told they may not."""
    folder = tmp_path / "read-only"
    folder.mkdir(mode=0o555)
    access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: Path(path) != folder and access(path, mode))
    return folder
