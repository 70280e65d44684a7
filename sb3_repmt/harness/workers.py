"""Worker processes and stop signals, shared by the protocol runner
(:mod:`sb3_repmt.harness.reproduce`) and the benchmarks that run workers of their own (the
fine-tuning ablation, the panda benchmark): a worker ignores Ctrl-C (:func:`worker_init`), the
main process turns SIGTERM and SIGINT into :class:`ProtocolInterrupted`
(:func:`signals_raise_interrupt`), and a script that starts spawned workers from its top level is
refused before it hangs (:func:`check_main_guard`).
"""

from __future__ import annotations

import ast
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "ProtocolInterrupted",
    "check_main_guard",
    "exit_with_parent",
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
