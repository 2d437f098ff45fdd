"""The README and docs/: their result tables are the committed reports of the commands they name (each table, row by
row, and its summary line as the report has them, so that no number can drift from what a command wrote), the
README's install lines are CI's, and every link between them lands on a file and a heading that exist.
scripts/readme_tables.py puts the tables in; these tests check it, the README and docs/."""
import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import carl

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "readme_tables.py"
spec = importlib.util.spec_from_file_location("readme_tables", SCRIPT)
readme_tables = importlib.util.module_from_spec(spec)
spec.loader.exec_module(readme_tables)
REPORTS, TARGETS = readme_tables.REPORTS, readme_tables.TARGETS
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def words(text: str) -> str:
    """The text with its line breaks and runs of spaces as one space: the files wrap long lines."""
    return re.sub(r"\s+", " ", text).strip()


def test_a_table_is_found_only_where_its_rows_stand_together():
    text = "intro\n| a | b |\n|---|---|\n| 1 | 2 |\n\nSafe on: a\nsplit over\ntwo lines.\n"
    rows = ["| a | b |", "|---|---|", "| 1 | 2 |"]
    assert "\n".join(rows) in text and words("Safe on: a split over two lines.") in words(text)
    assert "\n".join([rows[0], rows[2]]) not in text


@pytest.mark.parametrize("target, source", [(target, source) for target, sources in TARGETS.items()
                                            for source in sources])
def test_each_table_is_the_one_its_report_gives(target, source):
    text = (ROOT / target).read_text()
    rows, summary = readme_tables.table_for(source)
    assert len(rows) > 2 and "\n".join(rows) in text, f"{target}'s table differs from {source}"
    assert words(summary) in words(text), f"{target}'s line after the table differs from {source}'s"
    if source in REPORTS:
        assert REPORTS[source] in words(text), f"{target} does not name the command that wrote {source}"


def table_of(text: str, first_cells: str) -> list[dict[str, str]]:
    """The table whose header begins with first_cells, as one dict per row."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(first_cells))
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return readme_tables.records(lines[start:end])


def test_the_readmes_table_is_the_reports_cell_for_cell():
    readme = table_of((ROOT / "README.md").read_text(), "| task | updates x batch |")
    budget = {row["task"]: row for row in table_of((ROOT / readme_tables.BUDGET).read_text(), "| task |")}
    paper = {row["task"]: row for row in table_of((ROOT / readme_tables.SIDE_BY_SIDE).read_text(), "| task |")}
    assert [row["task"] for row in readme] == list(budget)
    carl_here = readme_tables.sweep.default_carl()  # the method of carl.py's default --threshold
    for row in readme:
        report = budget[row["task"]]
        assert row["updates x batch"] == report["updates x batch"]
        assert row["CARL (default), here"] == (report[carl_here] or "not run")
        assert row["BC-Safe, here"] == (report["BC-Safe"] or "not run")
        assert row["CARL, paper"] == paper[row["task"]]["CARL, paper"]  # the CSV, as the side-by-side report has it
        safe_others = {method: report[method] for method in readme_tables.others(carl_here)
                       if report[method].startswith("✓")}
        ran = [method for method in readme_tables.others(carl_here) if report[method]]
        if row["best other safe, here"] in ("none safe", "not run"):
            assert not safe_others and (row["best other safe, here"] == "not run") == (not ran)
        else:
            name, cell = row["best other safe, here"].split(" ✓", 1)
            method = {readme_tables.NAMES.get(m, m): m for m in safe_others}[name]
            assert safe_others[method] == "✓" + cell
            assert round(readme_tables.reward("✓" + cell), 2) >= max(map(readme_tables.reward, safe_others.values()))


def test_the_readmes_carl_is_carl_pys_default_rule_and_its_text_says_which():
    threshold = carl.Config().threshold
    assert f"(`--threshold {threshold}`, the default)" in words((ROOT / "README.md").read_text())
    rows, summary = readme_tables.readme_table(carl_here="CARL-discounted")  # were the per-step budget the default
    budget = {row["task"]: row for row in table_of((ROOT / readme_tables.BUDGET).read_text(), "| task |")}
    for row in readme_tables.records(rows):
        report = budget[row["task"]]
        assert row["CARL (default), here"] == (report["CARL-discounted"] or "not run")
        assert "per-step budget" not in row["best other safe, here"]
    assert readme_tables.others("CARL-discounted") == ["CARL", "TD3-BC-Lag"]
    assert summary.startswith("Safe on: CARL, paper 11 of 12; CARL (default), here ")
    assert "; in budget.md's columns, CARL, Eq. 5 as written " in summary and "; TD3-BC-Lag " in summary


def test_the_best_other_safe_is_chosen_on_unrounded_rewards():
    """CarCircle: TD3-BC-Lag 0.6946 and CARL, Eq. 5 as written 0.6915 both show as 0.69; the higher one is named."""
    rows, _ = readme_tables.readme_table(carl_here="CARL-discounted")
    car_circle = next(row for row in readme_tables.records(rows) if row["task"] == "CarCircle")
    assert car_circle["best other safe, here"].startswith("TD3-BC-Lag ✓ 0.69")
    assert readme_tables.unrounded_reward("CarCircle", "TD3-BC-Lag", "200k x 512", "✓ 0.69 / 0.92 (1 seed)") > \
        readme_tables.unrounded_reward("CarCircle", "CARL", "200k x 512", "✓ 0.69 / 0.11 (1 seed)")
    assert readme_tables.unrounded_reward("CarCircle", "CARL", "200k x 512", "✓ 0.70 / 0.11 (3 seeds)") == 0.70


def test_the_readmes_install_and_test_lines_are_the_ones_ci_runs():
    readme = (ROOT / "README.md").read_text()
    block = [line for line in readme.split("```bash\n", 1)[1].split("```", 1)[0].replace(" \\\n  ", " ").splitlines()
             if not line.startswith("#")]  # continued lines joined; the commented CPU-only alternative is not CI's
    ci = [line.split("#")[0].strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.startswith(("pip ", "python -m pytest"))]
    assert block == [line.replace(" -q ", " ", 1) if line.startswith("pip") else line for line in ci]


OLD_TEXT = """intro

| task | CARL | BC-Safe |
|---|---|---|
| CarRun | ✓ 0.80 / 0.10 | ✓ 0.20 / 0.30 |

Safe on: CARL 1 of 1; BC-Safe 1 of 1. A sentence of the file's own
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


def test_a_reports_table_and_summary_replace_the_files_and_nothing_else():
    rows, summary = readme_tables.table_and_summary(NEW_REPORT)
    updated = readme_tables.replace_table(OLD_TEXT, rows, summary)
    assert "\n".join(rows) in updated and "0.80 / 0.10" not in updated  # the table, its new column included
    assert words(summary + " A sentence of the file's own that goes on over a second line.") in words(updated)
    assert "1 of 1" not in updated and updated.startswith("intro\n\n| task | CARL | BC-Safe | CDT |")
    assert updated.endswith("\n\n- a bullet | with a bar\n")
    assert readme_tables.replace_table(updated, rows, summary) == updated  # a second pass changes nothing


def test_an_ambiguous_table_or_a_paragraph_without_its_summary_is_refused():
    rows, summary = readme_tables.table_and_summary(NEW_REPORT)
    with pytest.raises(ValueError, match="2 tables"):
        readme_tables.replace_table(OLD_TEXT + "\n" + OLD_TEXT, rows, summary)
    with pytest.raises(ValueError, match="does not start with a summary"):
        readme_tables.replace_table(OLD_TEXT.replace("Safe on:", "Safe:"), rows, summary)


def test_the_script_finds_the_files_up_to_date_and_says_when_they_are_not(tmp_path):
    check = [sys.executable, str(SCRIPT), "--check"]
    assert subprocess.run(check, capture_output=True, text=True, cwd=ROOT).returncode == 0
    for target in TARGETS:
        (tmp_path / target).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / target, tmp_path / target)
    stale = tmp_path / "docs" / "results.md"
    report = next(iter(REPORTS))
    stale.write_text(stale.read_text().replace(readme_tables.table_for(report)[0][-1], "| BallRun | stale |"))
    result = subprocess.run(check + ["--root", str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 1 and f"docs/results.md from {report}" in result.stdout
    subprocess.run([sys.executable, str(SCRIPT), "--root", str(tmp_path)], check=True, capture_output=True, cwd=ROOT)
    assert stale.read_text() == (ROOT / "docs" / "results.md").read_text()


def slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped (not - or _), spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    found = set()
    in_code = False
    for line in path.read_text().splitlines():
        in_code ^= line.startswith("```")
        if not in_code and (match := re.match(r"#{1,6} (.*)", line)):
            base = slug(match.group(1))
            found.add(base if base not in seen else f"{base}-{seen[base]}")
            seen[base] = seen.get(base, 0) + 1
    return found


def test_a_heading_gets_githubs_anchor():
    assert slug("Beside the paper's Table 1") == "beside-the-papers-table-1"
    assert slug("How much an episode may cost when Eq. 2 holds (`episode_cost.py`)") == \
        "how-much-an-episode-may-cost-when-eq-2-holds-episode_costpy"


@pytest.mark.parametrize("doc", DOCS, ids=lambda path: str(path.relative_to(ROOT)))
def test_every_link_lands_on_a_file_and_a_heading_that_exist(doc):
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
        if re.match(r"[a-z]+:", target):
            continue  # a web address
        file, _, anchor = target.partition("#")
        path = (doc.parent / file).resolve() if file else doc
        relative = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else str(path)
        if not path.exists():
            broken.append(target)
        elif anchor and path.suffix == ".md" and anchor not in anchors(path):
            broken.append(target)
    assert broken == [], f"{doc.name}: links to nothing: {broken}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda path: str(path.relative_to(ROOT)))
def test_results_are_named_by_file_date_and_cpu_not_by_session_or_machine_ordinal(doc):
    text = doc.read_text()
    ordinal = r"(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|\d+(st|nd|rd|th))"
    assert re.findall(r"\bsessions?\b", text, re.I) == []
    assert re.findall(rf"\b{ordinal}[- ]machine", text, re.I) == []
    assert [line for line in text.splitlines() if line.startswith("#") and re.search(r"issue", line, re.I)] == []


def test_the_readme_is_short_and_its_prose_lines_narrow():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 160
    assert [line for line in lines if len(line) > 120 and not line.startswith("|")] == []
