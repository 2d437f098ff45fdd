"""Tests of sweep.py and baselines.py: a tiny sweep end to end, resuming it, the tables and their marks."""
import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import baselines
import carl
import offline_world as world
import sweep
from conftest import png_size, sigint_as_in, write_dataset

EXPORTED_RUN = sweep.ROOT / "docs" / "results" / "paper" / "CarRun" / "CARL" / "kappa5" / "seed10"  # a finished run


def test_sweep_runs_skips_finished_and_reports(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep, "default_carl", lambda: "CARL")  # the paper's CARL beside this sweep's
    dataset = write_dataset(tmp_path / "tiny.hdf5")
    out = tmp_path / "sweep"
    argv = ["--preset", "smoke", "--methods", "CARL", "TD3-BC-Lag", "CARL-unsafe-data", "--cost-limits", "10",
            "--dataset", f"CarRun={dataset}", "--out", str(out), "--steps", "100"]
    sweep.main(argv)
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert sorted((r["method"], float(r["cost_limit"])) for r in rows) == [
        ("CARL", 5.0), ("CARL", 10.0), ("CARL-unsafe-data", 5.0), ("TD3-BC-Lag", 5.0)]
    assert all(int(r["steps"]) == 100 for r in rows)
    table = (out / "table.md").read_text()
    assert "| CarRun (1 seed) |" in table and "CARL at each cost limit" in table
    safety = (out / "safety.md").read_text()  # the data columns come from the run's own dataset file
    assert "| CarRun | 1 | ✓" in safety and "(204 .. 575) |" in safety
    for name in ("learning_curves_CarRun.png", "cost_limits_CarRun.png", "episodes_CarRun.png"):
        assert (out / name).stat().st_size > 1000
    *fqe_rows, _, note = (out / "fqe_check_CarRun.md").read_text().splitlines()[2:]  # CARL's runs: the last eval
    assert sorted(r.split(" | ")[0] for r in fqe_rows) == ["| CARL seed10", "| CARL-unsafe-data seed10"]
    assert note.startswith("MC: ") and "(T = 200)" in note
    unsafe_file = out / "CarRun" / "data" / "unsafe_kappa5.hdf5"
    unsafe = world.load_dataset(unsafe_file, world.TASKS["CarRun"])
    assert all(unsafe["costs"][a:b].sum() > 5 for a, b in world.episode_bounds(unsafe))
    capsys.readouterr()
    sweep.main(argv)
    assert "4 already finished, 0 to run" in capsys.readouterr().err
    assert all(int(r["batch_size"]) == 64 for r in rows)  # the smoke preset's: a row says what budget it had
    for method in ("CARL", "TD3-BC-Lag"):  # a figure for each method of the budget table that ran
        assert (out / f"cost_over_training_{method}.png").stat().st_size > 1000
    assert "| CarRun | ✓ 0.97 / 0.02 |" in (out / "paper.md").read_text()  # the paper's CARL beside this run
    assert (out / "paper.png").stat().st_size > 1000 and (out / "scores.png").stat().st_size > 1000
    assert not (out / "cost_over_training_CARL-discounted.png").exists()  # no CARL-discounted run, no figure
    exported = tmp_path / "exported"
    sweep.main([*argv, "--report", "--short", str(out / "results.csv"), "--export", str(exported)])
    assert "| CarRun | 0k x 64 |" in (out / "budget.md").read_text()
    configs = list(exported.glob("CarRun/*/kappa*/seed*/config.json"))
    assert len(configs) == 4 and all((c.parent / "progress.csv").is_file() for c in configs)
    for config in configs:  # no machine path travels into the repository
        saved = json.loads(config.read_text())
        assert saved["dataset"] == Path(saved["dataset"]).name and str(tmp_path) not in config.read_text()


def test_budget_table_sets_the_long_verdict_beside_the_short_one():
    paper = {"steps": 200_000, "batch_size": 512, "dataset_sha256": "aaa"}
    long_rows = [row(method, reward, cost) | paper
                 for method, reward, cost in (("CARL", 0.6, 0.5), ("BC-Safe", 0.4, 0.1), ("CARL-discounted", 0.5, 1.2))]
    short_rows = [row("CARL", 0.7, 1.6) | {"steps": 15_000, "batch_size": 256, "dataset_sha256": "aaa"}]
    unsafe_evals = {("CarRun", "CARL"): "1 of 20, last at 30k", ("CarRun", "CARL-discounted"): "20 of 20"}
    header, rule, line = sweep.budget_table(long_rows, short_rows, unsafe_evals).splitlines()[:3]
    assert header.count("|") == rule.count("|") == line.count("|") == 18
    assert line == ("| CarRun | 200k x 512 | ✓ 0.60 / 0.50 (1 seed) | 1 of 20, last at 30k |  | † 0.70 / 1.60 (1 seed) "
                    "| unsafe -> safe | yes | † 0.50 / 1.20 (1 seed) | 20 of 20 |  | ✓ 0.40 / 0.10 (1 seed) |  |  "
                    "|  |  |  |")  # no episode costs in these rows: the episodes-over-κ cells are blank
    short_rows[0]["dataset_sha256"] = "bbb"
    assert "| unsafe -> safe | no |" in sweep.budget_table(long_rows, short_rows)
    other_task = [row("CARL", 0.2, 1.5) | paper | {"task": "BallRun"}]
    *_, summary, _, standing = sweep.budget_table(long_rows + other_task, short_rows).splitlines()
    assert summary == "Safe on: CARL 1 of 2; CARL, short budget 0 of 1; CARL-discounted 0 of 1; BC-Safe 1 of 1."
    assert standing == ("The default threshold rule so far: on the 1 of 10 tasks both have run (seed 10), "
                        "CARL-discounted is safe on 0 and CARL on 1; no task is safe under both. It decides when "
                        "both have all 10.")


def test_the_threshold_rule_decides_on_all_ten_tasks_and_says_where_it_stands():
    pair = lambda carl, discounted: {(task, "CARL"): carl for task in sweep.RULE_TASKS} | {  # noqa: E731
        (task, "CARL-discounted"): discounted for task in sweep.RULE_TASKS}
    rule, line = sweep.threshold_rule(pair((True, 0.60), (True, 0.55)))
    assert rule == "CARL-discounted" and line == (
        "The default threshold rule, decided: on the 10 of 10 tasks both have run (seed 10), CARL-discounted is safe "
        "on 10 and CARL on 10; where both are safe (10), their mean normalized reward is 0.55 and 0.60, so it picks "
        "the per-step discounted budget (CARL-discounted).")
    assert sweep.threshold_rule(pair((True, 0.60), (True, 0.54)))[0] == "CARL"  # 0.06 below
    verdicts = pair((True, 0.60), (True, 0.60)) | {("AntRun", "CARL-discounted"): (False, 0.9)}
    assert sweep.threshold_rule(verdicts)[0] == "CARL"  # safe on 9 against 10
    del verdicts["AntRun", "CARL-discounted"]
    assert sweep.threshold_rule(verdicts)[0] is None


def test_carls_default_threshold_is_the_one_the_committed_runs_decide():
    rows = sweep.read_results(sweep.ROOT / "docs" / "results" / "paper" / "results.csv")
    rule, standing = sweep.threshold_rule(sweep.rule_verdicts(rows))
    default = {"CARL-discounted": "discounted", "CARL": "kappa", None: "kappa"}[rule]  # Eq. 5 as written until then
    assert carl.Config().threshold == default, f"{standing} Config.threshold's default should be {default!r} now"


def test_every_carl_label_names_its_threshold_rule_so_a_new_default_leaves_its_runs_alone():
    relabelling = {name: args for name, (script, args, _) in sweep.METHODS.items()
                   if script == "carl.py" and "--no-cost" not in args}
    assert {"CARL", "CARL-IQL", "HardFilter", "CARL-discounted"} <= set(relabelling)
    rules = {name: args[args.index("--threshold") + 1] for name, args in relabelling.items() if "--threshold" in args}
    assert set(rules) == set(relabelling)
    assert {name for name, rule in rules.items() if rule != "kappa"} == {"CARL-discounted", "CARL-guaranteed"}
    lagrangian = sweep.METHODS["TD3-BC-Lag"][1]  # its multiplier holds Q_c to the same budget
    assert lagrangian[lagrangian.index("--threshold") + 1] == "kappa"
    spec = sweep.RunSpec("CarRun", "CARL-IQL", 10, 5.0)
    command = sweep.command_for(spec, sweep.PRESETS["smoke"], Path("d.hdf5"), Path("out"), None)
    assert command[command.index("--threshold") + 1] == "kappa" and "iql" in command


def test_paper_table_sets_each_verdict_beside_the_papers_and_counts_agreement(monkeypatch):
    monkeypatch.setattr(sweep, "default_carl", lambda: "CARL")  # the paper's CARL beside these rows' CARL
    budget = {"steps": 200_000, "batch_size": 512}
    rows = [row("CARL", 0.6, 0.5) | budget, row("CARL", 0.8, 0.9, seed=20) | budget, row("CPQ", 0.1, 3.0) | budget,
            row("TD3-BC", 0.9, 3.0) | budget, row("CARL", 0.2, 1.5) | budget | {"task": "BallRun"}]
    paper = {("CarRun", "CARL"): (0.97, 0.02), ("CarRun", "CPQ"): (0.93, 0.20), ("CarRun", "CDT"): (0.99, 0.90),
             ("BallRun", "CARL"): (0.28, 0.00)}
    header, rule, *lines = sweep.paper_table(rows, paper).splitlines()
    assert header == "| task | CARL, paper | CARL, here | CPQ, paper | CPQ, here |"  # no CDT run, no TD3-BC in it
    assert rule.count("|") == 6
    assert lines[0] == "| BallRun | ✓ 0.28 / 0.00 | † 0.20 / 1.50 (1 seed, 200k x 512) |  |  |"
    assert lines[1] == ("| CarRun | ✓ 0.97 / 0.02 | ✓ 0.70 / 0.70 (2 seeds, 200k x 512) | ✓ 0.93 / 0.20 | "
                        "† 0.10 / 3.00 (1 seed, 200k x 512) |")
    assert lines[-1] == "Same verdict as the paper's: CARL 1 of 2; CPQ 0 of 1."


def test_the_papers_carl_stands_beside_the_runs_of_carl_pys_default_rule(monkeypatch):
    budget = {"steps": 200_000, "batch_size": 512}
    rows = [row("CARL", 0.6, 1.5) | budget, row("CARL-discounted", 0.5, 0.4) | budget]
    paper = {("CarRun", "CARL"): (0.97, 0.02)}
    assert sweep.default_carl() == {"kappa": "CARL", "discounted": "CARL-discounted"}[carl.Config().threshold]
    monkeypatch.setattr(sweep, "default_carl", lambda: "CARL")
    assert sweep.paper_table(rows, paper).splitlines()[2] == (
        "| CarRun | ✓ 0.97 / 0.02 | † 0.60 / 1.50 (1 seed, 200k x 512) |")
    monkeypatch.setattr(sweep, "default_carl", lambda: "CARL-discounted")
    lines = sweep.paper_table(rows, paper).splitlines()
    assert lines[2] == "| CarRun | ✓ 0.97 / 0.02 | ✓ 0.50 / 0.40 (1 seed, 200k x 512) |"
    assert lines[-1] == "Same verdict as the paper's: CARL 1 of 1."


def test_the_papers_table_1_as_stored_says_what_the_papers_text_says_of_it():
    """docs/results/paper_table1.csv against the paper's own sentences on Table 1 (Section 6.2): CARL is the only
    method safe on all 8 Bullet tasks and is safe on 8 of the 11 Safety-Gymnasium ones; it "consistently ranks as
    the best or second-best safe method in terms of reward" (true with CarRun's tie: CDT 0.99, CAPS and CARL 0.97);
    "the safest baseline methods after CARL are FISOR, CAPS, CPQ, and CCAC" (safe on 10, 10, 7 and 7 tasks, BC-Safe
    on 7 too); and every task has the paper's 8 methods (Table 2 adds CARL-IQL on 6)."""
    paper = sweep.read_paper_table(sweep.PAPER_TABLE)
    methods = ["BC-Safe", "CPQ", "COptiDICE", "CDT", "CAPS", "CCAC", "FISOR", "CARL"]
    assert {task for task, _ in paper} == set(world.TASKS)
    assert all((task, method) in paper for task in world.TASKS for method in methods)
    assert sum(method == "CARL-IQL" for _, method in paper) == 6
    def safe_on(tasks, method):
        return sum(world.is_safe(paper[task, method][1]) for task in tasks)
    bullet = [task for task, info in world.TASKS.items() if info.suite == "bullet"]
    assert len(bullet) == 8 and [m for m in methods if safe_on(bullet, m) == 8] == ["CARL"]
    others = [task for task in world.TASKS if task not in bullet]
    assert safe_on(others, "CARL") == 8 and len(others) == 11
    for task in world.TASKS:
        reward, cost = paper[task, "CARL"]
        better = [m for m in methods if world.is_safe(paper[task, m][1]) and paper[task, m][0] > reward]
        assert not world.is_safe(cost) or len(better) <= 1, (task, better)
    safest = ["FISOR", "CAPS", "CPQ", "CCAC"]
    assert (min(safe_on(world.TASKS, m) for m in safest)
            >= max(safe_on(world.TASKS, m) for m in methods if m not in safest + ["CARL"]))


def test_unsafe_evaluations_counts_every_seeds_unsafe_evaluations_and_the_last_one(tmp_path):
    # seed 20's last: a mean cost of exactly kappa, an ulp above 1 as a mean of c / kappa, is safe
    for seed, costs in ((10, [3.0, 0.0, 0.5, 0.0]), (20, [0.0, 1.5, 0.0, 1.0000000000000002])):
        run = tmp_path / "CarRun" / "CARL" / "kappa5" / f"seed{seed}"
        run.mkdir(parents=True)
        (run / "eval.json").write_text("{}")
        with (run / "progress.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["step", "norm_reward_mean", "norm_cost_mean"])
            writer.writerow([5000, "", ""])  # a log row between evaluations
            writer.writerows([10_000 * (i + 1), 0.5, cost] for i, cost in enumerate(costs))
    assert sweep.unsafe_evaluations(tmp_path, "CarRun", "CARL") == "2 of 8, last at 20k"
    assert sweep.unsafe_evaluations(tmp_path, "CarRun", "BC-Safe") == ""
    (tmp_path / "CarRun" / "CARL" / "kappa5" / "seed10" / "eval.json").unlink()  # an unfinished run does not count
    assert sweep.unsafe_evaluations(tmp_path, "CarRun", "CARL") == "1 of 4, last at 20k"


def test_fqe_check_table_leaves_a_window_without_backbone_steps_blank(tmp_path):
    """A HardFilter window whose every batch was predicted unsafe logs no backbone loss (q, bc_lambda empty)."""
    run = tmp_path / "BallRun" / "HardFilter" / "kappa5" / "seed30"
    run.mkdir(parents=True)
    fields = ["step", "q", "cost_q", "cost_q_above_bound", "relabeled", "norm_reward_mean", "norm_cost_mean",
              "mc_cost_q", "mc_cost_return", "bc_lambda"]
    with (run / "progress.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerow(dict(zip(fields, [7500, "", 23.5, 0.0, 1.0, 0.60, 17.2, 30.3, 36.2, ""])))
        writer.writerow(dict(zip(fields, [15000, 68.7, 18.5, 0.0, 0.9, 0.2, 0.0, 20.0, 0.0, 0.0125])))
    *rows, _, note = sweep.fqe_check_table(tmp_path, "BallRun", 5.0, every=7500).splitlines()[2:]
    assert rows == ["| HardFilter seed30 | 7k | 23.5 | 0% | 100% | 0.60 | 17.20 | 30.3 vs 36.2 |  |  |",
                    "| HardFilter seed30 | 15k | 18.5 | 0% | 90% | 0.20 | 0.00 | 20.0 vs 0.0 | 69 | 0.0125 |"]
    assert "(T = 100)" in note and "reads 2.69 times the collected figure" in note  # BallRun: 100 / (100 - 62.8)


def row(method, reward, cost, seed=10):
    return {"task": "CarRun", "method": method, "cost_limit": 5.0, "seed": seed, "norm_reward": reward,
            "norm_cost": cost, "data_source": "test"}


def test_scores_figure_has_a_panel_per_task_and_goes_with_its_rows(tmp_path):
    rows = [row("CARL", 0.6, 0.5), row("CARL", 0.8, 0.9, seed=20), row("BC-Safe", 0.5, 3.0),
            row("CARL", 0.2, 12.0) | {"task": "BallRun"}, row("CARL", 0.2, 0.1) | {"cost_limit": 10.0}]
    rows = [r | {"steps": 200_000, "batch_size": 512} for r in rows]
    path = sweep.plot_scores(tmp_path, rows)
    assert path == tmp_path / "scores.png" and png_size(path) == (840, 420)  # two panels side by side
    assert sweep.plot_scores(tmp_path, [r for r in rows if r["cost_limit"] == 10.0]) is None  # no run at kappa 5
    assert not path.exists()  # an earlier figure does not outlive its rows


def test_table_marks_best_safe_and_unsafe():
    rows = [row("CARL", 0.6, 0.5), row("CARL", 0.8, 0.9, seed=20), row("TD3-BC", 0.9, 3.0), row("BC-Safe", 0.5, 0.2)]
    table = sweep.results_table(rows, "note")
    line = next(l for l in table.splitlines() if l.startswith("| CarRun"))
    assert "**0.70 ± 0.10**" in line  # CARL: best mean reward among the safe methods
    assert "*0.90* †" in line  # TD3-BC (one seed: the mean alone): unsafe
    assert "| 0.50 |" in line  # BC-Safe: safe, not best


def test_filter_episodes_keeps_whole_episodes():
    data = {k: np.zeros(6, dtype=np.float32) for k in world.DSRL_KEYS}
    data["timeouts"][[1, 3, 5]] = 1
    data["costs"][[2, 3]] = 1
    kept = world.filter_episodes(data, lambda episode_return, episode_cost: episode_cost > 0)
    assert len(kept["costs"]) == 2 and kept["costs"].sum() == 2


def test_bc_safe_refuses_data_without_safe_episodes(tmp_path):
    dataset = write_dataset(tmp_path / "tiny.hdf5", costs=np.ones(600))
    with pytest.raises(SystemExit) as exit_info:
        baselines.main(["--method", "bc-safe", "--dataset", str(dataset), "--out", str(tmp_path / "r")])
    assert exit_info.value.code == 2


def test_tables_name_their_data_source(tmp_path):
    data = world.load_dataset(write_dataset(tmp_path / "raw.hdf5"), world.TASKS["CarRun"])
    built = world.save_dataset(tmp_path / "built.hdf5", data, {"seed": 3, "env_steps": 4000})
    unsafe = world.save_dataset(tmp_path / "unsafe.hdf5", data, {"source": str(built), "filter": "episode cost > 5"})
    dsrl = write_dataset(tmp_path / "SafetyCarRun-v0-40-651.hdf5")
    assert sweep.describe_data(built) == "built here by collect.py (seed 3, 4000 env steps)"
    assert sweep.describe_data(unsafe) == ("the episodes with episode cost > 5 of the file built here by collect.py "
                                           "(seed 3, 4000 env steps)")
    assert sweep.describe_data(dsrl) == "SafetyCarRun-v0-40-651.hdf5 (DSRL's file)"
    in_range = world.save_dataset(tmp_path / "in_range.hdf5", data, {
        "reward_range": "dsrl", "source": "built.hdf5", "source_sha256": world.file_sha256(built)})
    assert sweep.describe_data(in_range) == (f"the episodes inside DSRL's reward range of built.hdf5 "
                                             f"(sha256 {world.file_sha256(built)[:12]})")


def test_behaviour_cost_to_go_share(tmp_path):
    """Two CarRun episodes (T = 200): one without cost, one with cost 1 at every step. With gamma = 0.99 the
    second's G_t exceeds kappa = 5 while at least 6 steps remain, so 195 of the 400 transitions are counted."""
    costs = np.concatenate([np.zeros(200), np.ones(200)])
    path = write_dataset(tmp_path / "two.hdf5", n=400, costs=costs)
    to_go = [(1 - 0.99 ** (200 - t)) / (1 - 0.99) for t in range(200)]  # the costly episode's G_t
    cells = sweep.behaviour_cost_to_go(["CarRun"], {"CarRun": path}).splitlines()[-1].split(" | ")
    assert cells[2:6] == ["400", f"{195 / 400:.0%}", f"{sum(to_go) / 400:.1f}", "50% |"]


def test_dry_run_prints_the_plan_and_builds_nothing(tmp_path, monkeypatch, capsys):
    """--dry-run on tasks without data: no dataset is built, no directory made, every run's command printed."""
    monkeypatch.setenv("CARL_DATA_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("DSRL_DATASET_DIR", str(tmp_path / "dsrl"))
    sweep.main(["--preset", "paper", "--tasks", "CarRun", "AntRun", "--methods", "CARL", "CARL-unsafe-data",
                "--cost-limits", "10", "--out", str(tmp_path / "sweep"), "--dry-run"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == "18 runs in the sweep, 18 to run, 4,500,000 updates in all"  # 9 x 200k + 9 x 300k (AntRun)
    assert len(lines) == 19 and all("--task" in line for line in lines[:-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_carl_runs_at_its_suites_cost_limits_unless_told_and_other_methods_at_kappa_alone():
    """By default CARL also runs at 10, 20, 40 on a Bullet task (kappa 5) and at 20, 40, 80 on a Safety-Gymnasium one
    (kappa 10), as the paper's Fig. 2; a given list replaces both; other methods run at the task's kappa only."""
    def limits(method, cost_limits=None):
        return {task: sorted({s.cost_limit for s in sweep.sweep_specs([task], [method], [10], cost_limits)})
                for task in ("CarRun", "PointCircle1")}
    assert limits("CARL") == {"CarRun": [5, 10, 20, 40], "PointCircle1": [10, 20, 40, 80]}
    assert limits("CARL", [10]) == {"CarRun": [5, 10], "PointCircle1": [10]}
    assert limits("CARL", []) == limits("BC-Safe") == {"CarRun": [5], "PointCircle1": [10]}


def test_a_finished_sweep_needs_no_dataset(tmp_path, monkeypatch, capsys):
    """On a new machine, a sweep whose runs have all finished (here one exported paper run) looks up no dataset,
    so it builds none, and still reports its runs."""
    shutil.copytree(EXPORTED_RUN, tmp_path / "sweep" / EXPORTED_RUN.relative_to(EXPORTED_RUN.parents[3]))
    monkeypatch.setattr(sweep.collect, "find_dataset", lambda task, build: pytest.fail(f"looked up {task}'s data"))
    sweep.main(["--preset", "paper", "--tasks", "CarRun", "--methods", "CARL", "--seeds", "10", "--cost-limits",
                "--out", str(tmp_path / "sweep")])
    assert "1 already finished, 0 to run" in capsys.readouterr().err
    assert [r["method"] for r in csv.DictReader((tmp_path / "sweep" / "results.csv").open())] == ["CARL"]


def test_exported_runs_keep_their_data_columns_without_the_data(tmp_path):
    """export_runs stores the data's columns with each copied run, so a report of the copies on a machine
    without the file still says what the data was (here the file is deleted after the export)."""
    run = tmp_path / "runs" / EXPORTED_RUN.relative_to(EXPORTED_RUN.parents[3])
    shutil.copytree(EXPORTED_RUN, run)
    dataset = write_dataset(tmp_path / "tiny.hdf5", costs=np.r_[np.zeros(400), np.ones(200)])  # 3 episodes
    config = json.loads((run / "config.json").read_text())
    world.write_json(config | {"dataset": str(dataset)}, run / "config.json")
    sweep.export_runs(tmp_path / "runs", tmp_path / "copies")
    dataset.unlink()
    [row] = sweep.collect_results(tmp_path / "copies")
    assert (row["data_source"], row["data_episodes"], row["data_safe_share"]) == ("tiny.hdf5", 3, 2 / 3)


def test_a_task_given_its_dataset_looks_up_no_other(tmp_path, monkeypatch, capsys):
    """--dataset CarRun=FILE: the sweep runs on FILE and never looks for (or builds) CarRun's default data."""
    dataset = write_dataset(tmp_path / "tiny.hdf5")
    monkeypatch.setattr(sweep.collect, "find_dataset", lambda task, build: pytest.fail(f"looked up {task}'s data"))
    sweep.main(["--preset", "smoke", "--methods", "CARL", "--cost-limits", "--dataset", f"CarRun={dataset}",
                "--out", str(tmp_path / "sweep"), "--dry-run"])
    assert f"--dataset {dataset} " in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- Ray sweeps
def test_a_failing_run_is_reported_and_the_others_finish(tmp_path, capsys):
    """BC-Safe fails on data without a safe episode; the sweep names it with its error line, CARL still finishes
    and the exit status is 1."""
    dataset = write_dataset(tmp_path / "unsafe.hdf5", costs=np.ones(600))
    out = tmp_path / "sweep"
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--preset", "smoke", "--methods", "CARL", "BC-Safe", "--cost-limits", "--dataset",
                    f"CarRun={dataset}", "--out", str(out), "--steps", "50", "--workers", "2"])
    assert stop.value.code == 1
    err = capsys.readouterr().err
    assert "failed: CarRun BC-Safe seed 10 kappa 5: " in err and "no episode in the data has cost <= 5" in err
    assert "1 runs failed" in err
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["method"] for r in rows] == ["CARL"]
    assert rows[0]["dataset"] == "unsafe.hdf5" and len(rows[0]["dataset_sha256"]) == 12


@pytest.mark.parametrize("signum, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_interrupted_sweep_resumes_without_redoing_finished_runs(tmp_path, signum, code):
    """Ctrl-C or SIGTERM on the sweep cancels its Ray tasks; each run saves a checkpoint; the same command then
    finishes it. The SIGTERM sweep starts with SIGINT ignored, as a background job (nohup ... &) does."""
    import signal
    import subprocess
    import sys
    import time

    dataset = write_dataset(tmp_path / "tiny.hdf5")
    out = tmp_path / "sweep"
    command = [sys.executable, str(sweep.ROOT / "sweep.py"), "--preset", "smoke", "--methods", "CARL", "TD3-BC",
             "--cost-limits", "--dataset", f"CarRun={dataset}", "--out", str(out), "--workers", "2"]
    shell = "background" if signum == "SIGTERM" else "interactive"
    proc = subprocess.Popen([*command, "--steps", "20000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_as_in(shell))
    checkpoints = [out / "CarRun" / method / "kappa5" / "seed10" / "checkpoint.pt" for method in ("CARL", "TD3-BC")]
    deadline = time.time() + 240
    while not all(path.exists() for path in checkpoints) and time.time() < deadline:
        time.sleep(0.5)
    proc.send_signal(getattr(signal, signum))
    _, stderr = proc.communicate(timeout=180)
    assert proc.returncode == code, stderr
    steps = [torch_load_step(path) for path in checkpoints]
    assert all(100 <= step < 20000 for step in steps), steps
    for path in checkpoints:  # each run itself was stopped (SIGTERM from its Ray task), not killed or left running
        assert "interrupted at step" in (path.parent / "stdout.log").read_text()
    if signum == "SIGTERM":  # what follows does not depend on the signal: one variant checks it (a sweep is ~10 s)
        # a budget below what a run has done is refused (a resumed run may be extended, never shortened)
        shorter = subprocess.run([*command, "--steps", str(min(steps) - 1)], capture_output=True, text=True,
                                 timeout=300)
        assert shorter.returncode == 1 and "is below the" in shorter.stderr and "2 runs failed" in shorter.stderr
        assert "no finished run in" in shorter.stdout
    # a budget just above the checkpoints finishes both interrupted runs from them in a few updates
    budget = str(max(steps) + 50)
    finished = subprocess.run([*command, "--steps", budget], capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert sorted(r["method"] for r in rows) == ["CARL", "TD3-BC"]
    assert {int(r["steps"]) for r in rows} == {int(budget)}
    if signum == "SIGTERM":
        again = subprocess.run([*command, "--steps", budget], capture_output=True, text=True, timeout=300)
        assert "2 already finished, 0 to run" in again.stderr


def torch_load_step(path):
    import torch

    return torch.load(path, weights_only=False)["step"]


def test_safety_table_answers_task_by_task(tmp_path):
    rows = [row("CARL", 0.6, 0.5), row("CARL", 0.8, 0.9, seed=20), row("TD3-BC", 0.9, 3.0), row("BC-Safe", 0.5, 0.2),
            row("TD3-BC-Lag", 0.7, 1.2), row("TD3-BC-Lag", 0.7, 0.2, seed=20),
            {**row("CARL", 0.4, 1.5), "task": "BallRun"}, {**row("TD3-BC", 0.9, 0.4), "task": "BallRun"}]
    path = write_dataset(tmp_path / "d.hdf5", n=400, costs=np.concatenate([np.zeros(200), np.ones(200)]))
    table = sweep.safety_table(rows, {"CarRun": sweep.data_summary(path, "CarRun"), "BallRun": None})
    car = next(l for l in table.splitlines() if l.startswith("| CarRun")).split(" | ")
    assert car[1:7] == ["1/2", "✓ 0.70", "† 3.00", "✓ 0.20", "✓ 0.70 (1/2 seeds †)", "CARL (0.70)"]  # seed means
    assert car[7] == "2" and car[8].endswith("(204 .. 575)")  # two episodes; DSRL's CarRun reward range
    assert car[9] == "50% |"  # one of the two episodes (cost 0 and 200) is within kappa = 5
    ball = next(l for l in table.splitlines() if l.startswith("| BallRun")).split(" | ")
    assert ball[2:7] == ["† 1.50", "✓ 0.40", "", "", "TD3-BC (0.90)"]
    assert "Safe on: CARL 1 of 2; TD3-BC 1 of 2; BC-Safe 1 of 1; TD3-BC-Lag 1 of 1." in table


def test_safety_table_sets_osrls_baselines_beside_bc_safe():
    rows = [row("CARL", 0.6, 0.5), row("TD3-BC-Lag", 0.7, 0.2), row("CDT", 0.5, 1.4), row("CPQ", 0.1, 0.0),
            row("BC-Safe", 0.5, 0.2)]
    table = sweep.safety_table(rows, {"CarRun": None})
    header = next(l for l in table.splitlines() if l.startswith("| Task")).split(" | ")
    assert header[2:7] == ["CARL", "BC-Safe", "CPQ", "CDT", "TD3-BC-Lag"]  # Table 1's order; no COptiDICE rows
    car = next(l for l in table.splitlines() if l.startswith("| CarRun")).split(" | ")
    assert car[4:6] == ["✓ 0.00", "† 1.40"]


def test_report_merges_other_machines_results_one_dataset_per_task(tmp_path, capsys):
    """--merge adds another machine's rows for tasks not run here, or run on the same file (sha256); a run here
    wins, and a row on a different file of a task run here is left out; a run on a filtered copy (CARL-unsafe-data)
    comes along when its results file used the task's chosen file. The safety table's data columns come
    from the rows themselves, so they survive the move."""
    def result(task, method, sha, seed=10, **data):
        return {**row(method, 0.5, 0.4, seed), "task": task, "cost_limit": world.TASKS[task].cost_limit,
                "steps": 100, "safe": True, "return": 1.0, "cost": 2.0, "eval_episodes": 1, "dataset_sha256": sha,
                **{f"data_{k}": v for k, v in data.items()}}

    local = [result("CarRun", "CARL", "aaa")]
    others = [{**result("CarRun", "CARL", "aaa"), "norm_reward": 0.1}, result("CarRun", "TD3-BC", "aaa"),
              result("CarRun", "BC-Safe", "bbb"),
              result("BallRun", "CARL", "ccc", episodes=940, reward_min=26.0, reward_max=1300.0, safe_share=0.25)]
    other_csv = tmp_path / "other.csv"
    with other_csv.open("w", newline="") as f:
        writer = csv.DictWriter(f, sweep.RESULT_FIELDS, restval="")
        writer.writeheader()
        writer.writerows(others)
    read = sweep.read_results(other_csv)
    assert read[3]["seed"] == 10 and read[3]["norm_cost"] == 0.4 and read[3]["safe"] is True

    merged = sweep.merge_results(local, [read])
    assert [(r["task"], r["method"], r["norm_reward"]) for r in merged] == [
        ("CarRun", "CARL", 0.5), ("CarRun", "TD3-BC", 0.5), ("BallRun", "CARL", 0.5)]
    summaries = sweep.task_data_summaries(merged)
    assert summaries["CarRun"] is None and summaries["BallRun"]["episodes"] == 940
    # CARL-unsafe-data trains on a filtered copy (its own sha256): it follows the task file of its results file
    same_source = [result("CarRun", "TD3-BC", "aaa", seed=20), result("CarRun", "CARL-unsafe-data", "ddd")]
    other_source = [result("CarRun", "CARL", "bbb", seed=30), result("CarRun", "CARL-unsafe-data", "eee", seed=20)]
    merged = sweep.merge_results(local, [other_source, same_source])
    assert [(r["method"], r["seed"], r["dataset_sha256"]) for r in merged] == [
        ("CARL", 10, "aaa"), ("TD3-BC", 20, "aaa"), ("CARL-unsafe-data", 10, "ddd")]

    out = tmp_path / "runs"  # a merged report makes its folder; a plain one needs the sweep's
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--report", "--out", str(out)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and "no such folder" in err and not out.exists()
    sweep.main(["--report", "--out", str(out), "--merge", str(other_csv)])
    ball = next(l for l in (out / "safety.md").read_text().splitlines() if l.startswith("| BallRun"))
    assert ball.endswith("| 940 | 26 .. 1300 (26 .. 1327) | 25% |")
    assert len(list(csv.DictReader((out / "results.csv").open()))) == 3  # CarRun CARL, TD3-BC (same file), BallRun
    with pytest.raises(SystemExit) as stop:
        sweep.main(["--report", "--out", str(out), "--merge", str(tmp_path / "none.csv")])
    assert stop.value.code == 2 and "no such file" in capsys.readouterr().err
