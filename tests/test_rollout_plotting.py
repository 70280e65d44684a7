"""Rollouts, suite metrics and the path plot."""

import numpy as np

from multitask_quad.controller import CascadedController
from multitask_quad.env import MultiTaskQuadEnv
from multitask_quad.plotting import plot_episodes
from multitask_quad.rollout import evaluate_suite, run_episode
from multitask_quad.trajectories import one_hot


class Falling:
    def predict(self, observation, deterministic=True):
        return np.array([-1.0, 0.0, 0.0, 0.0], np.float32), None


def test_run_episode_records_path_and_reference():
    env = MultiTaskQuadEnv(episode_s=1.0)
    episode = run_episode(env, CascadedController.for_env(env), task=one_hot(0), seed=0)
    assert episode.positions.shape == episode.reference.shape == (51, 3)
    assert episode.success and len(episode.rewards) == 50
    np.testing.assert_array_equal(episode.task, one_hot(0))
    crashed = run_episode(env, Falling(), task=one_hot(0), seed=0)
    assert not crashed.success and crashed.info["crashed"]
    assert crashed.episode_return < episode.episode_return
    # The first observation is kept (for critic value estimates) and the discounted return is
    # sum_t gamma^t r_t.
    assert set(episode.first_observation) == {"state", "task", "reference"}
    gammas = 0.9 ** np.arange(50)
    assert episode.discounted_return(0.9) == np.float64(np.sum(episode.rewards * gammas))
    assert episode.discounted_return(1.0) == episode.episode_return
    env.close()


def test_evaluate_suite_metrics():
    metrics, episodes = evaluate_suite(Falling(), "source", episodes_per_task=2, episode_s=1.0)
    assert len(episodes) == 6 and metrics["episodes"] == 6
    assert metrics["success_rate"] == 0.0 and metrics["crash_rate"] == 1.0
    assert [e.task.argmax() for e in episodes] == [0, 0, 1, 1, 2, 2]


def test_plot_episodes_writes_a_file(tmp_path):
    env = MultiTaskQuadEnv(episode_s=1.0)
    episodes = [run_episode(env, CascadedController.for_env(env), task=one_hot(d)) for d in (0, 3)]
    env.close()
    path = tmp_path / "paths.png"
    plot_episodes(episodes, path, title="test")
    assert path.stat().st_size > 10_000
