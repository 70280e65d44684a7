"""Physics invariants of the PyBullet quadrotor against hand-derived expectations."""

import gc

import numpy as np
import pybullet as pb
import pytest

from multitask_quad.config import GRAVITY_M_S2, QuadrotorParams
from multitask_quad.dynamics import QuadrotorSim

HZ = 100


@pytest.fixture
def sim():
    s = QuadrotorSim(QuadrotorParams(), HZ)
    yield s
    s.close()


def test_hover_thrust_holds_altitude(sim):
    sim.reset(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    for _ in range(HZ * 2):
        sim.step(sim.params.weight_n, np.zeros(3))
    state = sim.state()
    np.testing.assert_allclose(state.position, [0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(state.velocity, 0.0, atol=1e-6)


def test_zero_thrust_falls_at_g_without_damping(sim):
    sim.reset(np.array([0.0, 0.0, 10.0]), np.zeros(3))
    steps = HZ  # one second
    for _ in range(steps):
        sim.step(0.0, np.zeros(3))
    state = sim.state()
    t = steps / HZ
    assert state.velocity[2] == pytest.approx(-GRAVITY_M_S2 * t, rel=1e-6)
    # Semi-implicit Euler: z is within g t dt of the exact parabola.
    assert state.position[2] == pytest.approx(
        10.0 - 0.5 * GRAVITY_M_S2 * t**2, abs=GRAVITY_M_S2 * t / HZ
    )


def test_horizontal_velocity_is_not_damped(sim):
    sim.reset(np.array([0.0, 0.0, 1.0]), np.array([1.0, -0.5, 0.0]))
    for _ in range(HZ):
        sim.step(sim.params.weight_n, np.zeros(3))
    np.testing.assert_allclose(sim.state().velocity, [1.0, -0.5, 0.0], atol=1e-6)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_pure_torque_gives_torque_over_inertia(sim, axis):
    # A rotated body: the torque is in the body frame and so is the measured rate.
    q = np.array([np.sin(0.3), 0.0, 0.0, np.cos(0.3)])  # 0.6 rad about x
    sim.reset(np.array([0.0, 0.0, 1.0]), np.zeros(3), quaternion=q)
    torque = np.zeros(3)
    torque[axis] = 2e-4
    steps = 5
    for _ in range(steps):
        sim.step(0.0, torque)
    expected = np.zeros(3)
    expected[axis] = torque[axis] / sim.params.inertia_kg_m2[axis] * steps / HZ
    np.testing.assert_allclose(sim.state().body_rates, expected, rtol=1e-3, atol=1e-6)


def test_thrust_acts_along_body_z(sim):
    q = np.array([0.0, np.sin(np.pi / 8), 0.0, np.cos(np.pi / 8)])  # 45 deg pitch about y
    sim.reset(np.array([0.0, 0.0, 1.0]), np.zeros(3), quaternion=q)
    thrust = 0.5
    sim.step(thrust, np.zeros(3))
    accel = sim.state().velocity * HZ
    expected = thrust / sim.params.mass_kg * np.array([np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)])
    expected[2] -= GRAVITY_M_S2
    np.testing.assert_allclose(accel, expected, rtol=1e-4)


def test_separate_sims_do_not_interfere():
    a, b = QuadrotorSim(QuadrotorParams(), HZ), QuadrotorSim(QuadrotorParams(), HZ)
    try:
        assert a.client != b.client
        a.reset(np.array([0.0, 0.0, 1.0]), np.zeros(3))
        b.reset(np.array([5.0, 0.0, 1.0]), np.zeros(3))
        for _ in range(10):
            a.step(0.0, np.zeros(3))
        np.testing.assert_allclose(b.state().position, [5.0, 0.0, 1.0])
        assert a.state().position[2] < 1.0
    finally:
        a.close()
        b.close()


def test_close_is_idempotent_and_a_dropped_sim_releases_its_client():
    sim = QuadrotorSim(QuadrotorParams(), HZ)
    cid = sim.client
    sim.close()
    sim.close()
    assert sim.client == -1 and not pb.isConnected(physicsClientId=cid)
    sim = QuadrotorSim(QuadrotorParams(), HZ)
    cid = sim.client
    assert pb.isConnected(physicsClientId=cid)
    del sim
    gc.collect()
    assert not pb.isConnected(physicsClientId=cid)


def _fly(s, steps, seed):
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(steps):
        s.step(float(rng.uniform(4.0, 6.0)), rng.uniform(-0.01, 0.01, 3))
        states.append(s.state().as_vector())
    return np.array(states)


def test_save_and_restore_state_continue_bit_for_bit(sim):
    sim.reset(np.array([0.1, -0.2, 1.0]), np.array([0.3, 0.0, -0.1]))
    _fly(sim, 37, seed=0)
    data = sim.save_state()
    expected = _fly(sim, 50, seed=1)
    other = QuadrotorSim(QuadrotorParams(), HZ)
    try:
        other.reset(np.zeros(3), np.zeros(3))
        _fly(other, 5, seed=2)  # somewhere else entirely
        other.restore_state(data)
        np.testing.assert_array_equal(_fly(other, 50, seed=1), expected)
    finally:
        other.close()
    with pytest.raises(ValueError, match="bytes that save_state returned"):
        sim.restore_state(b"")
