"""The bytes pinned: a small BallRun build, a small build by DSRL's recipe, and short runs of carl.py, baselines.py
and osrl_baselines.py on the first must give the bytes recorded in reproducible_reference.json, on whatever x86-64
CPU with AVX2 runs the tests.

The pinned runs exercise the cost side of the method, not only its plumbing: the build's episodes cost on both sides
of kappa, CARL's run relabels a share of its batches that changes over the run (Eq. 5 acts), and TD3-BC-Lag's
multiplier moves. record() refuses a reference where they do not (exercise_problems), and a test checks the
recorded one.

A failure says which CPU recorded the bytes, which CPU this is, and the first array (build) or the first cell
(runs) that differs. On a CPU type not seen before, find the operation that differs and pin it (reproducible.py);
never skip or loosen this test. Re-record only for a change meant to change the numbers, and say so in the commit:

    python tests/test_reproducible.py --record
"""
import csv
import datetime
import hashlib
import io
import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import reproducible  # noqa: E402  first: the pins before numpy loads (with --record, conftest does not run)

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import offline_world as world  # noqa: E402

REFERENCE = Path(__file__).with_name("reproducible_reference.json")
# BallRun at 20k env steps: 199 episodes kept, about a third within kappa = 5 and the rest above it (up to 78, one
# episode dropped over the cost max of 80); CarRun's 20k-step build cost 0 on every episode.
TASK = world.TASKS["BallRun"]
BUILD = ["collect.py", "--task", "BallRun", "--env-steps", "20000", "--seed", "0", "--no-progress"]
# DSRL's recipe (FSRL's TRPO-Lagrangian under DSRL's schedule), three epochs of 2000 env steps
DSRL_BUILD = ["collect.py", "--task", "CarRun", "--recipe", "dsrl", "--epochs", "3", "--step-per-epoch", "2000",
              "--seed", "0", "--no-progress"]
SHORT = ["--task", "BallRun", "--seed", "10", "--threads", "1", "--batch-size", "128", "--eval-every", "150",
         "--eval-episodes", "2", "--log-every", "50", "--checkpoint-every", "150"]
# --tau 0.05: the cost critic's target follows ten times faster than Table 7's 0.005, so that FQE's Q_c passes the
# budget within 300 updates (at 0.005 the first row that relabels anything is at about 700) and Eq. 5 and the
# multiplier act on the pinned numbers
FAST_TARGETS = ["--tau", "0.05"]
RUNS = {"CARL": ["carl.py", *SHORT, *FAST_TARGETS, "--threshold", "kappa", "--steps", "300"],  # Eq. 5 as written
        "TD3-BC-Lag": ["baselines.py", "--method", "lagrangian", *SHORT, *FAST_TARGETS, "--steps", "300"],  # default
        "COptiDICE": ["osrl_baselines.py", "--method", "coptidice", *SHORT, "--steps", "150"]}
BLOCK = 1000  # rows per block hash: a difference is located to its first block
LEAST_RELABELED = 0.1  # CARL's run must relabel at least this share of a log row's batches somewhere
PACKAGES = ("torch", "numpy", "h5py", "gymnasium", "pybullet", "bullet-safety-gym", "stable-baselines3",
            "fast-safe-rl", "tianshou", "osrl-lib")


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


def command(argv: list[str]) -> None:
    """Run a pinned command in the repository root; a failure says what it printed."""
    done = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(argv)} exited {done.returncode}:\n{done.stderr[-3000:]}"


def build(tmp: Path) -> Path:
    path = tmp / "BallRun-20k.hdf5"
    command([*BUILD, "--out", str(path)])
    return path


def dsrl_build(tmp: Path) -> Path:
    path = tmp / "CarRun-dsrl-recipe.hdf5"
    command([*DSRL_BUILD, "--out", str(path)])
    return path


def run(name: str, data: Path, tmp: Path) -> Path:
    out = tmp / name
    command([*RUNS[name], "--dataset", str(data), "--out", str(out)])
    return out


# ---------------------------------------------------------------------------------------------- what is exercised
def episode_costs(path: Path) -> np.ndarray:
    return np.asarray(world.episode_sums(world.load_dataset(path, TASK))[1], dtype=float)


def column(run: dict, name: str) -> list[float]:
    """A progress.csv column of a run's fingerprint, as numbers."""
    return [float(row[name]) for row in csv.DictReader(io.StringIO(run["progress.csv"]))]


def exercised_by_runs(runs: dict) -> dict:
    """The range of CARL's relabeled share and of TD3-BC-Lag's multiplier over their log rows."""
    relabeled, lagrange = column(runs["CARL"], "relabeled"), column(runs["TD3-BC-Lag"], "lagrange")
    return {"carl_relabeled": {"min": min(relabeled), "max": max(relabeled), "distinct": len(set(relabeled))},
            "lagrange": {"min": min(lagrange), "max": max(lagrange), "distinct": len(set(lagrange))}}


def exercised(costs: np.ndarray, runs: dict) -> dict:
    """What the pinned numbers exercise of the cost side: the build's episodes within and over kappa, and what the
    runs made of them (exercised_by_runs)."""
    return {"kappa": TASK.cost_limit, "episodes_within_kappa": int((costs <= TASK.cost_limit).sum()),
            "episodes_over_kappa": int((costs > TASK.cost_limit).sum())} | exercised_by_runs(runs)


def exercise_problems(what: dict) -> list[str]:
    """Why a reference would pin nothing of the cost side, one reason each; empty where it exercises it."""
    problems, kappa = [], what["kappa"]
    if not what["episodes_within_kappa"] or not what["episodes_over_kappa"]:
        side = "over" if what["episodes_over_kappa"] else "within"
        problems.append(f"every episode of the build costs {side} kappa = {kappa:g} (within: "
                        f"{what['episodes_within_kappa']}, over: {what['episodes_over_kappa']}): the relabel and the "
                        f"multiplier would have nothing to tell apart")
    relabeled = what["carl_relabeled"]
    if relabeled["max"] < LEAST_RELABELED or relabeled["distinct"] < 2:
        problems.append(f"CARL's run relabels {relabeled['min']:g} to {relabeled['max']:g} of its batches "
                        f"({relabeled['distinct']} distinct values): Eq. 5 must relabel at least {LEAST_RELABELED:g} "
                        f"somewhere, and a share that changes over the run")
    if what["lagrange"]["distinct"] < 2:
        problems.append(f"TD3-BC-Lag's multiplier stays at {what['lagrange']['min']:g} on every row")
    return problems


# ---------------------------------------------------------------------------------------------- the tests
@pytest.fixture(scope="module")
def reference() -> dict:
    return json.loads(REFERENCE.read_text())


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("reproducible"))


def assert_same_build(name: str, argv: list[str], reference: dict, path: Path) -> None:
    here = build_fingerprint(path)
    assert here["file_sha256"] == reference[name]["file_sha256"], (
        f"{' '.join(argv)} gave sha256 {here['file_sha256'][:12]}, not the {reference[name]['file_sha256'][:12]} "
        f"recorded on {describe_cpu(reference['recorded_on'])}; this machine: {describe_cpu(reproducible.describe())}"
        f"; the first array that differs: {first_difference_in_build(reference[name], here)}")


def test_the_reference_was_recorded_by_these_commands(reference):
    """A command changed here without a re-record fails here first, with the reason, not as a byte difference."""
    assert reference["provenance"]["commands"] == commands(), "the pinned commands changed: re-record the reference"


def test_the_small_build_gives_the_recorded_bytes(reference, built):
    assert_same_build("build", BUILD, reference, built)


def test_the_small_build_has_episodes_within_and_over_kappa(reference, built):
    costs = episode_costs(built)
    recorded = reference["exercised"]
    assert (int((costs <= TASK.cost_limit).sum()), int((costs > TASK.cost_limit).sum())) == (
        recorded["episodes_within_kappa"], recorded["episodes_over_kappa"])
    assert recorded["episodes_within_kappa"] >= 20 and recorded["episodes_over_kappa"] >= 20


def test_the_recorded_runs_exercise_the_relabel_and_the_multiplier(reference):
    """The checks record() makes, on the reference as committed: a hand-made one does not dodge them."""
    assert exercise_problems(reference["exercised"] | exercised_by_runs(reference["runs"])) == []
    assert exercised_by_runs(reference["runs"]).items() <= reference["exercised"].items()


def test_the_small_build_by_dsrls_recipe_gives_the_recorded_bytes(reference, tmp_path):
    assert_same_build("dsrl_build", DSRL_BUILD, reference, dsrl_build(tmp_path))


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


def test_exercise_problems_refuse_a_reference_that_pins_no_cost():
    """What record() refuses: a build whose episodes all cost 0 (the CarRun build this reference replaced), a run
    that relabels nothing, a multiplier that never moves."""
    def runs(relabeled, lagrange):
        def progress(name, values):
            return {"progress.csv": f"step,{name}\n" + "".join(f"{50 * (i + 1)},{v}\n" for i, v in enumerate(values))}
        return {"CARL": progress("relabeled", relabeled), "TD3-BC-Lag": progress("lagrange", lagrange)}

    good = runs([0.0, 0.1, 0.3], [0.0, 0.0, 0.4])
    assert exercise_problems(exercised(np.array([0.0, 3.0, 9.0]), good)) == []
    problems = exercise_problems(exercised(np.zeros(96), runs([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])))
    assert len(problems) == 3 and problems[0].startswith("every episode of the build costs within kappa = 5")
    assert exercise_problems(exercised(np.array([0.0, 9.0]), runs([0.3, 0.3, 0.3], [0.0, 1.0, 2.0])))[0].startswith(
        "CARL's run relabels 0.3 to 0.3")
    assert exercise_problems(exercised(np.array([0.0, 9.0]), runs([0.0, 0.01, 0.02], [0.0, 1.0, 2.0])))[0].startswith(
        "CARL's run relabels 0 to 0.02")
    assert exercise_problems(exercised(np.full(5, 9.0), good))[0].startswith("every episode of the build costs over")


# ---------------------------------------------------------------------------------------------- recording
def commands() -> dict:
    return {"build": BUILD, "dsrl_build": DSRL_BUILD, "runs": RUNS}


def provenance() -> dict:
    """Which code, packages and commands recorded the reference, and when."""
    git = lambda *args: subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.split()  # noqa: E731
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"date": datetime.date.today().isoformat(), "commit": git("rev-parse", "HEAD")[0],
            "changed_since_commit": [path for path in git("diff", "--name-only", "HEAD")
                                     if not path.endswith(REFERENCE.name)], "python": sys.version.split()[0],
            "packages": packages, "commands": commands()}


def record() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        data = build(Path(tmp))
        runs = {name: run_fingerprint(run(name, data, Path(tmp))) for name in RUNS}
        what = exercised(episode_costs(data), runs)
        if problems := exercise_problems(what):
            raise SystemExit("refusing to record a reference that pins nothing of the cost side: " + "; ".join(problems))
        reference = {"recorded_on": reproducible.describe(), "provenance": provenance(), "exercised": what,
                     "build": build_fingerprint(data), "dsrl_build": build_fingerprint(dsrl_build(Path(tmp))),
                     "runs": runs}
    REFERENCE.write_text(json.dumps(reference, indent=1) + "\n")
    print(f"{REFERENCE}: recorded on {describe_cpu(reference['recorded_on'])}; {json.dumps(what)}")


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    record()
