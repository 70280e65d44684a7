"""benchmarks/feature_probe.py: the statistics it reports, on inputs whose answer is known."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import feature_probe


def test_returns_to_go_discount_the_rewards_that_follow():
    g = feature_probe.returns_to_go([1.0, 0.0, 2.0], gamma=0.5)
    np.testing.assert_allclose(g, [1.0 + 0.25 * 2.0, 0.5 * 2.0, 2.0])


def test_effective_rank_counts_the_directions_the_features_use():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(32, 32)))[0]
    # 4 directions of equal variance in 32 dimensions: rank 4; adding 4 weaker ones raises it
    four = rng.choice([-1.0, 1.0], size=(4000, 4)) @ basis[:4]
    assert feature_probe.effective_rank(four) == pytest.approx(4.0, rel=0.02)
    weaker = rng.choice([-0.1, 0.1], size=(4000, 4)) @ basis[4:8]
    assert 4.2 < feature_probe.effective_rank(four + weaker) < 8.0


def test_ridge_r2_is_one_for_a_linear_target_and_low_for_an_unrelated_one():
    rng = np.random.default_rng(1)
    theta = rng.normal(size=8)

    def pair(n: int, linear: bool) -> tuple[np.ndarray, np.ndarray]:
        phi = rng.normal(size=(n, 8))
        return phi, (phi @ theta + 3.0 if linear else rng.normal(size=n))

    assert feature_probe.ridge_r2([pair(500, True)], [pair(500, True)]) > 0.999
    assert feature_probe.ridge_r2([pair(500, False)], [pair(500, False)]) < 0.05
