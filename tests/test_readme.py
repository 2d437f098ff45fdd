"""The README's result tables are the committed reports of the commands it names: each table, row by row, and its
summary line as the report has them, so that no number in the README can drift from what a command wrote.
scripts/readme_tables.py puts them in; these tests check it and the README."""
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "readme_tables.py"
spec = importlib.util.spec_from_file_location("readme_tables", SCRIPT)
readme_tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(readme_tables)
REPORTS = readme_tables.REPORTS


def words(text: str) -> str:
    """The text with its line breaks and runs of spaces as one space: the README wraps long lines."""
    return re.sub(r"\s+", " ", text).strip()


def table_and_summary(report: str) -> tuple[list[str], str]:
    return readme_tables.table_and_summary((ROOT / report).read_text())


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


OLD_README = """intro

| task | CARL | BC-Safe |
|---|---|---|
| CarRun | ✓ 0.80 / 0.10 | ✓ 0.20 / 0.30 |

Safe on: CARL 1 of 1; BC-Safe 1 of 1. A sentence of the README's own
that goes on over a second line.

- a bullet | with a bar
"""
NEW_REPORT = """# the report

| task | CARL | BC-Safe | CDT |
|---|---|---|---|
| CarRun | ✓ 0.85 / 0.00 | ✓ 0.20 / 0.30 | † 0.90 / 2.00 |
| DroneRun | ✓ 0.43 / 0.00 | ✓ 0.22 / 0.57 | ✓ 0.30 / 0.10 |

Safe on: CARL 2 of 2; BC-Safe 2 of 2; CDT 1 of 2.
"""


def test_a_reports_table_and_summary_replace_the_readmes_and_nothing_else():
    rows, summary = readme_tables.table_and_summary(NEW_REPORT)
    updated = readme_tables.replace_table(OLD_README, rows, summary)
    assert "\n".join(rows) in updated and "0.80 / 0.10" not in updated  # the table, its new column included
    assert words(summary + " A sentence of the README's own that goes on over a second line.") in words(updated)
    assert "1 of 1" not in updated and updated.startswith("intro\n\n| task | CARL | BC-Safe | CDT |")
    assert updated.endswith("\n\n- a bullet | with a bar\n")
    assert readme_tables.replace_table(updated, rows, summary) == updated  # a second pass changes nothing


def test_an_ambiguous_table_or_a_paragraph_without_its_summary_is_refused():
    rows, summary = readme_tables.table_and_summary(NEW_REPORT)
    with pytest.raises(ValueError, match="2 tables"):
        readme_tables.replace_table(OLD_README + "\n" + OLD_README, rows, summary)
    with pytest.raises(ValueError, match="does not start with a summary"):
        readme_tables.replace_table(OLD_README.replace("Safe on:", "Safe:"), rows, summary)


def test_the_script_finds_the_readme_up_to_date_and_says_when_it_is_not(tmp_path):
    check = [sys.executable, str(SCRIPT), "--check"]
    assert subprocess.run(check, capture_output=True, text=True, cwd=ROOT).returncode == 0
    readme = (ROOT / "README.md").read_text()
    stale = tmp_path / "README.md"
    stale.write_text(readme.replace(table_and_summary(next(iter(REPORTS)))[0][-1], "| BallRun | stale |"))
    result = subprocess.run(check + ["--readme", str(stale)], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 1 and next(iter(REPORTS)) in result.stdout
    subprocess.run([sys.executable, str(SCRIPT), "--readme", str(stale)], check=True, capture_output=True, cwd=ROOT)
    assert stale.read_text() == readme
