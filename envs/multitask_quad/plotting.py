"""Matplotlib pictures of rollouts: the flown path against its reference, top-down and in 3-D."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from multitask_quad.rollout import Episode


def plot_episodes(
    episodes: Sequence[Episode],
    path: str | Path | None = None,
    title: str | None = None,
    labels: Sequence[str] | None = None,
) -> Any:
    """Draw each episode's path (solid) against its reference (dashed).

    Left: top-down x-y view; right: 3-D view. Returns the matplotlib figure and, if ``path`` is
    given, saves it there (the format follows the suffix, e.g. ``.png`` or ``.pdf``).
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5))
    ax_top = fig.add_subplot(1, 2, 1)
    ax_3d = fig.add_subplot(1, 2, 2, projection="3d")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, episode in enumerate(episodes):
        color = colors[i % len(colors)]
        label = labels[i] if labels is not None else _task_label(episode)
        ref, pos = episode.reference, episode.positions
        status = "ok" if episode.success else ("crash" if episode.info.get("crashed") else "miss")
        ax_top.plot(ref[:, 0], ref[:, 1], "--", color=color, alpha=0.6)
        ax_top.plot(pos[:, 0], pos[:, 1], "-", color=color, label=f"{label} ({status})")
        ax_3d.plot(ref[:, 0], ref[:, 1], ref[:, 2], "--", color=color, alpha=0.6)
        ax_3d.plot(pos[:, 0], pos[:, 1], pos[:, 2], "-", color=color)
    ax_top.set_xlabel("x [m]")
    ax_top.set_ylabel("y [m]")
    ax_top.set_title("top-down (dashed: reference)")
    ax_top.axis("equal")
    ax_top.legend(fontsize=7, loc="best")
    ax_3d.set_xlabel("x [m]")
    ax_3d.set_ylabel("y [m]")
    ax_3d.set_zlabel("z [m]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def _task_label(episode: Episode) -> str:
    """'P3' for a one-hot task, else the rounded non-zero coefficients."""
    c = np.asarray(episode.task)
    nonzero = np.flatnonzero(np.abs(c) > 1e-9)
    if len(nonzero) == 1 and abs(c[nonzero[0]] - 1.0) < 1e-9:
        return f"P{nonzero[0]}"
    return "c=" + ",".join(f"{v:.2f}" for v in c)
