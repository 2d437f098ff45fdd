"""The README's result tables are the committed reports of the commands it names: each table, row by row, and its
summary line as the report has them, so that no number in the README can drift from what a command wrote."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# report file -> the option of the sweep.py --report command (quoted in the README) that wrote it
REPORTS = {"docs/results/paper/budget.md": "--export docs/results/paper",
           "docs/results/table1_side_by_side/paper.md": "--out docs/results/table1_side_by_side",
           "docs/results/cpu_readme/safety.md": "--out docs/results/cpu_readme"}


def words(text: str) -> str:
    """The text with its line breaks and runs of spaces as one space: the README wraps long lines."""
    return re.sub(r"\s+", " ", text).strip()


def table_and_summary(report: str) -> tuple[list[str], str]:
    """A report's table rows and the summary line that follows them ("Safe on: ...", "Same verdict as ...")."""
    lines = (ROOT / report).read_text().splitlines()
    rows = [line for line in lines if line.startswith("|")]
    after = lines[lines.index(rows[-1]) + 1:]
    return rows, next(line for line in after if line.strip())


def test_a_table_is_found_only_where_its_rows_stand_together():
    readme = "intro\n| a | b |\n|---|---|\n| 1 | 2 |\n\nSafe on: a\nsplit over\ntwo lines.\n"
    rows = ["| a | b |", "|---|---|", "| 1 | 2 |"]
    assert "\n".join(rows) in readme and words("Safe on: a split over two lines.") in words(readme)
    assert "\n".join([rows[0], rows[2]]) not in readme


@pytest.mark.parametrize("report", REPORTS)
def test_the_readmes_table_is_the_report_its_command_wrote(report):
    readme = (ROOT / "README.md").read_text()
    rows, summary = table_and_summary(report)
    assert len(rows) > 2 and "\n".join(rows) in readme, f"the README's table differs from {report}"
    assert words(summary) in words(readme), f"the README's line after the table differs from {report}'s"
    assert REPORTS[report] in words(readme), f"the README does not name the command that wrote {report}"
