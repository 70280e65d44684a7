"""What a protocol run is: its configuration, the layout of its folder, safe file writes.

Shared by the runner (:mod:`sb3_repmt.harness.reproduce`) and the report
(:mod:`sb3_repmt.harness.report`), which do not import each other's internals.

An ``--out`` folder holds ``config.json``, the report files (``results.json``, ``table.md``,
figures) and one folder per run, ``runs/<method>_seed<seed>/``, with:

- ``pretrained.zip``, ``eval_pretrained.json`` (the suites after pretraining): the pretraining
  stage, done when both are readable;
- ``finetuned.zip``, ``ood_after_paths.npz``, ``metrics.json``: the fine-tuning stage, done (and
  the run finished) when ``metrics.json`` is readable;
- ``curve_<stage>.jsonl``, ``log_<stage>/`` (SB3's CSV and TensorBoard logs), ``progress.json``.

Every file the resume logic reads is written atomically (written beside, then renamed), so a
killed run never leaves half a file that a rerun would trust.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from multitask_quad.trajectories import SUITE_SEED
from sb3_repmt import algorithms
from sb3_repmt.common.utils import check_int, json_safe

ENV_ID = "MultiTaskQuad-v0"


@dataclass
class ProtocolConfig:
    """Budgets and scope of a protocol run (defaults: the paper's budget).

    :param out: results folder.
    :param methods: algorithms, names of :data:`sb3_repmt.algorithms.ALGORITHMS`.
    :param seeds: a number of seeds (0..seeds-1) or an explicit list of seeds.
    :param pretrain_steps: pretraining env steps on the source set (paper: 250,000).
    :param finetune_steps: fine-tuning env steps on the OOD set (paper: 10% of pretraining).
    :param eval_every: env steps between two source-suite evaluations while pretraining.
    :param finetune_eval_every: env steps between two OOD-suite evaluations while fine-tuning.
    :param episodes_per_task: episodes per suite task in the final evaluations.
    :param pretrain_learning_starts: warm-up steps of pretraining (None: the shipped yaml's).
    :param finetune_learning_starts: warm-up steps of fine-tuning (None: the shipped yaml's).
    :param workers: parallel worker processes (one torch thread each).
    :param conf_dir: a folder of rl-zoo yaml files (``<method>.yml``, ``<method>_finetune.yml``)
        that replace the shipped ones; None uses the shipped hyperparameters.
    :param checkpoint_every: env steps between two checkpoints of a pretraining
        (:mod:`sb3_repmt.harness.checkpoint`), from which an interrupted run resumes bit for bit;
        0: none (an interrupted pretraining starts again). Fine-tuning, 10% of the budget, has
        none.
    :param suite_seed: the draw of the ID and OOD evaluation suites
        (:func:`multitask_quad.trajectories.evaluation_suite`) every table is scored on.
    :param extra_suite_seeds: further draws of the suites, each also evaluated (``tracking``
        scoring) and reported beside, e.g. the suites of earlier results.
    :param per_task_finetune: also fine-tune as the paper's authors did: one copy of the
        pretrained model per task of the paper's OOD suite (P3, P4, P5), each for the whole
        ``finetune_steps`` on its task alone, evaluated on its task; beside the fine-tuning on
        the mixed OOD set, which is always run.
    """

    out: str
    methods: list[str] = field(default_factory=algorithms.names)
    seeds: int | list[int] = 5
    pretrain_steps: int = 250_000
    finetune_steps: int = 25_000
    eval_every: int = 10_000
    finetune_eval_every: int = 2_500
    episodes_per_task: int = 2
    pretrain_learning_starts: int | None = None
    finetune_learning_starts: int | None = None
    workers: int = 2
    conf_dir: str | None = None
    checkpoint_every: int = 25_000
    suite_seed: int = SUITE_SEED
    extra_suite_seeds: list[int] = field(default_factory=list)
    per_task_finetune: bool = True

    def evaluations(self) -> dict[str, tuple[str, int]]:
        """The evaluations beside the main one (``tracking`` scoring on ``suite_seed``'s suites,
        the top-level ``source``/``id``/``ood_*`` of a run's metrics), by the name its metrics
        keep them under: ``"paper"`` (the paper's scoring) and ``"suite<seed>"`` for each of
        ``extra_suite_seeds``; each maps to (scoring, suite seed)."""
        plan = {"paper": ("paper", self.suite_seed)}
        plan.update({f"suite{s}": ("tracking", s) for s in self.extra_suite_seeds})
        return plan

    def per_task_stages(self) -> list[str]:
        """The stages of the per-task fine-tuning (:func:`per_task_stage_names`; none when it is
        off)."""
        return per_task_stage_names() if self.per_task_finetune else []

    def stage_offsets(self) -> dict[str, int]:
        """Per stage, the env steps of a run before it starts (the progress of a run is its
        stage's offset plus its steps); ``"total"``: all of a run's env steps."""
        offsets = {"pretrain": 0, "finetune": self.pretrain_steps}
        steps = self.pretrain_steps + self.finetune_steps
        for stage in self.per_task_stages():
            offsets[stage] = steps
            steps += self.finetune_steps
        offsets["total"] = steps
        return offsets

    def pretrain_warmup(self, pretrain_settings: dict[str, Any]) -> int:
        """The pretraining warm-up in env steps: ``pretrain_learning_starts``, else the
        ``learning_starts`` of ``pretrain_settings`` (a method's
        :func:`~sb3_repmt.zoo.model_settings`), else SB3's default (100)."""
        if self.pretrain_learning_starts is not None:
            return self.pretrain_learning_starts
        return int(pretrain_settings["model_kwargs"].get("learning_starts", 100))

    def finetune_warmup(self, finetune_settings: dict[str, Any]) -> int:
        """The fine-tuning warm-up in env steps: ``finetune_learning_starts``, else the
        ``learning_starts`` of ``finetune_settings`` (a method's fine-tuning
        :func:`~sb3_repmt.zoo.model_settings`), else 0."""
        if self.finetune_learning_starts is not None:
            return self.finetune_learning_starts
        return int(finetune_settings["model_kwargs"].get("learning_starts", 0))

    @classmethod
    def smoke(cls, out: str, **overrides: Any) -> ProtocolConfig:
        """A budget that finishes in a couple of minutes (what the tests run; without the
        per-task fine-tuning unless ``per_task_finetune=True`` is given)."""
        settings: dict[str, Any] = dict(
            seeds=1,
            pretrain_steps=800,
            finetune_steps=400,
            eval_every=400,
            finetune_eval_every=200,
            episodes_per_task=1,
            pretrain_learning_starts=200,
            finetune_learning_starts=100,
            per_task_finetune=False,
        )
        settings.update(overrides)
        return cls(out=out, **settings)

    def seed_list(self) -> list[int]:
        """The seeds of the runs."""
        if isinstance(self.seeds, list | tuple):
            return list(self.seeds)
        return list(range(self.seeds))  # a number (numpy's integers too, as validate accepts)

    def runs(self) -> list[tuple[str, int]]:
        """Every (method, seed) of the protocol, in order."""
        return [(m, s) for m in self.methods for s in self.seed_list()]

    def validate(self) -> None:
        """Raise ``ValueError`` for a budget, method or folder that cannot run."""
        if isinstance(self.methods, str) or not self.methods:
            raise ValueError(
                f"methods must be a non-empty list of names, got {self.methods!r}; accepted: "
                f"{algorithms.names()}"
            )
        unknown = sorted(set(self.methods) - set(algorithms.names()))
        if unknown:
            raise ValueError(f"unknown method(s) {unknown}; accepted: {algorithms.names()}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods {self.methods} name a method twice")
        if self.conf_dir is not None and not Path(self.conf_dir).is_dir():
            raise ValueError(f"conf_dir {self.conf_dir!r} is not a folder")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise ValueError(f"out {self.out!r} is a file, not a folder")
        if isinstance(self.seeds, list | tuple):
            for seed in self.seeds:
                check_int("every seed", seed, 0)
            if not self.seeds or len(set(self.seeds)) != len(self.seeds):
                raise ValueError(f"seeds {self.seeds} must be a non-empty list of distinct seeds")
        else:
            check_int("seeds", self.seeds, 1)
        for name in (
            "pretrain_steps",
            "finetune_steps",
            "eval_every",
            "finetune_eval_every",
            "episodes_per_task",
            "workers",
        ):
            check_int(name, getattr(self, name), 1)
        for name in ("pretrain_learning_starts", "finetune_learning_starts"):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 0)
        check_int("checkpoint_every", self.checkpoint_every, 0)
        check_int("suite_seed", self.suite_seed, 0)
        if isinstance(self.extra_suite_seeds, str | int) or not hasattr(
            self.extra_suite_seeds, "__iter__"
        ):
            raise ValueError(f"extra_suite_seeds must be a list, got {self.extra_suite_seeds!r}")
        for suite_seed in self.extra_suite_seeds:
            check_int("every extra suite seed", suite_seed, 0)
        if self.suite_seed in self.extra_suite_seeds or len(set(self.extra_suite_seeds)) != len(
            self.extra_suite_seeds
        ):
            raise ValueError(
                f"extra_suite_seeds {list(self.extra_suite_seeds)} must be distinct and differ "
                f"from suite_seed {self.suite_seed}"
            )
        if not isinstance(self.per_task_finetune, bool):
            raise ValueError(
                f"per_task_finetune must be True or False, got {self.per_task_finetune!r}"
            )
        self._check_budgets_make_updates()

    def _check_budgets_make_updates(self) -> None:
        """A stage whose steps do not pass its warm-up makes no update at all: refuse it. This
        reads every method's yaml (``conf_dir``'s too), so a bad file fails here, not in every
        worker."""
        from sb3_repmt.zoo import model_settings

        for method in self.methods:
            for stage, steps, stage_warmup in (
                ("pretrain", self.pretrain_steps, self.pretrain_warmup),
                ("finetune", self.finetune_steps, self.finetune_warmup),
            ):
                settings = model_settings(
                    method, ENV_ID, finetune=stage == "finetune", conf_dir=self.conf_dir
                )
                self._check_recipe(method, settings.get("recipe"))
                warmup = stage_warmup(settings)  # the warm-up the stage runs with
                if steps <= warmup:
                    raise ValueError(
                        f"{stage}_steps {steps} is not more than {method}'s {stage} warm-up "
                        f"(learning_starts {warmup}), so that stage would make no update; give "
                        "more steps"
                    )

    @staticmethod
    def _check_recipe(method: str, recipe: str | None) -> None:
        """A fine-tuning recipe that needs a representation (frozen phi, AWAC) for a method
        without one fails here, not after the pretraining."""
        from sb3_repmt.common.finetune import model_recipe

        if recipe is not None:
            try:
                model_recipe(algorithms.get(method).algorithm_class(), recipe)
            except ValueError as error:
                raise ValueError(f"{method}'s {error}") from None


def per_task_stage_names() -> list[str]:
    """The stage of each task of the per-task fine-tuning, in order: ``finetune_P3``,
    ``finetune_P4``, ``finetune_P5`` (the paper's OOD suite)."""
    from sb3_repmt.harness.scoring import SCORINGS

    return [f"finetune_P{d}" for d in SCORINGS["paper"].ood_degrees or ()]


def run_dir(config: ProtocolConfig | str | Path, method: str, seed: int) -> Path:
    """The folder of one run (``config`` may also be the ``--out`` folder itself)."""
    out = config.out if isinstance(config, ProtocolConfig) else config
    return Path(out) / "runs" / f"{method}_seed{seed}"


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Call ``write(tmp)`` on a file beside ``path``, then rename it to ``path``.

    A crash or a kill at any point leaves either the old file or the new one, never half of one.
    ``tmp`` keeps ``path``'s suffix (SB3's ``save`` and numpy's ``savez`` add theirs otherwise).

    :raises OSError: (:class:`WriteFailed`) when the write fails (a full disk): one line naming
        ``path``; the partial file is removed and the old ``path`` kept.
    """
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as error:
        raise write_failed(path, error) from error
    finally:
        if tmp.exists():
            tmp.unlink()


def write_failed(path: Path, error: OSError, kept: str = "the file it replaces") -> OSError:
    """The error of a failed atomic write of ``path`` (a full disk, a quota, an I/O error): an
    ``OSError`` with ``error``'s errno, in one line naming the path and saying that nothing was
    half-written (``kept``: what is still there) and what to do."""
    if isinstance(error, WriteFailed):
        return error
    reason = error.strerror or str(error)
    return WriteFailed(
        error.errno,
        f"could not write {path} ({reason}); nothing half-written is left, {kept} (if any) is "
        "kept: free some space (or fix the folder) and rerun the same command to resume",
    )


class WriteFailed(OSError):
    """An atomic write failed; its message names the path (see :func:`write_failed`)."""

    def __str__(self) -> str:
        return str(self.strerror)


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as valid, compact JSON (NaN becomes null), atomically (see
    :func:`atomic_write`). Compact (no indentation, no spaces after separators) because a
    protocol's ``results.json`` holds every curve and log of its runs: indented, a 5-seed,
    five-method report passes 1 MB. Read it with ``json.load``, or ``python -m json.tool``."""
    text = json.dumps(json_safe(data), separators=(",", ":"), allow_nan=False)
    atomic_write(path, lambda tmp: tmp.write_text(text))


def read_json(path: Path, required: Sequence[str] = ()) -> dict[str, Any] | None:
    """The JSON object in ``path``, or None when the file is missing, unreadable, not an object
    or lacks one of the ``required`` keys."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or any(key not in data for key in required):
        return None
    return data


# The keys a finished run's metrics.json must have to be trusted on resume and in the report.
METRICS_KEYS = ("method", "seed", "source", "id", "ood_before", "ood_after")

# A run folder's OOD paths after fine-tuning (the report's trajectory figure draws them).
PATHS_FILE = "ood_after_paths.npz"
