"""sb3_repmt.harness.workers.RunProcess: one run per spawned process, its outcome or why it
ended, whatever the run did (returned, raised, was killed)."""

from __future__ import annotations

import os
import signal
import time
from multiprocessing import get_context
from pathlib import Path

import pytest

from sb3_repmt.harness.workers import RunProcess, failure_reason


def returns(value: int) -> dict[str, int]:
    return {"value": value, "pid": os.getpid()}


def raises(message: str) -> None:
    raise ValueError(message + "\nsecond line")


def killed() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def exits() -> None:
    os._exit(3)


def wait_for(process: RunProcess, timeout_s: float = 60.0) -> tuple[str, object]:
    deadline = time.time() + timeout_s
    while not process.ended():
        assert time.time() < deadline, "the run's process did not end"
        time.sleep(0.05)
    return process.outcome()


@pytest.mark.parametrize(
    ("function", "args", "expected"),
    [
        (returns, (7,), None),
        (raises, ("bad input",), ("failed", "ValueError: bad input")),
        (killed, (), "killed by signal 9 (SIGKILL, as the out-of-memory killer does)"),
        (exits, (), "exited with status 3, unfinished"),
    ],
)
def test_a_run_process_reports_what_its_run_did(tmp_path, function, args, expected):
    process = RunProcess(get_context("spawn"), function, args, "test run", tmp_path)
    outcome, value = wait_for(process)
    if expected is None:
        assert outcome == "done" and value["value"] == 7
        assert value["pid"] != os.getpid()  # in a process of its own
    elif isinstance(expected, tuple):
        assert (outcome, value) == expected
    else:
        assert outcome == "failed" and value.startswith("its worker (pid ") and expected in value


def test_a_failure_without_a_path_names_the_run_folder():
    full = OSError(28, "No space left on device")
    folder = Path("/tmp/run")
    assert failure_reason(full, folder).endswith(
        "(writing in /tmp/run): free some space and rerun the same command to resume"
    )
