"""The paper's evaluation protocol (Table 1, learning curves, OOD adaptation): the runner.

For each method and seed: pretrain on the source task set, evaluate on the fixed source,
in-distribution and OOD suites ("OOD before"), fine-tune on the OOD task set (representation
frozen for the algorithms that have one, everything trained for the others), evaluate on the
OOD suite ("OOD after"). The report (table, figures) is :mod:`sb3_repmt.harness.report`.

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

    sb3-repmt reproduce --out results --seeds 3 --pretrain-steps 150000 --finetune-steps 15000
"""

from __future__ import annotations

import ast
import csv
import io
import json
import multiprocessing
import os
import shutil
import signal
import sys
import tarfile
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from sb3_repmt import algorithms
from sb3_repmt.common.utils import check_int
from sb3_repmt.harness.protocol import (
    ENV_ID,
    METRICS_KEYS,
    PATHS_FILE,
    ProtocolConfig,
    atomic_write,
    read_json,
    run_dir,
    write_json,
)

BACKENDS = ("local", "ray")

__all__ = [
    "BACKENDS",
    "ENV_ID",
    "ProtocolBusy",
    "ProtocolConfig",
    "ProtocolInterrupted",
    "fine_tune_stage",
    "run_dir",
    "run_one",
    "run_protocol",
]

# Fine-tuning reseeds every random generator with this offset plus the run's seed (and the OOD
# envs use 1000 + seed), so that it does not depend on what ran before it in the process.
FINETUNE_SEED_OFFSET = 2000
# Seed shift of each further fine-tuning replicate of one pretrained model (fine_tune_stage).
REPLICATE_SEED_STRIDE = 10_000
LOCK_NAME = ".protocol.lock"
# A run's pretraining checkpoint (sb3_repmt.harness.checkpoint), removed when the stage ends.
CHECKPOINT_NAME = "checkpoint"


class ProtocolInterrupted(Exception):
    """SIGTERM or SIGINT stopped the protocol; ``signal_number`` says which."""

    def __init__(self, signal_number: int, message: str = "") -> None:
        super().__init__(message or signal.Signals(signal_number).name)
        self.signal_number = signal_number


class ProtocolBusy(Exception):
    """Another runner holds the ``--out`` folder."""


def curve_callback(
    folder: Path,
    stage: str,
    task_set: str,
    every: int,
    total: int,
    episodes_per_task: int,
    resume: dict[str, Any] | None = None,
) -> Any:
    """An SB3 callback that evaluates a suite every ``every`` steps into ``curve_<stage>.jsonl``
    and keeps ``progress.json`` up to date.

    One callback serves a stage trained in several ``learn()`` calls (between checkpoints): it
    starts the curve at the first call only, and gives the model the stage's ``total`` as its
    horizon, so that a learning-rate schedule runs as in one call. ``resume`` is what its
    ``state()`` returned at a checkpoint: the curve keeps its rows up to there and the wall-clock
    columns go on from the checkpoint's.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_repmt.harness.evaluation import evaluate, value_estimates

    class Curve(BaseCallback):
        started = False

        def _on_training_start(self) -> None:
            self.model._total_timesteps = total  # the stage's horizon, not this call's
            if self.started:
                return
            self.started = True
            self.curve = folder / f"curve_{stage}.jsonl"
            if resume is None:
                self.start = time.time()
                self.next_eval = every
                self.curve.write_text("")
            else:
                self.start = time.time() - resume["wall_s"]
                self.next_eval = resume["next_eval"]
                rows = self.curve.read_text().splitlines() if self.curve.is_file() else []
                kept = [r for r in rows if r.strip() and json.loads(r)["steps"] <= resume["steps"]]
                self.curve.write_text("".join(row + "\n" for row in kept))
            self._progress(self.num_timesteps)

        def state(self) -> dict[str, Any]:
            """What a checkpoint keeps to resume this callback."""
            return {
                "steps": self.num_timesteps,
                "next_eval": self.next_eval,
                "wall_s": time.time() - self.start,
            }

        def _progress(self, steps: int) -> None:
            progress = {"stage": stage, "steps": steps, "total": total, "pid": os.getpid()}
            write_json(folder / "progress.json", progress)

        def _on_step(self) -> bool:
            steps = self.num_timesteps
            if steps >= self.next_eval or steps >= total:
                self.next_eval += every
                metrics, episodes = evaluate(
                    self.model, task_set, episodes_per_task=episodes_per_task, return_episodes=True
                )
                row = {"steps": steps, "wall_s": time.time() - self.start, **metrics[task_set]}
                if hasattr(self.model, "critic"):
                    values = value_estimates(self.model, episodes[task_set])
                    row.update(values)
                    for key, value in values.items():
                        self.logger.record(f"eval/{key}", value)
                with self.curve.open("a") as f:
                    f.write(json.dumps(row) + "\n")
            if steps % 500 == 0 or steps >= total:
                self._progress(steps)
            return True

    return Curve()


def _logger(folder: Path) -> Any:
    """SB3's logger writing CSV and, when tensorboard is installed, TensorBoard files."""
    from stable_baselines3.common.logger import configure

    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    return configure(str(folder), formats)


def fine_tune_stage(
    config: ProtocolConfig,
    method: str,
    seed: int,
    model: Any,
    folder: Path,
    replicate: int = 0,
    recipe: str | None = None,
) -> float:
    """The protocol's fine-tuning of ``model`` on the OOD set; returns its wall time in s.

    Every random generator is seeded with ``FINETUNE_SEED_OFFSET + seed`` first, the OOD envs
    with ``1000 + seed`` (``replicate`` > 0, for repeated fine-tuning of one pretrained model,
    adds ``REPLICATE_SEED_STRIDE * replicate`` to both; the protocol uses 0); the fine-tuning
    yaml's envs, warm-up and recipe; SB3's logs in ``folder/log_finetune`` and the OOD curve in
    ``folder/curve_finetune.jsonl``.

    :param recipe: the fine-tuning recipe (None: the fine-tuning yaml's, else the model class's
        default), which is how the fine-tuning ablation varies this stage and nothing else
    """

    from sb3_repmt.common.finetune import fine_tune
    from sb3_repmt.zoo import model_settings

    ft = model_settings(method, finetune=True, conf_dir=config.conf_dir)
    learning_starts = config.finetune_warmup(ft)
    shift = REPLICATE_SEED_STRIDE * check_int("replicate", replicate, 0)
    model.set_random_seed(FINETUNE_SEED_OFFSET + seed + shift)
    ood_env = algorithms.get(method).make_env(
        ENV_ID, ft["n_envs"], 1000 + seed + shift, ft["env_kwargs"]
    )
    model.set_logger(_logger(folder / "log_finetune"))
    callback = curve_callback(
        folder, "finetune", "ood", config.finetune_eval_every, config.finetune_steps, 1
    )
    start = time.time()
    fine_tune(
        model,
        ood_env,
        config.finetune_steps,
        recipe=recipe or ft["recipe"],
        learning_starts=learning_starts,
        callback=callback,
    )
    return time.time() - start


def _save_model(model: Any, path: Path) -> None:
    atomic_write(path, lambda tmp: model.save(tmp))


def _load_saved(algo_class: Any, path: Path, note: Callable[[str], None]) -> Any | None:
    """The model in ``path``, or None (with a note) when it is missing or unreadable."""
    if not path.is_file():
        return None
    try:
        return algo_class.load(path, device="cpu")
    except Exception as error:
        note(f"{path.name} is unreadable ({type(error).__name__}: {error}); redoing pretraining")
        return None


def _resume_pretraining(
    config: ProtocolConfig,
    algo_class: Any,
    pre: dict[str, Any],
    folder: Path,
    make_env: Callable[[], Any],
    notes: list[str],
) -> tuple[Any, dict[str, Any] | None]:
    """The model of the run's pretraining checkpoint and its saved extras, or ``(None, None)``
    (with a note why) when there is none to resume from."""
    from sb3_repmt.harness.checkpoint import checkpoint_steps, has_checkpoint, load_checkpoint
    from sb3_repmt.zoo import settings_record

    checkpoint = folder / CHECKPOINT_NAME
    if not has_checkpoint(checkpoint):
        return None, None
    recorded = read_json(folder / "settings.json", ("pretrain",))
    steps = checkpoint_steps(checkpoint)
    if recorded is None or recorded["pretrain"] != settings_record(pre):
        notes.append("the checkpoint's settings are not today's; pretraining from the start")
        return None, None
    if steps >= config.pretrain_steps:
        notes.append(
            f"the checkpoint is at {steps} steps, not before {config.pretrain_steps}; "
            "pretraining from the start"
        )
        return None, None
    log_dir = folder / "log_pretrain"
    _keep_log_rows(log_dir, steps)  # before the new logger starts progress.csv anew
    try:
        model, resume = load_checkpoint(algo_class, checkpoint, make_env(), logger=_logger(log_dir))
    except Exception as error:
        notes.append(
            f"the checkpoint is unreadable ({type(error).__name__}: {error}); "
            "pretraining from the start"
        )
        return None, None
    notes.append(f"pretraining resumed at its checkpoint ({steps})")
    return model, resume


def _pretrain(
    config: ProtocolConfig,
    method: str,
    seed: int,
    pre: dict[str, Any],
    folder: Path,
    notes: list[str],
) -> tuple[Any, float]:
    """The pretraining stage: a new model, or the one of the run's checkpoint, trained to
    ``config.pretrain_steps`` with a checkpoint every ``config.checkpoint_every`` steps.

    :return: the model and the stage's wall time (that of the steps before the checkpoint it
        resumed from included).
    """

    from sb3_repmt.harness.checkpoint import save_checkpoint
    from sb3_repmt.zoo import settings_record

    algo_class = algorithms.get(method).algorithm_class()
    settings_file = folder / "settings.json"
    checkpoint = folder / CHECKPOINT_NAME

    def make_env() -> Any:
        return algorithms.get(method).make_env(ENV_ID, pre["n_envs"], seed, pre["env_kwargs"])

    log_dir = folder / "log_pretrain"
    model, resume = _resume_pretraining(config, algo_class, pre, folder, make_env, notes)
    if model is None:
        shutil.rmtree(checkpoint, ignore_errors=True)
        (log_dir / KEPT_LOG).unlink(missing_ok=True)
        # What this run trains with, written before it starts, so that the report can say which
        # settings each run had even after the yaml files changed.
        write_json(settings_file, {"pretrain": settings_record(pre)})
        kwargs = {**pre["model_kwargs"], "learning_starts": config.pretrain_warmup(pre)}
        model = algo_class(pre["policy"], make_env(), seed=seed, device="cpu", **kwargs)
        model.set_logger(_logger(log_dir))
    curve = curve_callback(
        folder,
        "pretrain",
        "source",
        config.eval_every,
        config.pretrain_steps,
        2,
        resume=None if resume is None else resume["curve"],
    )
    total, every = config.pretrain_steps, config.checkpoint_every
    start = time.time() - (0.0 if resume is None else resume["curve"]["wall_s"])
    while model.num_timesteps < total:
        stop = total if not every else min(total, (model.num_timesteps // every + 1) * every)
        model.learn(
            stop - model.num_timesteps,
            callback=curve,
            reset_num_timesteps=model.num_timesteps == 0,
        )
        if model.num_timesteps < total:
            save_checkpoint(model, checkpoint, extra={"curve": curve.state()})
    _merge_log_rows(log_dir)
    return model, time.time() - start


KEPT_LOG = "progress.before_resume.csv"


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[dict[str, str]]) -> None:
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(rows)


def _keep_log_rows(log_dir: Path, steps: int) -> None:
    """Before a resumed stage's logger starts ``progress.csv`` anew: keep its rows up to the
    checkpoint's ``steps`` (after those of earlier resumes) in ``progress.before_resume.csv``."""

    def before(row: dict[str, str]) -> bool:
        return float(row.get("time/total_timesteps") or 0) <= steps

    kept = [*_read_rows(log_dir / KEPT_LOG), *_read_rows(log_dir / "progress.csv")]
    if kept:
        log_dir.mkdir(parents=True, exist_ok=True)
        _write_rows(log_dir / KEPT_LOG, [row for row in kept if before(row)])


def _merge_log_rows(log_dir: Path) -> None:
    """At the end of a resumed stage: one ``progress.csv``, the kept rows then the new ones."""
    kept_file = log_dir / KEPT_LOG
    if kept_file.is_file():
        _write_rows(
            log_dir / "progress.csv",
            [*_read_rows(kept_file), *_read_rows(log_dir / "progress.csv")],
        )
        kept_file.unlink()


def run_one(config: ProtocolConfig, method: str, seed: int) -> dict[str, Any]:
    """Pretrain, evaluate, fine-tune and evaluate one method and seed; resumes a started run.

    :return: the run's metrics (also in ``metrics.json``), with ``notes``: what the resume
        found and redid (not written to the file).
    """
    import torch as th

    from sb3_repmt.harness.evaluation import evaluate
    from sb3_repmt.zoo import model_settings, settings_record

    th.set_num_threads(1)
    folder = run_dir(config, method, seed)
    folder.mkdir(parents=True, exist_ok=True)
    algo_class = algorithms.get(method).algorithm_class()
    notes: list[str] = []
    timings: dict[str, float] = {}

    pretrained = folder / "pretrained.zip"
    before_file = folder / "eval_pretrained.json"
    settings_file = folder / "settings.json"
    checkpoint = folder / CHECKPOINT_NAME
    model = _load_saved(algo_class, pretrained, notes.append)
    if model is None:
        pre = model_settings(method, conf_dir=config.conf_dir)
        model, timings["pretrain_s"] = _pretrain(config, method, seed, pre, folder, notes)
        before_file.unlink(missing_ok=True)  # it belonged to an earlier pretraining
        _save_model(model, pretrained)
        # Fine-tuning starts from the file whether or not this call pretrained, so that an
        # interrupted run gives what an uninterrupted one gives.
        model = algo_class.load(pretrained, device="cpu")
    shutil.rmtree(checkpoint, ignore_errors=True)  # the stage it belonged to is over
    before = read_json(before_file, required=("source", "id", "ood"))
    if before is None:
        if before_file.exists():
            notes.append(f"{before_file.name} is unreadable; evaluating the pretrained model again")
        before = evaluate(
            model, ["source", "id", "ood"], episodes_per_task=config.episodes_per_task
        )
        write_json(before_file, {**before, "_timings": timings})
    timings = {**before.pop("_timings", {}), **timings}

    timings["finetune_s"] = fine_tune_stage(config, method, seed, model, folder)
    _save_model(model, folder / "finetuned.zip")
    after, episodes = evaluate(
        model, "ood", episodes_per_task=config.episodes_per_task, return_episodes=True
    )
    paths = {
        **{f"positions_{i}": e.positions for i, e in enumerate(episodes["ood"])},
        **{f"reference_{i}": e.reference for i, e in enumerate(episodes["ood"])},
        "tasks": np.stack([e.task for e in episodes["ood"]]),
        "success": np.array([e.success for e in episodes["ood"]]),
    }
    atomic_write(folder / PATHS_FILE, lambda tmp: np.savez_compressed(tmp, **paths))
    recorded = read_json(settings_file, ("pretrain",))
    if recorded is None:  # pretrained before settings were recorded
        notes.append(f"{settings_file.name} is missing; recording the pretraining settings of now")
        recorded = {"pretrain": settings_record(model_settings(method, conf_dir=config.conf_dir))}
    metrics = {
        "method": method,
        "seed": seed,
        "source": before["source"],
        "id": before["id"],
        "ood_before": before["ood"],
        "ood_after": after["ood"],
        "timings": timings,
        "settings": {
            "pretrain": recorded["pretrain"],
            "finetune": settings_record(
                model_settings(method, finetune=True, conf_dir=config.conf_dir)
            ),
        },
    }
    write_json(folder / "metrics.json", metrics)
    return {**metrics, "notes": notes}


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


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: only the main process handles it (and then
    # terminates the workers), so a worker never dies half-way through a write on its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def _signals_raise_interrupt() -> Iterator[None]:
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
) -> dict[str, Any]:
    """Run every unfinished run in parallel worker processes, then write the report files.

    :param backend: ``"local"``: ``config.workers`` spawned processes on this machine;
        ``"ray"``: one Ray task per run, reserving one CPU, on the Ray cluster at ``address``
        (None: a local Ray instance with ``config.workers`` CPUs). A Ray task gets the run's
        folder as it stands on this machine and sends it back when the run ends, so results,
        resume and the report are the same as with the local backend.
    :param address: the Ray cluster (``ray.init(address=...)``), for ``backend="ray"``.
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
    with _folder_lock(out), _signals_raise_interrupt():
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
                f"--seeds {n}, on the command line, seeds=[{n}] in Python)"
            )
        started = time.time()
        failures: dict[tuple[str, int], str] = {}
        try:
            if todo and backend == "ray":
                _run_on_ray(config, todo, failures, log, address)
            elif todo:
                _run_in_pool(config, todo, len(runs) - len(todo), len(runs), failures, log)
        except ProtocolInterrupted as interrupt:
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
        unfinished = [f"{m} seed {s}: failed: {why}" for (m, s), why in failures.items()]
        results = write_report(config, wall_s=time.time() - started, unfinished=unfinished)
    if failures:
        raise RuntimeError(
            "some runs failed (rerun to retry them): "
            + "; ".join(f"{m} seed {s}: {why}" for (m, s), why in failures.items())
        )
    return results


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


def _run_in_pool(
    config: ProtocolConfig,
    todo: Sequence[tuple[str, int]],
    done_count: int,
    total: int,
    failures: dict[tuple[str, int], str],
    log: Callable[[str], Any],
) -> None:
    """Run ``todo`` in ``config.workers`` spawned processes (a fresh one per run)."""
    context = multiprocessing.get_context("spawn")  # clean torch state in every worker
    pool = context.Pool(config.workers, initializer=_worker_init, maxtasksperchild=1)
    try:
        pending = {run: pool.apply_async(run_one, (config, *run)) for run in todo}
        last_line = time.time()
        while pending:
            time.sleep(0.2)
            for run in [r for r, result in pending.items() if result.ready()]:
                result = pending.pop(run)
                done_count += 1
                try:
                    _log_done(run, result.get(), log)
                except Exception as error:  # one failed run must not lose the others
                    failures[run] = repr(error)
                    log(f"FAILED {run[0]} seed {run[1]}: {error!r}")
            if pending and time.time() - last_line >= 30:
                last_line = time.time()
                running = [
                    r
                    for r in todo
                    if r in pending and (run_dir(config, *r) / "progress.json").is_file()
                ][: config.workers]
                log(_progress_line(config, running, done_count, total))
        pool.close()
    except BaseException:
        pool.terminate()  # SIGTERM to every worker: nothing half-written is trusted later
        raise
    finally:
        pool.join()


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


def _run_on_ray(
    config: ProtocolConfig,
    todo: Sequence[tuple[str, int]],
    failures: dict[tuple[str, int], str],
    log: Callable[[str], Any],
    address: str | None,
) -> None:
    """Run ``todo`` as Ray tasks (one CPU each, a fresh worker process per run)."""
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"address": address, "include_dashboard": False}
        if address is None:  # a local instance: its workers at normal priority (Ray's is 15)
            kwargs["num_cpus"] = config.workers
            kwargs["_system_config"] = {"worker_niceness": 0}
        ray.init(**kwargs, log_to_driver=False, configure_logging=False)
    task = ray.remote(num_cpus=1, max_calls=1)(_ray_run_one)
    pending = {task.remote(config, m, s, _pack(run_dir(config, m, s))): (m, s) for m, s in todo}
    cpus = ray.cluster_resources().get("CPU", 0)
    log(f"running {len(pending)} runs as Ray tasks on a cluster of {cpus:.0f} CPUs")
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in ready:
                run = pending.pop(ref)
                try:
                    metrics, archive = ray.get(ref)
                except Exception as error:  # one failed run must not lose the others
                    failures[run] = repr(error)
                    log(f"FAILED {run[0]} seed {run[1]}: {error!r}")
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
