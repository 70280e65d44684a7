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


def sleeps(seconds: float, marker: str) -> None:
    Path(marker + ".tmp").write_text(str(os.getpid()))
    os.replace(marker + ".tmp", marker)
    time.sleep(seconds)


def waits_for(marker: str) -> None:
    while not Path(marker).exists():
        time.sleep(0.05)


def test_run_jobs_keeps_to_the_workers_and_a_failure_does_not_stop_the_others(tmp_path):
    from sb3_repmt.harness.workers import Job, run_jobs

    jobs = [
        Job("a", returns, (1,), "job a", tmp_path),
        Job("b", raises, ("bad",), "job b", tmp_path),
        Job("c", killed, (), "job c", tmp_path),
        Job("d", returns, (4,), "job d", tmp_path),
    ]
    ended, most = [], 0

    def tick(running: list[Job]) -> None:
        nonlocal most
        most = max(most, len(running))

    run_jobs(jobs, 2, lambda job, outcome, value: ended.append((job.key, outcome, value)), tick)
    assert most == 2  # never more than the workers, and both used
    by_key = {key: (outcome, value) for key, outcome, value in ended}
    assert sorted(by_key) == ["a", "b", "c", "d"]
    assert by_key["a"][0] == by_key["d"][0] == "done" and by_key["d"][1]["value"] == 4
    assert by_key["b"] == ("failed", "ValueError: bad")
    assert by_key["c"][0] == "failed" and "SIGKILL" in by_key["c"][1]
    assert len({by_key[k][1]["pid"] for k in "ad"} | {os.getpid()}) == 3  # a process per job


def test_run_jobs_stops_every_running_process_when_the_caller_stops(tmp_path):
    from sb3_repmt.harness.workers import Job, run_jobs

    marker = str(tmp_path / "slow")
    jobs = [
        Job("slow", sleeps, (600, marker), "slow", tmp_path),
        Job("waiter", waits_for, (marker,), "waiter", tmp_path),  # ends once "slow" is running
    ]

    def on_end(job: Job, outcome: str, value: object) -> None:
        assert job.key == "waiter"
        raise KeyboardInterrupt  # as a signal turned into an exception would

    started = time.time()
    with pytest.raises(KeyboardInterrupt):
        run_jobs(jobs, 2, on_end)
    assert time.time() - started < 120  # it did not wait for the slow job
    with pytest.raises(ProcessLookupError):
        os.kill(int(Path(marker).read_text()), 0)  # terminated and joined: gone
