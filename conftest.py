"""Repository-wide pytest setup: the code blocks of README.md and docs/ run in a temporary folder."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _docs_code_blocks_run_in_tmp(request: pytest.FixtureRequest, tmp_path, monkeypatch) -> None:
    """A code block of the README or a guide writes its files (models, logs) where a user's would
    go, the working folder: give each block its own, so that a run leaves the checkout clean."""
    if request.node.get_closest_marker("markdown-docs") is not None:
        monkeypatch.chdir(tmp_path)
