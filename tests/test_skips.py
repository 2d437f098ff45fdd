"""A skip is never a silent pass: pytest reports every skip with its reason (-ra), and under CARL_TEST_NO_SKIPS=1,
which CI sets, a skip fails, but for the skips that are about the machine (conftest.MACHINE_SKIPS)."""
import os
import subprocess
import sys
from pathlib import Path

import conftest

ROOT = Path(__file__).resolve().parents[1]
TESTS = '''
import pytest

def test_passes():
    pass

def test_an_optional_dependency_that_is_missing():
    pytest.importorskip("no_such_module_here", reason="no_such_module_here is not installed")

def test_a_library_that_does_not_import():
    pytest.skip("OSRL does not import: a broken install")

@pytest.mark.skipif(True, reason="needs a CUDA device")
def test_on_a_gpu():
    pass
'''
A_MODULE_THAT_SKIPS = '''
import pytest

pytest.importorskip("no_such_module_either")

def test_never_collected():
    pass
'''


def pytest_in(folder: Path, no_skips: str | None) -> subprocess.CompletedProcess:
    """The suite's conftest (as a plugin) and -ra on two test files in `folder`, with CARL_TEST_NO_SKIPS as given."""
    (folder / "test_some.py").write_text(TESTS)
    (folder / "test_module_skip.py").write_text(A_MODULE_THAT_SKIPS)
    (folder / "pytest.ini").write_text("[pytest]\naddopts = -p no:cacheprovider -ra\n")
    env = {key: value for key, value in os.environ.items() if key != conftest.NO_SKIPS}
    env |= {"PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), str(ROOT)]), "COLUMNS": "300"}  # whole lines
    if no_skips is not None:
        env[conftest.NO_SKIPS] = no_skips
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-c", str(folder / "pytest.ini"),
                           "--rootdir", str(folder), "--continue-on-collection-errors", str(folder)], capture_output=True, text=True, cwd=folder,
                          env=env, timeout=300)


def summary(result: subprocess.CompletedProcess) -> str:
    return result.stdout.strip().splitlines()[-1]


def test_locally_a_skip_stays_a_skip_and_says_why(tmp_path):
    result = pytest_in(tmp_path, None)
    assert summary(result).startswith("1 passed, 4 skipped"), result.stdout
    for reason in ("no_such_module_here is not installed", "OSRL does not import: a broken install",
                   "needs a CUDA device", "could not import 'no_such_module_either'"):
        assert reason in result.stdout  # -ra: the short summary names each skip's reason


def test_under_ci_a_skip_fails_but_a_gpu_test_on_a_cpu_machine(tmp_path):
    """A module that skips as a whole is a collection error then, which stops a run without that option."""
    result = pytest_in(tmp_path, "1")
    assert result.returncode == 1 and summary(result).startswith("2 failed, 1 passed, 1 skipped, 1 error"), (
        result.stdout)
    for failed in ("test_an_optional_dependency_that_is_missing", "test_a_library_that_does_not_import"):
        assert f"FAILED test_some.py::{failed} - skipped, and {conftest.NO_SKIPS}=1 fails a skip" in result.stdout
    assert f"ERROR test_module_skip.py - skipped, and {conftest.NO_SKIPS}=1 fails a skip" in result.stdout
    assert "OSRL does not import: a broken install" in result.stdout
    assert "SKIPPED [1] test_some.py" in result.stdout and "needs a CUDA device" in result.stdout


def test_ci_sets_the_flag_before_it_runs_the_tests_and_pytest_reports_skips():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    pytest_line = ci.index("python -m pytest -q")
    assert any(line.startswith(f"export {conftest.NO_SKIPS}=1") for line in ci[:pytest_line])
    addopts = next(line for line in (ROOT / "pytest.ini").read_text().splitlines() if line.startswith("addopts"))
    assert "-ra" in addopts.split()
