"""The protocol's report: ``results.json``, ``table.md`` and the figures, from run folders.

Reads what :mod:`sb3_repmt.harness.reproduce` wrote (the layout is in
:mod:`sb3_repmt.harness.protocol`) and never trains anything, so it can run on any machine, on
folders copied from others:

    sb3-repmt report results_machine_a results_machine_b --out merged
"""

from __future__ import annotations

import copy
import csv
import functools
import json
import os
import platform
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from multitask_quad.trajectories import SUITE_SEED
from sb3_repmt import algorithms
from sb3_repmt.harness import protocol, verdicts
from sb3_repmt.harness.intervals import format_interval, iqm_interval


def read_curve(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``curve_<stage>.jsonl`` file (a missing file or a torn last line, from a
    run killed while writing it, is left out)."""
    rows = []
    lines = path.read_text().splitlines() if path.is_file() else []
    for line in lines:
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return rows


def load_run(folder: Path) -> dict[str, Any] | None:
    """A finished run read from its folder (metrics, curves, training logs), or None when the
    run has no readable ``metrics.json`` (not finished)."""
    run = protocol.read_json(folder / "metrics.json", required=protocol.METRICS_KEYS)
    if run is None:
        return None
    for stage in ("pretrain", "finetune"):
        run[f"curve_{stage}"] = read_curve(folder / f"curve_{stage}.jsonl")
        run[f"train_log_{stage}"] = read_train_log(folder / f"log_{stage}" / "progress.csv")
    # The fine-tuning curve starts where pretraining left the OOD suite.
    start = {k: v for k, v in run["ood_before"].items() if k != "records"}
    run["curve_finetune"].insert(0, {"steps": 0, "wall_s": 0.0, **start})
    return run


def load_runs(config: protocol.ProtocolConfig) -> list[dict[str, Any]]:
    """The finished runs of ``config`` (its methods and seeds), in order."""
    runs = []
    for method, seed in config.runs():
        run = load_run(protocol.run_dir(config, method, seed))
        if run is not None:
            runs.append(run)
    return runs


TRAIN_LOG_KEYS = (
    "train/critic_loss",
    "train/q_pi",
    "train/q_target_max",
    "train/awac_weight",
    "eval/q_s0",
    "eval/mc_return_s0",
    "train/actor_loss",
    "train/ent_coef",
    "train/feature_loss",
    "train/feature_accuracy",
    "train/phi_spread",
    "rollout/ep_rew_mean",
)


def read_train_log(path: Path) -> dict[str, list[float | None]]:
    """The columns of SB3's ``progress.csv`` that explain training, keyed by name.

    ``steps`` holds ``time/total_timesteps``; a missing value (e.g. the feature loss of SAC, or
    the losses before the first update) is None. A missing file gives an empty dict.
    """
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))

    def number(text: str | None) -> float | None:
        return float(text) if text not in (None, "") else None

    log: dict[str, list[float | None]] = {
        "steps": [number(row.get("time/total_timesteps")) for row in rows]
    }
    for key in TRAIN_LOG_KEYS:
        if any(row.get(key) for row in rows):
            log[key] = [number(row.get(key)) for row in rows]
    return log


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value)."""
    std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return float(np.mean(values)), std


TABLE_COLUMNS = (
    ("source", "Source"),
    ("id", "ID"),
    ("ood_before", "OOD (before)"),
    ("ood_after", "OOD (after)"),
)
#: The column of the per-task fine-tuning (one model per task of P3-P5, as the paper's authors
#: fine-tuned), where a run has it; and, beside it in the ``tracking`` view, the zero-shot
#: numbers of the same tasks (P3-P5 are the OOD suite's first three tasks in every draw).
PER_TASK_COLUMN = ("ood_after_per_task", "OOD P3-P5 (after, per task)")
PER_TASK_BEFORE_COLUMN = ("ood_before_p3_p5", "OOD P3-P5 (before)")
# The suite each column's numbers come from (a reference controller is not fine-tuned: its OOD
# numbers are the same before and after; it has no per-task column).
_SUITE_OF = {"source": "source", "id": "id", "ood_before": "ood", "ood_after": "ood"}


def views(config: protocol.ProtocolConfig) -> dict[str, tuple[str, int]]:
    """The report's views of the runs, by name: ``tracking`` (the main scoring on the
    protocol's suites) and each of the protocol's further evaluations (``paper``,
    ``suite<seed>``), as (scoring, suite seed)."""
    return {"tracking": ("tracking", config.suite_seed), **config.evaluations()}


def view_runs(runs: Sequence[dict[str, Any]], view: str) -> list[dict[str, Any]]:
    """The runs as one view sees them: ``method``, ``seed`` and, per column of
    :data:`TABLE_COLUMNS` (and :data:`PER_TASK_COLUMN`) the run has in that view, its suite
    metrics; runs without the view (run before it existed) are left out."""
    out = []
    for run in runs:
        if view == "tracking":
            metrics = {k: run[k] for k, _ in TABLE_COLUMNS}
        elif view in run.get("evaluations", {}):
            metrics = dict(run["evaluations"][view])
        else:
            continue
        per_task = run.get("per_task", {}).get(view)
        if per_task is not None:
            metrics[PER_TASK_COLUMN[0]] = per_task["ood_after"]
            if view == "tracking" and "records" in metrics["ood_before"]:
                from sb3_repmt.harness.evaluation import suite_subset

                metrics[PER_TASK_BEFORE_COLUMN[0]] = suite_subset(metrics["ood_before"], [0, 1, 2])
        out.append({"method": run["method"], "seed": run["seed"], **metrics})
    return out


def view_columns(runs: Sequence[dict[str, Any]]) -> list[tuple[str, str]]:
    """The columns some run of ``runs`` (:func:`view_runs`) has, in the tables' order."""
    every = (*TABLE_COLUMNS, PER_TASK_BEFORE_COLUMN, PER_TASK_COLUMN)
    return [c for c in every if any(c[0] in r for r in runs)]


def intervals(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    columns: Sequence[tuple[str, str]] = TABLE_COLUMNS,
) -> dict[str, Any]:
    """Per method and column, the IQM of success (%) and reward over runs x suite tasks, with
    95% stratified-bootstrap intervals (:func:`iqm_interval`); runs evaluated before per-task
    scores were kept are left out."""
    out: dict[str, Any] = {}
    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        for key, _ in columns:
            rows = [r[key] for r in mine if key in r and "task_success" in r[key]]
            if not rows or len({len(row["task_success"]) for row in rows}) != 1:
                continue
            out.setdefault(method, {})[key] = {
                "runs": len(rows),
                "success": iqm_interval(100 * np.array([row["task_success"] for row in rows])),
                "reward": iqm_interval(np.array([row["task_reward"] for row in rows])),
            }
    return out


def interval_markdown(
    estimates: dict[str, Any],
    methods: Sequence[str],
    columns: Sequence[tuple[str, str]] = TABLE_COLUMNS,
) -> str:
    """The IQM table: success (%) IQM [95% CI] per column."""
    header = "| Method | runs | " + " | ".join(f"{t} S (%)" for _, t in columns) + " |"
    lines = [header, "|" + "---|" * (2 + len(columns))]
    for method in methods:
        if method not in estimates:
            continue
        mine = estimates[method]
        runs = max(v["runs"] for v in mine.values())
        cells = [algorithms.label(method), str(runs)]
        cells += [format_interval(mine[k]["success"]) if k in mine else "-" for k, _ in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: The reference controllers of every report, as (key, row label, class name in
#: ``multitask_quad``): the observation-limited one (it reads what a policy reads: the state and
#: the look-ahead window) and the full-knowledge one (it rebuilds the whole reference from the
#: task). Every table gets one row per controller, every curve figure one dashed line.
REFERENCE_CONTROLLERS: tuple[tuple[str, str, str], ...] = (
    ("cascaded", "cascaded controller (observation-limited)", "CascadedController"),
    ("planning", "planning controller (full knowledge)", "PlanningController"),
)


@functools.lru_cache(maxsize=16)
def _controller_metrics(
    class_name: str, scoring: str = "tracking", suite_seed: int | None = None
) -> dict[str, dict[str, Any]]:
    import multitask_quad
    from multitask_quad.env import MultiTaskQuadEnv
    from multitask_quad.trajectories import SUITE_SEED
    from sb3_repmt.harness.evaluation import evaluate_quad_suites

    env = MultiTaskQuadEnv()
    try:
        controller = getattr(multitask_quad, class_name).for_env(env)
    finally:
        env.close()
    metrics = evaluate_quad_suites(
        controller,
        ["source", "id", "ood"],
        scoring=scoring,
        suite_seed=SUITE_SEED if suite_seed is None else suite_seed,
    )
    for suite in metrics.values():
        suite.pop("records")
    return metrics


def controller_reference(
    controllers: Sequence[tuple[str, str, str]] = REFERENCE_CONTROLLERS,
    scoring: str = "tracking",
    suite_seed: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Each reference controller on every suite (one episode per task, seed k for task k, the
    env's defaults), scored by ``scoring`` on the suites of ``suite_seed`` (None: the
    default draw): by key, its ``label`` and its metrics per suite (``source``, ``id``,
    ``ood``). Computed once per process (the episodes are deterministic)."""
    return {
        key: {"label": label, **copy.deepcopy(_controller_metrics(class_name, scoring, suite_seed))}
        for key, label, class_name in controllers
    }


def _controller_rows(controllers: dict[str, dict[str, Any]], cells: Any) -> str:
    """One table row per reference controller: its label in italics, ``-`` for the runs, then
    ``cells(metrics)`` (the controller's metrics by suite) joined by `` | ``."""
    return "".join(
        f"| *{c['label']}* | - | " + " | ".join(cells(c)) + " |\n" for c in controllers.values()
    )


def _reference_metrics(
    controllers: dict[str, dict[str, Any]], suite: str
) -> dict[str, dict[str, float]]:
    """The reference controllers' metrics on one suite, by label (what the curve figures draw)."""
    return {c["label"]: c[suite] for c in controllers.values()}


def suite_task_labels(task_set: str) -> list[str]:
    """Short names of a suite's tasks, in its order: ``P3`` for the pure Legendre polynomial
    P_3, ``mix 1``, ``mix 2``, ... for the combinations."""
    from multitask_quad.trajectories import evaluation_suite

    labels, mixes = [], 0
    for task in evaluation_suite(task_set):
        nonzero = np.flatnonzero(task)
        if len(nonzero) == 1 and task[nonzero[0]] == 1.0:
            labels.append(f"P{nonzero[0]}")
        else:
            mixes += 1
            labels.append(f"mix {mixes}")
    return labels


def per_task_markdown(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    controllers: dict[str, dict[str, Any]] | None = None,
) -> str:
    """OOD success per suite task (%), mean over seeds, before -> after fine-tuning: which of
    the new tasks a method solves, and which fine-tuning adds; a row per reference controller
    of ``controllers`` (as :func:`controller_reference` returns) below them."""
    labels = suite_task_labels("ood")
    lines = [
        "| Method | seeds | " + " | ".join(labels) + " |",
        "|" + "---|" * (2 + len(labels)),
    ]

    def mean_success(mine: Sequence[dict[str, Any]], key: str) -> list[float] | None:
        rows = [r[key].get("task_success") for r in mine]
        if not rows or any(row is None or len(row) != len(labels) for row in rows):
            return None
        return list(100 * np.mean(rows, axis=0))

    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        before, after = mean_success(mine, "ood_before"), mean_success(mine, "ood_after")
        if before is None or after is None:
            continue
        cells = [f"{b:.0f} → {a:.0f}" for b, a in zip(before, after, strict=True)]
        lines.append(f"| {algorithms.label(method)} | {len(mine)} | " + " | ".join(cells) + " |")
    for reference in (controllers or {}).values():
        known = reference.get("ood", {}).get("task_success")
        if known is not None and len(known) == len(labels):
            cells = [f"{100 * s:.0f}" for s in known]
            lines.append(f"| *{reference['label']}* | - | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def first_reaching(curve: Sequence[dict[str, Any]], success: float = 0.9) -> dict[str, Any] | None:
    """The first evaluation of a learning curve at or above ``success``, or None."""
    for row in curve:
        if row["success_rate"] >= success:
            return row
    return None


class PaperCell(NamedTuple):
    """One cell of the paper's Table 1: mean and sample std over 5 seeds of the episode reward
    and of the success rate (%)."""

    reward: float
    reward_std: float
    success: float
    success_std: float


# The paper's Table 1 (mean +- std over 5 seeds; its rewards are on its own simulator's scale,
# so only success rates and the ordering of the methods compare), per method and column.
PAPER_TABLE1: dict[str, dict[str, PaperCell]] = {
    "ctrl_sac": {
        "source": PaperCell(377.9, 35.4, 0.0, 0.0),
        "id": PaperCell(432.1, 128.4, 0.0, 0.0),
        "ood_before": PaperCell(300.8, 114.2, 0.0, 0.0),
        "ood_after": PaperCell(481.1, 183.6, 0.0, 0.0),
    },
    "sac": {
        "source": PaperCell(857.1, 277.9, 60.0, 54.8),
        "id": PaperCell(876.1, 294.4, 60.0, 54.8),
        "ood_before": PaperCell(524.4, 180.4, 26.7, 27.9),
        "ood_after": PaperCell(775.6, 155.6, 40.0, 54.8),
    },
    "repmt_sac": {
        "source": PaperCell(1094.2, 17.9, 100.0, 0.0),
        "id": PaperCell(1100.7, 16.1, 100.0, 0.0),
        "ood_before": PaperCell(577.8, 388.1, 53.3, 50.6),
        "ood_after": PaperCell(1034.8, 23.3, 100.0, 0.0),
    },
}


def paper_cell(method: str, column: str) -> str:
    """The paper's success (%) of ``method`` in ``column`` as ``"mean ± std"``, or ``-`` for a
    method the paper did not run."""
    paper = PAPER_TABLE1.get(method)
    if paper is None:
        return "-"
    cell = paper[column]
    return f"{cell.success:.1f} ± {cell.success_std:.1f}"


def ordering(
    values: dict[str, float], tiebreak: dict[str, float] | None = None, tol: float = 1e-9
) -> str:
    """Methods from best to worst by ``values``, labels joined by ``>``; methods with equal
    values are joined by ``=`` and, within that, ordered by ``tiebreak`` when given."""
    second = tiebreak or {}
    ranked = sorted(values, key=lambda m: (-values[m], -second.get(m, 0.0)))
    text = ""
    for i, method in enumerate(ranked):
        if i:
            text += " = " if abs(values[ranked[i - 1]] - values[method]) <= tol else " > "
        text += algorithms.label(method)
    return text


def paper_markdown(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    controllers: dict[str, dict[str, Any]] | None = None,
    paper_column: str = "ood_after",
) -> str:
    """Success (%) beside the paper's Table 1, column by column, and the ordering of the
    methods in each column, ours (methods the paper has; by mean success, equal success ordered
    by mean reward) and the paper's. Methods the paper did not run show ``-`` for the paper; a
    row per reference controller of ``controllers`` (as :func:`controller_reference` returns)
    comes under the methods' rows, in the table's columns, before the ordering table.

    :param paper_column: the column of ``runs`` set beside the paper's fine-tuned OOD column:
        ``"ood_after"`` (our mixed fine-tuning) or ``"ood_after_per_task"`` (the paper's
        procedure), where every run has it."""
    if any(paper_column not in r for r in runs):
        paper_column = "ood_after"
    runs = [{**r, "ood_after": r[paper_column]} for r in runs]
    titles = " | ".join(f"{t} S ours | {t} S paper" for _, t in TABLE_COLUMNS)
    lines = [f"| Method | seeds | {titles} |", "|" + "---|" * (2 + 2 * len(TABLE_COLUMNS))]
    ours: dict[str, dict[str, tuple[float, float]]] = {}
    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        cells = [algorithms.label(method), str(len(mine))]
        for key, _ in TABLE_COLUMNS:
            s_mean, s_std = _mean_std([100 * r[key]["success_rate"] for r in mine])
            r_mean = float(np.mean([r[key]["mean_reward"] for r in mine]))
            ours.setdefault(method, {})[key] = (s_mean, r_mean)
            cells += [f"{s_mean:.1f} ± {s_std:.1f}", paper_cell(method, key)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += _controller_rows(
        controllers or {},
        lambda c: (f"{100 * c[_SUITE_OF[k]]['success_rate']:.1f} | -" for k, _ in TABLE_COLUMNS),
    ).splitlines()
    common = [m for m in ours if m in PAPER_TABLE1]
    if len(common) >= 2:
        lines += [
            "",
            "Ordering by mean success (methods both tables have; `=` is equal success, ordered "
            "by mean reward):",
            "",
            "| Column | ours | paper |",
            "|---|---|---|",
        ]
        for key, title in TABLE_COLUMNS:
            success = {m: ours[m][key][0] for m in common}
            reward = {m: ours[m][key][1] for m in common}
            paper = {m: PAPER_TABLE1[m][key].success for m in common}
            paper_reward = {m: PAPER_TABLE1[m][key].reward for m in common}
            lines.append(
                f"| {title} | {ordering(success, reward)} | {ordering(paper, paper_reward)} |"
            )
    return "\n".join(lines) + "\n"


def table_markdown(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    columns: Sequence[tuple[str, str]] = TABLE_COLUMNS,
) -> str:
    """Table 1's layout: mean +- sample std over seeds of reward R and success S (%) (``-``
    for a column a method's runs lack)."""
    titles = " | ".join(f"{t} R | {t} S (%)" for _, t in columns)
    header = f"| Method | seeds | {titles} |"
    lines = [header, "|" + "---|" * (2 + 2 * len(columns))]
    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        cells = [algorithms.label(method), str(len(mine))]
        for key, _ in columns:
            have = [r[key] for r in mine if key in r]
            if not have:
                cells += ["-", "-"]
                continue
            r_mean, r_std = _mean_std([m["mean_reward"] for m in have])
            s_mean, s_std = _mean_std([100 * m["success_rate"] for m in have])
            cells += [f"{r_mean:.1f} ± {r_std:.1f}", f"{s_mean:.1f} ± {s_std:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ``metrics.json``'s ``timings`` keys, one per stage, as the speed table shows them.
_STAGES = ("pretrain_s", "finetune_s", "per_task_finetune_s")


def speed_markdown(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Env steps and wall time to first reach 90% source success, and the wall time of each
    stage (pretraining, fine-tuning), per method (medians over its runs)."""
    lines = [
        "| Method | runs reaching 90% | median env steps | median wall time (s) "
        "| median pretraining wall time (s) | median fine-tuning wall time (s) "
        "| median per-task fine-tuning wall time (s, all tasks) |",
        "|---|---|---|---|---|---|---|",
    ]

    def median_of(values: Sequence[float | None]) -> str:
        known = [v for v in values if v is not None]
        return f"{np.median(known):.0f}" if known else "-"

    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        hits = [h for h in (first_reaching(r["curve_pretrain"]) for r in mine) if h]
        steps = median_of([h["steps"] for h in hits])
        wall = median_of([h["wall_s"] for h in hits])
        stages = [median_of([r.get("timings", {}).get(k) for r in mine]) for k in _STAGES]
        cells = [algorithms.label(method), f"{len(hits)}/{len(mine)}", steps, wall, *stages]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def stage_updates(
    env_steps: int, warmup: int, n_envs: int, train_freq: Any, gradient_steps: Any
) -> int | None:
    """The gradient updates SB3 makes in a stage of ``env_steps`` (counted over all envs) with
    ``learning_starts=warmup``: ``gradient_steps`` after each rollout of ``train_freq`` vector
    steps that ends past the warm-up (``gradient_steps=-1``: as many as the rollout's env steps);
    SB3 collects rollouts until ``env_steps`` is reached. None when ``train_freq`` counts
    episodes (the count then depends on the episodes' lengths)."""
    if isinstance(train_freq, list | tuple):
        frequency, unit = int(train_freq[0]), str(train_freq[1])
        if unit != "step":
            return None
    else:
        frequency = int(train_freq)
    per_rollout_steps = n_envs * frequency
    rollouts = -(-env_steps // per_rollout_steps)  # the last one may pass env_steps
    warmup_rollouts = warmup // per_rollout_steps  # they end at or before the warm-up
    per_rollout = per_rollout_steps if int(gradient_steps) < 0 else int(gradient_steps)
    return max(rollouts - warmup_rollouts, 0) * per_rollout


def _count(value: int | None) -> str:
    return "-" if value is None else f"{value:,}"


def budget_markdown(
    runs: Sequence[dict[str, Any]], methods: Sequence[str], config: protocol.ProtocolConfig
) -> str:
    """Per method, what each stage's budget is made of: env steps (all envs together), envs,
    warm-up, and the gradient updates it gives (from the settings of the method's first run;
    the fine-tuning keeps the pretrained model's update schedule)."""
    lines = [
        "| Method | pretraining env steps (envs) | warm-up | updates | fine-tuning env steps "
        "(envs) | warm-up | updates |",
        "|---|---|---|---|---|---|---|",
    ]
    for method in methods:
        mine = [r for r in runs if r["method"] == method and "settings" in r]
        if not mine:
            continue
        pre, ft = mine[0]["settings"]["pretrain"], mine[0]["settings"]["finetune"]
        schedule = pre["model_kwargs"]
        train_freq, gradient_steps = (
            schedule.get("train_freq", 1),
            schedule.get("gradient_steps", 1),
        )
        pre_warmup, ft_warmup = config.pretrain_warmup(pre), config.finetune_warmup(ft)
        pre_envs, ft_envs = int(pre.get("n_envs") or 1), int(ft.get("n_envs") or 1)
        pre_updates = stage_updates(
            config.pretrain_steps, pre_warmup, pre_envs, train_freq, gradient_steps
        )
        ft_updates = stage_updates(
            config.finetune_steps, ft_warmup, ft_envs, train_freq, gradient_steps
        )
        cells = [
            algorithms.label(method),
            f"{config.pretrain_steps:,} ({pre_envs})",
            f"{pre_warmup:,}",
            _count(pre_updates),
            f"{config.finetune_steps:,} ({ft_envs})",
            f"{ft_warmup:,}",
            _count(ft_updates),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def fill_settings(run: dict[str, Any], conf_dir: str | None) -> None:
    """Give a run that predates recorded settings (no ``settings`` in its ``metrics.json``) the
    settings of its yaml files as they are now, marked ``"resolved_at_report": True``."""
    from sb3_repmt.zoo import model_settings, settings_record

    if "settings" in run:
        return
    method = run["method"]
    run["settings"] = {
        "pretrain": settings_record(model_settings(method, conf_dir=conf_dir)),
        "finetune": settings_record(model_settings(method, finetune=True, conf_dir=conf_dir)),
        "resolved_at_report": True,
    }


def _same_settings(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return all(a.get(k) == b.get(k) for k in ("pretrain", "finetune"))


def method_settings(runs: Sequence[dict[str, Any]], method: str) -> dict[str, Any]:
    """The settings the runs of ``method`` ran with (see :func:`fill_settings`): one record
    when every seed ran the same, else ``{"per_seed": {seed: record}}``; ``{}`` without runs."""
    mine = [r for r in runs if r["method"] == method]
    if not mine:
        return {}
    first = mine[0]["settings"]
    if all(_same_settings(r["settings"], first) for r in mine):
        return {
            **first,
            "resolved_at_report": any(r["settings"].get("resolved_at_report") for r in mine),
        }
    return {"per_seed": {str(r["seed"]): r["settings"] for r in mine}}


def cpu_model() -> str:
    """The CPU's model name (Linux: ``/proc/cpuinfo``; elsewhere ``platform.processor()``), or
    ``"unknown"``. Runs repeat bit for bit only on one CPU type: float rounding differs."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _versions() -> dict[str, str]:
    import gymnasium
    import pybullet  # noqa: F401
    import stable_baselines3
    import torch

    from sb3_repmt import __version__

    return {
        "sb3_repmt": __version__,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "cpus": str(os.cpu_count()),
        "cpu": cpu_model(),
    }


def _controller_cells(columns: Sequence[tuple[str, str]], with_reward: bool) -> Any:
    """The cells of a reference controller's row in a table of ``columns`` (``-`` where it has
    no number: the per-task fine-tuning)."""

    def cells(c: dict[str, Any]) -> Any:
        for key, _ in columns:
            suite = c.get(_SUITE_OF.get(key, ""))
            if suite is None:
                yield "- | -" if with_reward else "-"
            elif with_reward:
                yield f"{suite['mean_reward']:.1f} | {100 * suite['success_rate']:.1f}"
            else:
                yield f"{100 * suite['success_rate']:.1f}"

    return cells


def _view_text(
    runs: Sequence[dict[str, Any]],
    config: protocol.ProtocolConfig,
    view: str,
    controllers: dict[str, dict[str, Any]],
    first: bool,
) -> str:
    """The tables of one view (:func:`views`): Table 1's layout, the IQM table and, for a
    scoring view, RepMT-SAC's leads by interval non-overlap (:mod:`verdicts`) and the table
    beside the paper's Table 1 (the first view's headings have no prefix)."""
    from sb3_repmt.harness.scoring import get_scoring

    scoring, suite_seed = views(config)[view]
    rule = get_scoring(scoring)
    mine = view_runs(runs, view)
    columns = view_columns(mine) or list(TABLE_COLUMNS)
    estimates = intervals(mine, config.methods, columns)
    prefix = "" if first else f"{view}: "
    text = (
        f"# View `{view}`: scoring `{scoring}` (success = {rule.requires}), suites of suite "
        f"seed {suite_seed}\n\n"
        f"## {prefix}Table 1 layout (mean ± sample std over seeds; R = episode reward, "
        "S = success %)\n\n"
        + table_markdown(mine, config.methods, columns)
        + _controller_rows(controllers, _controller_cells(columns, True))
        + f"\n## {prefix}Success (%), interquartile mean over seeds x suite tasks, [95% "
        "stratified bootstrap interval]\n\n"
        + interval_markdown(estimates, config.methods, columns)
        + _controller_rows(controllers, _controller_cells(columns, False))
    )
    if not view.startswith("suite") and verdicts.FOCUS in config.methods:
        text += (
            f"\n## {prefix}Leads by interval non-overlap (A leads B when A's interval lies "
            "entirely above B's)\n\n"
            + verdicts.verdicts_markdown(
                verdicts.view_verdicts(estimates, scoring, config.methods), config.methods
            )
        )
    if not view.startswith("suite"):
        paper_column = PER_TASK_COLUMN[0] if scoring == "paper" else "ood_after"
        if not mine or any(paper_column not in r for r in mine):
            paper_column = "ood_after"
        procedure = "per-task" if paper_column == PER_TASK_COLUMN[0] else "mixed"
        text += (
            f"\n## {prefix}Beside the paper's Table 1 (success %, mean ± sample std over "
            f"seeds, ours and the paper's; OOD (after): our {procedure} fine-tuning)\n\n"
            + paper_markdown(mine, config.methods, controllers, paper_column)
        )
    return text + "\n"


def _table_text(
    runs: Sequence[dict[str, Any]],
    config: protocol.ProtocolConfig,
    controllers: dict[str, dict[str, dict[str, Any]]],
    unfinished: Sequence[str],
    scoring: str = "tracking",
) -> str:
    """The text of ``table.md``: every view's tables (``scoring``'s first, then the other
    scoring, then the further suite draws), a row per reference controller under the methods'
    rows of each; the OOD per-task table, the speed and budget tables."""
    order = sorted(views(config), key=lambda v: (v != scoring, v.startswith("suite"), v))
    order = [v for v in order if v == "tracking" or view_runs(runs, v)]
    text = "".join(
        _view_text(runs, config, view, controllers[view], i == 0) for i, view in enumerate(order)
    )
    return (
        text + "## OOD success per suite task (%), mean over seeds, before → after fine-tuning "
        "(scoring `tracking`)\n\n"
        + per_task_markdown(runs, config.methods, controllers["tracking"])
        + "\n## Time to 90% success on the source suite (pretraining curves), and wall time "
        "per stage\n\n"
        + speed_markdown(runs, config.methods)
        + "\n## Budget of each stage (env steps counted over all envs; the paper's fine-tuning: "
        "25,000 iterations, 10% of its pretraining, with 32 envs in its authors' code)\n\n"
        + budget_markdown(runs, config.methods, config)
        + (
            "\n## Unfinished runs (not in the table; rerun the same command to resume)\n\n"
            + "".join(f"- {line}\n" for line in unfinished)
            if unfinished
            else ""
        )
    )


#: What ``results.json`` leaves out of each run: the training logs (SB3's ``progress.csv``
#: columns), which stay in the run folders' ``log_<stage>/``.
_NOT_IN_RESULTS = ("train_log_pretrain", "train_log_finetune")
#: What ``results.json`` keeps of a learning-curve row (the per-task lists stay in the run
#: folders' ``curve_<stage>.jsonl``, the episodes' records in ``records_<stage>.jsonl``).
CURVE_KEYS = (
    "steps",
    "wall_s",
    "success_rate",
    "mean_reward",
    "crash_rate",
    "q_s0",
    "mc_return_s0",
)


def compact_run(run: dict[str, Any], tasks: list[Any]) -> dict[str, Any]:
    """A run as ``results.json`` keeps it (at most 1 MB for a five-method, five-seed report):
    no training logs, curve rows of :data:`CURVE_KEYS`, and each records table's ``tasks``
    (the suite's coefficients, the same in every run) moved to ``tasks`` of ``results.json``,
    the table keeping its index there as ``tasks_ref`` (:func:`expand_records` undoes it)."""

    def visit(value: Any) -> Any:
        if isinstance(value, dict):
            out = {k: visit(v) for k, v in value.items()}
            if "task_index" in out and isinstance(out.get("tasks"), list):
                table = out.pop("tasks")
                if table not in tasks:
                    tasks.append(table)
                out["tasks_ref"] = tasks.index(table)
            return out
        if isinstance(value, list):
            return [visit(v) for v in value]
        return value

    kept = {k: v for k, v in run.items() if k not in _NOT_IN_RESULTS}
    for stage in ("curve_pretrain", "curve_finetune"):
        if stage in kept:
            kept[stage] = [{k: row[k] for k in CURVE_KEYS if k in row} for row in kept[stage]]
    return visit(kept)


def expand_records(results: dict[str, Any]) -> dict[str, Any]:
    """``results.json``'s content with each records table's ``tasks`` back in place of its
    ``tasks_ref`` (the form the run folders keep)."""
    tasks = results.get("tasks", [])

    def visit(value: Any) -> Any:
        if isinstance(value, dict):
            out = {k: visit(v) for k, v in value.items() if k != "tasks_ref"}
            if "tasks_ref" in value:
                out["tasks"] = tasks[value["tasks_ref"]]
            return out
        if isinstance(value, list):
            return [visit(v) for v in value]
        return value

    return {**results, "runs": visit(results.get("runs", []))}


def write_report(
    config: protocol.ProtocolConfig,
    wall_s: float | None = None,
    unfinished: Sequence[str] = (),
    runs: Sequence[dict[str, Any]] | None = None,
    folders: dict[str, Path] | None = None,
    merged_from: Sequence[str] = (),
    provenance: dict[str, Any] | None = None,
    scoring: str = "tracking",
) -> dict[str, Any]:
    """Write ``results.json``, ``table.md`` and the figures from the finished runs.

    :param config: the protocol (its ``out`` is where the report goes).
    :param wall_s: wall time of the runner's call, recorded as ``wall_s_last_call``.
    :param unfinished: runs that did not finish (``"method seed N: why"``), recorded as
        ``unfinished`` and listed under the table.
    :param runs: the finished runs (default: read from ``config.out``).
    :param folders: per method, the run folder whose OOD paths are drawn (default: seed 0's, or
        the method's first seed, under ``config.out``).
    :param merged_from: the protocol folders a merged report was built from (recorded).
    :param provenance: entries of ``results.json`` that say where the runs come from, over the
        defaults (this host's ``versions``, ``merged_from``): what :func:`merge_reports` keeps of
        a report folder it rebuilds (:func:`report_provenance`).
    :param scoring: the scoring whose tables come first (``"tracking"`` or ``"paper"``); the
        other is always reported beside it. The figures draw the ``tracking`` evaluations (the
        learning curves are evaluated that way).
    """
    from sb3_repmt.harness.scoring import get_scoring

    get_scoring(scoring)
    out = Path(config.out)
    runs = load_runs(config) if runs is None else list(runs)
    if folders is None:
        folders = {}
        for method in config.methods:
            seeds = sorted(r["seed"] for r in runs if r["method"] == method)
            if seeds:
                folders[method] = protocol.run_dir(config, method, seeds[0])
    plan = views(config)
    controllers = {
        view: controller_reference(scoring=rule, suite_seed=suite_seed)
        for view, (rule, suite_seed) in plan.items()
    }
    by_view = {}
    for view, (rule, suite_seed) in plan.items():
        mine = view_runs(runs, view)
        by_view[view] = {
            "scoring": rule,
            "requires": get_scoring(rule).requires,
            "suite_seed": suite_seed,
            "intervals": intervals(mine, config.methods, view_columns(mine)),
        }
        if not view.startswith("suite") and verdicts.FOCUS in config.methods:
            by_view[view]["verdicts"] = verdicts.view_verdicts(
                by_view[view]["intervals"], rule, config.methods
            )
    estimates = by_view["tracking"]["intervals"]
    for run in runs:
        fill_settings(run, config.conf_dir)
    results = {
        "config": asdict(config),
        "hyperparameters": {m: method_settings(runs, m) for m in config.methods},
        "versions": _versions(),
        "wall_s_last_call": wall_s,
        "unfinished": list(unfinished),
        **({"merged_from": list(merged_from)} if merged_from else {}),
        **(provenance or {}),
        "intervals": estimates,
        "views": by_view,
        "controllers": controllers["tracking"],
    }
    tasks: list[Any] = []
    results["runs"] = [compact_run(r, tasks) for r in runs]
    results["tasks"] = tasks
    protocol.write_json(out / "results.json", results)
    text = _table_text(runs, config, controllers, unfinished, scoring)
    protocol.atomic_write(out / "table.md", lambda tmp: tmp.write_text(text))
    from sb3_repmt.harness import report_figures

    if runs:
        report_figures.learning_curves(
            runs,
            config.methods,
            out / "learning_curves.png",
            _reference_metrics(controllers["tracking"], "source"),
        )
        report_figures.finetune_curves(
            runs,
            config.methods,
            out / "finetune_curves.png",
            _reference_metrics(controllers["tracking"], "ood"),
        )
        report_figures.ood_trajectories(folders, out / "ood_trajectories.png")
        report_figures.training_diagnostics(runs, config.methods, out / "training_log.png")
    report_figures.task_family(out / "task_family.png")
    return results


# Config fields that must agree for runs of several protocol folders to share one table.
_BUDGET_FIELDS = (
    "pretrain_steps",
    "finetune_steps",
    "eval_every",
    "finetune_eval_every",
    "episodes_per_task",
    "pretrain_learning_starts",
    "finetune_learning_starts",
    "suite_seed",
    "extra_suite_seeds",
    "per_task_finetune",
)
# What a config.json written before a field existed ran with.
_BUDGET_DEFAULTS = {"suite_seed": SUITE_SEED, "extra_suite_seeds": [], "per_task_finetune": False}


def _budget(config: dict[str, Any], key: str) -> Any:
    return config.get(key, _BUDGET_DEFAULTS.get(key))


def folder_runs(folder: Path) -> dict[tuple[str, int], tuple[Path, dict[str, Any]]]:
    """The finished runs in a protocol folder, by (method, seed), with their run folders."""
    runs = {}
    for run_folder in sorted((folder / "runs").glob("*_seed*")):
        method, _, seed = run_folder.name.rpartition("_seed")
        if method not in algorithms.ALGORITHMS or not seed.isdigit():
            continue
        run = load_run(run_folder)
        if run is not None:
            runs[(method, int(seed))] = (run_folder, run)
    return runs


def source_runs(
    folder: Path,
) -> tuple[dict[str, Any], dict[tuple[str, int], tuple[Path, dict[str, Any]]]]:
    """The protocol config and the finished runs (by (method, seed), with the folder they were
    read from) of a protocol folder (``config.json`` and ``runs/``), or of a report folder that
    holds only a ``results.json`` (a report committed or copied from another machine, whose
    run folders are gone: its runs are read from the file, as the report recorded them).

    :raises ValueError: for a folder that is neither.
    """
    config = protocol.read_json(folder / "config.json")
    if config is not None:
        return config, folder_runs(folder)
    results = protocol.read_json(folder / "results.json", required=("config", "runs"))
    if results is not None:
        results = expand_records(results)
    if results is None:
        raise ValueError(
            f"{folder} has no readable config.json (a protocol folder) or results.json with "
            "'config' and 'runs' (a report folder): not a protocol folder"
        )
    runs = {}
    for run in results["runs"]:
        if not isinstance(run, dict) or any(k not in run for k in protocol.METRICS_KEYS):
            raise ValueError(
                f"{folder / 'results.json'} has a run without {list(protocol.METRICS_KEYS)}"
            )
        runs[(run["method"], int(run["seed"]))] = (folder, run)
    return results["config"], runs


def merge_reports(
    sources: Sequence[str | Path], out: str | Path, scoring: str = "tracking"
) -> dict[str, Any]:
    """One table and one set of figures from protocol folders run on different machines (or
    report folders that hold only a ``results.json``: :func:`source_runs`).

    The folders must have run the same budgets (``_BUDGET_FIELDS``), and every run of a method
    the same settings (its ``conf_dir`` may differ between folders: the runs' recorded settings
    are compared, see :func:`fill_settings`); a (method, seed) found in two folders must have the
    same metrics there (then it is counted once). ``out`` may be one of the sources (a report
    rebuilt in place).

    :return: the merged results (also written to ``<out>/results.json``).
    :raises ValueError: for a folder that is not a protocol folder, budgets that differ, or a
        run whose metrics differ between two folders.
    """
    folders = [Path(f) for f in sources]
    if not folders:
        raise ValueError("give at least one protocol folder")
    configs, sources_runs = [], []
    for folder in folders:
        config, runs = source_runs(folder)
        configs.append(config)
        sources_runs.append(runs)
    first = configs[0]
    for folder, config in zip(folders[1:], configs[1:], strict=True):
        differ = [k for k in _BUDGET_FIELDS if _budget(config, k) != _budget(first, k)]
        if differ:
            raise ValueError(
                f"{folder} ran other settings than {folders[0]} ({differ}): its runs cannot "
                "share a table"
            )
    merged: dict[tuple[str, int], tuple[Path, dict[str, Any]]] = {}
    settings_from: dict[str, tuple[Path, dict[str, Any]]] = {}
    for folder_config, runs in zip(configs, sources_runs, strict=True):
        for key, (run_folder, run) in runs.items():
            fill_settings(run, folder_config.get("conf_dir"))
            known = settings_from.setdefault(key[0], (run_folder, run["settings"]))
            if not _same_settings(run["settings"], known[1]):
                raise ValueError(
                    f"{key[0]} ran other settings in {run_folder} than in {known[0]}: its runs "
                    "cannot share a table (compare the settings in their metrics.json)"
                )
            if key in merged:
                other = merged[key][1]
                if any(run[k] != other[k] for k in ("source", "id", "ood_before", "ood_after")):
                    raise ValueError(
                        f"{key[0]} seed {key[1]} is in {merged[key][0]} and {run_folder} with "
                        "different metrics; remove one"
                    )
                continue
            merged[key] = (run_folder, run)
    methods = [m for m in algorithms.names() if any(k[0] == m for k in merged)]
    seeds = sorted({seed for _, seed in merged})
    if not merged:
        raise ValueError(f"no finished run in {[str(f) for f in folders]}")
    config = protocol.ProtocolConfig(
        out=str(out),
        methods=methods,
        seeds=seeds,
        workers=1,
        # Every run has its settings by now; conf_dir is only recorded.
        conf_dir=first.get("conf_dir") if len({c.get("conf_dir") for c in configs}) == 1 else None,
        **{k: _budget(first, k) for k in _BUDGET_FIELDS if k in first or k in _BUDGET_DEFAULTS},
    )
    reports = {f: r for f in folders if (r := _report_folder_results(f)) is not None}
    provenance = report_provenance(folders, reports)
    ordered = sorted(merged, key=lambda k: (methods.index(k[0]), k[1]))
    # Per method, the OOD paths of its first seed whose run folder is here (a report folder
    # holds none).
    figures: dict[str, Path] = {}
    for method, seed in ordered:
        folder = merged[(method, seed)][0]
        if method not in figures or (
            not (figures[method] / protocol.PATHS_FILE).is_file()
            and (folder / protocol.PATHS_FILE).is_file()
        ):
            figures[method] = folder
    Path(out).mkdir(parents=True, exist_ok=True)
    return write_report(
        config,
        unfinished=provenance.pop("unfinished", ()),
        runs=[merged[k][1] for k in ordered],
        folders=figures,
        provenance=provenance,
        scoring=scoring,
    )


def _report_folder_results(folder: Path) -> dict[str, Any] | None:
    """The ``results.json`` of a report folder (one without ``config.json``), else None."""
    if protocol.read_json(folder / "config.json") is not None:
        return None
    return protocol.read_json(folder / "results.json")


def _utc_now() -> str:
    from datetime import datetime, timezone

    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def report_provenance(
    folders: Sequence[Path], reports: dict[Path, dict[str, Any]]
) -> dict[str, Any]:
    """What a report built from ``folders`` records of where its runs come from; ``reports``
    holds the ``results.json`` of the folders that are report folders (no run folders).

    Built from protocol folders only: ``merged_from``, the folders. A report folder rebuilt on
    its own keeps its ``versions`` (the host that ran its runs), its ``merged_from``, its
    ``unfinished`` runs and its earlier ``rebuilt`` records; one merged with others gives its
    own ``merged_from`` in place of its folder, and its ``versions`` under ``source_versions``.
    Either way a ``rebuilt`` record is added: when (UTC), by which sb3-repmt, from which
    folders, and this host's versions (the reference controllers' rows are flown again here).
    """
    if not reports:
        return {"merged_from": [str(f) for f in folders]}
    record = {
        "at": _utc_now(),
        "sb3_repmt": _versions()["sb3_repmt"],
        "from": [str(f) for f in folders],
        "versions": _versions(),
    }
    if len(folders) == 1:
        (source,) = reports.values()
        kept = {k: source[k] for k in ("versions", "merged_from", "unfinished") if k in source}
        return {**kept, "rebuilt": [*source.get("rebuilt", []), record]}
    merged_from: list[str] = []
    for folder in folders:
        merged_from += reports.get(folder, {}).get("merged_from") or [str(folder)]
    return {
        "merged_from": merged_from,
        "source_versions": {str(f): r.get("versions") for f, r in reports.items()},
        "rebuilt": [record],
    }
