"""Fixtures shared by several test modules."""

import pytest

from sb3_repmt.cli import main


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """A finished ``reproduce --smoke`` folder of every method (seed 0). Tests that damage it
    must leave it as they found it (a rerun of the protocol restores the same metrics)."""
    out = tmp_path_factory.mktemp("protocol")
    assert main(["reproduce", "--out", str(out), "--smoke", "--workers", "2"]) == 0
    return out
