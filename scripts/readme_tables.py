"""Put the committed reports' result tables into the README and docs/results.md, after a `sweep.py --report
... --export/--merge`.

docs/results.md holds three reports' tables as they are: the paper-budget table (docs/results/paper/budget.md),
the side-by-side with the paper's Table 1 (docs/results/table1_side_by_side/paper.md) and the cpu preset's table
(docs/results/cpu_readme/safety.md). The README holds one table made from the committed files alone: per
paper-budget task, the paper's CARL (docs/results/paper_table1.csv) beside this project's CARL (the runs of
carl.py's default --threshold rule, sweep.default_carl) and BC-Safe and the best safe other method at that budget
(budget.md's cells, copied as they are).

Each table replaces the table in its file that begins with the same two header cells (columns may have been added),
and its summary line ("Safe on: ...", "Same verdict as the paper's: ...") replaces the start of the paragraph after
it; the paragraph's own sentences after the summary stay. The rest of each file is left as it is.
tests/test_readme.py checks that the files and the reports agree; this makes them agree.

    python scripts/readme_tables.py            # rewrite README.md and docs/results.md, naming the tables that changed
    python scripts/readme_tables.py --check    # exit 1 where a table differs, writing nothing
"""
from __future__ import annotations

import argparse
import csv
import re
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sweep  # noqa: E402

BUDGET = "docs/results/paper/budget.md"
SIDE_BY_SIDE = "docs/results/table1_side_by_side/paper.md"
CPU = "docs/results/cpu_readme/safety.md"
PAPER_CSV = "docs/results/paper_table1.csv"
# report file -> the option of the sweep.py --report command (quoted in the file that holds it) that wrote it
REPORTS = {BUDGET: "--export docs/results/paper",
           SIDE_BY_SIDE: "--out docs/results/table1_side_by_side",
           CPU: "--out docs/results/cpu_readme"}
README_TABLE = "the README's table"  # made by readme_table() from BUDGET and PAPER_CSV
# file -> the tables it holds
TARGETS = {"README.md": [README_TABLE], "docs/results.md": list(REPORTS)}
SUMMARY = re.compile(r"^(Safe on|Same verdict as the paper's): .*?\d+ of \d+\.")  # the report's line, in a paragraph
WIDTH = 117  # the prose lines


def others(carl_here: str) -> list[str]:
    """budget.md's methods that are candidates for "best other safe" beside `carl_here`: the other threshold rule
    and TD3-BC-Lag."""
    return [method for method in (*sweep.RULE_METHODS, "TD3-BC-Lag") if method != carl_here]


def table_and_summary(report_text: str) -> tuple[list[str], str]:
    """A report's table rows and the summary line that follows them."""
    lines = report_text.splitlines()
    rows = [line for line in lines if line.startswith("|")]
    after = lines[lines.index(rows[-1]) + 1:]
    return rows, next(line for line in after if line.strip())


def cells(row: str) -> list[str]:
    """A markdown table row's cells, stripped."""
    return [cell.strip() for cell in row.strip().strip("|").split("|")]


def records(rows: list[str]) -> list[dict[str, str]]:
    """A markdown table (header, rule, rows) as one dict per row, keyed by the header's cells."""
    header = cells(rows[0])
    return [dict(zip(header, cells(row))) for row in rows[2:]]


def reward(cell: str) -> float:
    """The reward of a cell such as '✓ 0.85 / 0.00 (1 seed)'."""
    return float(cell.split()[1])


RESULTS_CSV = "docs/results/paper/results.csv"  # the runs behind budget.md's cells
NAMES = {"CARL": "CARL, Eq. 5 as written", "CARL-discounted": "CARL, per-step budget"}  # the README's method names


def unrounded_reward(task: str, method: str, updates: str, cell: str, root: Path = ROOT) -> float:
    """The mean normalized reward behind a budget.md cell, from results.csv's runs of `method` on `task` at the
    cell's budget (`updates`, e.g. '200k x 512'), so that two cells that round alike are still ordered; the cell's
    own rounded reward where results.csv does not hold exactly the cell's seeds."""
    steps, batch = updates.replace("k", "000").split(" x ")
    with open(root / RESULTS_CSV, newline="") as file:
        rewards = [float(row["norm_reward"]) for row in csv.DictReader(file)
                   if (row["task"], row["method"], row["steps"], row["batch_size"]) == (task, method, steps, batch)]
    seeds = int(cell.rsplit("(", 1)[1].split()[0]) if "(" in cell else None
    mean = sum(rewards) / len(rewards) if rewards else None
    if mean is None or len(rewards) != seeds or f"{mean:.2f}" != f"{reward(cell):.2f}":
        return reward(cell)
    return mean


def paper_carl(root: Path = ROOT) -> dict[str, str]:
    """The paper's Table 1 CARL cell per task, '✓ reward / cost' (safe iff the normalized cost is <= 1)."""
    with open(root / PAPER_CSV, newline="") as file:
        return {row["task"]: f"{'✓' if float(row['norm_cost_mean']) <= 1 else '†'} "
                             f"{row['norm_reward_mean']} / {row['norm_cost_mean']}"
                for row in csv.DictReader(file) if row["method"] == "CARL" and row["paper_table"] == "1"}


def readme_table(root: Path = ROOT, carl_here: str | None = None) -> tuple[list[str], str]:
    """The README's table and its summary line, from budget.md's cells and the paper's Table 1; "CARL, here" is
    `carl_here`'s column (default: carl.py's default rule, sweep.default_carl)."""
    carl_here = carl_here or sweep.default_carl()
    candidates = others(carl_here)
    budget = records(table_and_summary((root / BUDGET).read_text())[0])
    paper = paper_carl(root)
    header = ["task", "updates x batch", "CARL, paper", "CARL (default), here", "BC-Safe, here",
              "best other safe, here"]
    rows = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    safe = {"CARL, paper": [], "CARL (default), here": [], "BC-Safe, here": [], **{method: [] for method in candidates}}
    for row in budget:
        task = row["task"]
        if task not in paper:
            raise ValueError(f"{PAPER_CSV} has no Table 1 CARL row for {task}")
        ran = {method: row.get(method, "") for method in candidates if row.get(method, "")}
        best = max((method for method, cell in ran.items() if cell.startswith("✓")),
                   key=lambda method: unrounded_reward(task, method, row["updates x batch"], ran[method], root),
                   default=None)
        other = f"{NAMES.get(best, best)} {ran[best]}" if best else "none safe" if ran else "not run"
        line = [task, row["updates x batch"], paper[task], row[carl_here] or "not run", row["BC-Safe"] or "not run",
                other]
        rows.append("| " + " | ".join(line) + " |")
        for name, cell in [("CARL, paper", paper[task]), ("CARL (default), here", row[carl_here]),
                           ("BC-Safe, here", row["BC-Safe"]), *ran.items()]:
            if cell:
                safe[name].append(cell.startswith("✓"))
    counts = [f"{NAMES.get(name, name)} {sum(verdicts)} of {len(verdicts)}" for name, verdicts in safe.items()
              if verdicts]
    shown, others_only = counts[:3], counts[3:]  # the table's columns, then budget.md's (its cells, linked)
    summary = "Safe on: " + "; ".join(shown) + ("; in budget.md's columns, " + "; ".join(others_only)
                                                 if others_only else "") + "."
    return rows, summary


def table_for(source: str, root: Path = ROOT) -> tuple[list[str], str]:
    """The rows and summary line that `source` (a report, or README_TABLE) puts into its file."""
    return readme_table(root) if source == README_TABLE else table_and_summary((root / source).read_text())


def replace_table(text: str, rows: list[str], summary: str) -> str:
    """The text with the table whose first two header cells are rows[0]'s, and its summary, replaced."""
    lines = text.splitlines()
    anchor = "|".join(rows[0].split("|")[:3]) + "|"
    starts = [i for i, line in enumerate(lines) if line.startswith(anchor)]
    if len(starts) != 1:
        raise ValueError(f"{len(starts)} tables begin with {anchor!r}; expected one")
    start = end = starts[0]
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    first = end
    while first < len(lines) and not lines[first].strip():
        first += 1
    last = first
    while last < len(lines) and lines[last].strip():
        last += 1
    paragraph = " ".join(lines[first:last])
    old_summary = SUMMARY.match(paragraph)
    if old_summary is None:
        raise ValueError(f"the paragraph after the {anchor!r} table does not start with a summary line")
    new_paragraph = summary + paragraph[old_summary.end():]
    wrapped = lines[first:last] if new_paragraph == paragraph else textwrap.wrap(  # the same words keep their lines
        new_paragraph, WIDTH, break_long_words=False, break_on_hyphens=False)
    new_lines = lines[:start] + rows + lines[end:first] + wrapped + lines[last:]
    return "\n".join(new_lines) + ("\n" if text.endswith("\n") else "")


def refresh(text: str, sources: list[str], root: Path = ROOT) -> tuple[str, list[str]]:
    """The text with each source's table put in, and the sources whose table changed."""
    changed = []
    for source in sources:
        updated = replace_table(text, *table_for(source, root))
        if updated != text:
            changed.append(source)
        text = updated
    return text, changed


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 where a table differs; write nothing")
    parser.add_argument("--root", type=Path, default=ROOT,
                        help="the folder whose README.md and docs/results.md to check or rewrite (default: the "
                             "repository's); the reports are always the repository's")
    args = parser.parse_args(argv)
    differ = []
    for target, sources in TARGETS.items():
        path = args.root / target
        try:
            text, changed = refresh(path.read_text(), sources)
        except (OSError, ValueError) as err:
            print(f"error: {target}: {err}", file=sys.stderr)
            raise SystemExit(2)
        differ += [(target, source) for source in changed]
        if changed and not args.check:
            path.write_text(text)
    verb = "differs" if args.check else "updated"
    print("\n".join(f"{verb}: {target} from {source}" for target, source in differ)
          or ("the tables are the reports'" if args.check else "nothing to update"))
    raise SystemExit(1 if args.check and differ else 0)


if __name__ == "__main__":
    main()
