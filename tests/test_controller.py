"""The shipped controllers: the cascaded one (the sanity check of physics and success metric)
and the planning one (full knowledge: it flies every suite task)."""

import numpy as np
import pytest

from multitask_quad.config import QuadConfig
from multitask_quad.controller import (
    CascadedController,
    PlanningController,
    PlanningGains,
    jerk_integration,
)
from multitask_quad.env import ACTION_MODES, MultiTaskQuadEnv
from multitask_quad.rollout import evaluate_suite, run_episode
from multitask_quad.trajectories import config_reference, evaluation_suite


@pytest.mark.parametrize("action_mode", ACTION_MODES)
@pytest.mark.parametrize("task_set", ["source", "id"])
def test_controller_succeeds_on_every_source_and_id_task(action_mode, task_set):
    env = MultiTaskQuadEnv(action_mode=action_mode)
    metrics, episodes = evaluate_suite(CascadedController.for_env(env), task_set, env=env)
    env.close()
    assert metrics["success_rate"] == 1.0, [e.info["rms_error"] for e in episodes]
    assert all(e.info["rms_error"] < 0.06 for e in episodes)


def test_controller_batched_predict_matches_single():
    env = MultiTaskQuadEnv(task_set="id")
    controller = CascadedController.for_env(env)
    obs = [env.reset(seed=i)[0] for i in range(3)]
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    actions, _ = controller.predict(batch)
    np.testing.assert_allclose(actions, np.stack([controller.act(o) for o in obs]), rtol=1e-6)
    env.close()


def test_controller_reads_observations_through_the_env_layout():
    env = MultiTaskQuadEnv(window=3, window_spacing_steps=2)
    controller = CascadedController.for_env(env)
    assert controller.layout == env.observation_layout
    obs, _ = env.reset(seed=0)
    assert controller.act(obs).shape == (4,)
    with pytest.raises(ValueError, match="window=10"):
        CascadedController(QuadConfig()).act(obs)  # built for another window
    env.close()


# ----------------------------------------------------------------- the planning controller


def test_jerk_integration_matches_a_step_by_step_triple_integrator():
    dt, n = 0.02, 7
    rng = np.random.default_rng(0)
    jerks = rng.normal(size=n)
    positions, velocities, accelerations = jerk_integration(n, dt)
    p = v = a = 0.0
    expected = []
    for j in jerks:  # exact over a step of constant jerk
        p, v, a = p + v * dt + a * dt**2 / 2 + j * dt**3 / 6, v + a * dt + j * dt**2 / 2, a + j * dt
        expected.append((p, v, a))
    got = np.stack([positions @ jerks, velocities @ jerks, accelerations @ jerks], axis=1)
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-12, atol=1e-15)


def test_planning_controller_reads_the_step_from_the_observation():
    env = MultiTaskQuadEnv(task_set="ood")
    controller = PlanningController.for_env(env)
    obs, _ = env.reset(seed=3)
    for step in range(60):
        assert controller.step_of(obs) == step == env.unwrapped._step
        obs, *_ = env.step(controller.predict(obs)[0])
    env.close()


def test_planning_controller_plan_respects_its_limits_and_starts_at_the_state():
    env = MultiTaskQuadEnv()
    controller = PlanningController.for_env(env)
    gains = controller.gains
    p6 = evaluation_suite("ood")[3]
    plan = controller.plan(p6, 0, np.array([0.01, -0.01, 0.0]), np.zeros(3))
    np.testing.assert_allclose(plan.position_m[0], [0.01, -0.01, 0.0])
    assert plan.position_m.shape == (env.unwrapped.config.episode_steps + 1, 3)
    assert np.linalg.norm(plan.acceleration_m_s2[:, :2], axis=1).max() <= gains.accel_limit
    assert np.abs(plan.jerk_m_s3[:, :2]).max() <= gains.jerk_limit
    # The plan catches the reference up: after 1 s it is within 1 cm of it.
    reference = env.unwrapped.config
    reference_p = config_reference(p6, reference, 600).position_m[50:501] - [0, 0, 1.0]
    assert np.abs(plan.position_m[50:] - reference_p).max() < 0.01
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("action_mode", ACTION_MODES)
def test_planning_controller_flies_p6_that_the_cascaded_one_misses(action_mode):
    env = MultiTaskQuadEnv(action_mode=action_mode)
    p6 = evaluation_suite("ood")[3:4]
    planning = evaluate_suite(PlanningController.for_env(env), "ood", env=env)
    cascaded_episode = run_episode(env, CascadedController.for_env(env), task=p6[0], seed=3)
    env.close()
    _, episodes = planning
    rms = [e.info["rms_error"] for e in episodes]
    assert all(e.success for e in episodes), rms  # every OOD task, P5 and P6 included
    assert rms[3] < 0.14 and cascaded_episode.info["rms_error"] > 0.15


def test_planning_controller_keeps_one_plan_per_env_of_a_batch():
    envs = [MultiTaskQuadEnv(task_set="ood") for _ in range(2)]
    batched, single = PlanningController.for_env(envs[0]), PlanningController.for_env(envs[0])
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]
    for _ in range(5):
        batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        actions, _ = batched.predict(batch)
        np.testing.assert_array_equal(actions[1], single.predict(obs[1])[0])
        obs = [env.step(a)[0] for env, a in zip(envs, actions, strict=True)]
    assert set(batched._plans) == {0, 1}
    for env in envs:
        env.close()


def test_planning_gains_out_of_range_fail_at_construction():
    with pytest.raises(ValueError, match="smoothing must be a non-empty"):
        PlanningController(gains=PlanningGains(smoothing=()))
    with pytest.raises(ValueError, match="accel_limit > 0"):
        PlanningController(gains=PlanningGains(accel_limit=0.0))
