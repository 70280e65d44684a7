"""The results pages and the repository's files: paths and links resolve, every results page is
in the index with a status line, and no committed file is too large. Fast: no training."""

from __future__ import annotations

import functools
import glob
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
INDEX = RESULTS / "README.md"
STATUSES = ("headline", "supporting", "negative", "superseded")
STATUS_LINE = re.compile(
    r"^\*\*Status: (" + "|".join(STATUSES) + r")\*\* \(\d{4}-\d{2}-\d{2}\) — \S"
)


@functools.cache
def tracked() -> tuple[str, ...]:
    """The tracked files that are in the working tree (a tracked file deleted but not yet
    committed is left out)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return tuple(f for f in out.split("\0") if f and (ROOT / f).is_file())


def results_pages() -> list[Path]:
    """Every results page: the README.md of a folder under docs/results (not the index)."""
    return sorted(p for p in RESULTS.rglob("README.md") if p != INDEX)


# (a) Paths named in text files. Searched: the tracked .md, .py, .yml, .yaml, .cfg, .toml and
# .txt files. Not searched: .json and .jsonl files. They are the records a run wrote (its
# config's `out` folder, the protocol folders an ablation read), kept as they were written:
# rewriting them after a folder moves would change the record, and no command reads a path
# from them. A guide that needs an example folder writes it as a placeholder,
# `docs/results/<name>/`, which is skipped.
TEXT_SUFFIXES = (".md", ".py", ".yml", ".yaml", ".cfg", ".toml", ".txt")
RESULTS_PATH = re.compile(r"docs/results/(?:[\w./*\-]|\[[\w\-]+\])*")  # [0-4]: a glob class


def named_results_paths() -> dict[str, set[str]]:
    """Per results path named in a text file, the files that name it. A path ends at the
    first character that cannot be part of a file name here; placeholders (``<name>``,
    ``...``) and the bare folder are left out."""
    named: dict[str, set[str]] = {}
    for name in tracked():
        if not name.endswith(TEXT_SUFFIXES):
            continue
        text = (ROOT / name).read_text(encoding="utf-8", errors="replace")
        for match in RESULTS_PATH.finditer(text):
            path = match.group(0).rstrip(".-/")
            after = text[match.end() : match.end() + 1]
            if path == "docs/results" or "..." in match.group(0) or (after and after in "<{"):
                continue
            named.setdefault(path, set()).add(name)
    return named


def test_every_results_path_named_in_a_text_file_exists() -> None:
    named = named_results_paths()
    assert named, "no docs/results path found: the search itself is broken"
    missing = {
        path: sorted(files)
        for path, files in named.items()
        if not (
            glob.glob(str(ROOT / path), recursive=True) if "*" in path else (ROOT / path).exists()
        )
    }
    assert not missing, f"paths named but missing (path: files naming it): {missing}"


# (b) Relative Markdown links.
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", re.MULTILINE)
FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)


def markdown_files() -> list[str]:
    return [
        f
        for f in tracked()
        if f.endswith(".md")
        and (f == "README.md" or f.startswith("docs/"))
        and not f.startswith("docs/_build/")
    ]


def relative_links(text: str) -> list[str]:
    """The relative link targets of a Markdown text (fenced code left out), without their
    ``#fragment``; URLs, ``mailto:``, pure fragments and absolute paths are not relative."""
    text = FENCE.sub("", text)
    targets = LINK.findall(text) + REFERENCE_LINK.findall(text)
    out = []
    for target in targets:
        if re.match(r"^[a-zA-Z][\w+.-]*:", target) or target.startswith(("#", "/")):
            continue
        target = target.split("#", 1)[0]
        if target:
            out.append(target)
    return out


def test_relative_links_finds_links_and_skips_urls() -> None:
    text = (
        "[`../a/`](../a/README.md) ![fig](b.png) [web](https://x.org) [top](#top)\n"
        '[t](c.md#part "title")\n[ref]: ../d.md\n```\n[in code](e.md)\n```\n'
    )
    assert relative_links(text) == ["../a/README.md", "b.png", "c.md", "../d.md"]


def test_every_relative_markdown_link_resolves() -> None:
    files = markdown_files()
    assert "docs/results/README.md" in files
    broken = []
    for name in files:
        path = ROOT / name
        for target in relative_links(path.read_text(encoding="utf-8")):
            if not (path.parent / target).exists():
                broken.append(f"{name}: {target}")
    assert not broken, "broken relative links:\n" + "\n".join(broken)


# (c) The index and the status lines.
def page_status(page: Path) -> str | None:
    """The status of a results page: its status line must be within the first 4 lines, right
    after its heading."""
    lines = page.read_text(encoding="utf-8").splitlines()[:4]
    for line in lines:
        match = STATUS_LINE.match(line)
        if match:
            return match.group(1)
    return None


def index_rows() -> dict[str, str]:
    """Per page linked from the index table (its path relative to docs/results), the status
    column of its row."""
    rows = {}
    for line in INDEX.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        match = re.match(r"\[`[^`]+`\]\(([^)]+/README\.md)\)$", cells[0]) if cells else None
        if match:
            rows[match.group(1)] = cells[3]
    return rows


def test_every_results_page_has_a_status_line() -> None:
    pages = results_pages()
    assert len(pages) > 10
    missing = [str(p.relative_to(ROOT)) for p in pages if page_status(p) is None]
    assert not missing, f"pages without a status line ({'|'.join(STATUSES)}): {missing}"


def test_every_results_page_is_in_the_index_with_its_status() -> None:
    rows = index_rows()
    pages = {str(p.relative_to(RESULTS)): page_status(p) for p in results_pages()}
    assert sorted(rows) == sorted(pages), "the index lists other pages than docs/results holds"
    differ = {p: (rows[p], s) for p, s in pages.items() if rows[p] != s}
    assert not differ, f"index status against the page's own (index, page): {differ}"


def test_one_headline_and_superseded_pages_are_archived() -> None:
    pages = {str(p.relative_to(RESULTS)): page_status(p) for p in results_pages()}
    assert list(pages.values()).count("headline") == 1
    for page, status in pages.items():
        assert (status == "superseded") == page.startswith("archive/"), page


# (d) Sizes.
MB = 1_000_000


def test_no_tracked_file_is_over_1_mb() -> None:
    """Nothing over 1 MB, but the pretrained models a results page keeps for users to load
    again (``runs/<method>_seed<k>/pretrained.zip``, no replay buffer), up to 3 MB each."""
    sizes = {f: (ROOT / f).stat().st_size for f in tracked()}
    models = {f for f in sizes if re.fullmatch(r"docs/results/[^/]+/runs/[^/]+/pretrained\.zip", f)}
    large = {f: size for f, size in sizes.items() if size > (3 * MB if f in models else MB)}
    assert not large, f"tracked files over 1 MB (pretrained models: 3 MB): {large}"


def test_no_image_under_docs_is_over_300_kb() -> None:
    images = [
        f for f in tracked() if f.startswith("docs/") and f.endswith((".png", ".gif", ".jpg"))
    ]
    assert images
    large = {f: (ROOT / f).stat().st_size for f in images if (ROOT / f).stat().st_size > 300_000}
    assert not large, f"images over 300 KB: {large}"


def test_an_ood_path_figure_of_five_methods_stays_under_300_kb(tmp_path: Path) -> None:
    """The report's OOD path figure with five panels of 10 wiggly paths each (the widest a
    report draws) is written with a palette, under the 300 KB that committed figures keep."""
    from sb3_repmt.harness import report_figures
    from sb3_repmt.harness.protocol import PATHS_FILE

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, 500)
    folders = {}
    for method in ("repmt_sac", "ctrl_sac", "sac", "tqc", "crossq"):
        folder = tmp_path / "runs" / f"{method}_seed0"
        folder.mkdir(parents=True)
        data = {"tasks": np.repeat(np.eye(10, 7), 2, axis=0), "success": rng.random(20) < 0.5}
        for i in range(20):
            c = rng.normal(size=6)
            y = 0.3 * sum(c[k] * np.sin((k + 1) * t / 3) for k in range(6))
            ref = np.stack([0.5 * t, y], axis=1)
            data[f"reference_{i}"] = ref
            data[f"positions_{i}"] = ref + np.cumsum(rng.normal(0, 0.01, ref.shape), axis=0)
        np.savez_compressed(folder / PATHS_FILE, **data)
        folders[method] = folder
    path = tmp_path / "ood_trajectories.png"
    report_figures.ood_trajectories(folders, path)
    assert 0 < path.stat().st_size < 300_000
