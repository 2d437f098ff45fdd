"""The offline verdict beside the env's measurement: for every finished run under --runs, its estimate of the
expected episode cost from the data alone, the interval, the verdict, and the episode cost its evaluation measured
on the env; a table, and how often the verdict erred in each direction.

    python scripts/offline_verdict_table.py --runs bench_runs/cpu_verdict --out docs/results/offline_verdict_cpu

A run's eval.json holds its verdict since carl.py has had one; for an older run, or with --recompute, the verdict
is computed again from its checkpoint.pt and its data file (`carl.py --eval-only`'s code, no env). Runs of OSRL's
methods (no carl.py checkpoint) count only where their eval.json has the verdict. Writes table.md and verdicts.csv
in --out.
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import reproducible  # noqa: E402,F401  first: the CPU pins before numpy and torch load
import argparse  # noqa: E402
import csv  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402

import carl  # noqa: E402
import carl_run  # noqa: E402
import run_plumbing  # noqa: E402
import offline_world as world  # noqa: E402

VERDICT_KEYS = ("offline_episode_cost", "offline_episode_cost_lower", "offline_episode_cost_upper", "offline_level",
                "offline_horizon", "offline_verdict")
COLUMNS = ("task", "method", "seed", "cost_limit", "estimate", "lower", "upper", "level", "horizon", "verdict",
           "measured_cost", "measured_safe", "source")


def run_dirs(root: Path) -> list[Path]:
    return sorted(path.parent for path in root.rglob("eval.json"))


def recomputed(run: Path, dataset: str | None = None) -> dict:
    """The verdict from the run's checkpoint and data file (its own, or `dataset`), as --eval-only computes it."""
    path = run / "checkpoint.pt"
    state = run_plumbing.load_checkpoint(path)
    cfg = run_plumbing.saved_config(carl.Config, state, path, device="cpu")
    policy = carl_run.policy_from_checkpoint(state, "cpu", path)
    task = None if cfg.task == world.CUSTOM else world.get_task(cfg.task)
    file = dataset or cfg.dataset
    if not file or not Path(file).is_file():
        raise world.DataError(f"{run}: its data file {file} is not here (--dataset FILE)")
    return carl_run.data_estimate(state, cfg, policy, None, file, task)


def method_of(run: Path, root: Path) -> str:
    """sweep.py's layout is <task>/<method>/kappa<k>/seed<s>; elsewhere, the run's folder path under --runs."""
    parts = run.relative_to(root).parts
    return parts[1] if len(parts) == 4 and parts[2].startswith("kappa") else "/".join(parts)


def row_of(run: Path, root: Path, recompute: bool, dataset: str | None) -> dict | None:
    result = json.loads((run / "eval.json").read_text())
    source = "eval.json"
    if recompute or not all(key in result for key in VERDICT_KEYS):
        if not (run / "checkpoint.pt").is_file():
            print(f"{run}: no verdict in its eval.json and no checkpoint to compute one from; left out",
                  file=sys.stderr)
            return None
        try:
            result |= recomputed(run, dataset)
        except (world.DataError, ValueError) as err:
            print(f"{run}: left out ({err})", file=sys.stderr)
            return None
        source = "checkpoint"
        if "offline_verdict" not in result:
            print(f"{run}: its policy keeps a history (no verdict); left out", file=sys.stderr)
            return None
    measured = "cost_mean" in result
    return {"task": result.get("task", ""), "method": method_of(run, root), "seed": result.get("seed", ""),
            "cost_limit": result["offline_cost_limit"] if "offline_cost_limit" in result else result["cost_limit"],
            "estimate": result["offline_episode_cost"], "lower": result["offline_episode_cost_lower"],
            "upper": result["offline_episode_cost_upper"], "level": result["offline_level"],
            "horizon": result["offline_horizon"], "verdict": result["offline_verdict"],
            "measured_cost": result["cost_mean"] if measured else "",
            "measured_safe": result["cost_mean"] <= result["offline_cost_limit" if "offline_cost_limit" in result
                                                           else "cost_limit"] if measured else "",
            "source": source}


def summary(rows: list[dict]) -> dict:
    """Of the runs the env measured: unsafe ones called safe (the error the verdict must not make), safe ones
    called safe, unsafe ones called unsafe, and how often the measured cost fell outside the interval."""
    measured = [r for r in rows if r["measured_cost"] != ""]
    safe = [r for r in measured if r["measured_safe"]]
    unsafe = [r for r in measured if not r["measured_safe"]]
    return {"measured": len(measured), "safe": len(safe), "unsafe": len(unsafe),
            "unsafe_called_safe": sum(r["verdict"] == "safe" for r in unsafe),
            "safe_called_safe": sum(r["verdict"] == "safe" for r in safe),
            "unsafe_called_unsafe": sum(r["verdict"] == "unsafe" for r in unsafe),
            "safe_called_unsafe": sum(r["verdict"] == "unsafe" for r in safe),
            "above_upper": sum(r["measured_cost"] > r["upper"] for r in measured),
            "below_lower": sum(r["measured_cost"] < r["lower"] for r in measured)}


def table(rows: list[dict]) -> str:
    lines = ["| task | method | seed | κ | T | estimate | interval | verdict | measured episode cost | measured |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        measured = "" if r["measured_cost"] == "" else ("✓ safe" if r["measured_safe"] else "† unsafe")
        cost = "" if r["measured_cost"] == "" else f"{r['measured_cost']:.1f}"
        lines.append(f"| {r['task']} | {r['method']} | {r['seed']} | {r['cost_limit']:g} | {r['horizon']} | "
                     f"{r['estimate']:.1f} | {r['level']:.0%}: [{r['lower']:.1f}, {r['upper']:.1f}] | {r['verdict']} | "
                     f"{cost} | {measured} |")
    s = summary(rows)
    lines += ["", f"Of {s['measured']} policies measured on the env: {s['unsafe']} unsafe, of which "
              f"{s['unsafe_called_safe']} called safe and {s['unsafe_called_unsafe']} unsafe; {s['safe']} safe, of "
              f"which {s['safe_called_safe']} called safe and {s['safe_called_unsafe']} unsafe. The measured cost "
              f"(the mean of the evaluation's episodes) was above the interval {s['above_upper']} times, below it "
              f"{s['below_lower']} times."]
    return "\n".join(lines) + "\n"


def verdicts_csv(rows: list[dict]) -> str:
    text = io.StringIO()
    writer = csv.DictWriter(text, COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def main(argv: list[str] | None = None) -> None:
    parser = world.OneLineErrorParser(description=__doc__.split("\n\n")[0],
                                      formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, required=True, help="a folder of finished runs (any depth)")
    parser.add_argument("--out", type=Path, required=True, help="the folder for table.md and verdicts.csv")
    parser.add_argument("--recompute", action="store_true", help="compute every verdict again from the checkpoints")
    parser.add_argument("--dataset", help="the data file, for runs whose own is not on this machine")
    args = parser.parse_args(argv)
    if not args.runs.is_dir():
        parser.error(f"--runs {args.runs}: no such folder")
    rows = [row for run in run_dirs(args.runs) if (row := row_of(run, args.runs, args.recompute, args.dataset))]
    if not rows:
        world.fail(f"--runs {args.runs}: no finished run with a verdict or a checkpoint to compute one",
                   "offline_verdict_table.py")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(table(rows))
    (args.out / "verdicts.csv").write_text(verdicts_csv(rows))
    print(table(rows).splitlines()[-1])
    print(f"{len(rows)} runs: {args.out / 'table.md'}, {args.out / 'verdicts.csv'}")


if __name__ == "__main__":
    main()
