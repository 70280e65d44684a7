"""The written front of the package: the README's shape, the words of every page and docstring,
and the files an open-source package ships (CITATION.cff, CONTRIBUTING.md, CHANGELOG.md).

(The code blocks of the README and the guides run as tests of their own, through
pytest-markdown-docs; the results pages and their paths are checked in test_results_pages.py.)
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
import yaml

import sb3_repmt

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def tracked(*patterns: str) -> list[Path]:
    """The files git tracks under ROOT that match the pathspecs (untracked new pages too)."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "--", *patterns],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return [ROOT / line for line in out.splitlines() if (ROOT / line).is_file()]


LINK_DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s")


def paragraphs(markdown: str) -> list[list[str]]:
    """The prose paragraphs of a Markdown text: runs of non-blank lines outside code fences,
    tables, headings, lists and link reference definitions (``[name]: URL``)."""
    result: list[list[str]] = []
    current: list[str] = []
    in_fence = False
    for line in [*markdown.splitlines(), ""]:
        if line.startswith("```"):
            in_fence = not in_fence
            line = ""
        prose = (
            not in_fence
            and line.strip()
            and not line.lstrip().startswith(("|", "#", "-"))
            and not LINK_DEFINITION.match(line)
        )
        if prose:
            current.append(line)
        elif current:
            result.append(current)
            current = []
    return result


def test_readme_is_a_front_door() -> None:
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; at most 200"
    long = [p[0][:60] for p in paragraphs(text) if len(p) > 6]
    assert not long, f"README paragraphs longer than six lines: {long}"
    headings = [line for line in lines if line.startswith("## ")]
    assert headings[:2] == ["## Quickstart", "## Command line"], headings
    # The two set-up commands come first, before any section.
    first_section = text.index("\n## ")
    assert "examples/finetune_ood.py" in text[:first_section]
    assert "python -m pytest" in text[:first_section]


def test_readme_test_command_is_what_ci_runs() -> None:
    commands = [line for line in README.read_text().splitlines() if "python -m pytest" in line]
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands and commands[0] in ci.splitlines()


def test_readme_result_tables_have_the_five_methods_and_bold_marks_only_a_best() -> None:
    # The result tables (one per scoring) are the runs of lines with "ours / paper" cells.
    tables: list[list[str]] = [[]]
    for line in section(README.read_text(), "Result").splitlines():
        if line.startswith("| ") and " / " in line:
            tables[-1].append(line)
        elif tables[-1]:
            tables.append([])
    tables = [table for table in tables if table]
    assert len(tables) == 2, f"expected a table per scoring, found {len(tables)}"
    for table in tables:
        rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in table]
        rows = [row for row in rows if not row[0].startswith("*")]  # reference rows
        names = [row[0].split(" (")[0] for row in rows]
        assert names == ["RepMT-SAC", "CTRL-SAC", "SAC", "TQC", "CrossQ"], names
        for column in range(1, len(rows[0])):
            means = [float(row[column].strip("*").split()[0]) for row in rows]
            bold = [row[column].startswith("**") for row in rows]
            # Bold is optional (the headline marks no lead), but never on a lower mean.
            assert all(mean == max(means) for mean, b in zip(means, bold, strict=True) if b), column


# What a user of the package cannot follow: how the work was organised, and files they do not
# have. Dates and commands are fine.
FORBIDDEN = {
    "an issue number": re.compile(r"\bissues? #?\d+|(?<![\w/&])#\d+\b", re.IGNORECASE),
    "a work session": re.compile(r"\bsessions?\b", re.IGNORECASE),
    "the planning notes": re.compile(r"REFERENCE\.md|\bplanners?\b|shared/", re.IGNORECASE),
    "an issue's target": re.compile(r"\bthe issue'?s?\b", re.IGNORECASE),
}

USER_FACING = [
    "README.md",
    "CHANGELOG.md",
    "CONTRIBUTING.md",
    "docs/*.md",
    "docs/**/*.md",  # the results pages too
    "sb3_repmt/*.py",  # (a pathspec "dir/**/*.py" needs a subfolder)
    "sb3_repmt/**/*.py",
    "sb3_repmt/**/*.yml",
    "envs/**/*.py",
    "examples/*.py",
    "benchmarks/*.py",
]


@pytest.mark.parametrize("what", sorted(FORBIDDEN))
def test_no_bookkeeping_words_for_users(what: str) -> None:
    pattern = FORBIDDEN[what]
    hits = []
    for path in tracked(*USER_FACING):
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:100]}")
    assert not hits, f"{len(hits)} lines name {what}:\n" + "\n".join(hits[:30])


def test_changelog_has_the_released_versions() -> None:
    text = (ROOT / "CHANGELOG.md").read_text()
    versions = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - \d{4}-\d{2}-\d{2}$", text, re.MULTILINE)
    assert versions[-1] == "0.1.0"
    assert sb3_repmt.__version__ in (versions[0], "0+unknown")


def test_citation_file_names_the_paper_and_the_version() -> None:
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert citation["cff-version"] == "1.2.0"
    assert citation["version"] == sb3_repmt.__version__ or sb3_repmt.__version__ == "0+unknown"
    paper = citation["preferred-citation"]
    assert paper["title"].startswith("Learning to Adapt")
    assert [a["family-names"] for a in paper["authors"]] == ["Naveen", "Ma", "Balim", "Li"]


def test_contributing_names_the_checks_ci_runs() -> None:
    text = (ROOT / "CONTRIBUTING.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    checks = ("ruff check", "ruff format --check", "sphinx -W", "python -m build", "twine check")
    for check in checks:
        assert check in text and check in ci, check


# -- The extras, the torch build and the reference controllers, as the pages name them ----------
def extras() -> dict[str, list[str]]:
    """setup.cfg's extras: per extra, the names of its requirements (lowercase)."""
    from configparser import ConfigParser

    from packaging.requirements import Requirement

    config = ConfigParser()
    config.read(ROOT / "setup.cfg")
    section = config["options.extras_require"]
    return {
        extra: [Requirement(line).name.lower() for line in section[extra].split("\n") if line]
        for extra in section
    }


def test_extras_are_read_from_setup_cfg() -> None:
    found = extras()
    assert {"zoo", "plots", "ray", "panda", "docs", "test", "release"} <= set(found)
    assert "panda-gym" in found["panda"] and "twine" in found["release"]


def test_readme_and_getting_started_name_every_extra() -> None:
    pages = {"README.md": README, "docs/getting_started.md": ROOT / "docs" / "getting_started.md"}
    for name, path in pages.items():
        text = path.read_text()
        missing = [extra for extra in extras() if f"`{extra}`" not in text]
        assert not missing, f"{name} does not name the extras {missing}"


def test_getting_started_lists_what_each_extra_brings() -> None:
    """Each row of the extras table names every package of its extra, or names another extra
    whose packages it has (the test extra: "the packages of `zoo`, ...")."""
    found = extras()
    text = (ROOT / "docs" / "getting_started.md").read_text()
    rows = {}
    for line in text.splitlines():
        match = re.match(r"\| `([a-z]+)` \| ([^|]+) \|", line)
        if match:
            rows[match.group(1)] = match.group(2).lower()
    assert sorted(rows) == sorted(found), "the table lists other extras than setup.cfg"
    for extra, packages in found.items():
        named = set(re.findall(r"`([a-z]+)`", rows[extra])) & set(found)
        covered = {p for other in named for p in found[other]}
        missing = [p for p in packages if p not in rows[extra] and p not in covered]
        assert not missing, f"the {extra} row does not say it brings {missing}"


def test_the_test_extra_has_what_the_tests_import() -> None:
    """The README's test command installs only `.[test]`: it must bring the packages of every
    extra that tests use (rl-zoo3's workflow, Ray, panda-gym, and Sphinx for the site's build)."""
    found = extras()
    for extra in ("zoo", "ray", "panda", "docs"):
        missing = sorted(set(found[extra]) - set(found["test"]))
        assert not missing, f"the test extra lacks {missing} of {extra}"


def test_readme_and_getting_started_say_the_same_about_torch_builds() -> None:
    cpu_index = "pip install torch --index-url https://download.pytorch.org/whl/cpu"
    for path in (README, ROOT / "docs" / "getting_started.md"):
        text = " ".join(path.read_text().split())
        assert cpu_index in text, path.name
        assert "the CUDA build" in text and "torch>=2.3" in text, path.name
        # The pin picks a version: from PyPI on Linux it is the CUDA build as well.
        assert not re.search(r"pin[^.]*CPU build", text), path.name


def test_no_page_speaks_of_one_reference_controller() -> None:
    """Every table has two reference controllers (the cascaded and the planning one); pages
    that are not dated results pages say which, never "the classical controller"."""
    singular = re.compile(r"\b(?:the|a) (?:classical|reference) controller\b(?!s)", re.I)
    pages = [
        p
        for p in tracked("README.md", "CONTRIBUTING.md", "docs/*.md", "docs/**/*.md")
        if not str(p.relative_to(ROOT)).startswith("docs/results/")
    ]
    assert ROOT / "docs" / "protocol.md" in pages
    hits = []
    for page in pages:
        text = " ".join(page.read_text().split())  # the phrase may wrap over two lines
        for match in singular.finditer(text):
            context = text[max(match.start() - 40, 0) : match.end() + 40]
            hits.append(f"{page.relative_to(ROOT)}: ...{context}...")
    assert not hits, "\n".join(hits)


# -- The site's landing page -------------------------------------------------------------------
def section(markdown: str, heading: str) -> str:
    """The text of a second-level section, up to the next one."""
    return markdown.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


def test_docs_index_has_the_readmes_quickstart_and_result() -> None:
    """The site's landing page repeats the README's Quickstart block and its headline (the first
    paragraph and the table of "Result"), so that the two stay the same."""
    readme = README.read_text()
    index = (ROOT / "docs" / "index.md").read_text()
    block = re.compile(r"```python[^\n]*\n(.*?)```", re.S)
    assert block.findall(section(index, "Quickstart")) == block.findall(
        section(readme, "Quickstart")
    )
    readme_result = section(readme, "Result").strip().split("\n\n")
    index_result = section(index, "Result").strip().split("\n\n")
    assert readme_result[1].startswith("| Method |")
    assert index_result[:2] == readme_result[:2], "docs/index.md's Result differs from README's"
