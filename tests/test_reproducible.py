"""The bytes pinned: a small CarRun build and short runs of carl.py, baselines.py and osrl_baselines.py on it must
give the bytes recorded in reproducible_reference.json, on whatever x86-64 CPU with AVX2 runs the tests.

A failure says which CPU recorded the bytes, which CPU this is, and the first array (build) or the first cell
(runs) that differs. On a CPU type not seen before, find the operation that differs and pin it (reproducible.py);
never skip or loosen this test. Re-record only for a change meant to change the numbers, and say so in the commit:

    python tests/test_reproducible.py --record
"""
import csv
import hashlib
import io
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import reproducible  # noqa: E402  first: the pins before numpy loads (with --record, conftest does not run)

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

REFERENCE = Path(__file__).with_name("reproducible_reference.json")
BUILD = ["collect.py", "--task", "CarRun", "--env-steps", "20000", "--seed", "0", "--no-progress"]
SHORT = ["--task", "CarRun", "--seed", "10", "--threads", "1", "--batch-size", "128", "--eval-every", "150",
         "--eval-episodes", "2", "--log-every", "50", "--checkpoint-every", "150"]
RUNS = {"CARL": ["carl.py", *SHORT, "--threshold", "kappa", "--steps", "300"],  # Eq. 5 as written, whatever the default
        "TD3-BC-Lag": ["baselines.py", "--method", "lagrangian", *SHORT, "--threshold", "kappa", "--steps", "300"],
        "COptiDICE": ["osrl_baselines.py", "--method", "coptidice", *SHORT, "--steps", "150"]}
BLOCK = 1000  # rows per block hash: a difference is located to its first block


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def build_fingerprint(path: Path) -> dict:
    """The file's sha256, its attributes, and per array the sha256 of its bytes and of each block of rows."""
    with h5py.File(path, "r") as f:
        arrays = {key: np.ascontiguousarray(f[key][()]) for key in f}
        attrs = {key: str(value) for key, value in sorted(f.attrs.items())}
    return {"file_sha256": sha(path.read_bytes()), "attrs": attrs,
            "arrays": {key: {"shape": list(a.shape), "sha256": sha(a.tobytes()),
                             "blocks": [sha(a[i:i + BLOCK].tobytes())[:12] for i in range(0, len(a), BLOCK)]}
                       for key, a in arrays.items()}}


def run_fingerprint(out: Path) -> dict:
    """progress.csv without its time columns, and eval.json without its times: the numbers a run computed."""
    rows = list(csv.DictReader((out / "progress.csv").open()))
    columns = [c for c in rows[0] if "time" not in c]
    text = io.StringIO()
    writer = csv.DictWriter(text, columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    result = {k: v for k, v in json.loads((out / "eval.json").read_text()).items() if "time" not in k}
    return {"progress.csv": text.getvalue(), "eval.json": result}


def describe_cpu(machine: dict) -> str:
    cpu = machine["cpu"]
    return (f"{cpu['model']} ({cpu['vendor']} family {cpu['family']} model {cpu['model_number']}; "
            f"{' '.join(cpu['flags']) or 'no AVX2'}; pins: {', '.join(machine['pins']) or 'none'})")


def first_difference_in_build(recorded: dict, here: dict) -> str:
    if recorded["attrs"] != here["attrs"]:
        return f"the attributes: {here['attrs']} (recorded {recorded['attrs']})"
    for key in ("observations", "actions", "rewards", "costs", "next_observations", "terminals", "timeouts"):
        mine, theirs = here["arrays"][key], recorded["arrays"][key]
        if mine["shape"] != theirs["shape"]:
            return f"{key}: shape {mine['shape']} (recorded {theirs['shape']})"
        for block, (a, b) in enumerate(zip(mine["blocks"], theirs["blocks"])):
            if a != b:
                return f"{key}, rows {block * BLOCK:,} to {(block + 1) * BLOCK - 1:,}"
    return "no array: the file's bytes alone (hdf5 layout or compression)"


def first_difference_in_run(recorded: dict, here: dict) -> str:
    mine, theirs = [list(csv.reader(io.StringIO(r["progress.csv"]))) for r in (here, recorded)]
    for i, (row, old) in enumerate(zip(mine, theirs)):
        for column, a, b in zip(mine[0], row, old):
            if a != b:
                return f"progress.csv row {i}, column {column}: {a} (recorded {b})"
    if len(mine) != len(theirs):
        return f"progress.csv has {len(mine)} rows (recorded {len(theirs)})"
    keys = [k for k in recorded["eval.json"] if here["eval.json"].get(k) != recorded["eval.json"][k]]
    return f"eval.json's {keys[0] if keys else 'keys'}"


def build(tmp: Path) -> Path:
    path = tmp / "CarRun-20k.hdf5"
    subprocess.run([sys.executable, *BUILD, "--out", str(path)], cwd=ROOT, check=True, capture_output=True)
    return path


def run(name: str, data: Path, tmp: Path) -> Path:
    out = tmp / name
    subprocess.run([sys.executable, *RUNS[name], "--dataset", str(data), "--out", str(out)], cwd=ROOT, check=True,
                   capture_output=True)
    return out


@pytest.fixture(scope="module")
def reference() -> dict:
    return json.loads(REFERENCE.read_text())


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("reproducible"))


def test_the_small_build_gives_the_recorded_bytes(reference, built):
    here = build_fingerprint(built)
    assert here["file_sha256"] == reference["build"]["file_sha256"], (
        f"{' '.join(BUILD)} gave sha256 {here['file_sha256'][:12]}, not the {reference['build']['file_sha256'][:12]} "
        f"recorded on {describe_cpu(reference['recorded_on'])}; this machine: {describe_cpu(reproducible.describe())}"
        f"; the first array that differs: {first_difference_in_build(reference['build'], here)}")


@pytest.mark.parametrize("name", list(RUNS))
def test_a_short_run_gives_the_recorded_numbers(reference, built, name, tmp_path):
    here = run_fingerprint(run(name, built, tmp_path))
    recorded = reference["runs"][name]
    assert here == recorded, (
        f"{' '.join(RUNS[name])} on the small build computed other numbers than on "
        f"{describe_cpu(reference['recorded_on'])}; this machine: {describe_cpu(reproducible.describe())}; "
        f"the first that differs: {first_difference_in_run(recorded, here)}")


def test_the_pins_are_in_force_on_an_avx2_cpu():
    if "avx2" in reproducible.cpu()["flags"]:
        assert set(reproducible.IN_FORCE) == set(reproducible.applicable_pins()) and reproducible.warning() is None
        assert ("NPY_DISABLE_CPU_FEATURES" in reproducible.IN_FORCE) == ("avx512f" in reproducible.cpu()["flags"])
    else:
        assert reproducible.IN_FORCE == {} and "no AVX2" in reproducible.warning()


def record() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        data = build(Path(tmp))
        reference = {"recorded_on": reproducible.describe(), "build": build_fingerprint(data),
                     "runs": {name: run_fingerprint(run(name, data, Path(tmp))) for name in RUNS}}
    REFERENCE.write_text(json.dumps(reference, indent=1) + "\n")
    print(f"{REFERENCE}: recorded on {describe_cpu(reference['recorded_on'])}")


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    record()
