"""The docs speak of the method, its code and its results, never of how the project is worked on.

A reader of README.md, docs/*.md, tabular/README.md or inflight/README.md has no way to place words about the
project's own making, so these tests forbid them:

- the words "helper", "session", "engineer" and "issue" (singular or plural, any case: issue numbers, "the issues
  this project was built from", "other engineers' jobs");
- a bare commit hash: a run of 7 to 40 hex digits, with at least one digit and at least one of a-f, standing as a
  word of its own. A data file is named by the first 12 hex digits of its sha256 in code type (`f38455badb9c`), so
  exactly that form is allowed: 12 hex digits inside backticks. Any other length, or 12 digits outside backticks,
  counts as a commit hash; a result is named by its data file, its date and its CPU instead;
- "the queue" on a page that does not say the queue is `scripts/paper_budget.py`.

Fenced code blocks (commands a reader runs) and link targets (addresses, paths) are not prose and are not read.
The study pages that docs/results.md lists also each open with what they show, on which files, which CPU and date.
"""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "tabular" / "README.md",
         ROOT / "inflight" / "README.md"]
WORDS = re.compile(r"\b(helpers?|sessions?|engineers?|issues?)\b", re.I)
HEX = re.compile(r"(?<![0-9A-Za-z_./#-])[0-9a-fA-F]{7,40}(?![0-9A-Za-z_/-])")
SHA256_PREFIX = 12  # the length of a data file's sha256 prefix, as the docs give it in backticks


def prose(text: str) -> str:
    """The text without its fenced code blocks and without its links' targets (the link text stays)."""
    kept, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            kept.append(line)
    return re.sub(r"\]\([^)\s]*\)", "]", "\n".join(kept))


def commit_hashes(text: str) -> list[str]:
    """The hex runs of the prose that are not a data file's 12-digit sha256 prefix in backticks."""
    found = []
    for match in HEX.finditer(prose(text)):
        run = match.group(0)
        if not (re.search(r"\d", run) and re.search(r"[a-fA-F]", run)):
            continue  # a number, or a word such as "defaced"
        line = match.string
        in_backticks = line[match.start() - 1:match.start()] == "`" and line[match.end():match.end() + 1] == "`"
        if not (in_backticks and len(run) == SHA256_PREFIX):
            found.append(run)
    return found


def test_the_rules_tell_a_commit_hash_from_a_data_files_sha256():
    assert commit_hashes("on `f38455badb9c` (sha256), built 2026-12-17") == []
    assert commit_hashes("since bf0ed1f a resumed run, and `6d0db02` too") == ["bf0ed1f", "6d0db02"]
    assert commit_hashes("a bare f38455badb9c, 1000000 updates, a defaced page") == ["f38455badb9c"]
    assert commit_hashes("```\ngit checkout 3c122bb\n```\n[a run](results/ab12cd3/x.md)") == []
    assert WORDS.findall("no test or helper running; the issues this project was built from") == ["helper", "issues"]
    assert WORDS.findall("an engineering note; reissued") == []


@pytest.mark.parametrize("page", PAGES, ids=lambda path: str(path.relative_to(ROOT)))
def test_no_word_of_how_the_project_is_worked_on(page):
    text = page.read_text()
    assert WORDS.findall(prose(text)) == [], f"{page.name}: words a reader cannot place"
    assert commit_hashes(text) == [], f"{page.name}: commit hashes in prose (name the date or the change instead)"
    if re.search(r"\bqueue\b", prose(text), re.I):
        assert "scripts/paper_budget.py" in text, f"{page.name} speaks of the queue without naming scripts/paper_budget.py"


def studies() -> list[Path]:
    """The pages docs/results.md lists under "The studies"."""
    text = (ROOT / "docs" / "results.md").read_text()
    section = text.partition("\n## The studies\n")[2].split("\n## ", 1)[0]
    return [ROOT / "docs" / name for name in re.findall(r"^- \[[^\]]+\]\(([\w.]+\.md)\)", section, re.M)]


def test_results_md_is_an_index_of_the_studies():
    assert len((ROOT / "docs" / "results.md").read_text().splitlines()) <= 170
    assert len(studies()) >= 10 and all(page.exists() for page in studies())


@pytest.mark.parametrize("page", studies(), ids=lambda path: path.name)
def test_each_study_opens_with_its_files_cpu_and_date(page):
    opening = " ".join(page.read_text().split("\n\n")[1].split())  # the paragraph under the title
    assert re.search(r"\b20\d\d-\d\d-\d\d\b", opening), f"{page.name}: no date in its opening"
    assert re.search(r"Intel Xeon|AMD EPYC", opening), f"{page.name}: no CPU in its opening"
    assert re.search(r"sha256|`[0-9a-f]{12}`", opening), f"{page.name}: no data file in its opening"
