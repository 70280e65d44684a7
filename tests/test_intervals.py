"""Tests of :mod:`sb3_repmt.harness.intervals`."""

import numpy as np
import pytest


def test_iqm_interval_is_the_rliable_recipe():
    from scipy import stats

    from sb3_repmt.harness.intervals import iqm_interval

    rng = np.random.default_rng(0)
    scores = rng.random((5, 10))
    estimate = iqm_interval(scores)
    assert estimate["iqm"] == pytest.approx(stats.trim_mean(scores.ravel(), 0.25))
    assert estimate["low"] < estimate["iqm"] < estimate["high"]
    assert iqm_interval(scores) == estimate  # seeded: the report is reproducible
    # Stratified: every resample draws runs within each task's column, so tasks where all runs
    # agree add no spread.
    constant = np.column_stack([scores[:, :5], np.full((5, 5), 0.5)])
    wide = iqm_interval(scores)["high"] - iqm_interval(scores)["low"]
    narrow = iqm_interval(constant)["high"] - iqm_interval(constant)["low"]
    assert narrow < wide
    one = iqm_interval(scores[:1])  # one run: the IQM, no interval
    assert one["iqm"] == pytest.approx(np.mean(np.sort(scores[0])[2:8])) and one["low"] is None
    assert iqm_interval(np.ones((3, 4))) == {"iqm": 1.0, "low": 1.0, "high": 1.0}


def test_format_interval_writes_the_iqm_and_its_interval():
    from sb3_repmt.harness.intervals import format_interval

    assert format_interval({"iqm": 81.25, "low": 62.5, "high": 100.0}) == "81.2 [62.5, 100.0]"
    assert format_interval({"iqm": 0.5, "low": 0.25, "high": 0.875}, 2) == "0.50 [0.25, 0.88]"
    assert format_interval({"iqm": 70.0, "low": None, "high": None}) == "70.0"
