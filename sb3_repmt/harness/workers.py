"""Worker processes and stop signals, shared by the protocol runner
(:mod:`sb3_repmt.harness.reproduce`) and the benchmarks that run workers of their own (the
fine-tuning ablation, the panda benchmark): each run in a process of its own
(:class:`RunProcess`), at most so many at a time (:func:`run_jobs`), a worker ignores Ctrl-C
(:func:`worker_init`), the main process turns SIGTERM and SIGINT into
:class:`ProtocolInterrupted` (:func:`signals_raise_interrupt`), and a script that starts spawned
workers from its top level is refused before it hangs (:func:`check_main_guard`).
"""

from __future__ import annotations

import ast
import errno
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

__all__ = [
    "Job",
    "ProtocolInterrupted",
    "RunProcess",
    "check_main_guard",
    "exit_with_parent",
    "failure_reason",
    "run_jobs",
    "signals_raise_interrupt",
    "worker_init",
]


class ProtocolInterrupted(Exception):
    """SIGTERM or SIGINT stopped the protocol; ``signal_number`` says which."""

    def __init__(self, signal_number: int, message: str = "") -> None:
        super().__init__(message or signal.Signals(signal_number).name)
        self.signal_number = signal_number


def worker_init() -> None:
    """The initializer of a worker process: it ignores SIGINT. Ctrl-C reaches the whole process
    group: only the main process handles it (and then terminates the workers), so a worker never
    dies half-way through a write on its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def exit_with_parent(poll_s: float = 1.0) -> threading.Thread:
    """End this process (status 1) within ``poll_s`` seconds of its parent's death.

    A SIGKILL of the runner alone (``kill -9 <pid>``, a job scheduler that signals only the
    process it started) cannot be caught, so the runner cannot stop its workers then: each
    worker watches its parent instead (a daemon thread polling ``os.getppid()``, which changes
    when the parent dies and the worker is re-parented), so that no orphan goes on writing into
    a folder that a rerun works in. Every file the resume reads is written atomically, so ending
    at any point is safe.

    :return: the watching thread (already started).
    """
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    thread = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    thread.start()
    return thread


@contextmanager
def signals_raise_interrupt() -> Iterator[None]:
    """SIGTERM and SIGINT raise :class:`ProtocolInterrupted` in the main thread meanwhile."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise ProtocolInterrupted(signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def failure_reason(error: BaseException, folder: Path) -> str:
    """Why a run failed, in one line: the type and the first line of what it raised. A full
    disk met by a write that names no path (an append to a curve, SB3's CSV log) gets the run's
    ``folder`` and what to do; the atomic writes name their path already."""
    first = (str(error).strip().splitlines() or [""])[0]
    reason = f"{type(error).__name__}: {first}"
    full = isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT)
    if full and not getattr(error, "filename", None) and str(folder) not in first:
        reason += f" (writing in {folder}): free some space and rerun the same command to resume"
    return reason


def _child_main(
    connection: Any, function: Callable[..., Any], args: tuple[Any, ...], folder: Path
) -> None:
    """A worker process: ``function(*args)`` (one run), its outcome sent back as ``("done",
    result)`` or ``("failed", reason)``. It ignores Ctrl-C (the runner stops it) and ends itself
    when the runner dies (a SIGKILL, which nothing can catch), so that no orphan writes on."""
    import traceback

    from sb3_repmt.harness.divergence import TrainingDiverged

    worker_init()
    exit_with_parent()
    try:
        message: tuple[str, Any] = ("done", function(*args))
    except Exception as error:
        if not isinstance(error, TrainingDiverged | OSError):  # those say all in one line
            traceback.print_exc()  # to the runner's stderr; the reason is its first line
        message = ("failed", failure_reason(error, folder))
    connection.send(message)
    connection.close()


class RunProcess:
    """One run in a spawned process of its own, and the end of the pipe its outcome comes back
    on. A process per run, not a slot in a shared pool: a worker that dies (the out-of-memory
    killer's SIGKILL, a segfault) fails its run alone, with the signal or the exit status as its
    reason (a ``multiprocessing.Pool`` waits forever for a result its dead worker never sends).

    :param context: a multiprocessing context (``get_context("spawn")``)
    :param function: the run, a module-level function (it is pickled to the child)
    :param args: its arguments
    :param name: the process's name
    :param folder: the run's folder, named by a failure reason that names no path
    """

    def __init__(
        self,
        context: Any,
        function: Callable[..., Any],
        args: tuple[Any, ...],
        name: str,
        folder: Path,
    ) -> None:
        self.receive, send = context.Pipe(duplex=False)
        self.process = context.Process(
            target=_child_main,
            args=(send, function, args, folder),
            name=name,
            daemon=True,  # stopped by multiprocessing if the runner exits without cleaning up
        )
        self.process.start()
        send.close()  # the child holds its own copy: EOF here once the child has gone
        self.message: tuple[str, Any] | None = None

    def ended(self) -> bool:
        """Whether the outcome came back or the process is gone (read as soon as it comes:
        a large outcome would block the child's send otherwise)."""
        if self.message is None and self.receive.poll():
            try:
                self.message = self.receive.recv()
            except EOFError:  # the child died without a word
                self.message = ("failed", None)
        return self.message is not None or self.process.exitcode is not None

    def outcome(self) -> tuple[str, Any]:
        """``("done", result)``, or ``("failed", reason)`` where the reason names what the
        run raised, or the signal or exit status its process ended with."""
        if self.message is None and self.receive.poll():  # sent just before it exited
            self.ended()
        self.process.join()
        self.receive.close()
        if self.message is not None and self.message[1] is not None:
            return self.message
        code, pid = self.process.exitcode, self.process.pid
        if code is not None and code < 0:
            name = signal.Signals(-code).name
            why = ", as the out-of-memory killer does" if -code == signal.SIGKILL else ""
            return "failed", f"its worker (pid {pid}) was killed by signal {-code} ({name}{why})"
        return "failed", f"its worker (pid {pid}) exited with status {code}, unfinished"


class Job(NamedTuple):
    """One run for :func:`run_jobs`: ``function(*args)`` in a process named ``name``; ``key``
    names it to the caller, ``folder`` is the run's folder (named by a failure reason)."""

    key: Any
    function: Callable[..., Any]
    args: tuple[Any, ...]
    name: str
    folder: Path


def run_jobs(
    jobs: Sequence[Job],
    workers: int,
    on_end: Callable[[Job, str, Any], Any],
    tick: Callable[[list[Job]], Any] = lambda running: None,
    poll_s: float = 0.2,
) -> None:
    """Run ``jobs`` in at most ``workers`` spawned processes at a time, a fresh
    :class:`RunProcess` per job, in their order.

    ``on_end(job, outcome, value)`` is called in this process as each job ends: ``"done"`` with
    its result or ``"failed"`` with the reason (a failed job does not stop the others);
    ``tick(running)`` between polls. Whatever stops the loop (an exception in ``on_end``,
    :class:`ProtocolInterrupted` from :func:`signals_raise_interrupt`) first terminates every
    process still running, so none goes on writing into a run folder that a rerun resumes.
    """
    import multiprocessing

    context = multiprocessing.get_context("spawn")  # a clean torch state in every worker
    waiting = list(jobs)
    running: list[tuple[Job, RunProcess]] = []  # (a job's arguments need not be hashable)
    try:
        while waiting or running:
            while waiting and len(running) < workers:
                job = waiting.pop(0)
                process = RunProcess(context, job.function, job.args, job.name, job.folder)
                running.append((job, process))
            time.sleep(poll_s)
            tick([job for job, _ in running])
            for job, process in [(j, p) for j, p in running if p.ended()]:
                # Out of ``running`` one at a time: if ``on_end`` raises, the runs that ended
                # beside it are still there, joined below.
                running = [(j, p) for j, p in running if p is not process]
                on_end(job, *process.outcome())
    finally:
        for _, process in running:  # stopped: nothing half-written is trusted later
            process.process.terminate()
        for _, process in running:
            process.process.join()


def _guarded_lines(tree: ast.Module) -> set[int]:
    """The line numbers inside the ``if __name__ == "__main__":`` blocks of a module."""
    lines: set[int] = set()
    for node in tree.body:
        test = node.test if isinstance(node, ast.If) else None
        if (
            isinstance(test, ast.Compare)
            and isinstance(test.left, ast.Name)
            and test.left.id == "__name__"
            and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in test.comparators)
        ):
            end = node.end_lineno or node.lineno
            lines.update(range(node.lineno, end + 1))
    return lines


def check_main_guard() -> None:
    """Refuse a call to the local runner from a script's top level, outside
    ``if __name__ == "__main__":``.

    The local backend's worker processes are spawned, and each one imports the script it was
    started from: an unguarded call would start the protocol again in every worker, and
    ``multiprocessing.Pool`` would replace the failing workers for ever (the call hangs).
    The interactive interpreter and notebooks (no script file) and ``python -m package`` (its
    ``__main__`` is not imported again) are fine.

    :raises RuntimeError: if the script that is running called the runner unguarded.
    """
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if path is None or not Path(path).is_file():
        return
    spec_name = getattr(getattr(main, "__spec__", None), "name", "") or ""
    if spec_name.endswith("__main__"):  # ``python -m package``: multiprocessing does not rerun it
        return
    frame = sys._getframe(1)
    while frame is not None and not (
        frame.f_code.co_name == "<module>" and frame.f_globals.get("__name__") == "__main__"
    ):
        frame = frame.f_back
    if frame is None:  # the script's top level is not on the stack (a thread, an import hook)
        return
    try:
        tree = ast.parse(Path(path).read_text())
    except (OSError, SyntaxError, ValueError):
        return
    if frame.f_lineno not in _guarded_lines(tree):
        raise RuntimeError(
            f"run_protocol was called at the top level of {path} (line {frame.f_lineno}): its "
            "worker processes are spawned and import that script again, so put the call under "
            '`if __name__ == "__main__":`'
        )
