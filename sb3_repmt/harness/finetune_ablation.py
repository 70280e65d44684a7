"""Fine-tuning recipes on the pretrained models of a protocol run: which adaptation works?

    python benchmarks/finetune_ablation.py --protocol docs/results/archive/cpu_150k \
        --out docs/results/archive/cpu_150k/finetune_ablation [--methods repmt_sac ctrl_sac] \
        [--variants pretrained shipped trained_awac] [--replicates 0 1 2] [--workers 2]

Every ``runs/<method>_seed<k>/pretrained.zip`` of the protocol folder is fine-tuned on the OOD
set once per variant, with the protocol's own fine-tuning budget, warm-up, env seed and OOD
evaluations (read from the folder's ``config.json``), so the only difference to the protocol's
"OOD after" is the variant. A variant (:data:`VARIANTS`) is a fine-tuning recipe and an amount of
fine-tuning data:

- ``pretrained``: no fine-tuning at all (the "before" of the validation tasks);
- ``shipped``: the method's fine-tuning yaml's recipe (what the protocol does: RepMT-SAC
  ``frozen_awac``, CTRL-SAC ``frozen_sac``, SAC, TQC and CrossQ ``trained_sac``);
- ``frozen_awac``, ``trained_awac``, ``frozen_sac``, ``trained_sac``: that recipe of
  :data:`sb3_repmt.common.recipes.RECIPES` for every method (a frozen or AWAC recipe needs a
  representation: SAC, TQC and CrossQ skip it, with a note);
- ``<x>_data8x`` for ``shipped`` and each recipe: the same recipe on ``DATA_RICH_ENVS`` (32)
  fine-tuning envs instead of the yaml's 4, for 8x the env steps after the same warm-up, so the
  same number of gradient updates sees 8x as many OOD transitions (episodes, tasks, starts): is
  the fine-tuning short of data rather than of updates? (The paper's code steps 32 envs per
  trainer step. This exceeds the protocol's 10%-of-pretraining budget in env steps.)
- ``no_freeze``, ``no_freeze_data8x``: the names of ``trained_sac`` and ``trained_sac_data8x``
  in the results of sb3-repmt 0.1 (the other variants of 0.1 need options removed in 1.0: rerun
  them at commit a271630).

Every variant is also evaluated on a validation set of OOD tasks (``VALIDATION_TASKS`` tasks drawn
from the OOD family with ``VALIDATION_SEED``, not the fixed evaluation suite's seed), and the
choice between variants is made on it, so that the evaluation suite is not tuned on.

Fine-tuning is itself random (exploration, minibatches, the OOD envs' tasks and starts), and one
fine-tuning run per pretrained model swings the OOD result by tens of reward units:
``--replicates 0 1 2`` fine-tunes every (method, seed, variant) once per replicate index r, with
the protocol's fine-tuning seeds shifted by ``REPLICATE_SEED_STRIDE * r`` (r = 0, the default,
is the protocol's own draw: for ``shipped`` it repeats the protocol's "OOD after").

Results go to ``<out>/results.jsonl`` (one line per method, seed, variant and replicate, with
the OOD curve and SB3's training log) and ``<out>/table.md`` (statistics over every seed and
replicate); a rerun skips the lines already there, so a stopped ablation (Ctrl-C or SIGTERM,
which end its worker processes with it) resumes with the same command. Each variant run keeps
its curve and SB3's CSV log in ``<out>/runs/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path
from typing import Any

SHIPPED = "shipped"  # Variant.recipe: the method's fine-tuning yaml's recipe
DATA_RICH_ENVS = 32
DATA_SCALE = 8  # DATA_RICH_ENVS over the shipped fine-tuning yamls' 4 envs
VALIDATION_SEED = 777
VALIDATION_TASKS = 10


@dataclasses.dataclass(frozen=True)
class Variant:
    """One fine-tuning of the ablation.

    :param recipe: None (no fine-tuning), :data:`SHIPPED` (the fine-tuning yaml's recipe) or a
        name of :data:`sb3_repmt.common.recipes.RECIPES`
    :param data_scale: 1 (the protocol's fine-tuning data) or :data:`DATA_SCALE`
        (:func:`data_rich_config`: ``DATA_RICH_ENVS`` envs, as many updates)
    """

    recipe: str | None
    data_scale: int = 1


# name: (recipe, data_scale); one per recipe of RECIPES, each also with 8x the data
VARIANTS: dict[str, Variant] = {
    "pretrained": Variant(None),
    "shipped": Variant(SHIPPED),
    "frozen_awac": Variant("frozen_awac"),
    "trained_awac": Variant("trained_awac"),
    "frozen_sac": Variant("frozen_sac"),
    "trained_sac": Variant("trained_sac"),
    "shipped_data8x": Variant(SHIPPED, DATA_SCALE),
    "frozen_awac_data8x": Variant("frozen_awac", DATA_SCALE),
    "trained_awac_data8x": Variant("trained_awac", DATA_SCALE),
    "frozen_sac_data8x": Variant("frozen_sac", DATA_SCALE),
    "trained_sac_data8x": Variant("trained_sac", DATA_SCALE),
    # sb3-repmt 0.1's names of trained_sac (freeze=False, actor_loss="sac", fit_heads=False)
    "no_freeze": Variant("trained_sac"),
    "no_freeze_data8x": Variant("trained_sac", DATA_SCALE),
}


def get_variant(name: str) -> Variant:
    """The variant called ``name``.

    :raises ValueError: for an unknown name (the message lists the accepted ones).
    """
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}; accepted: {list(VARIANTS)}") from None


def applies_to(variant: str, method: str) -> bool:
    """Whether ``method`` can be fine-tuned with ``variant``: a frozen or AWAC recipe needs a
    representation (RepMT-SAC, CTRL-SAC); the yaml's recipe and no fine-tuning fit all."""
    from sb3_repmt.algorithms import algorithm_classes
    from sb3_repmt.common.finetune import model_recipe

    recipe = get_variant(variant).recipe
    if recipe is None or recipe == SHIPPED:
        return True
    try:
        model_recipe(algorithm_classes()[method], recipe)
    except ValueError:
        return False
    return True


def validation_tasks() -> Any:
    """OOD tasks drawn with another seed than the evaluation suite: variants are chosen on them."""
    import numpy as np

    from multitask_quad.trajectories import sample_task

    rng = np.random.default_rng(VALIDATION_SEED)
    return np.stack([sample_task("ood", rng) for _ in range(VALIDATION_TASKS)])


def evaluate_validation(model: Any, episodes_per_task: int = 1) -> dict[str, float]:
    """The summary of deterministic episodes on :func:`validation_tasks`."""
    import numpy as np

    from multitask_quad.env import MultiTaskQuadEnv
    from multitask_quad.rollout import run_episode, summarize

    env = MultiTaskQuadEnv(task_set="ood")
    try:
        tasks = np.repeat(validation_tasks(), episodes_per_task, axis=0)
        episodes = [run_episode(env, model, task=t, seed=k) for k, t in enumerate(tasks)]
    finally:
        env.close()
    return summarize(episodes)


def load_config(protocol: str) -> Any:
    """The ``ProtocolConfig`` of a protocol folder (which may have moved since the run).

    The ``finetune_critic_warmup`` of a config.json of sb3-repmt 0.1 is dropped when it is 0
    (no critic warm-up, today's fine-tuning).

    :raises ValueError: when it is not 0: that fine-tuning needs commit a271630.
    """
    from sb3_repmt.harness.protocol import ProtocolConfig

    saved = json.loads((Path(protocol) / "config.json").read_text())
    warmup = saved.pop("finetune_critic_warmup", 0)
    if warmup:
        raise ValueError(
            f"{protocol}/config.json has finetune_critic_warmup {warmup}, which sb3-repmt 1.0 "
            "removed: rerun this ablation at commit a271630 (`git checkout a271630`)"
        )
    return ProtocolConfig(**{**saved, "out": protocol})


def data_rich_config(config: Any, method: str, out: str, data_scale: int = DATA_SCALE) -> Any:
    """``config`` for a variant of ``data_scale`` > 1: the method's fine-tuning yaml (the
    protocol's own, or the shipped one) with ``n_envs: DATA_RICH_ENVS``, written to
    ``<out>/conf_data_rich/``, and the fine-tuning steps after the warm-up scaled by
    ``data_scale``, so the number of gradient updates stays the same (SB3 trains once per vector
    step); OOD evaluations as often, counted in updates.

    :raises ValueError: when the yaml's ``n_envs`` times ``data_scale`` is not
        ``DATA_RICH_ENVS``, or its ``n_envs`` line cannot be found.
    """
    from sb3_repmt.zoo import hyperparams_path, model_settings

    ft = model_settings(method, finetune=True, conf_dir=config.conf_dir)
    n_envs = ft["n_envs"]
    starts = config.finetune_warmup(ft)
    if n_envs * data_scale != DATA_RICH_ENVS:
        raise ValueError(
            f"{method}'s fine-tuning yaml has n_envs {n_envs}: {data_scale}x its data would not "
            f"be the {DATA_RICH_ENVS} envs of the data-rich variants with as many updates"
        )
    text = hyperparams_path(method, True, config.conf_dir).read_text()
    line = f"  n_envs: {n_envs}\n"
    if text.count(line) != 1:
        raise ValueError(f"cannot set n_envs in {method}'s fine-tuning yaml (no line {line!r})")
    folder = Path(out) / "conf_data_rich"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{method}_finetune.yml").write_text(
        text.replace(line, f"  n_envs: {DATA_RICH_ENVS}\n")
    )
    return dataclasses.replace(
        config,
        conf_dir=str(folder),
        finetune_steps=starts + (config.finetune_steps - starts) * data_scale,
        finetune_eval_every=config.finetune_eval_every * data_scale,
    )


def run_variant(
    protocol: str, out: str, method: str, seed: int, name: str, replicate: int = 0
) -> dict[str, Any]:
    """Fine-tune one pretrained model with the variant ``name``; return its OOD curve and
    result."""
    import torch as th

    from sb3_repmt.algorithms import algorithm_classes
    from sb3_repmt.common.finetune import model_recipe
    from sb3_repmt.harness.evaluation import evaluate_quad_suites
    from sb3_repmt.harness.protocol import run_dir
    from sb3_repmt.harness.report import read_train_log
    from sb3_repmt.harness.stages import fine_tune_stage
    from sb3_repmt.zoo import model_settings

    th.set_num_threads(1)
    variant = get_variant(name)
    config = load_config(protocol)
    if variant.data_scale != 1:
        config = data_rich_config(config, method, out, variant.data_scale)
    model = algorithm_classes()[method].load(
        run_dir(config, method, seed) / "pretrained.zip", device="cpu"
    )
    suffix = f"_r{replicate}" if replicate else ""
    folder = Path(out) / "runs" / f"{method}_seed{seed}_{name}{suffix}"
    folder.mkdir(parents=True, exist_ok=True)
    wall_s, recipe = 0.0, None
    if variant.recipe is not None:
        stage_recipe = None if variant.recipe == SHIPPED else variant.recipe
        ft = model_settings(method, finetune=True, conf_dir=config.conf_dir)
        recipe = model_recipe(model, stage_recipe or ft["recipe"]).name
        wall_s = fine_tune_stage(
            config, method, seed, model, folder, replicate=replicate, recipe=stage_recipe
        )
    curve_file = folder / "curve_finetune.jsonl"
    return {
        "method": method,
        "seed": seed,
        "variant": name,
        "replicate": replicate,
        "recipe": recipe,
        "data_scale": variant.data_scale,
        "finetune_steps": config.finetune_steps if recipe else 0,
        "gradient_steps": model.gradient_steps,
        "ood_after": evaluate_quad_suites(model, "ood", episodes_per_task=config.episodes_per_task)[
            "ood"
        ],
        "ood_validation_after": evaluate_validation(model),
        "train_log": read_train_log(folder / "log_finetune" / "progress.csv"),
        "curve": [json.loads(line) for line in curve_file.open()] if curve_file.is_file() else [],
        "wall_s": wall_s,
    }


def _stat(values: list[float], digits: int = 1) -> str:
    spread = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.{digits}f} ± {spread:.{digits}f}"


def _gain_cell(gains: list[tuple[bool, bool]] | None) -> str:
    if not gains:
        return "-"
    n = len(gains)
    return f"{sum(r for r, _ in gains)}/{n} / {sum(s for _, s in gains)}/{n}"


def _iqm_cell(group: list[dict[str, Any]]) -> str:
    """The interquartile mean of the suite's per-task success (%) over the group's runs x
    tasks, with its 95% stratified-bootstrap interval (the protocol report's statistic); "-"
    when a run lacks per-task results."""
    import numpy as np

    from sb3_repmt.harness.intervals import format_interval, iqm_interval

    tasks = [g.get("task_success") for g in group]
    if any(t is None for t in tasks) or len({len(t) for t in tasks}) != 1:
        return "-"
    return format_interval(iqm_interval(100 * np.array(tasks, dtype=float)))


def _beats(after: dict[str, Any], before: dict[str, Any]) -> tuple[bool, bool]:
    return (
        after["mean_reward"] > before["mean_reward"],
        after["success_rate"] > before["success_rate"],
    )


def _protocol_metrics(rows: list[dict[str, Any]], protocol: str) -> dict[tuple[str, int], Any]:
    """The protocol's ``metrics.json`` of every (method, seed) of ``rows`` that has one."""
    from sb3_repmt.harness.protocol import run_dir

    config = load_config(protocol)
    metrics: dict[tuple[str, int], dict[str, Any]] = {}
    for row in rows:
        key = (row["method"], row["seed"])
        path = run_dir(config, *key) / "metrics.json"
        if key not in metrics and path.is_file():
            metrics[key] = json.loads(path.read_text())
    return metrics


def _group_rows(
    rows: list[dict[str, Any]], metrics: dict[tuple[str, int], Any]
) -> tuple[dict[Any, list[Any]], ...]:
    """Per (method, variant): the OOD suite results, the validation results, and the runs'
    gains over the pretrained policy on the validation tasks and on the suite."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for key, m in sorted(metrics.items()):
        groups.setdefault((key[0], "(protocol) before"), []).append(m["ood_before"])
        groups.setdefault((key[0], "(protocol) after"), []).append(m["ood_after"])
    before = {
        (r["method"], r["seed"]): r["ood_validation_after"]
        for r in rows
        if r["variant"] == "pretrained" and r.get("ood_validation_after")
    }
    validation: dict[tuple[str, str], list[dict[str, Any]]] = {}
    improved: dict[tuple[str, str], list[tuple[bool, bool]]] = {}
    improved_suite: dict[tuple[str, str], list[tuple[bool, bool]]] = {}
    for row in rows:
        key, run = (row["method"], row["variant"]), (row["method"], row["seed"])
        groups.setdefault(key, []).append(row["ood_after"])
        suite_before = metrics.get(run, {}).get("ood_before")
        if suite_before is not None and row["variant"] != "pretrained":
            improved_suite.setdefault(key, []).append(_beats(row["ood_after"], suite_before))
        after = row.get("ood_validation_after")
        if after:
            validation.setdefault(key, []).append(after)
            if before.get(run) is not None and row["variant"] != "pretrained":
                improved.setdefault(key, []).append(_beats(after, before[run]))
    return groups, validation, improved, improved_suite


def table(rows: list[dict[str, Any]], protocol: str) -> str:
    """Markdown: OOD reward and success after fine-tuning, mean and sample std over every seed
    and replicate (and the success's IQM over runs x suite tasks with its interval), beside the
    protocol's own "OOD before" and "OOD after" of the same pretrained models; "improved"
    counts the fine-tuning runs whose validation reward (and success) beat the pretrained
    policy's on the same validation tasks, and on the OOD suite (against the protocol's "OOD
    before" of the same seed)."""
    metrics = _protocol_metrics(rows, protocol)
    groups, validation, improved, improved_suite = _group_rows(rows, metrics)
    lines = [
        "| method | fine-tuning | runs | validation R | validation S (%) "
        "| improved R / S (validation) | OOD suite R | OOD suite S (%) "
        "| OOD suite S IQM [95% CI] | OOD suite RMS error (m) | improved R / S (suite) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, group in sorted(groups.items()):
        val = validation.get(key)
        val_cells = (
            f"{_stat([v['mean_reward'] for v in val])} "
            f"| {_stat([100 * v['success_rate'] for v in val])}"
            if val
            else "- | -"
        )
        lines.append(
            f"| {key[0]} | {key[1]} | {len(group)} | {val_cells} "
            f"| {_gain_cell(improved.get(key))} "
            f"| {_stat([g['mean_reward'] for g in group])} "
            f"| {_stat([100 * g['success_rate'] for g in group])} "
            f"| {_iqm_cell(group)} "
            f"| {_stat([g['mean_rms_error'] for g in group], 3)} "
            f"| {_gain_cell(improved_suite.get(key))} |"
        )
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, checked (``seeds``: the protocol's when none is given)."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--protocol", required=True, help="a finished `sb3-repmt reproduce` folder")
    parser.add_argument("--out", required=True)
    parser.add_argument("--methods", nargs="+", default=["repmt_sac", "ctrl_sac"])
    parser.add_argument(
        "--variants", nargs="+", default=["pretrained", SHIPPED], help=f"of {list(VARIANTS)}"
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="seeds to run (default: the protocol's)"
    )
    parser.add_argument(
        "--replicates",
        type=int,
        nargs="+",
        default=[0],
        help="replicate indices r: fine-tuning runs per pretrained model, seeds shifted by r",
    )
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if min(args.replicates) < 0:
        parser.error(f"--replicates must be integers >= 0, got {args.replicates}")
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; accepted: {list(VARIANTS)}")
    protocol = Path(args.protocol)
    if not (protocol / "config.json").is_file():
        parser.error(f"{protocol} has no config.json: it is not a `sb3-repmt reproduce` folder")
    try:
        config = load_config(str(protocol))
    except ValueError as error:
        parser.error(str(error))
    from sb3_repmt.harness.protocol import run_dir

    args.seeds = config.seed_list() if args.seeds is None else args.seeds
    missing = [
        f"{m}_seed{s}"
        for m in args.methods
        for s in args.seeds
        if not (run_dir(config, m, s) / "pretrained.zip").is_file()
    ]
    if missing:
        parser.error(f"no pretrained.zip yet for {missing}: let the protocol pretrain them first")
    return args


def todo_runs(args: argparse.Namespace, done: set[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
    """The (method, seed, variant, replicate) still to run, in order; notes the variants a
    method cannot use (skipped)."""
    skipped = sorted({(m, v) for v in args.variants for m in args.methods if not applies_to(v, m)})
    for method, variant in skipped:
        print(f"note: {method} has no representation: {variant} skipped", flush=True)
    return [
        (m, s, v, k)
        for v in args.variants
        for k in ([0] if VARIANTS[v].recipe is None else sorted(set(args.replicates)))
        for m in args.methods
        for s in args.seeds
        if (m, s, v, k) not in done and (m, v) not in skipped
    ]


def run_all(
    arguments: list[tuple[Any, ...]], workers: int, results_file: Path, rows: list[dict[str, Any]]
) -> None:
    """Run :func:`run_variant` on every tuple of ``arguments`` in ``workers`` processes, a fresh
    one per run (:func:`workers.run_jobs`), each row appended to ``rows`` and ``results_file``
    as soon as its run ends; a failed run is reported and the others go on.

    :raises SystemExit: 128 + the signal number, on SIGTERM or SIGINT (the finished rows kept);
        1 when a run failed (rerun to retry it)
    """
    from sb3_repmt.harness.workers import (
        Job,
        ProtocolInterrupted,
        run_jobs,
        signals_raise_interrupt,
    )

    if not arguments:
        return
    jobs = []
    for a in arguments:
        out, method, seed, variant = a[1:5]
        folder = Path(out) / "runs" / f"{method}_seed{seed}_{variant}"
        jobs.append(Job(a, run_variant, a, f"ablation {method} seed {seed} {variant}", folder))
    failed: list[str] = []

    def on_end(job: Job, outcome: str, row: Any) -> None:
        method, seed, variant = job.key[2:5]
        if outcome != "done":  # one failed run must not lose the others
            failed.append(f"{method} seed {seed} {variant}")
            print(f"FAILED {method} seed {seed} {variant}: {row}", flush=True)
            return
        rows.append(row)
        with results_file.open("a") as f:
            f.write(json.dumps(row) + "\n")
        after = row["ood_after"]
        print(
            f"{row['method']} seed {row['seed']} {row['variant']} "
            f"replicate {row['replicate']}: OOD reward "
            f"{after['mean_reward']:.1f}, success {after['success_rate']:.0%}",
            flush=True,
        )

    try:
        with signals_raise_interrupt():
            run_jobs(jobs, workers, on_end)
    except ProtocolInterrupted as interrupt:
        print(
            f"interrupted by {interrupt}: {len(rows)} runs finished and kept in {results_file}; "
            "rerun the same command to resume",
            file=sys.stderr,
        )
        raise SystemExit(128 + interrupt.signal_number) from None
    if failed:
        raise SystemExit(f"{len(failed)} run(s) failed: {', '.join(failed)}; rerun to retry them")


def main(argv: list[str] | None = None) -> None:
    """The command line (``benchmarks/finetune_ablation.py``): run the variants not done yet,
    then write the results table."""
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_file = out / "results.jsonl"
    rows = (
        [json.loads(line) for line in results_file.read_text().splitlines()]
        if results_file.is_file()
        else []
    )
    done = {(r["method"], r["seed"], r["variant"], r.get("replicate", 0)) for r in rows}
    todo = todo_runs(args, done)
    print(f"{len(done)} done, {len(todo)} to run with {args.workers} worker(s)", flush=True)
    arguments = [(args.protocol, str(out), m, s, v, k) for m, s, v, k in todo]
    run_all(arguments, args.workers, results_file, rows)
    (out / "table.md").write_text(table(rows, args.protocol))
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
