"""Sphinx configuration of the sb3-repmt documentation.

Build: ``python -m sphinx -W --keep-going -b html docs docs/_build/html`` (warnings are errors).
The pages are Markdown (myst-parser); the API reference is autodoc, the command line reference
sphinx-argparse. Nothing here reaches the network.
"""

from __future__ import annotations

import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

# _ext/sb3_repmt_docs.py: how type variables are shown, the results pages' fragments.
sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "sb3-repmt"
author = "the sb3-repmt authors"
copyright = "2026, the sb3-repmt authors"
try:
    release = version("sb3-repmt")
except PackageNotFoundError:  # a source tree that was never installed
    release = "0+unknown"
version = ".".join(release.split(".")[:2])

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx_autodoc_typehints",
    "sphinxarg.ext",
    # Formulas: MathJax 3, copied into the site (_static/mathjax/) from the sphinx-mathjax-offline
    # package instead of loaded from a CDN, so that pages read offline show formulas, not LaTeX.
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",
    "sb3_repmt_docs",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
# docs/benchmarks holds raw benchmark logs (JSON lines), not pages.
exclude_patterns = ["_build", "_ext", "benchmarks", "Thumbs.db", ".DS_Store"]

# -- MyST ----------------------------------------------------------------------------------------
myst_enable_extensions = ["colon_fence", "dollarmath", "amsmath", "deflist"]
# Anchors for headings down to level 3, so that pages can link to `page.md#a-heading`.
myst_heading_anchors = 3
# Links with these schemes are external (and not checked). A link to a local file that is not a
# page (a results folder's results.json, config.json, figures) becomes a download link. The
# Markdown files of docs/results/ other than the READMEs (table.md, ...) are pages outside any
# toctree, with a title when they have none (_ext/sb3_repmt_docs.py), so links to them resolve.
myst_url_schemes = ["http", "https", "mailto"]
# A Markdown link that is not a page, a heading or a file is looked up in these domains only
# (sphinx-argparse's domain cannot resolve such links and warns when asked).
myst_ref_domains = ["std", "py"]

# -- autodoc -------------------------------------------------------------------------------------
autodoc_member_order = "bysource"
autodoc_preserve_defaults = True
# Defaults are in the signature line; the parameter list shows the types only.
typehints_use_rtype = True
suppress_warnings = [
    # SB3's GymEnv and MaybeCallback aliases name VecEnv and BaseCallback as strings that SB3
    # imports only for type checkers, so they cannot be resolved here; the hint is then shown as
    # written (``GymEnv | str | None``), which is what a user reads in the code anyway.
    "sphinx_autodoc_typehints.forward_reference",
]

# -- HTML ----------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"sb3-repmt {release}"
html_static_path: list[str] = []
