"""Interquartile means with stratified-bootstrap intervals, and how a table prints them.

The statistics every results table of the benchmarks uses (the quadrotor report, its verdicts,
the fine-tuning ablation, the panda transfer); a module of its own so that each of them can
import it without importing the others.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def iqm_interval(
    scores: np.ndarray, confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0
) -> dict[str, float | None]:
    """The interquartile mean of a (runs, tasks) score matrix, with a stratified-bootstrap
    confidence interval (Agarwal et al. 2021, the rliable recipe).

    The IQM is the mean of the middle 50% of all run x task scores. The bootstrap resamples
    the runs independently within each task (scipy's multi-sample bootstrap, one sample per
    task), percentile interval. rliable itself is not used: its 1.2 release pins ``arch < 8``,
    which fails to import with pandas 3.

    :return: ``iqm``, ``low``, ``high`` (the interval is None with a single run).
    """
    from scipy import stats

    scores = np.asarray(scores, dtype=float)
    iqm = float(stats.trim_mean(scores.ravel(), 0.25))
    if scores.shape[0] < 2:
        return {"iqm": iqm, "low": None, "high": None}
    if np.ptp(scores) == 0:  # every resample gives the same value
        return {"iqm": iqm, "low": iqm, "high": iqm}

    def statistic(*columns: np.ndarray, axis: int = -1) -> np.ndarray:
        matrix = np.stack(columns, axis=-1)  # (..., runs, tasks)
        return stats.trim_mean(matrix.reshape(*matrix.shape[:-2], -1), 0.25, axis=-1)

    result = stats.bootstrap(
        tuple(scores[:, j] for j in range(scores.shape[1])),
        statistic,
        n_resamples=n_resamples,
        confidence_level=confidence,
        vectorized=True,
        paired=False,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    interval = result.confidence_interval
    return {"iqm": iqm, "low": float(interval.low), "high": float(interval.high)}


def format_interval(estimate: dict[str, Any], digits: int = 1) -> str:
    """An :func:`iqm_interval` result as a table cell: ``"81.2 [62.5, 100.0]"``, or the IQM
    alone when there is no interval (a single run)."""
    iqm, low, high = estimate["iqm"], estimate["low"], estimate["high"]
    if low is None:
        return f"{iqm:.{digits}f}"
    return f"{iqm:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
