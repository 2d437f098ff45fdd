"""Put the committed reports' result tables into the README, after a `sweep.py --report ... --export/--merge`.

Each report's table replaces the README's table that begins with the same two header cells (columns may have been
added), and its summary line ("Safe on: ...", "Same verdict as the paper's: ...") replaces the start of the
paragraph after it; the paragraph's own sentences after the summary stay. The rest of the README is left as it is.
tests/test_readme.py checks that the README and the reports agree; this makes them agree.

    python scripts/readme_tables.py            # rewrite README.md, naming the tables that changed
    python scripts/readme_tables.py --check    # exit 1 where a table differs, writing nothing
"""
from __future__ import annotations

import argparse
import re
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# report file -> the option of the sweep.py --report command (quoted in the README) that wrote it
REPORTS = {"docs/results/paper/budget.md": "--export docs/results/paper",
           "docs/results/table1_side_by_side/paper.md": "--out docs/results/table1_side_by_side",
           "docs/results/cpu_readme/safety.md": "--out docs/results/cpu_readme"}
SUMMARY = re.compile(r"^(Safe on|Same verdict as the paper's): .*?\d+ of \d+\.")  # the report's line, in a paragraph
WIDTH = 117  # the README's prose lines


def table_and_summary(report_text: str) -> tuple[list[str], str]:
    """A report's table rows and the summary line that follows them."""
    lines = report_text.splitlines()
    rows = [line for line in lines if line.startswith("|")]
    after = lines[lines.index(rows[-1]) + 1:]
    return rows, next(line for line in after if line.strip())


def replace_table(readme: str, rows: list[str], summary: str) -> str:
    """The README with the table whose first two header cells are rows[0]'s, and its summary, replaced."""
    lines = readme.splitlines()
    anchor = "|".join(rows[0].split("|")[:3]) + "|"
    starts = [i for i, line in enumerate(lines) if line.startswith(anchor)]
    if len(starts) != 1:
        raise ValueError(f"{len(starts)} tables in the README begin with {anchor!r}; expected one")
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
        raise ValueError(f"the paragraph after the README's {anchor!r} table does not start with a summary line")
    new_paragraph = summary + paragraph[old_summary.end():]
    wrapped = lines[first:last] if new_paragraph == paragraph else textwrap.wrap(  # the same words keep their lines
        new_paragraph, WIDTH, break_long_words=False, break_on_hyphens=False)
    new_lines = lines[:start] + rows + lines[end:first] + wrapped + lines[last:]
    return "\n".join(new_lines) + ("\n" if readme.endswith("\n") else "")


def refresh(readme: str, root: Path = ROOT) -> tuple[str, list[str]]:
    """The README with every report's table put in, and the reports whose table changed."""
    changed = []
    for report in REPORTS:
        updated = replace_table(readme, *table_and_summary((root / report).read_text()))
        if updated != readme:
            changed.append(report)
        readme = updated
    return readme, changed


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 where a table differs; write nothing")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md", help="the README (default: the repo's)")
    args = parser.parse_args(argv)
    try:
        readme, changed = refresh(args.readme.read_text())
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2)
    if args.check:
        print("\n".join(f"differs: {report}" for report in changed) or "the README's tables are the reports'")
        raise SystemExit(1 if changed else 0)
    if changed:
        args.readme.write_text(readme)
    print("\n".join(f"updated from {report}" for report in changed) or "nothing to update")


if __name__ == "__main__":
    main()
