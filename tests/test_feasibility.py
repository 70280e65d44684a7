"""sb3_repmt.harness.feasibility (benchmarks/feasibility.py): the lower bound on any controller's
RMS tracking error."""

from __future__ import annotations

import numpy as np
import pytest

from multitask_quad import QuadConfig, evaluation_suite
from multitask_quad.trajectories import one_hot


@pytest.fixture(scope="module")
def feasibility():
    from sb3_repmt.harness import feasibility

    return feasibility


def test_the_matrix_integrates_as_pybullet(feasibility):
    """Semi-implicit Euler: v += h a, then p += h v, sampled at every control step."""
    rng = np.random.default_rng(0)
    accelerations = rng.normal(size=12)
    h, substeps = 0.005, 4
    p = v = 0.0
    positions = []
    for j, a in enumerate(accelerations):
        v += h * a
        p += h * v
        if j % substeps == substeps - 1:
            positions.append(p)
    matrix = feasibility.integration_matrix(3, substeps, h)
    np.testing.assert_allclose(matrix @ accelerations, positions, rtol=1e-12)


def test_the_limits_are_the_thrust_to_weight_ratios(feasibility):
    limits = feasibility.acceleration_limits(QuadConfig())
    assert limits["level"] == pytest.approx(19.77, abs=0.01)
    assert limits["any"] == pytest.approx(22.07, abs=0.01)


def test_a_gentle_task_costs_nothing_and_p6_costs_its_catch_up(feasibility):
    config = QuadConfig()
    assert feasibility.rms_bound(one_hot(0), config, 19.77, horizon_s=1.0) < 1e-3
    p6 = feasibility.rms_bound(one_hot(6), config, 19.77, horizon_s=1.0)
    assert 0.035 < p6 < 0.045  # the reference starts sideways at 4.2 m/s, the vehicle at rest
    # a longer horizon only adds errors; a larger acceleration only removes them
    assert feasibility.rms_bound(one_hot(6), config, 19.77, horizon_s=1.5) >= p6 - 1e-12
    assert feasibility.rms_bound(one_hot(6), config, 40.0, horizon_s=1.0) < p6
    assert evaluation_suite("ood")[3].tolist() == one_hot(6).tolist()  # P6 is in the suite
