"""Bad inputs to carl.py, baselines.py and osrl_baselines.py, and resumes: each gives one line on stderr and a
non-zero exit (2 for usage), or a one-line warning where training goes on; nothing starts that the input did not
ask for (no data read, no output folder), nothing half-written is left, nothing earlier is lost. A resume goes on
exactly or refuses in one line; library calls raise exceptions with the same line."""
import dataclasses
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import baselines
import carl
import carl_run
import run_plumbing
import offline_world as world
import osrl_baselines
from conftest import files_under, one_line, read_only_folder, write_dataset

CAR_RUN = world.TASKS["CarRun"]
SMALL = ["--hidden", "32", "--batch-size", "64", "--log-every", "10", "--eval-episodes", "1", "--threads", "1",
         "--eval-every", "1000", "--checkpoint-every", "10"]
SCRIPTS = {"carl.py": carl.main, "baselines.py": baselines.main, "osrl_baselines.py": osrl_baselines.main}
OSRL_MISSING = osrl_baselines.osrl_missing("cpq")
OLD_CHECKPOINT = Path(__file__).with_name("data") / "checkpoint_2026-12-24_custom.pt"  # by the code of 2026-12-24


def refused(main, argv: list[str], capsys, code: int = 2) -> str:
    """The one line a refused command printed, after checking its exit code."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(argv)
    line = one_line(capsys.readouterr().err)
    assert stop.value.code == code, line
    return line


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """A dataset and three finished runs on it, 20 updates each: CARL (Eq. 5 as written, whatever the default),
    CARL on IQL, and TD3-BC-Lag."""
    root = tmp_path_factory.mktemp("runs")
    data = write_dataset(root / "tiny.hdf5")
    for name, main, extra in (("carl", carl.main, ["--threshold", "kappa"]), ("iql", carl.main, ["--backbone", "iql"]),
                              ("lag", baselines.main, ["--method", "lagrangian"])):
        main(["--dataset", str(data), *SMALL, *extra, "--steps", "20", "--out", str(root / name)])
    return root


@pytest.fixture
def run(runs, tmp_path) -> Path:
    """A copy of the finished CARL run (and its dataset) of its own."""
    shutil.copy(runs / "tiny.hdf5", tmp_path / "tiny.hdf5")
    shutil.copytree(runs / "carl", tmp_path / "carl")
    state = torch.load(tmp_path / "carl" / "checkpoint.pt", weights_only=False)
    state["config"]["dataset"] = str(tmp_path / "tiny.hdf5")
    torch.save(state, tmp_path / "carl" / "checkpoint.pt")
    config = json.loads((tmp_path / "carl" / "config.json").read_text())
    (tmp_path / "carl" / "config.json").write_text(json.dumps(config | {"dataset": str(tmp_path / "tiny.hdf5")}))
    return tmp_path / "carl"


@pytest.fixture
def no_data_read(monkeypatch):
    """Reading a dataset fails the test: a refusal comes before any data is loaded or built."""
    for module in (carl_run, run_plumbing):  # a run's file is read in run_plumbing, --eval-only's in carl_run
        monkeypatch.setattr(module, "load_dataset", lambda *args: pytest.fail("the data was read"))
    monkeypatch.setattr(run_plumbing, "find_dataset", lambda *args: pytest.fail("the data was looked up"))


# ---------------------------------------------------------------------------------------------- --out
def a_text_file(tmp_path: Path, monkeypatch) -> Path:
    (tmp_path / "notes.txt").write_text("the user's own notes\n")
    return tmp_path / "notes.txt"


def inside_a_file(tmp_path: Path, monkeypatch) -> Path:
    return a_text_file(tmp_path, monkeypatch) / "run"


def in_a_read_only_folder(tmp_path: Path, monkeypatch) -> Path:
    return read_only_folder(tmp_path, monkeypatch) / "run"


@pytest.mark.parametrize("script", list(SCRIPTS))
@pytest.mark.parametrize("make_out, problem", [(a_text_file, "exists and is not a directory"),
                                               (inside_a_file, "notes.txt is not a directory"),
                                               (in_a_read_only_folder, "read-only is not writable")])
def test_an_out_that_cannot_be_written_is_refused_before_the_data_is_read(script, make_out, problem, tmp_path,
                                                                         monkeypatch, capsys, no_data_read):
    if script == "osrl_baselines.py" and OSRL_MISSING:
        pytest.skip(OSRL_MISSING)
    out = make_out(tmp_path, monkeypatch)
    before = files_under(tmp_path)
    method = {"carl.py": [], "baselines.py": ["--method", "bc-safe"], "osrl_baselines.py": ["--method", "cpq"]}
    line = refused(SCRIPTS[script], ["--dataset", str(tmp_path / "d.hdf5"), *method[script], "--out", str(out)],
                   capsys)
    assert f"--out {out}" in line and problem in line
    assert files_under(tmp_path) == before


def test_a_run_folder_that_cannot_be_written_is_refused_before_a_resume(run, monkeypatch, capsys, no_data_read):
    access, before = os.access, files_under(run)
    monkeypatch.setattr(os, "access", lambda path, mode: Path(path) != run and access(path, mode))
    assert f"{run} is not writable" in refused(carl.main, ["--resume", str(run), "--steps", "40"], capsys)
    assert files_under(run) == before


# ---------------------------------------------------------------------------------------------- damaged checkpoints
class RunsCode:
    """A pickle that would run code on loading: it writes a file."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (exec, (f"open({str(self.path)!r}, 'w').write('code ran')",))


DAMAGED = {  # name -> (write the checkpoint at path, words of the one-line refusal)
    "a pickled list": (lambda path: torch.save([1, 2, 3], path), "holds a list, not a checkpoint"),
    "a dict without its config": (lambda path: torch.save({"step": 3}, path), "a dict without a run's config"),
    "bytes that are no checkpoint": (lambda path: path.write_bytes(b"not a checkpoint"), "not a readable checkpoint"),
    "a pickle that runs code": (lambda path: torch.save({"config": RunsCode(path.with_name("ran"))}, path),
                                "could run code"),
    "a config of no version": (lambda path: torch.save(
        {"config": {"speed": 1}, "actor": {}, "obs_mean": 0, "obs_std": 1, "step": 0, "train_time": 0.0,
         "learner": {}, "generator": torch.Generator().get_state(), "torch_rng": torch.get_rng_state()}, path),
        "its config does not fit this version's"),
}


def damaged_run(run: Path, damage: str) -> Path:
    DAMAGED[damage][0](run / "checkpoint.pt")
    return run / "checkpoint.pt"


@pytest.mark.parametrize("damage", list(DAMAGED))
@pytest.mark.parametrize("entry", ["--resume", "--eval-only", "load_policy"])
def test_a_damaged_or_foreign_checkpoint_is_refused_in_one_line(run, damage, entry, capsys, no_data_read):
    path = damaged_run(run, damage)
    before, words = files_under(run), DAMAGED[damage][1]
    if entry == "load_policy":
        with pytest.raises(carl.CheckpointError, match=words) as error:  # a ValueError and a DataError
            carl.load_policy(path)
        assert isinstance(error.value, ValueError) and isinstance(error.value, world.DataError)
        assert str(path) in one_line(str(error.value))
    else:
        argv = ["--resume", str(run)] if entry == "--resume" else ["--eval-only", "--checkpoint", str(path)]
        assert words in refused(carl.main, argv, capsys)
    assert files_under(run) == before and not (run / "ran").exists()


def test_a_damaged_config_json_is_refused_before_a_resume(run, capsys, no_data_read):
    (run / "config.json").write_text('{"task": "CarRun", "dat')
    before = files_under(run)
    assert "config.json: not a run's config.json" in refused(carl.main, ["--resume", str(run)], capsys)
    assert files_under(run) == before


def test_load_policy_of_a_missing_file_raises_an_exception_not_system_exit(tmp_path):
    with pytest.raises(carl.CheckpointError, match="missing.pt: no such checkpoint file"):
        carl.load_policy(tmp_path / "missing.pt")
    try:
        carl.load_policy(tmp_path / "missing.pt")
    except Exception as err:  # what a caller catches
        assert "no such checkpoint" in str(err)


def test_a_checkpoint_of_this_projects_earlier_code_still_loads_and_resumes(tmp_path, capsys):
    """Written by the code of 2026-12-24 (torch.load(weights_only=False) then): custom data's action ranges and the
    observation statistics are numpy arrays, and TD3-BC kept its last actor loss; the run's file is gone, so the
    resume names it again (--dataset: a moved file, checked by its sha256 where config.json has one)."""
    policy = carl.load_policy(OLD_CHECKPOINT)
    assert policy(np.zeros(3)).shape == (2,)
    rng = np.random.default_rng(1)  # the data the checkpoint was trained on, as tests/data's was made
    n = 200
    actions = np.stack([rng.uniform(0, 10, n), rng.uniform(-5, 5, n)], axis=1)
    data = {"observations": rng.normal(size=(n, 3)), "next_observations": rng.normal(size=(n, 3)),
            "actions": actions, "rewards": rng.uniform(0, 1, n), "costs": (rng.uniform(size=n) < .3).astype(float),
            "terminals": np.zeros(n), "timeouts": (np.arange(n) % 100 == 99).astype(float)}
    path = world.save_dataset(tmp_path / "custom.hdf5", data)
    (tmp_path / "run").mkdir()
    shutil.copy(OLD_CHECKPOINT, tmp_path / "run" / "checkpoint.pt")
    carl.main(["--resume", str(tmp_path / "run"), "--dataset", str(path), "--steps", "20"])
    assert json.loads((tmp_path / "run" / "eval.json").read_text())["steps"] == 20


# ---------------------------------------------------------------------------------------------- resume
def test_a_resume_that_would_change_the_run_names_each_option_it_refuses(run, tmp_path, capsys, no_data_read):
    other = write_dataset(tmp_path / "other.hdf5", seed=1)
    before = files_under(run)
    line = refused(carl.main, ["--resume", str(run), "--cost-limit", "10", "--backbone", "iql", "--batch-size",
                               "128", "--dataset", str(other), "--steps", "40"], capsys)
    for option in ("--cost-limit 10.0 (the run's: 5.0)", "--backbone iql (the run's: td3bc)",
                   "--batch-size 128 (the run's: 64)", f"--dataset {other}"):
        assert option in line
    assert "--steps" not in line  # honoured: it extends the run
    assert files_under(run) == before


def test_a_resume_given_the_runs_own_values_goes_on(run, capsys):
    carl.main(["--resume", str(run), "--batch-size", "64", "--cost-limit", "5", "--out", str(run), "--steps", "30"])
    assert json.loads((run / "eval.json").read_text())["steps"] == 30


def test_a_run_resumes_under_its_own_threshold_rule_when_the_default_changes(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(carl.Config.__dataclass_fields__["threshold"], "default", "discounted")
    carl.main(["--dataset", str(tmp_path / "tiny.hdf5"), *SMALL, "--steps", "10", "--out", str(tmp_path / "new")])
    assert json.loads((tmp_path / "new" / "config.json").read_text())["threshold"] == "discounted"
    capsys.readouterr()
    carl.main(["--resume", str(run), "--steps", "30"])
    assert "Q_c budget 5.000," in capsys.readouterr().err  # kappa itself, the rule the run was started with
    assert json.loads((run / "config.json").read_text())["threshold"] == "kappa"
    assert json.loads((run / "eval.json").read_text())["steps"] == 30


@pytest.mark.parametrize("script, run_of, right", [("baselines.py", "carl", "carl.py"),
                                                   ("osrl_baselines.py", "carl", "carl.py"),
                                                   ("carl.py", "lag", "baselines.py"),
                                                   ("osrl_baselines.py", "lag", "baselines.py"),
                                                   ("baselines.py", "cpq", "osrl_baselines.py"),
                                                   ("carl.py", "cpq", "osrl_baselines.py")])
def test_a_resume_by_another_script_names_the_one_that_trains_the_run(script, run_of, right, runs, tmp_path, capsys,
                                                                      no_data_read):
    if script == "osrl_baselines.py" and OSRL_MISSING:
        pytest.skip(OSRL_MISSING)
    shutil.copytree(runs / ("carl" if run_of == "cpq" else run_of), tmp_path / "run")
    if run_of == "cpq":  # an OSRL run's config names its learner
        state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
        state["config"]["learner"] = "cpq"
        torch.save(state, tmp_path / "run" / "checkpoint.pt")
    line = refused(SCRIPTS[script], ["--resume", str(tmp_path / "run")], capsys)
    assert f"resume it with python {right} --resume" in line


def test_a_resume_by_osrl_baselines_names_the_right_script_where_osrl_is_missing(runs, monkeypatch, capsys):
    monkeypatch.setattr(osrl_baselines, "osrl_missing", lambda method: "OSRL is not installed")
    line = refused(osrl_baselines.main, ["--resume", str(runs / "lag")], capsys)
    assert f"resume it with python baselines.py --resume {runs / 'lag'}" in line
    assert "OSRL is not installed" in refused(osrl_baselines.main, ["--method", "cpq"], capsys)


def test_every_learner_is_named_with_the_script_that_trains_it():
    scripts = {name: "carl.py" for name in carl.LEARNERS} | {name: "baselines.py" for name in baselines.BASELINES}
    scripts |= {name: "osrl_baselines.py" for name in osrl_baselines.OSRL_LEARNERS}
    assert run_plumbing.LEARNER_SCRIPTS == scripts


def faked_device(run: Path, device: str, generator: torch.Tensor) -> None:
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    state["config"]["device"], state["generator"] = device, generator
    torch.save(state, run / "checkpoint.pt")


CUDA_STATE = torch.zeros(16, dtype=torch.uint8)  # a CUDA (Philox) generator's state: its seed and offset


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine without CUDA")
def test_a_run_saved_on_cuda_resumes_on_its_device_or_says_it_cannot(run, capsys):
    faked_device(run, "cuda", CUDA_STATE)
    before = files_under(run)
    line = refused(carl.main, ["--resume", str(run), "--steps", "30"], capsys)  # the run's device, not the default
    assert "ran on cuda, and torch sees no CUDA device here: resume it with --device cpu" in line
    assert files_under(run) == before
    carl.main(["--resume", str(run), "--steps", "30", "--device", "cpu"])
    err = capsys.readouterr().err
    assert err.count("note: the run was on cuda, this resume is on cpu") == 1 and "Traceback" not in err
    assert json.loads((run / "eval.json").read_text())["steps"] == 30


def test_a_generator_state_of_the_wrong_kind_is_refused_as_damaged(run, capsys):
    faked_device(run, "cpu", CUDA_STATE)
    before = files_under(run)
    line = refused(carl.main, ["--resume", str(run), "--steps", "30"], capsys)
    assert "its random generator's state is not a cpu generator's, a damaged checkpoint" in line
    assert files_under(run) == before


def test_an_iql_run_is_not_extended(runs, tmp_path, capsys):
    """IQL's actor learning rate follows a cosine over the run's --steps: an extension would restart it partway
    (a schedule of neither length), so it is refused; a resume to the run's own length goes on."""
    shutil.copytree(runs / "iql", tmp_path / "iql")
    before = files_under(tmp_path / "iql")
    line = refused(carl.main, ["--resume", str(tmp_path / "iql"), "--steps", "40"], capsys)
    assert "IQL's actor learning rate decays by a cosine over the run's --steps" in line and "20 updates" in line
    assert files_under(tmp_path / "iql") == before
    carl.main(["--resume", str(tmp_path / "iql"), "--steps", "20"])  # the finished run, evaluated again


# ---------------------------------------------------------------------------------------------- eval-only
def test_eval_only_scores_at_a_new_cost_limit_and_says_so(run, capsys):
    capsys.readouterr()
    carl.main(["--eval-only", "--checkpoint", str(run / "checkpoint.pt"), "--cost-limit", "0.01", "--eval-episodes",
               "1"])
    out, err = capsys.readouterr()
    result = json.loads(out.splitlines()[0])
    assert result["offline_cost_limit"] == 0.01 and result["norm_cost_mean"] == pytest.approx(result["cost_mean"] / 0.01)
    assert err.count("note: scored at --cost-limit 0.01, not the run's 5.0") == 1


def test_eval_only_refuses_the_training_options_it_cannot_change(run, capsys):
    line = refused(carl.main, ["--eval-only", "--checkpoint", str(run / "checkpoint.pt"), "--cost-limit", "0.01",
                               "--threshold", "guaranteed", "--steps", "5"], capsys)
    assert "cannot change --steps 5 (the run's: 20), --threshold guaranteed (the run's: kappa)" in line
    assert "--cost-limit" not in line.split("; it reads")[0]


def test_the_run_records_its_data_file_absolute_and_eval_only_says_when_it_is_gone(runs, tmp_path, monkeypatch,
                                                                                   capsys):
    monkeypatch.chdir(tmp_path)
    shutil.copy(runs / "tiny.hdf5", tmp_path / "tiny.hdf5")
    carl.main(["--dataset", "tiny.hdf5", *SMALL, "--steps", "10", "--out", "run"])
    data_file = (tmp_path / "tiny.hdf5").resolve()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["dataset"] == str(data_file)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    carl.main(["--eval-only", "--checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--eval-episodes", "1"])
    assert "cost_q_start_mean" in json.loads(capsys.readouterr().out.splitlines()[0])
    (tmp_path / "tiny.hdf5").unlink()
    carl.main(["--eval-only", "--checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--eval-episodes", "1"])
    out, err = capsys.readouterr()
    assert "cost_q_start_mean" not in json.loads(out.splitlines()[0])
    assert err.count(f"note: {data_file}, the run's data file, is not here") == 1


def test_the_monte_carlo_check_says_how_far_an_exact_critic_reads_above_the_collected_cost():
    """For a constant per-step cost an exact infinite-horizon Q_c reads 1.75 times the discounted cost collected
    to the end of a 200-step episode, 1.11 times at 1000 steps: the note gives those factors."""
    for horizon, factor in ((200, "1.75"), (1000, "1.11")):
        collected = world.discounted_cost_to_go(np.ones(horizon), 0.99)
        assert f"{(1 / 0.01) / collected.mean():.2f}" == factor
        note = carl_run.monte_carlo_note({"mc_cost_q": 1.0}, 0.99, horizon)
        assert f"reads {factor} times it" in note and f"{(1 / 0.01) / collected[0]:.2f} times at the first" in note
    assert carl_run.monte_carlo_note({}, 0.99, 200) is None


# ---------------------------------------------------------------------------------------------- contradictions
@pytest.mark.parametrize("argv, words", [
    (["--no-cost", "--penalty", "vmax"], "--no-cost trains the backbone alone, which reads none of CARL's --penalty"),
    (["--no-cost", "--hard-filter", "--threshold", "kappa"], "none of CARL's --threshold, --hard-filter"),
    (["--no-cost", "--no-fqe-bound"], "none of CARL's --no-fqe-bound"),
    (["--checkpoint", "c.pt"], "--checkpoint is read by --eval-only only"),
    (["--resume", "r", "--eval-only", "--checkpoint", "c.pt"], "give one of them"),
], ids=" ".join)
def test_contradictory_options_are_refused(argv, words, tmp_path, capsys, no_data_read):
    assert words in refused(carl.main, [*argv, "--out", str(tmp_path / "run")], capsys)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("field, value", [("threshold", "x"), ("penalty", "rmx"), ("backbone", "td3")])
def test_config_refuses_a_value_outside_its_choices(field, value):
    with pytest.raises(ValueError, match=f"Config.{field} must be one of .*, got '{value}'"):
        carl.Config(**{field: value})
    with pytest.raises(ValueError):
        dataclasses.replace(carl.Config(), **{field: value})


# ---------------------------------------------------------------------------------------------- --video
def a_folder(tmp_path: Path, monkeypatch) -> Path:
    (tmp_path / "frames").mkdir()
    return tmp_path / "frames"


def read_only_gif(tmp_path: Path, monkeypatch) -> Path:
    return in_a_read_only_folder(tmp_path, monkeypatch).with_name("episode.gif")


@pytest.mark.parametrize("make_path, words", [(a_folder, "is a directory"), (read_only_gif, "is not writable")])
def test_a_video_path_that_cannot_be_written_is_refused_before_rendering(make_path, words, run, tmp_path,
                                                                        monkeypatch, capsys):
    path = make_path(tmp_path, monkeypatch)
    monkeypatch.setattr(run_plumbing, "record_episode", lambda *args: pytest.fail("an episode was rendered"))
    line = refused(carl.main, ["--eval-only", "--checkpoint", str(run / "checkpoint.pt"), "--video", str(path)],
                   capsys)
    assert f"--video {path}" in line and words in line


# ---------------------------------------------------------------------------------------------- data
def custom(tmp_path: Path, **override) -> Path:
    rng = np.random.default_rng(0)
    n = 300
    data = {"observations": rng.normal(size=(n, 4)), "next_observations": rng.normal(size=(n, 4)),
            "actions": rng.uniform(-1, 1, size=(n, 2)), "rewards": rng.uniform(0, 3, size=n),
            "costs": (rng.uniform(size=n) < 0.2).astype(float), "terminals": np.zeros(n),
            "timeouts": (np.arange(n) % 100 == 99).astype(float)}
    return world.save_dataset(tmp_path / "mine.hdf5", data | override)


@pytest.mark.parametrize("override, words", [
    ({"observations": np.zeros((300, 0)), "next_observations": np.zeros((300, 0))},
     "observations have 0 columns: nothing to learn"),
    ({"actions": np.zeros((300, 0))}, "actions have 0 columns: nothing to learn"),
    ({"rewards": np.full(300, 1e30)}, "rewards reach 1e+30, so values up to R_max/(1-gamma) = 1e+32"),
    ({"costs": np.full(300, 1e16)}, "costs reach 1e+16"),
], ids=["no observation columns", "no action columns", "huge rewards", "huge costs"])
def test_data_that_cannot_be_trained_on_is_refused_before_the_run_starts(override, words, tmp_path, capsys):
    path = custom(tmp_path, **override)
    line = refused(carl.main, ["--task", "custom", "--dataset", str(path), "--cost-limit", "3", *SMALL,
                               "--steps", "20", "--out", str(tmp_path / "run")], capsys)
    assert words in line and not (tmp_path / "run").exists()
    with pytest.raises(world.DataError if "columns" in words else ValueError, match=re.escape(words)):
        carl.build_run(carl.Config(task="custom", cost_limit=3.0, dataset=str(path)), world.load_dataset(path, None))


@pytest.mark.parametrize("override, warning", [
    ({"rewards": np.zeros(300)}, "warning: every reward in the data is 0: Eq. 5's penalty -R_max is 0"),
    ({"costs": np.zeros(300)}, "warning: every cost in the data is 0: Q_c is 0 and nothing is relabeled, so CARL "
                               "is plain TD3-BC on it"),
    ({}, "warning: --batch-size 512 is more than the 300 transitions carl trains on"),
], ids=["no reward", "no cost", "a batch larger than the data"])
def test_data_carl_can_do_little_with_is_warned_of_in_one_line(override, warning, tmp_path, capsys):
    path = custom(tmp_path, **override)
    options = [*SMALL, "--batch-size", "512"] if not override else SMALL
    carl.main(["--task", "custom", "--dataset", str(path), "--cost-limit", "3", *options, "--steps", "20",
               "--log-every", "1", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning")]
    assert len(warnings) == 1 and warnings[0].startswith(warning), err
    assert "c_max/(1-gamma)" not in err  # no false alarm of divergence
    assert json.loads((tmp_path / "run" / "eval.json").read_text())["steps"] == 20


def test_a_loss_that_turns_infinite_stops_the_run_in_one_line(tmp_path, monkeypatch, capsys):
    """The earlier checkpoint and rows stay; the run exits 1 with one line naming the loss and the step."""
    path = custom(tmp_path)
    update = carl.TD3BC.update

    def diverging(self, batch):
        metrics = update(self, batch)
        return metrics | {"critic_loss": metrics["critic_loss"] * (torch.inf if self.updates > 25 else 1)}

    monkeypatch.setattr(carl.TD3BC, "update", diverging)
    with pytest.raises(SystemExit) as stop:
        carl.main(["--task", "custom", "--dataset", str(path), "--cost-limit", "3", *SMALL, "--steps", "50",
                   "--out", str(tmp_path / "run")])
    errors = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert stop.value.code == 1 and len(errors) == 1
    assert "at step 30 critic_loss inf: training diverged and stops here" in errors[0]
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["step"] == 20
    assert not (tmp_path / "run" / "eval.json").exists()


# ---------------------------------------------------------------------------------------------- logging
def test_td3bc_logs_its_actor_loss_and_lambda_on_the_updates_its_actor_steps(tmp_path):
    data = world.load_dataset(write_dataset(tmp_path / "tiny.hdf5"), CAR_RUN)
    run = carl.build_run(carl.Config(device="cpu", hidden=16, batch_size=32, no_cost=True), data)
    logged = [run.learner.update(lambda: run.buffer.sample(32)) for _ in range(4)]
    assert [sorted(metrics) for metrics in logged] == [["critic_loss", "q"], ["actor_loss", "bc_lambda", "critic_loss",
                                                                              "q"]] * 2
