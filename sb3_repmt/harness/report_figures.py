"""Figures of the protocol report: learning curves, fine-tuning curves, OOD paths, task family."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_repmt import algorithms
from sb3_repmt.harness.protocol import PATHS_FILE


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shrink_png(path: Path) -> None:
    """Re-save the PNG at ``path`` with a 256-colour palette (no dithering), in place.

    A line plot has few distinct colours beyond its anti-aliasing, so the palette keeps it
    legible at a third to a quarter of the size: the OOD path figure of five methods (100
    paths) is about 600 KB as matplotlib writes it and under 200 KB after. Pillow comes
    with matplotlib.
    """
    from PIL import Image

    with Image.open(path) as image:
        palette = image.convert("RGB").quantize(colors=256, dither=Image.Dither.NONE)
    palette.save(path, optimize=True)


def _curves(runs: Sequence[dict[str, Any]], method: str, key: str) -> list[list[dict[str, Any]]]:
    return [r[key] for r in runs if r["method"] == method and r[key]]


def _plot_mean_spread(
    ax: Any, curves: list[list[dict[str, Any]]], metric: str, method: str
) -> None:
    """Mean over seeds and a band of ± the sample std, on the steps all seeds share, in the
    method's colour."""
    spec = algorithms.get(method)
    n = min(len(c) for c in curves)
    steps = np.array([row["steps"] for row in curves[0][:n]])
    values = np.array([[row[metric] for row in c[:n]] for c in curves])
    label = f"{spec.label} ({len(curves)} seed{'s' if len(curves) > 1 else ''})"
    mean = values.mean(axis=0)
    std = values.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(mean)
    ax.plot(steps, mean, label=label, color=spec.color)
    ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=spec.color)


def _steps_axis(ax: Any) -> None:
    """Env steps as readable ticks (50k, 1.5M)."""
    from matplotlib.ticker import FuncFormatter

    def short(x: float, _: Any) -> str:
        if abs(x) >= 1e6:
            return f"{x / 1e6:g}M"
        return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"

    ax.xaxis.set_major_formatter(FuncFormatter(short))
    ax.set_xlabel("env steps")


def _two_panel_curves(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    key: str,
    title: str,
    path: Path,
    references: dict[str, dict[str, float]] | None = None,
) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for method in methods:
        curves = _curves(runs, method, key)
        if curves:
            _plot_mean_spread(axes[0], curves, "success_rate", method)
            _plot_mean_spread(axes[1], curves, "mean_reward", method)
    styles = ("--", ":", "-.")
    for k, (label, metrics) in enumerate((references or {}).items()):
        for ax, metric in zip(axes, ("success_rate", "mean_reward"), strict=True):
            ax.axhline(metrics[metric], color="k", ls=styles[k % len(styles)], lw=1, label=label)
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].set_ylabel("episode reward")
    axes[1].set_ylim(bottom=0)
    for ax in axes:
        _steps_axis(ax)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title + " (line: mean over seeds, band: ± sample std)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def learning_curves(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    path: Path,
    references: dict[str, dict[str, float]] | None = None,
) -> None:
    """Source-suite success and reward during pretraining (``references``: by label, the
    reference controllers' source-suite metrics, each drawn as a black horizontal line)."""
    title = "Pretraining on source tasks"
    _two_panel_curves(runs, methods, "curve_pretrain", title, path, references)


def finetune_curves(
    runs: Sequence[dict[str, Any]],
    methods: Sequence[str],
    path: Path,
    references: dict[str, dict[str, float]] | None = None,
) -> None:
    """OOD-suite success and reward during fine-tuning (``references``: by label, the reference
    controllers' OOD-suite metrics, each drawn as a black horizontal line)."""
    title = "Fine-tuning on OOD tasks"
    _two_panel_curves(runs, methods, "curve_finetune", title, path, references)


def ood_trajectories(folders: dict[str, Path], path: Path) -> None:
    """Top-down OOD paths after fine-tuning against the reference, one panel per method.

    :param folders: per method, the run folder (``runs/<method>_seed<seed>``) to draw.
    """
    files = [(m, Path(f) / PATHS_FILE) for m, f in folders.items()]
    files = [(m, f) for m, f in files if f.is_file()]
    if not files:
        return
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(files), figsize=(5 * len(files), 4.5), squeeze=False)
    for ax, (method, file) in zip(axes[0], files, strict=True):
        data = np.load(file)
        n = len(data["tasks"])
        first = [
            i
            for i in range(n)
            if not any(np.array_equal(data["tasks"][i], data["tasks"][j]) for j in range(i))
        ]
        for i in first:  # one episode per suite task keeps the picture readable
            ref, pos = data[f"reference_{i}"], data[f"positions_{i}"]
            (line,) = ax.plot(ref[:, 0], ref[:, 1], "--", alpha=0.5)
            style = "-" if data["success"][i] else ":"
            ax.plot(pos[:, 0], pos[:, 1], style, color=line.get_color())
        seed = file.parent.name.rpartition("_seed")[2]
        successes = int(data["success"].sum())
        ax.set_title(f"{algorithms.label(method)} seed {seed}: {successes}/{n} OOD successes")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    fig.suptitle("OOD suite after fine-tuning (dashed: reference, solid: success, dotted: failure)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    _shrink_png(path)  # many paths: keeps the committed figure of a report under 300 KB


def task_family(path: Path) -> None:
    """The task family: source basis, in-distribution combinations, OOD suite (y versus x)."""
    from multitask_quad.config import QuadConfig
    from multitask_quad.trajectories import config_reference, evaluation_suite

    cfg = QuadConfig()
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4), sharey=True)
    for ax, task_set, title in zip(
        axes,
        ("source", "id", "ood"),
        ("source: P_0, P_1, P_2", "in-distribution suite", "out-of-distribution suite"),
        strict=True,
    ):
        for task in evaluation_suite(task_set):
            ref = config_reference(task, cfg, cfg.episode_steps + 1)
            ax.plot(ref.position_m[:, 0], ref.position_m[:, 1])
        ax.set_title(title)
        ax.set_xlabel("x [m]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def training_diagnostics(
    runs: Sequence[dict[str, Any]], methods: Sequence[str], path: Path
) -> None:
    """SB3's training log of pretraining, one line per run: critic loss, entropy coefficient,
    for the representation methods the contrastive accuracy and phi's spread (collapse), and at
    every source evaluation the critic's Q(s0) minus the Monte-Carlo discounted return of the
    same episodes (overestimation, which the TD loss does not show)."""
    plt = _pyplot()
    panels = [
        ("train/critic_loss", "critic (TD) loss", "log"),
        ("train/ent_coef", "entropy coefficient", "log"),
        ("train/feature_accuracy", "contrastive top-1 accuracy", "linear"),
        ("train/phi_spread", "phi spread (mean per-dim std)", "linear"),
    ]
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(20, 3.6))
    colors = {m: algorithms.get(m).color for m in methods}
    ax = axes[-1]
    for method in methods:
        first = True
        for run in runs:
            rows = [r for r in run.get("curve_pretrain", []) if "q_s0" in r]
            if run["method"] != method or not rows:
                continue
            gap = [r["q_s0"] - r["mc_return_s0"] for r in rows]
            label = algorithms.label(method) if first else None
            ax.plot([r["steps"] for r in rows], gap, color=colors[method], alpha=0.7, label=label)
            first = False
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_title("Q(s0) - Monte-Carlo return (evaluations)", fontsize=10)
    _steps_axis(ax)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    for ax, (key, title, scale) in zip(axes[:-1], panels, strict=True):
        for method in methods:
            first = True
            for run in runs:
                log = run.get("train_log_pretrain") or {}
                if run["method"] != method or key not in log:
                    continue
                # None: not logged at that row; a log-scale panel cannot draw v <= 0, but a
                # linear one must (an accuracy of 0, a collapsed phi's spread of 0).
                points = [
                    (s, v)
                    for s, v in zip(log["steps"], log[key], strict=True)
                    if v is not None and (scale == "linear" or v > 0)
                ]
                if points:
                    steps, values = zip(*points, strict=True)
                    label = algorithms.label(method) if first else None
                    ax.plot(steps, values, color=colors[method], alpha=0.7, lw=1, label=label)
                    first = False
        ax.set_title(title, fontsize=10)
        ax.set_yscale(scale)
        _steps_axis(ax)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle("Pretraining, SB3 training log (one line per seed)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
