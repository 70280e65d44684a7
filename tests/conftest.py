"""Fixtures shared by several test modules."""

import shutil

import pytest
from filelock import FileLock

from sb3_repmt.harness.cli import main


@pytest.fixture(scope="session")
def smoke(request, tmp_path_factory):
    """A finished ``reproduce --smoke`` folder of every method (seed 0). Tests that damage it
    must leave it as they found it (a rerun of the protocol restores the same metrics).

    With pytest-xdist (``-n 2``) the protocol runs once, under a file lock, and each worker gets
    its own copy of the folder, so that one worker's repairs never race another's reads.
    """
    out = tmp_path_factory.mktemp("protocol")
    if not hasattr(request.config, "workerinput"):  # one process: no one to share with
        assert main(["reproduce", "--out", str(out), "--smoke", "--workers", "2"]) == 0
        return out
    shared = tmp_path_factory.getbasetemp().parent / "smoke_protocol"
    with FileLock(f"{shared}.lock"):
        if not (shared / "results.json").is_file():
            assert main(["reproduce", "--out", str(shared), "--smoke", "--workers", "2"]) == 0
    shutil.copytree(shared, out, dirs_exist_ok=True)
    return out


def pytest_collection_modifyitems(config, items):
    """Every test that needs the smoke protocol (a minute to build) or the CLI's rl-zoo3 runs
    (``trained``, 15 s) is ``slow``, so the edit loop (``-m "not slow"``) runs without them."""
    for item in items:
        if {"smoke", "trained"} & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
