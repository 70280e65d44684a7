"""Repository-wide pytest setup for the code blocks of README.md and docs/ (markdown-docs)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _docs_code_blocks_setup(
    request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[None]:
    """Run each README or guide code block in its own temporary folder (a block writes its files,
    models and logs, where a user's would go: the working folder) and with one torch thread (two
    test workers on two cores: more threads only contend)."""
    if request.node.get_closest_marker("markdown-docs") is None:
        yield
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The code blocks of the docs train small models for seconds each: they are ``slow`` (the
    edit loop, ``-m "not slow"``, leaves them out; the full suite and CI run them)."""
    for item in items:
        if item.get_closest_marker("markdown-docs") is not None:
            item.add_marker(pytest.mark.slow)
