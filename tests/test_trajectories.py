"""Task sets, evaluation suites and the Legendre reference."""

import numpy as np
import pytest

from multitask_quad.trajectories import (
    MAX_ABS_COEFF,
    NUM_COEFFS,
    OOD_DEGREES,
    SUITE_SEED,
    TASK_SETS,
    evaluation_suite,
    one_hot,
    reference_trajectory,
    sample_task,
    validate_task,
)


def test_source_tasks_are_the_first_three_legendre_polynomials():
    rng = np.random.default_rng(0)
    drawn = {tuple(sample_task("source", rng)) for _ in range(100)}
    assert drawn == {tuple(one_hot(d)) for d in (0, 1, 2)}


def test_id_tasks_are_affine_combinations_of_the_source_basis():
    rng = np.random.default_rng(1)
    for _ in range(200):
        c = sample_task("id", rng)
        assert np.all(c[3:] == 0.0)
        assert np.all(np.abs(c[:3]) <= 1.0)
        assert c[:3].sum() == pytest.approx(1.0)


def test_ood_tasks_reach_beyond_the_source_basis():
    rng = np.random.default_rng(2)
    tasks = [sample_task("ood", rng) for _ in range(200)]
    assert all(np.any(c[3:] != 0.0) for c in tasks)
    assert any(np.count_nonzero(c) == 1 for c in tasks)  # one-hot P_3..P_6
    assert any(abs(c[6]) >= 0.2 and np.count_nonzero(c) == NUM_COEFFS for c in tasks)


def test_evaluation_suites_are_fixed_and_sized():
    for name, size in (("source", 3), ("id", 10), ("ood", 10)):
        suite = evaluation_suite(name)
        assert suite.shape == (size, NUM_COEFFS)
        np.testing.assert_array_equal(suite, evaluation_suite(name))
    ood = evaluation_suite("ood")
    for degree in OOD_DEGREES:
        assert any(np.array_equal(c, one_hot(degree)) for c in ood)
    np.testing.assert_array_equal(evaluation_suite("source"), np.eye(NUM_COEFFS)[:3])


def test_reference_follows_the_parameterisation():
    c = np.array([0.3, -0.5, 0.8, 0.1, 0.0, -0.2, 0.05])
    dt = 0.02
    ref = reference_trajectory(
        c, speed_m_s=0.5, duration_s=10.0, height_m=1.2, dt_s=dt, n_samples=501
    )
    np.testing.assert_allclose(ref.position_m[0], [0.0, 0.0, 1.2], atol=1e-12)
    np.testing.assert_allclose(ref.position_m[:, 0], 0.5 * dt * np.arange(501))
    np.testing.assert_allclose(ref.position_m[:, 2], 1.2)
    # y(x) = g(x) - g(0), with g(L) - g(-1 end) = sum c_i (P_i(1) - P_i(-1)).
    expected_end = sum(ci * (1 - (-1) ** i) for i, ci in enumerate(c))
    assert ref.position_m[-1, 1] == pytest.approx(expected_end)
    # Velocity and acceleration are the time derivatives of the samples.
    fd_velocity = np.gradient(ref.position_m[:, 1], dt)
    np.testing.assert_allclose(ref.velocity_m_s[5:-5, 1], fd_velocity[5:-5], atol=1e-3)
    fd_accel = np.gradient(ref.velocity_m_s[:, 1], dt)
    np.testing.assert_allclose(ref.acceleration_m_s2[5:-5, 1], fd_accel[5:-5], atol=1e-3)


def test_reference_is_clamped_after_the_end():
    ref = reference_trajectory(
        one_hot(3), speed_m_s=0.5, duration_s=2.0, height_m=1.0, dt_s=0.02, n_samples=150
    )
    np.testing.assert_array_equal(ref.position_m[100], ref.position_m[149])


@pytest.mark.parametrize(
    "task, match",
    [
        ([1.0, 0.0], "7 Legendre coefficients"),
        ([0.0] * 6 + [np.nan], "finite"),
        ([[0.0] * 7], "shape"),
        ([0.0] * 6 + [1e39], r"finite with \|c_i\| <= 1000"),  # float32 overflow
        ([-1000.001] + [0.0] * 6, r"\|c_i\| <= 1000"),
        (["x"] * 7, "7 Legendre coefficients"),
        (None, "7 Legendre coefficients"),
    ],
)
def test_bad_tasks_raise(task, match):
    with pytest.raises(ValueError, match=match):
        validate_task(task)


def test_largest_accepted_coefficients_give_a_float32_reference():
    c = validate_task([MAX_ABS_COEFF, -MAX_ABS_COEFF] * 3 + [MAX_ABS_COEFF])
    ref = reference_trajectory(
        c, speed_m_s=0.5, duration_s=0.02, height_m=1.0, dt_s=0.02, n_samples=50
    )
    for part in (ref.position_m, ref.velocity_m_s, ref.acceleration_m_s2):
        assert np.all(np.isfinite(part.astype(np.float32)))


def test_unknown_task_set_raises():
    with pytest.raises(ValueError, match="accepted"):
        sample_task("easy", np.random.default_rng(0))
    with pytest.raises(ValueError, match="accepted"):
        evaluation_suite("hard")


def test_fit_legendre_recovers_a_task_from_its_waypoints():
    from multitask_quad.trajectories import fit_legendre

    c = np.array([0.0, 0.3, -0.4, 0.2, 0.1, -0.05, 0.02])
    ref = reference_trajectory(
        c, speed_m_s=0.5, duration_s=10.0, height_m=1.0, dt_s=0.1, n_samples=101
    )
    fitted = fit_legendre(ref.position_m[::5, 0], ref.position_m[::5, 1])
    np.testing.assert_allclose(fitted, c, atol=1e-9)
    with pytest.raises(ValueError, match=r"\[0, L\]"):
        fit_legendre([0.0, 9.0, 1.0, 2.0, 3.0, 4.0], [0.0] * 6)


def test_a_suite_seed_is_a_new_draw_of_the_mixes_that_keeps_the_one_hot_tasks():
    for task_set in TASK_SETS:
        np.testing.assert_array_equal(
            evaluation_suite(task_set, SUITE_SEED), evaluation_suite(task_set)
        )
    np.testing.assert_array_equal(evaluation_suite("source", 7), evaluation_suite("source"))
    new, old = evaluation_suite("ood", 7), evaluation_suite("ood")
    np.testing.assert_array_equal(new[:4], old[:4])  # P3..P6
    assert not np.allclose(new[4:], old[4:])
    assert not np.allclose(evaluation_suite("id", 7), evaluation_suite("id"))
    np.testing.assert_array_equal(evaluation_suite("id", 7), evaluation_suite("id", np.int64(7)))
    for bad in (-1, 1.5, True, "7"):
        with pytest.raises(ValueError, match="suite_seed must be"):
            evaluation_suite("id", bad)
