"""The paper's evaluation protocol (Table 1, learning curves, OOD adaptation): the runner.

For each method and seed: pretrain on the source task set, evaluate on the fixed source,
in-distribution and OOD suites ("OOD before"), fine-tune on the OOD task set (representation frozen
for the algorithms that have one, everything trained for the others), evaluate on the OOD suite
("OOD after"). A run's stages are :mod:`sb3_repmt.harness.stages`; the report (table, figures) is
:mod:`sb3_repmt.harness.report`.

What the runner guarantees:

- **Resume.** A run is two stages; each ends by writing its files atomically (the layout is in
  :mod:`sb3_repmt.harness.protocol`). A rerun of the same command skips the finished runs, starts a
  run whose pretraining finished at fine-tuning, and redoes a stage whose files are missing or
  unreadable (with one line saying so). A pretraining that was in flight resumes from its last
  checkpoint (every ``checkpoint_every`` steps, 25,000 by default, in ``checkpoint/``; the model,
  replay buffer, envs' episodes and random generators, :mod:`sb3_repmt.harness.checkpoint`), bit for
  bit; a fine-tuning in flight restarts from its beginning. Fine-tuning always starts from the saved
  ``pretrained.zip`` with its random generators seeded anew, so a resumed protocol gives the same
  metrics as an uninterrupted one. The pretraining's ``progress.csv`` keeps the rows up to the
  checkpoint; TensorBoard gets a new event file, which repeats the steps between the checkpoint and
  the interruption.
- **One runner per folder.** A second call on an ``--out`` in use refuses at once (a file lock,
  released when the first call ends, however it ends).
- **Termination.** SIGTERM or Ctrl-C stops every worker, keeps what finished, lists the
  unfinished runs in ``results.json`` and ``table.md``, and raises :class:`ProtocolInterrupted`
  (the command exits with status 130 or 143).
- **Faults stay with their run.** Each run has a worker process of its own: a worker that dies
  (the out-of-memory killer's SIGKILL) fails its run alone, with the signal as its reason, and
  a worker whose runner died ends itself. A training that becomes NaN or infinite is stopped
  (:mod:`sb3_repmt.harness.divergence`) and a write that fails (a full disk) names its path;
  either fails its run, keeping its last checkpoint and every finished file. A failed run is
  listed with its reason under the report's unfinished runs, and a rerun retries it. The
  faults the tests inject are listed in the docs' reliability page.

    sb3-repmt reproduce --out results --num-seeds 3 --pretrain-steps 150000 --finetune-steps 15000
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

from sb3_repmt.harness.protocol import (
    ENV_ID,
    METRICS_KEYS,
    ProtocolConfig,
    read_json,
    run_dir,
    write_json,
)
from sb3_repmt.harness.stages import fine_tune_stage, run_one
from sb3_repmt.harness.workers import (
    Job,
    ProtocolInterrupted,
    check_main_guard,
    failure_reason,
    run_jobs,
    signals_raise_interrupt,
)

BACKENDS = ("local", "ray")

__all__ = [
    "BACKENDS",
    "ENV_ID",
    "ProtocolBusy",
    "ProtocolConfig",
    "ProtocolInterrupted",
    "RunsProgress",
    "check_main_guard",
    "failure_reason",
    "fine_tune_stage",
    "run_dir",
    "run_finished",
    "run_one",
    "run_protocol",
    "run_steps",
]

LOCK_NAME = ".protocol.lock"


class ProtocolBusy(Exception):
    """Another runner holds the ``--out`` folder."""


def run_finished(config: ProtocolConfig, method: str, seed: int) -> bool:
    """Whether the run has a readable ``metrics.json`` (then the runner skips it)."""
    return read_json(run_dir(config, method, seed) / "metrics.json", METRICS_KEYS) is not None


def _run_state(config: ProtocolConfig, method: str, seed: int) -> str:
    """Where an unfinished run stands, from its files: ``"pretrain 40%"``, ``"not started"``."""
    progress = read_json(run_dir(config, method, seed) / "progress.json", ("stage", "steps"))
    if progress is None:
        return "not started"
    total = progress.get("total") or 1
    return f"{progress['stage']} {100 * progress['steps'] / total:.0f}%"


def _progress_line(
    config: ProtocolConfig, running: Sequence[tuple[str, int]], done: int, total: int
) -> str:
    parts = [
        f"{m}/{s} {_run_state(config, m, s).replace('not started', 'starting')}" for m, s in running
    ]
    return f"[{done}/{total} runs done] " + ", ".join(parts)


def run_steps(config: ProtocolConfig, method: str, seed: int) -> int:
    """The env steps a run has made, stage after stage (pretraining, fine-tuning, the per-task
    fine-tunings): all of them once it finished, else from its ``progress.json`` (0 before it
    starts)."""
    offsets = config.stage_offsets()
    if run_finished(config, method, seed):
        return offsets["total"]
    progress = read_json(run_dir(config, method, seed) / "progress.json", ("stage", "steps"))
    if progress is None or progress["stage"] not in offsets:
        return 0
    stage = progress["stage"]
    budget = config.pretrain_steps if stage == "pretrain" else config.finetune_steps
    return offsets[stage] + min(int(progress["steps"]), budget)


class RunsProgress:
    """A progress bar over the env steps of the runs a call runs (:func:`run_steps` of each),
    with how many of them are done; the runner's lines print above it. Disabled (or with
    nothing to run) it does nothing, and ``wrap`` gives the log back as it was.

    :param file: where the bar goes (tqdm's default, stderr, when None).
    """

    def __init__(
        self,
        config: ProtocolConfig,
        todo: Sequence[tuple[str, int]],
        enabled: bool,
        file: Any = None,
    ) -> None:
        self.config, self.todo = config, list(todo)
        self.per_run = config.stage_offsets()["total"]
        self.bar: Any = None
        self.shown = 0.0
        if enabled and self.todo:
            from tqdm import tqdm

            total = self.per_run * len(self.todo)
            self.bar = tqdm(total=total, unit="step", unit_scale=True, file=file, desc="protocol")
            self.update(force=True)

    def wrap(self, log: Callable[[str], Any]) -> Callable[[str], Any]:
        """``log`` writing above the bar when it is ``print`` and the bar shows."""
        if self.bar is None or log is not print:
            return log
        return lambda line: self.bar.write(str(line))

    def update(self, force: bool = False) -> None:
        """Read the runs' steps again (at most once a second unless ``force``)."""
        if self.bar is None or (not force and time.time() - self.shown < 1.0):
            return
        self.shown = time.time()
        steps = [run_steps(self.config, m, s) for m, s in self.todo]
        done = sum(run_finished(self.config, m, s) for m, s in self.todo)
        self.bar.n = sum(steps)
        self.bar.set_postfix_str(f"{done}/{len(self.todo)} runs done", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        """Show the last state and close the bar."""
        if self.bar is not None:
            self.update(force=True)
            self.bar.close()


@contextmanager
def _folder_lock(out: Path) -> Iterator[None]:
    from filelock import FileLock, Timeout

    lock = FileLock(str(out / LOCK_NAME))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise ProtocolBusy(
            f"{out} is in use by another 'sb3-repmt reproduce' (it holds {out / LOCK_NAME}); "
            "wait for it to end, or give another --out"
        ) from None
    try:
        yield
    finally:
        lock.release()


def run_protocol(
    config: ProtocolConfig,
    log: Callable[[str], Any] = print,
    backend: str = "local",
    address: str | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Run every unfinished run in parallel worker processes, then write the report files.

    :param backend: ``"local"``: ``config.workers`` spawned processes on this machine;
        ``"ray"``: one Ray task per run, reserving one CPU, on the Ray cluster at ``address``
        (None: a local Ray instance with ``config.workers`` CPUs). A Ray task gets the run's
        folder as it stands on this machine and sends it back when the run ends, so results,
        resume and the report are the same as with the local backend.
    :param address: the Ray cluster (``ray.init(address=...)``), for ``backend="ray"``.
    :param progress: show a progress bar over the runs' env steps (:class:`RunsProgress`), with
        the lines of ``log`` (when it is ``print``) above it.
    :return: the results (also written to ``<out>/results.json``).
    :raises ProtocolBusy: if another runner works in ``config.out``.
    :raises ProtocolInterrupted: on SIGTERM or SIGINT, after the workers ended and the report
        of the finished runs was written.
    :raises RuntimeError: if some runs failed (the others are kept and reported).
    """
    from sb3_repmt.harness.report import write_report

    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; accepted: {list(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError("address is for backend='ray'")
    if backend == "ray":
        _import_ray()  # before anything is written
    else:
        check_main_guard()
    config.validate()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    with _folder_lock(out), signals_raise_interrupt():
        previous = read_json(out / "config.json")
        current = json.loads(json.dumps(asdict(config)))
        if previous is not None and previous != current:
            changed = sorted(k for k in {*previous, *current} if previous.get(k) != current.get(k))
            log(
                f"note: config differs from the earlier call in {out} ({changed}); finished "
                "runs are kept as they are"
            )
        write_json(out / "config.json", current)

        runs = config.runs()
        todo = [r for r in runs if not run_finished(config, *r)]
        for method, seed in todo:
            if (run_dir(config, method, seed) / "metrics.json").exists():
                log(f"{method} seed {seed}: metrics.json is unreadable; redoing its fine-tuning")
        log(
            f"{len(runs) - len(todo)} of {len(runs)} runs already done; running {len(todo)} "
            f"with {config.workers} worker(s)"
        )
        if not todo and isinstance(config.seeds, int) and not isinstance(config.seeds, bool):
            n = config.seeds
            log(
                f"(seeds={n} is a number of seeds, 0..{n - 1}; for seed {n} alone give a list: "
                f"--seeds {n}, on the command line (--num-seeds {n} is the number), seeds=[{n}] "
                "in Python)"
            )
        started = time.time()
        failures: dict[tuple[str, int], str] = {}
        bar = RunsProgress(config, todo, progress)
        try:
            if todo and backend == "ray":
                _run_on_ray(config, todo, failures, bar.wrap(log), address, bar.update)
            elif todo:
                done = len(runs) - len(todo)
                _run_in_pool(config, todo, done, len(runs), failures, bar.wrap(log), bar.update)
        except ProtocolInterrupted as interrupt:
            bar.close()
            unfinished = [
                f"{m} seed {s}: {failures.get((m, s), _run_state(config, m, s))}"
                for m, s in runs
                if not run_finished(config, m, s)
            ]
            write_report(config, wall_s=time.time() - started, unfinished=unfinished)
            raise ProtocolInterrupted(
                interrupt.signal_number,
                f"interrupted by {interrupt}: {len(runs) - len(unfinished)} of {len(runs)} runs "
                f"finished and kept, {len(unfinished)} unfinished "
                f"({', '.join(u.split(':')[0] for u in unfinished)}); rerun the same command to "
                "resume",
            ) from None
        bar.close()
        unfinished = [f"{m} seed {s}: failed: {why}" for (m, s), why in failures.items()]
        results = write_report(config, wall_s=time.time() - started, unfinished=unfinished)
    if failures:
        raise RuntimeError(
            "some runs failed (rerun to retry them): "
            + "; ".join(f"{m} seed {s}: {why}" for (m, s), why in failures.items())
        )
    return results


def _run_in_pool(
    config: ProtocolConfig,
    todo: Sequence[tuple[str, int]],
    done_count: int,
    total: int,
    failures: dict[tuple[str, int], str],
    log: Callable[[str], Any],
    tick: Callable[[], Any] = lambda: None,
) -> None:
    """Run ``todo`` in at most ``config.workers`` spawned processes at a time, a fresh one per
    run (in ``todo``'s order; :func:`workers.run_jobs`); ``tick`` is called between polls (the
    progress bar's update).

    Each run has a process of its own, not a slot in a shared pool: a worker that dies (the
    out-of-memory killer's SIGKILL, a segfault) fails its run alone, with the signal or the
    exit status as its reason, and the other runs go on.
    """
    jobs = [
        Job((m, s), run_one, (config, m, s), f"sb3-repmt {m} seed {s}", run_dir(config, m, s))
        for m, s in todo
    ]
    ended, last_line = done_count, time.time()

    def on_end(job: Job, outcome: str, value: Any) -> None:
        nonlocal ended
        ended += 1
        if outcome == "done":
            _log_done(job.key, value, log)
        else:  # one failed run must not lose the others
            failures[job.key] = value
            log(f"FAILED {job.key[0]} seed {job.key[1]}: {value}")

    def poll(running: list[Job]) -> None:
        nonlocal last_line
        tick()
        if running and time.time() - last_line >= 30:
            last_line = time.time()
            log(_progress_line(config, [j.key for j in running], ended, total))

    run_jobs(jobs, config.workers, on_end, poll)


def _log_done(run: tuple[str, int], metrics: dict[str, Any], log: Callable[[str], Any]) -> None:
    method, seed = run
    for note in metrics["notes"]:
        log(f"{method} seed {seed}: {note}")
    log(
        f"done {method} seed {seed}: source success {metrics['source']['success_rate']:.0%}, "
        f"OOD after {metrics['ood_after']['success_rate']:.0%}"
    )


def _pack(folder: Path) -> bytes:
    """A run folder as a gzipped tar (empty when the folder does not exist)."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        if folder.is_dir():
            for path in sorted(folder.iterdir()):
                archive.add(path, arcname=path.name)
    return buffer.getvalue()


def _unpack(data: bytes, folder: Path) -> None:
    """Replace ``folder``'s files by those of a :func:`_pack` archive: extracted beside, then
    each moved in with a rename (every file atomic, as the runner writes them)."""
    folder.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".incoming-", dir=folder.parent))
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
            archive.extractall(staging, filter="data")
        for path in sorted(staging.iterdir()):
            target = folder / path.name
            if path.is_dir():
                shutil.rmtree(target, ignore_errors=True)
            os.replace(path, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError("the ray backend needs ray: pip install 'sb3-repmt[ray]'") from None
    return ray


def _ray_run_one(
    config: ProtocolConfig, method: str, seed: int, folder_archive: bytes
) -> tuple[dict[str, Any], bytes]:
    """One run in a Ray worker, in a scratch copy of its folder; returns the metrics and the
    run folder as it ends."""
    with tempfile.TemporaryDirectory(prefix="sb3-repmt-") as scratch:
        local = ProtocolConfig(**{**config.__dict__, "out": scratch})
        folder = run_dir(local, method, seed)
        _unpack(folder_archive, folder)
        metrics = run_one(local, method, seed)
        return metrics, _pack(folder)


def _ray_failure(error: Exception) -> str:
    """Why a Ray task of a run failed, in one line: what the run raised, or (its worker process
    died: a SIGKILL, the out-of-memory killer) Ray's error."""
    cause = getattr(error, "cause", None)  # a RayTaskError wraps what the run raised
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {(str(cause).splitlines() or [''])[0]}"
    first = (str(error).strip().splitlines() or [""])[0]
    return f"{type(error).__name__}: {first} (its Ray worker process died)"


def _run_on_ray(
    config: ProtocolConfig,
    todo: Sequence[tuple[str, int]],
    failures: dict[tuple[str, int], str],
    log: Callable[[str], Any],
    address: str | None,
    tick: Callable[[], Any] = lambda: None,
) -> None:
    """Run ``todo`` as Ray tasks (one CPU each, a fresh worker process per run); ``tick`` is
    called between polls (a run's steps show when its folder comes back)."""
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"address": address, "include_dashboard": False}
        if address is None:  # a local instance: its workers at normal priority (Ray's is 15)
            kwargs["num_cpus"] = config.workers
            kwargs["_system_config"] = {"worker_niceness": 0}
        ray.init(**kwargs, log_to_driver=False, configure_logging=False)
    # No retries: a run whose worker died fails alone with the reason, as on the local backend
    # (Ray would start it again from its folder as it was sent, which a rerun does as well).
    task = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(_ray_run_one)
    pending = {task.remote(config, m, s, _pack(run_dir(config, m, s))): (m, s) for m, s in todo}
    cpus = ray.cluster_resources().get("CPU", 0)
    log(f"running {len(pending)} runs as Ray tasks on a cluster of {cpus:.0f} CPUs")
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            tick()
            for ref in ready:
                run = pending.pop(ref)
                try:
                    metrics, archive = ray.get(ref)
                except Exception as error:  # one failed run must not lose the others
                    failures[run] = _ray_failure(error)
                    log(f"FAILED {run[0]} seed {run[1]}: {failures[run]}")
                    continue
                _unpack(archive, run_dir(config, *run))
                _log_done(run, metrics, log)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()
