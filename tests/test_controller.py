"""The shipped cascaded controller: the sanity check of physics and success metric."""

import numpy as np
import pytest

from multitask_quad.config import QuadConfig
from multitask_quad.controller import CascadedController
from multitask_quad.env import ACTION_MODES, MultiTaskQuadEnv
from multitask_quad.rollout import evaluate_suite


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
