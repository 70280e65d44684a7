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
from sb3_repmt.harness.divergence import FiniteCheck, TrainingDiverged
from sb3_repmt.harness.protocol import (
    ENV_ID,
    PATHS_FILE,
    ProtocolConfig,
    atomic_write,
    per_task_stage_names,
    read_json,
    run_dir,
    write_json,
)

__all__ = [
    "CHECKPOINT_NAME",
    "FINETUNE_SEED_OFFSET",
    "PER_TASK_SEED_STRIDE",
    "REPLICATE_SEED_STRIDE",
    "curve_callback",
    "fine_tune_stage",
    "per_task_tasks",
    "run_one",
]

# Fine-tuning reseeds every random generator with this offset plus the run's seed (and the OOD
# envs use 1000 + seed), so that it does not depend on what ran before it in the process.
FINETUNE_SEED_OFFSET = 2000
# Seed shift of each further fine-tuning replicate of one pretrained model (fine_tune_stage).
REPLICATE_SEED_STRIDE = 10_000
# Seed shift of the per-task fine-tuning of task k (k + 1 strides; fine_tune_stage).
PER_TASK_SEED_STRIDE = 100_000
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
    tasks: np.ndarray | None = None,
) -> Any:
    """An SB3 callback that evaluates a suite every ``every`` steps into ``curve_<stage>.jsonl``
    (the episodes' records, :mod:`sb3_repmt.harness.scoring`, into ``records_<stage>.jsonl``)
    and keeps ``progress.json`` up to date. ``tasks``: fly these tasks (as suite ``task_set``)
    in place of the suite's.

    One callback serves a stage trained in several ``learn()`` calls (between checkpoints): it
    starts the curve at the first call only, and gives the model the stage's ``total`` as its
    horizon, so that a learning-rate schedule runs as in one call. ``resume`` is what its
    ``state()`` returned at a checkpoint: the curve keeps its rows up to there and the wall-clock
    columns go on from the checkpoint's.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_repmt.harness.evaluation import evaluate_quad_suites, evaluate_tasks, value_estimates

    def evaluate(model: Any) -> tuple[dict[str, Any], list[Any]]:
        if tasks is not None:
            return evaluate_tasks(model, tasks, task_set, episodes_per_task=episodes_per_task)
        metrics, episodes = evaluate_quad_suites(
            model, task_set, episodes_per_task=episodes_per_task, return_episodes=True
        )
        return metrics[task_set], episodes[task_set]

    class Curve(BaseCallback):
        started = False

        def _on_training_start(self) -> None:
            self.model._total_timesteps = total  # the stage's horizon, not this call's
            if self.started:
                return
            self.started = True
            self.curve = folder / f"curve_{stage}.jsonl"
            self.records = folder / f"records_{stage}.jsonl"
            if resume is None:
                self.start = time.time()
                self.next_eval = every
                self.curve.write_text("")
                self.records.write_text("")
            else:
                self.start = time.time() - resume["wall_s"]
                self.next_eval = resume["next_eval"]
                for path in (self.curve, self.records):
                    _keep_rows_until(path, resume["steps"])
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
                metrics, episodes = evaluate(self.model)
                records = metrics.pop("records")
                row = {"steps": steps, "wall_s": time.time() - self.start, **metrics}
                if hasattr(self.model, "critic"):
                    values = value_estimates(self.model, episodes)
                    row.update(values)
                    for key, value in values.items():
                        self.logger.record(f"eval/{key}", value)
                with self.curve.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                with self.records.open("a") as f:
                    f.write(json.dumps({"steps": steps, "records": records}) + "\n")
            if steps % 500 == 0 or steps >= total:
                self._progress(steps)
            return True

    return Curve()


def _keep_rows_until(path: Path, steps: int) -> None:
    """Keep the rows of a ``.jsonl`` file (curve, records) up to ``steps`` (a resume)."""
    rows = path.read_text().splitlines() if path.is_file() else []
    kept = []
    for row in rows:
        try:
            if json.loads(row)["steps"] <= steps:
                kept.append(row)
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line, from a run killed while writing it
    path.write_text("".join(row + "\n" for row in kept))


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


def per_task_tasks() -> np.ndarray:
    """The tasks of the per-task fine-tuning, in order: the paper's OOD suite (P3, P4, P5)."""
    from sb3_repmt.harness.scoring import SCORINGS

    return SCORINGS["paper"].suite("ood", 0)


def fine_tune_stage(
    config: ProtocolConfig,
    method: str,
    seed: int,
    model: Any,
    folder: Path,
    replicate: int = 0,
    recipe: str | None = None,
    per_task_index: int | None = None,
) -> float:
    """The protocol's fine-tuning of ``model`` on the OOD set; returns its wall time in s.

    Every random generator is seeded with ``FINETUNE_SEED_OFFSET + seed`` first, the OOD envs
    with ``1000 + seed`` (``replicate`` > 0, for repeated fine-tuning of one pretrained model,
    adds ``REPLICATE_SEED_STRIDE * replicate`` to both; the protocol uses 0); the fine-tuning
    yaml's envs, warm-up and recipe; SB3's logs in ``folder/log_finetune`` and the OOD curve in
    ``folder/curve_finetune.jsonl``.

    :param recipe: the fine-tuning recipe (None: the fine-tuning yaml's, else the model class's
        default), which is how the fine-tuning ablation varies this stage and nothing else
    :param per_task_index: fine-tune on task ``k`` of :func:`per_task_tasks` alone (its envs
        hold that one task, the yaml's other env settings kept), the stage ``finetune_P<d>``:
        both seeds shifted by ``PER_TASK_SEED_STRIDE * (k + 1)``, logs in
        ``folder/log_finetune_P<d>``, the curve (on that task) in ``curve_finetune_P<d>.jsonl``
    """

    from sb3_repmt.common.finetune import fine_tune
    from sb3_repmt.zoo import model_settings

    ft = model_settings(method, finetune=True, conf_dir=config.conf_dir)
    learning_starts = config.finetune_warmup(ft)
    shift = REPLICATE_SEED_STRIDE * check_int("replicate", replicate, 0)
    env_kwargs, stage, tasks = dict(ft["env_kwargs"]), "finetune", None
    if per_task_index is not None:
        tasks = per_task_tasks()[[per_task_index]]
        stage = per_task_stage_names()[per_task_index]
        shift += PER_TASK_SEED_STRIDE * (per_task_index + 1)
        env_kwargs.pop("task_set", None)
        env_kwargs["tasks"] = tasks.tolist()
    model.set_random_seed(FINETUNE_SEED_OFFSET + seed + shift)
    ood_env = algorithms.get(method).make_env(ENV_ID, ft["n_envs"], 1000 + seed + shift, env_kwargs)
    model.set_logger(_logger(folder / f"log_{stage}"))
    callback = curve_callback(
        folder,
        stage,
        "ood",
        config.finetune_eval_every,
        config.finetune_steps,
        1,
        tasks=tasks,
    )
    where = f"{method} seed {seed}, {stage}" + (f" (replicate {replicate})" if replicate else "")
    check = FiniteCheck(where)
    start = time.time()
    try:
        with check.guard():
            fine_tune(
                model,
                ood_env,
                config.finetune_steps,
                recipe=recipe or ft["recipe"],
                learning_starts=learning_starts,
                callback=[callback, check],
            )
    except TrainingDiverged as error:
        raise TrainingDiverged(
            f"{error}; nothing of this fine-tuning was saved ({folder / 'pretrained.zip'} and its "
            "evaluation are kept): lower its learning rate (--conf-dir) and rerun, which "
            "fine-tunes from the pretrained model again",
            error.step,
        ) from error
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
    check = FiniteCheck(f"{method} seed {seed}, pretrain")
    while model.num_timesteps < total:
        stop = total if not every else min(total, (model.num_timesteps // every + 1) * every)
        try:
            with check.guard():
                model.learn(
                    stop - model.num_timesteps,
                    callback=[curve, check],
                    reset_num_timesteps=model.num_timesteps == 0,
                )
        except TrainingDiverged as error:
            kept = _kept_checkpoint(checkpoint)
            raise TrainingDiverged(f"{error}; {kept}", error.step) from error
        if model.num_timesteps < total:  # the check at the end of learn() passed: finite
            save_checkpoint(model, checkpoint, extra={"curve": curve.state()})
    _merge_log_rows(log_dir)
    return model, time.time() - start


def _kept_checkpoint(checkpoint: Path) -> str:
    """What a pretraining that diverged keeps, and what to do, for its error message."""
    from sb3_repmt.harness.checkpoint import checkpoint_steps, has_checkpoint

    advice = (
        "lower the learning rate (--conf-dir) and rerun: the pretraining then starts anew, "
        "as it does for any change of its settings"
    )
    if has_checkpoint(checkpoint):
        return (
            f"its last good checkpoint ({checkpoint_steps(checkpoint)} steps, finite) is kept in "
            f"{checkpoint} (a rerun with the same settings resumes from it); {advice}"
        )
    return f"it had no checkpoint yet; {advice}"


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


def _evaluate(
    config: ProtocolConfig, model: Any, task_sets: list[str]
) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """The protocol's evaluation of ``model`` on ``task_sets``: the main one (``tracking`` on
    ``config.suite_seed``'s suites) by task set, and each of ``config.evaluations()`` under
    ``"evaluations"`` (the further suite draws without ``source``, whose tasks they share);
    with the main evaluation's episodes by task set."""
    from sb3_repmt.harness.evaluation import evaluate_quad_suites

    def suites(scoring: str, suite_seed: int, names: list[str]) -> Any:
        return evaluate_quad_suites(
            model,
            names,
            episodes_per_task=config.episodes_per_task,
            scoring=scoring,
            suite_seed=suite_seed,
            return_episodes=True,
        )

    result, episodes = suites("tracking", config.suite_seed, task_sets)
    result["evaluations"] = {}
    for name, (scoring, suite_seed) in config.evaluations().items():
        names = task_sets if scoring != "tracking" else [t for t in task_sets if t != "source"]
        result["evaluations"][name] = suites(scoring, suite_seed, names)[0]
    return result, episodes


def _per_task_finetune(
    config: ProtocolConfig, method: str, seed: int, folder: Path, notes: list[str]
) -> dict[str, Any]:
    """The per-task fine-tuning (:func:`fine_tune_stage` with ``per_task_index``): for each task
    of :func:`per_task_tasks`, a copy of ``pretrained.zip`` fine-tuned on it alone, evaluated on
    it by every scoring; each task's result in ``<stage>.json`` (written atomically, so a
    rerun skips the tasks that finished). Returns, per scoring, the ``ood_after`` metrics over
    the tasks (one suite task each), with the tasks and each one's wall time."""
    from sb3_repmt.harness.evaluation import evaluate_tasks, merge_suite_metrics

    algo_class = algorithms.get(method).algorithm_class()
    tasks = per_task_tasks()
    parts: list[dict[str, Any]] = []
    for k in range(len(tasks)):
        stage = per_task_stage_names()[k]
        done_file = folder / f"{stage}.json"
        done = read_json(done_file, ("tracking", "paper", "finetune_s"))
        if done is None:
            if done_file.exists():
                notes.append(f"{done_file.name} is unreadable; fine-tuning {stage} again")
            model = algo_class.load(folder / "pretrained.zip", device="cpu")
            wall_s = fine_tune_stage(config, method, seed, model, folder, per_task_index=k)
            done = {"task": tasks[k].tolist(), "finetune_s": wall_s}
            for scoring in ("tracking", "paper"):
                done[scoring], _ = evaluate_tasks(
                    model,
                    tasks[[k]],
                    "ood",
                    scoring=scoring,
                    episodes_per_task=config.episodes_per_task,
                    seed=k * config.episodes_per_task,  # the start noise it has in the suite
                )
            write_json(done_file, done)
        parts.append(done)
    return {
        "tasks": [p["task"] for p in parts],
        "finetune_s": [p["finetune_s"] for p in parts],
        **{
            scoring: {"ood_after": merge_suite_metrics([p[scoring] for p in parts])}
            for scoring in ("tracking", "paper")
        },
    }


def _joined_evaluations(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """Per further evaluation, its suites before fine-tuning (``ood`` as ``ood_before``) and its
    OOD suite after (``ood_after``), as the run's metrics keep them."""
    return {
        name: {
            **{k: v for k, v in suites.items() if k != "ood"},
            "ood_before": suites["ood"],
            "ood_after": after[name]["ood"],
        }
        for name, suites in before.items()
    }


def run_one(config: ProtocolConfig, method: str, seed: int) -> dict[str, Any]:
    """Pretrain, evaluate, fine-tune and evaluate one method and seed; resumes a started run.

    :return: the run's metrics (also in ``metrics.json``), with ``notes``: what the resume
        found and redid (not written to the file).
    """
    import torch as th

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
    before = read_json(before_file, required=("source", "id", "ood", "evaluations"))
    if before is None or set(before["evaluations"]) != set(config.evaluations()):
        if before_file.exists():
            notes.append(
                f"{before_file.name} is unreadable or lacks this protocol's evaluations; "
                "evaluating the pretrained model again"
            )
        saved_timings = (read_json(before_file) or {}).get("_timings", {})
        before, _ = _evaluate(config, model, ["source", "id", "ood"])
        write_json(before_file, {**before, "_timings": {**saved_timings, **timings}})
    timings = {**before.pop("_timings", {}), **timings}

    timings["finetune_s"] = fine_tune_stage(config, method, seed, model, folder)
    _save_model(model, folder / "finetuned.zip")
    after, by_set = _evaluate(config, model, ["ood"])
    episodes = by_set["ood"]
    paths = {
        **{f"positions_{i}": e.positions for i, e in enumerate(episodes)},
        **{f"reference_{i}": e.reference for i, e in enumerate(episodes)},
        "tasks": np.stack([e.task for e in episodes]),
        "success": np.array([e.success for e in episodes]),
    }
    atomic_write(folder / PATHS_FILE, lambda tmp: np.savez_compressed(tmp, **paths))
    recorded = read_json(settings_file, ("pretrain",))
    if recorded is None:  # pretrained before settings were recorded
        notes.append(f"{settings_file.name} is missing; recording the pretraining settings of now")
        recorded = {"pretrain": settings_record(model_settings(method, conf_dir=config.conf_dir))}
    metrics: dict[str, Any] = {
        "method": method,
        "seed": seed,
        "source": before["source"],
        "id": before["id"],
        "ood_before": before["ood"],
        "ood_after": after["ood"],
        "evaluations": _joined_evaluations(before["evaluations"], after["evaluations"]),
        "timings": timings,
        "settings": {
            "pretrain": recorded["pretrain"],
            "finetune": settings_record(
                model_settings(method, finetune=True, conf_dir=config.conf_dir)
            ),
        },
    }
    if config.per_task_finetune:
        metrics["per_task"] = _per_task_finetune(config, method, seed, folder, notes)
        timings["per_task_finetune_s"] = float(sum(metrics["per_task"]["finetune_s"]))
    write_json(folder / "metrics.json", metrics)
    return {**metrics, "notes": notes}
