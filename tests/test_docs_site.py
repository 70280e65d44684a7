"""The docs site: the README's links into it, and the built site itself (it must work offline:
every script and stylesheet a page loads is a file of the site)."""

from __future__ import annotations

import re
import subprocess
import sys
from configparser import ConfigParser
from html.parser import HTMLParser
from pathlib import Path

import pytest
from filelock import FileLock

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def documentation_url() -> str:
    """setup.cfg's Documentation URL (the site .readthedocs.yaml builds)."""
    config = ConfigParser()
    config.read(ROOT / "setup.cfg")
    urls = dict(
        line.split("=", 1) for line in config["metadata"]["project_urls"].split("\n") if line
    )
    return {k.strip(): v.strip() for k, v in urls.items()}["Documentation"]


def site_links() -> list[str]:
    """The README's links into the docs site, as paths of the built site (``results/x/README
    .html``; the site's root is ``index.html``), fragments left out."""
    prefix = documentation_url() + "en/latest/"
    links = re.findall(re.escape(prefix) + r"([^\s)\]>\"']*)", (ROOT / "README.md").read_text())
    return [link.split("#", 1)[0] or "index.html" for link in links]


def source_of(html: str) -> Path:
    """The page of docs/ that Sphinx builds into ``html`` (a path of the site)."""
    assert html.endswith(".html"), html
    return DOCS / (html[: -len(".html")] + ".md")


def test_the_documentation_url_is_the_read_the_docs_site() -> None:
    assert documentation_url() == "https://sb3-repmt.readthedocs.io/"


def test_readme_links_to_the_site_not_to_files_of_the_checkout() -> None:
    """On a package index's page a relative link has nowhere to go: every link of the README is
    absolute, and most of them lead into the docs site."""
    text = (ROOT / "README.md").read_text()
    text = re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)
    inline = re.findall(r"\]\(([^)\s]+)\)", text)
    definitions = re.findall(r"^\[[^\]]+\]:\s*(\S+)", text, flags=re.MULTILINE)
    relative = [t for t in inline + definitions if not re.match(r"https?://", t)]
    assert not relative, f"relative links in README.md: {relative}"
    assert len(site_links()) >= 10


def test_every_readme_link_into_the_site_has_its_page() -> None:
    links = site_links()
    assert "results/paper_250k_defaults/README.html" in links
    missing = [link for link in links if not source_of(link).is_file()]
    assert not missing, f"README links to pages that docs/ does not have: {missing}"


def test_source_of_maps_pages_as_sphinx_names_them() -> None:
    assert source_of("index.html") == DOCS / "index.md"
    assert source_of("results/feasibility/README.html") == DOCS / "results/feasibility/README.md"


# -- The built site ------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def site(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site as ``python -m sphinx -W -b html docs OUT`` builds it (warnings are errors), once
    per test run: with pytest-xdist the first worker builds it under a file lock, the other
    reads the same folder."""
    if hasattr(request.config, "workerinput"):
        out = tmp_path_factory.getbasetemp().parent / "docs_site"
    else:
        out = tmp_path_factory.mktemp("docs_site")
    with FileLock(f"{out}.lock"):
        if not (out / "index.html").is_file():
            command = [sys.executable, "-m", "sphinx", "-W", "-q", "-j", "1", "-b", "html"]
            build = subprocess.run(
                [*command, str(DOCS), str(out)], cwd=ROOT, capture_output=True, text=True
            )
            assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    return out


class _Loads(HTMLParser):
    """The URLs of the scripts (``<script src>``) and stylesheets (``<link rel=stylesheet>``) of
    an HTML page."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        attributes = dict(attrs)
        if tag == "script" and attributes.get("src"):
            self.urls.append(attributes["src"] or "")
        rel = (attributes.get("rel") or "").lower().split()
        if tag == "link" and "stylesheet" in rel and attributes.get("href"):
            self.urls.append(attributes["href"] or "")


def loads(page: Path) -> list[str]:
    parser = _Loads()
    parser.feed(page.read_text(encoding="utf-8"))
    return parser.urls


def test_loads_finds_scripts_and_stylesheets() -> None:
    parser = _Loads()
    parser.feed(
        '<script src="a.js"></script><script>inline()</script><link rel="stylesheet" '
        'href="//cdn/b.css"><link rel="next" href="c.html"><link rel="Stylesheet" href="d.css">'
    )
    assert parser.urls == ["a.js", "//cdn/b.css", "d.css"]


@pytest.mark.slow
def test_the_site_loads_nothing_from_outside_it(site: Path) -> None:
    """Offline, a page shows its formulas and styles: no page loads a script or a stylesheet
    from another host, and each one it loads is a file of the site."""
    pages = sorted(site.rglob("*.html"))
    assert len(pages) > 20
    outside, missing = [], []
    for page in pages:
        for url in loads(page):
            name = f"{page.relative_to(site)}: {url}"
            if re.match(r"^(?:[a-z][\w+.-]*:|//)", url, re.IGNORECASE):
                outside.append(name)
            elif not (page.parent / url.split("?", 1)[0].split("#", 1)[0]).is_file():
                missing.append(name)
    assert not outside, "pages loading from outside the site:\n" + "\n".join(outside[:20])
    assert not missing, "pages loading files the site lacks:\n" + "\n".join(missing[:20])


@pytest.mark.slow
def test_pages_with_formulas_load_mathjax_from_the_site(site: Path) -> None:
    page = site / "algorithms" / "repmt_sac.html"
    assert r"\(\phi\)" in page.read_text(encoding="utf-8")  # the formulas MathJax typesets
    mathjax = [url for url in loads(page) if "mathjax" in url.lower()]
    assert mathjax, "the page loads no MathJax"
    assert all(
        (page.parent / url).resolve().is_relative_to((site / "_static").resolve())
        for url in mathjax
    )


@pytest.mark.slow
def test_the_site_has_the_page_of_every_readme_link(site: Path) -> None:
    missing = [link for link in site_links() if not (site / link).is_file()]
    assert not missing, f"README links to pages the build does not make: {missing}"


def test_the_citation_page_has_the_readmes_bibtex() -> None:
    bibtex = re.compile(r"```bibtex\n(.*?)```", re.S)
    readme = bibtex.findall((ROOT / "README.md").read_text())
    assert readme and bibtex.findall((DOCS / "citation.md").read_text()) == readme


@pytest.mark.slow
def test_table_cells_keep_mean_and_std_on_one_line(site: Path) -> None:
    """A wide table's cells keep ``100.0 ± 0.0`` whole (no-break spaces) instead of wrapping it
    into one number per line."""
    html = (site / "results.html").read_text(encoding="utf-8")
    cells = re.findall(r"<td>(.*?)</td>", html, re.S)
    assert any("100.0\u00a0±\u00a00.0" in cell for cell in cells)
    assert not [cell for cell in cells if re.search(r"\d ± \d", cell)]
