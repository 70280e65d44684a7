"""One run of the paper's protocol, stage by stage: pretraining on the source task set (with
checkpoints it resumes from), the evaluation on the fixed suites, the fine-tuning on the OOD set,
the evaluation after it, and the run's files (the layout is in :mod:`sb3_repmt.harness.protocol`).

:func:`run_one` is what a worker process of the runner (:mod:`sb3_repmt.harness.reproduce`) does
for one method and seed; :func:`fine_tune_stage` is the fine-tuning alone, which the fine-tuning
ablation (:mod:`sb3_repmt.harness.finetune_ablation`) repeats with other recipes. How a stage
resumes, and why a resumed run gives an uninterrupted one's metrics, is in the runner's
documentation.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sb3_repmt import algorithms
from sb3_repmt.common.utils import check_int
from sb3_repmt.harness.protocol import (
    ENV_ID,
    PATHS_FILE,
    ProtocolConfig,
    atomic_write,
    read_json,
    run_dir,
    write_json,
)

__all__ = [
    "CHECKPOINT_NAME",
    "FINETUNE_SEED_OFFSET",
    "REPLICATE_SEED_STRIDE",
    "curve_callback",
    "fine_tune_stage",
    "run_one",
]

# Fine-tuning reseeds every random generator with this offset plus the run's seed (and the OOD
# envs use 1000 + seed), so that it does not depend on what ran before it in the process.
FINETUNE_SEED_OFFSET = 2000
# Seed shift of each further fine-tuning replicate of one pretrained model (fine_tune_stage).
REPLICATE_SEED_STRIDE = 10_000
# A run's pretraining checkpoint (sb3_repmt.harness.checkpoint), removed when the stage ends.
CHECKPOINT_NAME = "checkpoint"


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

    from sb3_repmt.harness.evaluation import evaluate_quad_suites, value_estimates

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
                metrics, episodes = evaluate_quad_suites(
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

    from sb3_repmt.harness.evaluation import evaluate_quad_suites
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
        before = evaluate_quad_suites(
            model, ["source", "id", "ood"], episodes_per_task=config.episodes_per_task
        )
        write_json(before_file, {**before, "_timings": timings})
    timings = {**before.pop("_timings", {}), **timings}

    timings["finetune_s"] = fine_tune_stage(config, method, seed, model, folder)
    _save_model(model, folder / "finetuned.zip")
    after, episodes = evaluate_quad_suites(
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
