"""Fine-tuning variants on the pretrained models of a protocol run: what causes the OOD dip?

    python benchmarks/finetune_ablation.py --protocol docs/results/cpu_150k \
        --out docs/results/cpu_150k/finetune_ablation [--methods repmt_sac ctrl_sac] \
        [--variants critic_warmup no_freeze] [--workers 2]

Every ``runs/<method>_seed<k>/pretrained.zip`` of the protocol folder is fine-tuned on the OOD
set once per variant, with the protocol's own fine-tuning budget, warm-up, env seed and OOD
evaluations (read from the folder's ``config.json``), so the only difference to the protocol's
"OOD after" is the variant:

- ``pretrained``: no fine-tuning at all (the "before" of the validation tasks);
- ``shipped``: what the protocol does now (the fine-tuning yaml's options, else the class's
  ``fine_tune_defaults``: for RepMT-SAC the head fit, then AWAC at temperature 0.1);
- ``sac``: frozen representation, policy warm-up, the SAC actor step, no head fit (what the
  protocol did before, ``docs/results/cpu_150k``);
- ``critic_warmup``: ``sac``, but the first ``--critic-warmup`` updates train only the critic;
- ``low_lr``: ``sac``, with every learning rate at ``--low-lr`` (the paper's code: 1e-4);
- ``no_freeze``: ``sac`` with phi and mu trained too;
- ``random_warmup``: ``sac`` with uniform random actions during the warm-up;
- ``awac``: frozen, the actor trained by advantage-weighted regression on the replay actions
  (``actor_loss="awac"``, temperature 1.0) instead of the SAC step, no head fit;
- ``fit_sac``: frozen, the critic heads fitted in closed form on the warm-up data
  (``fit_heads=True``), then the SAC step;
- ``fit_awac``: both: closed-form head fit, then the AWAC actor (temperature 1.0);
- ``awac_t01``, ``fit_awac_t01``: ``awac`` and ``fit_awac`` at temperature
  ``--awac-temperature-low`` (default 0.1);
- ``critic_warmup_awac_t01``: ``awac_t01``, but the first ``--critic-warmup`` updates train only
  the critic (so that the first advantages come from heads fitted to the new tasks);
- ``shipped_utd4``: ``shipped`` with 4 gradient steps per env step instead of the pretraining's
  (more updates of the heads and the actor on the same fine-tuning data; same env steps);
- ``shipped_high_lr``: ``shipped`` with every learning rate at ``--high-lr`` (default 1e-3)
  during fine-tuning (``fine_tune(learning_rate=...)``);
- ``shipped_low_lr``: ``shipped`` with every learning rate at ``--low-lr`` (default 1e-4, the
  paper's code) during fine-tuning: smaller steps of the heads and the AWAC actor;
- ``shipped_unfrozen``: ``shipped`` (AWAC at the fine-tuning yaml's temperature) with phi and mu
  trained too (not the paper's frozen downstream phase; the comparison it needs);
- ``shipped_target_adv``: ``shipped`` with ``awac_advantage="target"``: the AWAC weights rank the
  replay actions by their TD targets (observed reward, then the target critics' value) instead of
  the critics' value of the action (``benchmarks/advantage_probe.py``: the latter does not rank
  the policy's own actions on the OOD tasks);
- ``shipped_q_adv``: ``shipped`` with ``awac_advantage="q"`` (RepMT-SAC's default before
  2026-12-18): the AWAC weights rank the replay actions by the critics' Q(s, a), which needs a
  critic that orders actions on the new tasks (``state_block_dim``:
  ``docs/results/state_block_150k/``);
- ``shipped_q_adv_t003``: ``shipped_q_adv`` at AWAC temperature 0.03 instead of the fine-tuning
  yaml's (0.1): sharper weights on the critic's advantages, which the two-block critic makes safe
  to follow but flat;
- ``shipped_noise03``, ``shipped_q_adv_noise03``: ``shipped`` and ``shipped_q_adv`` with Gaussian
  exploration noise of std 0.3 on the fine-tuning's actions (``fine_tune(action_noise=0.3)``, in
  [-1, 1] units, the advantage probe's perturbation scale): replay actions that differ from the
  nearly deterministic pretrained policy's, for the advantage weights to rank;
- ``shipped_noise005``, ``shipped_q_adv_noise005``: the same with noise of std 0.05 (0.3 on
  every step crashed the fine-tuning's episodes within a few steps);
- ``shipped_nstep``: ``shipped`` with an n-step fine-tuning buffer (``--n-steps``, default 5):
  n-step TD targets for the heads, the AWAC advantage as shipped;
- ``shipped_nstep_target_adv``: both: AWAC weights from n observed rewards, then the critic.
- ``awac_t01_target``: RepMT-SAC's fine-tuning default written out, for any method: phi and mu
  frozen, AWAC at temperature ``--awac-temperature-low`` with ``awac_advantage="target"``, no
  head fit (for CTRL-SAC, whose fine-tuning yaml keeps the SAC step).
- ``shipped_select4``: ``shipped`` with ``selection_episodes=4``: the deterministic policy flies
  the same 4 episodes of the fine-tuning env (random OOD-family tasks, seeded apart from the
  suite's and the validation tasks) before and after, and the fine-tuning is undone if they
  earn less after; their env steps come out of the fine-tuning budget.
- ``shipped_nstep_select4``: ``shipped_nstep_target_adv`` with the same selection (the n-step
  recipe gained more but collapsed one run in ten at 250k: ``docs/results/advantage_probe/``).
- ``shipped_select4_warm``: ``shipped_select4`` whose first selection's episodes also go into
  the replay buffer as warm-up data (``selection_warmup=True``), so training starts that many
  steps earlier.
- ``shipped_unfrozen_td_only`` / ``shipped_unfrozen_contrastive_only``: ``shipped_unfrozen``
  with phi trained by the TD loss alone (``feature_steps=0``: no contrastive loss, mu unchanged)
  or by the contrastive loss alone (``td_updates_phi=False``): which of the two losses on the new
  tasks' data makes the unfrozen recipe's gain.
- ``shipped_output_layer``: ``shipped`` with phi's output layer (and its LayerNorm) trainable by
  TD, the rest of phi and mu frozen (``trainable_phi_layers=1``).
- ``shipped_unfrozen_select4``: ``shipped_unfrozen`` with the same selection (training phi too
  raised the OOD reward in 9 of 10 runs at 250k and collapsed one:
  ``docs/results/task_only_heads_250k/``).
- ``shipped_data8x``: ``shipped`` on ``DATA_RICH_ENVS`` (32) fine-tuning envs instead of the
  yaml's 4, for 8x the env steps after the same warm-up, so the same number of gradient updates
  sees 8x as many OOD transitions (episodes, tasks, starts): is the frozen phase short of data
  rather than of updates? (The paper's code steps 32 envs per trainer step; its "25,000
  iterations" would be 800,000 transitions. This exceeds the protocol's 10%-of-pretraining
  budget in env steps.) ``shipped_unfrozen_data8x``: the same data with phi and mu trained too
  (``shipped_unfrozen``'s options); ``sac_data8x``: the same data with the ``sac`` variant's
  options (phi frozen, the SAC actor step instead of AWAC, no head fit);
  ``no_freeze_data8x``: the same data with ``no_freeze``'s (the SAC step, phi and mu trained);
  ``output_layer_sac_data8x``: the same data with the SAC step and only phi's output layer (and
  its LayerNorm) trainable by TD, the rest of phi and mu frozen (``trainable_phi_layers=1``):
  is a small trainable part of phi enough for the SAC step to learn what the frozen phi cannot?
- ``zeroed``: no fine-tuning, but the first-layer weights of the task inputs that are 0 in every
  pretraining task set to 0 (``sb3_repmt.zero_unseen_inputs``: they never trained);
  ``zeroed_shipped``: that, then ``shipped``.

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
import json
import statistics
import sys
import time
from multiprocessing import get_context
from pathlib import Path
from typing import Any

DATA_RICH_VARIANTS = (
    "shipped_data8x",
    "shipped_unfrozen_data8x",
    "sac_data8x",
    "no_freeze_data8x",
    "output_layer_sac_data8x",
)
VARIANTS = (
    "pretrained",
    "shipped",
    "sac",
    "critic_warmup",
    "low_lr",
    "no_freeze",
    "random_warmup",
    "awac",
    "fit_sac",
    "fit_awac",
    "awac_t01",
    "fit_awac_t01",
    "critic_warmup_awac_t01",
    "shipped_utd4",
    "shipped_high_lr",
    "shipped_low_lr",
    "shipped_unfrozen",
    "shipped_target_adv",
    "shipped_q_adv",
    "shipped_q_adv_t003",
    "shipped_noise03",
    "shipped_q_adv_noise03",
    "shipped_noise005",
    "shipped_q_adv_noise005",
    "shipped_nstep",
    "shipped_nstep_target_adv",
    "awac_t01_target",
    "shipped_select4",
    "shipped_nstep_select4",
    "shipped_unfrozen_select4",
    "shipped_select4_warm",
    "shipped_unfrozen_td_only",
    "shipped_unfrozen_contrastive_only",
    "shipped_output_layer",
    *DATA_RICH_VARIANTS,
    "zeroed",
    "zeroed_shipped",
)
DATA_RICH_ENVS = 32
VALIDATION_SEED = 777
VALIDATION_TASKS = 10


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


def zero_pretraining_unseen_inputs(model: Any, method: str, conf_dir: str | None) -> Any:
    """Zero the model's weights on the task inputs that no pretraining task uses
    (``sb3_repmt.zero_unseen_inputs``, the tasks drawn from the pretraining yaml's task set)."""
    import numpy as np

    from multitask_quad.trajectories import sample_task
    from sb3_repmt.common.unseen_inputs import zero_unseen_inputs
    from sb3_repmt.zoo import model_settings

    task_set = model_settings(method, conf_dir=conf_dir)["env_kwargs"].get("task_set", "source")
    rng = np.random.default_rng(0)
    tasks = np.stack([sample_task(task_set, rng) for _ in range(1000)])
    return zero_unseen_inputs(model, {"task": tasks})


def load_config(protocol: str) -> Any:
    """The ``ProtocolConfig`` of a protocol folder (which may have moved since the run)."""
    from sb3_repmt.reproduce import ProtocolConfig

    saved = json.loads((Path(protocol) / "config.json").read_text())
    return ProtocolConfig(**{**saved, "out": protocol})


def data_rich_config(config: Any, method: str, out: str) -> Any:
    """``config`` for the ``DATA_RICH_VARIANTS``: the method's fine-tuning yaml (the
    protocol's own, or the shipped one) with ``n_envs: DATA_RICH_ENVS``, written to
    ``<out>/conf_data_rich/``, and the fine-tuning steps after the warm-up scaled by
    ``DATA_RICH_ENVS / n_envs``, so the number of gradient updates stays the same (SB3 trains
    once per vector step); OOD evaluations as often, counted in updates."""
    import dataclasses

    from sb3_repmt.zoo import hyperparams_path, model_settings

    ft = model_settings(method, finetune=True, conf_dir=config.conf_dir)
    n_envs = ft["n_envs"]
    starts = config.finetune_warmup(ft)
    if DATA_RICH_ENVS % n_envs:
        raise ValueError(
            f"{method}'s fine-tuning yaml has n_envs {n_envs}, which does not divide "
            f"{DATA_RICH_ENVS}: the data-rich variants would not keep the number of updates"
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
    scale = DATA_RICH_ENVS // n_envs
    return dataclasses.replace(
        config,
        conf_dir=str(folder),
        finetune_steps=starts + (config.finetune_steps - starts) * scale,
        finetune_eval_every=config.finetune_eval_every * scale,
    )


def variant_overrides(
    variant: str,
    method: str,
    critic_warmup: int = 0,
    low_lr: float = 1e-4,
    awac_temperature_low: float = 0.1,
    high_lr: float = 1e-3,
    n_steps: int = 5,
) -> dict[str, Any]:
    """The options a variant passes to the protocol's fine-tuning stage (``fine_tune_stage``) on
    top of the fine-tuning yaml's; ``shipped_utd4`` also sets the model's gradient steps."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; accepted: {list(VARIANTS)}")
    overrides: dict[str, Any] = {}
    sac_step = ("sac", "critic_warmup", "low_lr", "no_freeze", "random_warmup", "fit_sac")
    if variant in (*sac_step, "sac_data8x", "no_freeze_data8x", "output_layer_sac_data8x"):
        overrides.update(actor_loss="sac", fit_heads=False)
    awac_variants = (
        "awac",
        "fit_awac",
        "awac_t01",
        "fit_awac_t01",
        "critic_warmup_awac_t01",
        "awac_t01_target",
    )
    if variant in awac_variants:
        overrides.update(actor_loss="awac", awac_temperature=1.0, fit_heads=False)
    if variant in ("fit_sac", "fit_awac", "fit_awac_t01"):
        overrides["fit_heads"] = True
    if variant in ("awac_t01", "fit_awac_t01", "critic_warmup_awac_t01", "awac_t01_target"):
        overrides["awac_temperature"] = awac_temperature_low
    unfrozen = ("shipped_unfrozen", "shipped_unfrozen_td_only", "shipped_unfrozen_contrastive_only")
    unfrozen_data = ("shipped_unfrozen_data8x", "no_freeze_data8x")
    if variant in ("no_freeze", *unfrozen, "shipped_unfrozen_select4", *unfrozen_data):
        overrides["freeze"] = False
    if variant in ("shipped_target_adv", "shipped_nstep_target_adv", "awac_t01_target"):
        overrides["awac_advantage"] = "target"
    if variant in ("shipped_q_adv", "shipped_q_adv_t003"):
        overrides["awac_advantage"] = "q"
    if variant == "shipped_q_adv_t003":
        overrides["awac_temperature"] = 0.03
    noise = {
        "shipped_noise03": 0.3,
        "shipped_q_adv_noise03": 0.3,
        "shipped_noise005": 0.05,
        "shipped_q_adv_noise005": 0.05,
    }
    if variant in noise:
        overrides["action_noise"] = noise[variant]
    if variant in ("shipped_q_adv_noise03", "shipped_q_adv_noise005"):
        overrides["awac_advantage"] = "q"
    if variant in ("shipped_nstep", "shipped_nstep_target_adv", "shipped_nstep_select4"):
        overrides["n_steps"] = n_steps
    if variant == "shipped_nstep_select4":
        overrides["awac_advantage"] = "target"
    if variant in ("low_lr", "shipped_low_lr", "shipped_high_lr"):
        overrides["learning_rate"] = high_lr if variant == "shipped_high_lr" else low_lr
    selection = ("shipped_select4", "shipped_nstep_select4", "shipped_unfrozen_select4")
    if variant in (*selection, "shipped_select4_warm"):
        overrides["selection_episodes"] = 4
    if variant == "shipped_select4_warm":
        overrides["selection_warmup"] = True
    if variant in ("shipped_output_layer", "output_layer_sac_data8x"):
        overrides["trainable_phi_layers"] = 1
    if variant == "random_warmup":
        overrides["warmup"] = "random"
    if variant in ("critic_warmup", "critic_warmup_awac_t01"):
        overrides["critic_warmup_updates"] = critic_warmup
    if method == "sac":  # plain SAC has no representation options
        representation_only = ("awac_advantage", "trainable_phi_layers")
        for key in ("actor_loss", "awac_temperature", "fit_heads", *representation_only):
            overrides.pop(key, None)
    return overrides


def run_variant(
    protocol: str,
    out: str,
    method: str,
    seed: int,
    variant: str,
    critic_warmup: int,
    low_lr: float,
    awac_temperature_low: float = 0.1,
    replicate: int = 0,
    high_lr: float = 1e-3,
    n_steps: int = 5,
) -> dict[str, Any]:
    """Fine-tune one pretrained model with one variant; return its OOD curve and result."""
    import torch as th

    from sb3_repmt.evaluation import algorithm_classes, evaluate
    from sb3_repmt.report import read_train_log
    from sb3_repmt.reproduce import fine_tune_stage, run_dir

    th.set_num_threads(1)
    config = load_config(protocol)
    if variant in DATA_RICH_VARIANTS:
        config = data_rich_config(config, method, out)
    model = algorithm_classes()[method].load(
        run_dir(config, method, seed) / "pretrained.zip", device="cpu"
    )
    overrides = variant_overrides(
        variant, method, critic_warmup, low_lr, awac_temperature_low, high_lr, n_steps
    )
    if variant == "shipped_utd4":
        model.gradient_steps = 4
    if variant == "shipped_unfrozen_td_only":
        model.feature_steps = 0  # type: ignore[attr-defined]
    if variant == "shipped_unfrozen_contrastive_only":
        model.td_updates_phi = False  # type: ignore[attr-defined]
    unseen = None
    if variant in ("zeroed", "zeroed_shipped"):
        unseen = zero_pretraining_unseen_inputs(model, method, config.conf_dir)
    suffix = f"_r{replicate}" if replicate else ""
    folder = Path(out) / "runs" / f"{method}_seed{seed}_{variant}{suffix}"
    folder.mkdir(parents=True, exist_ok=True)
    wall_s = 0.0
    if variant not in ("pretrained", "zeroed"):
        wall_s = fine_tune_stage(
            config, method, seed, model, folder, replicate=replicate, **overrides
        )
    curve_file = folder / "curve_finetune.jsonl"
    after = evaluate(model, "ood", episodes_per_task=config.episodes_per_task)["ood"]
    validation = evaluate_validation(model)
    return {
        "method": method,
        "seed": seed,
        "variant": variant,
        "replicate": replicate,
        "fine_tune_options": overrides,
        "critic_warmup_updates": overrides.get("critic_warmup_updates", 0),
        "learning_rate": overrides.get("learning_rate", model.lr_schedule(1.0)),
        "gradient_steps": model.gradient_steps,
        "ood_after": after,
        "ood_validation_after": validation,
        "head_fit": getattr(model, "head_fit_report", None),
        "selection": getattr(model, "selection_report", None),
        "unseen_inputs": unseen,
        "train_log": read_train_log(folder / "log_finetune" / "progress.csv"),
        "curve": [json.loads(line) for line in curve_file.open()] if curve_file.is_file() else [],
        "wall_s": wall_s,
    }


def table(rows: list[dict[str, Any]], protocol: str) -> str:
    """Markdown: OOD reward and success after fine-tuning, mean and sample std over every seed
    and replicate, beside the protocol's own "OOD before" and "OOD after" of the same pretrained
    models; "improved" counts the fine-tuning runs whose validation reward (and success) beat
    the pretrained policy's on the same validation tasks, and on the OOD suite (against the
    protocol's "OOD before" of the same seed)."""
    from sb3_repmt.reproduce import run_dir

    config = load_config(protocol)
    metrics: dict[tuple[str, int], dict[str, Any]] = {}
    for row in rows:
        key = (row["method"], row["seed"])
        path = run_dir(config, *key) / "metrics.json"
        if key not in metrics and path.is_file():
            metrics[key] = json.loads(path.read_text())
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for key, m in sorted(metrics.items()):
        groups.setdefault((key[0], "(protocol) before"), []).append(m["ood_before"])
        groups.setdefault((key[0], "(protocol) after"), []).append(m["ood_after"])
    for row in rows:
        groups.setdefault((row["method"], row["variant"]), []).append(row["ood_after"])

    def stat(values: list[float], digits: int = 1) -> str:
        spread = statistics.stdev(values) if len(values) > 1 else 0.0
        return f"{statistics.fmean(values):.{digits}f} ± {spread:.{digits}f}"

    before = {
        (r["method"], r["seed"]): r["ood_validation_after"]
        for r in rows
        if r["variant"] == "pretrained" and r.get("ood_validation_after")
    }
    validation: dict[tuple[str, str], list[dict[str, Any]]] = {}
    improved: dict[tuple[str, str], list[tuple[bool, bool]]] = {}
    improved_suite: dict[tuple[str, str], list[tuple[bool, bool]]] = {}
    for row in rows:
        suite_before = metrics.get((row["method"], row["seed"]), {}).get("ood_before")
        if suite_before is not None and row["variant"] != "pretrained":
            improved_suite.setdefault((row["method"], row["variant"]), []).append(
                (
                    row["ood_after"]["mean_reward"] > suite_before["mean_reward"],
                    row["ood_after"]["success_rate"] > suite_before["success_rate"],
                )
            )
        if row.get("ood_validation_after"):
            key = (row["method"], row["variant"])
            after = row["ood_validation_after"]
            validation.setdefault(key, []).append(after)
            base = before.get((row["method"], row["seed"]))
            if base is not None and row["variant"] != "pretrained":
                improved.setdefault(key, []).append(
                    (
                        after["mean_reward"] > base["mean_reward"],
                        after["success_rate"] > base["success_rate"],
                    )
                )

    lines = [
        "| method | fine-tuning | runs | validation R | validation S (%) "
        "| improved R / S (validation) | OOD suite R | OOD suite S (%) "
        "| OOD suite RMS error (m) | improved R / S (suite) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def gain_cell(gains: list[tuple[bool, bool]] | None) -> str:
        if not gains:
            return "-"
        n = len(gains)
        return f"{sum(r for r, _ in gains)}/{n} / {sum(s for _, s in gains)}/{n}"

    for (method, variant), group in sorted(groups.items()):
        val = validation.get((method, variant))
        val_cells = (
            f"{stat([v['mean_reward'] for v in val])} "
            f"| {stat([100 * v['success_rate'] for v in val])}"
            if val
            else "- | -"
        )
        lines.append(
            f"| {method} | {variant} | {len(group)} | {val_cells} "
            f"| {gain_cell(improved.get((method, variant)))} "
            f"| {stat([g['mean_reward'] for g in group])} "
            f"| {stat([100 * g['success_rate'] for g in group])} "
            f"| {stat([g['mean_rms_error'] for g in group], 3)} "
            f"| {gain_cell(improved_suite.get((method, variant)))} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--protocol", required=True, help="a finished `sb3-repmt reproduce` folder")
    parser.add_argument("--out", required=True)
    parser.add_argument("--methods", nargs="+", default=["repmt_sac", "ctrl_sac"])
    parser.add_argument("--variants", nargs="+", default=["critic_warmup", "no_freeze"])
    parser.add_argument("--critic-warmup", type=int, default=2500, help="updates (critic_warmup)")
    parser.add_argument(
        "--low-lr", type=float, default=1e-4, help="learning rate (low_lr, shipped_low_lr)"
    )
    parser.add_argument(
        "--high-lr", type=float, default=1e-3, help="learning rate (shipped_high_lr)"
    )
    parser.add_argument(
        "--awac-temperature-low", type=float, default=0.1, help="AWAC temperature (awac_t01)"
    )
    parser.add_argument(
        "--n-steps", type=int, default=5, help="n of the n-step buffer (shipped_nstep*)"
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
    args = parser.parse_args()
    if args.n_steps < 1:
        parser.error(f"--n-steps must be an integer >= 1, got {args.n_steps}")
    if min(args.replicates) < 0:
        parser.error(f"--replicates must be integers >= 0, got {args.replicates}")
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; accepted: {list(VARIANTS)}")
    protocol = Path(args.protocol)
    if not (protocol / "config.json").is_file():
        parser.error(f"{protocol} has no config.json: it is not a `sb3-repmt reproduce` folder")
    from sb3_repmt.reproduce import run_dir

    config = load_config(str(protocol))
    seeds = config.seed_list() if args.seeds is None else args.seeds
    missing = [
        f"{m}_seed{s}"
        for m in args.methods
        for s in seeds
        if not (run_dir(config, m, s) / "pretrained.zip").is_file()
    ]
    if missing:
        parser.error(f"no pretrained.zip yet for {missing}: let the protocol pretrain them first")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_file = out / "results.jsonl"
    rows = (
        [json.loads(line) for line in results_file.read_text().splitlines()]
        if (results_file.is_file())
        else []
    )
    done = {(r["method"], r["seed"], r["variant"], r.get("replicate", 0)) for r in rows}
    todo = [
        (m, s, v, k)
        for v in args.variants
        for k in ([0] if v in ("pretrained", "zeroed") else sorted(set(args.replicates)))
        for m in args.methods
        for s in seeds
        if (m, s, v, k) not in done
    ]
    print(f"{len(done)} done, {len(todo)} to run with {args.workers} worker(s)", flush=True)
    from sb3_repmt.reproduce import ProtocolInterrupted, _signals_raise_interrupt, _worker_init

    arguments = [
        (
            str(protocol),
            str(out),
            m,
            s,
            v,
            args.critic_warmup,
            args.low_lr,
            args.awac_temperature_low,
            k,
            args.high_lr,
            args.n_steps,
        )
        for m, s, v, k in todo
    ]
    # As the protocol runner: a fresh spawned process per run, and on SIGTERM / SIGINT every
    # worker is terminated with the main process (none is left writing into a run folder).
    pool = get_context("spawn").Pool(args.workers, initializer=_worker_init, maxtasksperchild=1)
    finished = 0
    try:
        with _signals_raise_interrupt():
            # Every run is queued at once, so that the workers run them side by side; each
            # result is kept as soon as its run ends.
            pending = [pool.apply_async(run_variant, a) for a in arguments]
            while pending:
                ready = next((r for r in pending if r.ready()), None)
                if ready is None:
                    time.sleep(0.2)
                    continue
                pending.remove(ready)
                row = ready.get()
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
                finished += 1
        pool.close()
    except ProtocolInterrupted as interrupt:
        pool.terminate()
        pool.join()
        print(
            f"interrupted by {interrupt}: {finished} of {len(todo)} runs finished "
            f"and kept in {results_file}; rerun the same command to resume",
            file=sys.stderr,
        )
        raise SystemExit(128 + interrupt.signal_number) from None
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
    (out / "table.md").write_text(table(rows, str(protocol)))
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
