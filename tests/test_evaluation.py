"""sb3_repmt.harness.evaluation: suite evaluation, per-task scores, flat-observation models acting
on the env's Dict observations, and the critic's value of the first states, bad input included."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import FlattenObservation
from stable_baselines3 import SAC

from multitask_quad.env import MultiTaskQuadEnv
from multitask_quad.rollout import Episode
from multitask_quad.trajectories import evaluation_suite
from sb3_repmt.harness import evaluation
from sb3_repmt.harness.evaluation import (
    FlattenedObservationPolicy,
    as_dict_observation_policy,
    evaluate_quad_suites,
    flatten_observation,
    per_task_scores,
    value_estimates,
)

th.set_num_threads(1)

# 10 control steps per episode: evaluations of a whole suite take a fraction of a second.
SHORT: dict[str, Any] = {"episode_s": 0.2}
TINY: dict[str, Any] = dict(policy_kwargs=dict(net_arch=[8]), buffer_size=100, seed=0)
SUMMARY_KEYS = {
    "episodes",
    "mean_reward",
    "std_reward",
    "success_rate",
    "mean_rms_error",
    "mean_max_error",
    "crash_rate",
    "task_success",
    "task_reward",
}


@pytest.fixture(scope="module")
def dict_model() -> SAC:
    """An untrained SAC acting on the env's Dict observations."""
    return SAC("MultiInputPolicy", MultiTaskQuadEnv(**SHORT), device="cpu", **TINY)


@pytest.fixture(scope="module")
def flat_model() -> SAC:
    """An untrained SAC trained behind ``FlattenObservation`` (flat Box observations)."""
    return SAC("MlpPolicy", FlattenObservation(MultiTaskQuadEnv(**SHORT)), device="cpu", **TINY)


class ConstantPolicy:
    """Not an SB3 model: anything with ``predict`` is evaluated as it is."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = action
        self.calls = 0

    def predict(self, observation: Any, deterministic: bool = True) -> tuple[np.ndarray, None]:
        self.calls += 1
        return self.action, None


def _episode(reward: float, success: bool, steps: int = 2) -> Episode:
    return Episode(
        task=np.zeros(7),
        positions=np.zeros((steps + 1, 3)),
        reference=np.zeros((steps + 1, 3)),
        rewards=np.full(steps, reward),
        info={"is_success": success},
    )


def test_evaluate_summarises_each_task_set_from_its_episodes(dict_model: SAC) -> None:
    """Each task set's metrics are computed from its own episodes, which come task by task in
    the suite's order, ``episodes_per_task`` each."""
    metrics, episodes = evaluate_quad_suites(
        dict_model, ["source", "id"], episodes_per_task=2, env_kwargs=SHORT, return_episodes=True
    )
    assert list(metrics) == list(episodes) == ["source", "id"]
    for name, n_tasks in (("source", 3), ("id", 10)):
        m, eps = metrics[name], episodes[name]
        assert set(m) == SUMMARY_KEYS | {"records"}
        assert m["episodes"] == len(eps) == 2 * n_tasks
        # One record per episode, in order, from which the success is scored again.
        records = m["records"]
        assert records["suite"] == name and len(records["tasks"]) == n_tasks
        assert records["task_index"] == [i // 2 for i in range(2 * n_tasks)]
        assert records["success"] == [e.success for e in eps]
        assert records["reward"] == pytest.approx([e.episode_return for e in eps], rel=1e-5)
        tasks = np.repeat(evaluation_suite(name), 2, axis=0)
        np.testing.assert_array_equal(np.stack([e.task for e in eps]), tasks)
        assert all(len(e.rewards) <= 10 for e in eps)  # SHORT's 10 steps, or a crash before
        returns = [e.episode_return for e in eps]
        assert m["mean_reward"] == pytest.approx(np.mean(returns))
        assert m["std_reward"] == pytest.approx(np.std(returns))
        assert m["success_rate"] == pytest.approx(np.mean([e.success for e in eps]))
        assert len(m["task_success"]) == len(m["task_reward"]) == n_tasks
        pairs = np.reshape(returns, (n_tasks, 2)).mean(axis=1)
        np.testing.assert_allclose(m["task_reward"], pairs)
        assert np.mean(m["task_success"]) == pytest.approx(m["success_rate"])
        assert all(0.0 <= m[k] <= 1.0 for k in ("success_rate", "crash_rate"))


def test_evaluate_is_seeded_and_a_name_is_a_one_item_list(dict_model: SAC) -> None:
    """The same seed gives the same metrics (deterministic actions, seeded start noise);
    another seed other starts; a task set name is evaluated as the list of that name."""
    one = evaluate_quad_suites(dict_model, "source", seed=4, env_kwargs=SHORT)
    assert list(one) == ["source"]
    assert evaluate_quad_suites(dict_model, ["source"], seed=4, env_kwargs=SHORT) == one
    _, a = evaluate_quad_suites(
        dict_model, "source", seed=4, env_kwargs=SHORT, return_episodes=True
    )
    _, b = evaluate_quad_suites(
        dict_model, "source", seed=5, env_kwargs=SHORT, return_episodes=True
    )
    # Episode k is seeded seed + k: seed 5's first episode starts where seed 4's second did,
    # but on the first task, not the second.
    assert not np.array_equal(a["source"][0].positions[0], b["source"][0].positions[0])
    np.testing.assert_array_equal(a["source"][1].positions[0], b["source"][0].positions[0])


def test_env_kwargs_configure_the_env_but_not_the_suite(dict_model: SAC) -> None:
    """``task_set`` and ``tasks`` in ``env_kwargs`` cannot replace the evaluated suite, the
    caller's dict is left as it was, and the other keys reach the env (episode length)."""
    kwargs = {**SHORT, "task_set": "ood", "tasks": [np.ones(7)]}
    _, episodes = evaluate_quad_suites(
        dict_model, "source", env_kwargs=kwargs, return_episodes=True
    )
    np.testing.assert_array_equal([e.task for e in episodes["source"]], evaluation_suite("source"))
    assert set(kwargs) == {"episode_s", "task_set", "tasks"}
    longer = evaluate_quad_suites(
        dict_model, "source", env_kwargs={"episode_s": 0.3}, return_episodes=True
    )
    assert max(len(e.rewards) for e in longer[1]["source"]) > 10


def test_any_object_with_predict_is_evaluated_unwrapped() -> None:
    """A non-SB3 policy is used as it is, one ``predict`` per env step."""
    policy = ConstantPolicy(np.zeros(4, np.float32))
    assert as_dict_observation_policy(policy) is policy
    metrics, episodes = evaluate_quad_suites(
        policy, "source", env_kwargs=SHORT, return_episodes=True
    )
    assert policy.calls == sum(len(e.rewards) for e in episodes["source"])
    assert metrics["source"]["episodes"] == 3


def test_the_paper_scoring_scores_survival_on_p3_to_p5_from_its_own_rollouts() -> None:
    """Hovering: every episode of the benchmark's scoring ends as a crash 1 m behind the
    reference; the paper's scoring flies P3-P5 to the end (no position-error termination) and
    counts each as a success (it survived in the altitude band), from the records."""
    hover = ConstantPolicy(np.zeros(4, np.float32))
    kwargs = {"episode_s": 3.0}
    ours = evaluate_quad_suites(hover, "ood", env_kwargs=kwargs)["ood"]
    paper = evaluate_quad_suites(hover, "ood", env_kwargs=kwargs, scoring="paper")["ood"]
    assert ours["success_rate"] == 0.0 and ours["crash_rate"] == 1.0 and ours["episodes"] == 10
    assert paper["episodes"] == 3 and paper["task_success"] == [1.0, 1.0, 1.0]
    assert paper["success_rate"] == 1.0 and paper["crash_rate"] == 0.0
    assert paper["records"]["length"] == [150] * 3 and paper["records"]["success"] == [False] * 3
    np.testing.assert_array_equal(paper["records"]["tasks"], np.eye(7)[3:6])
    with pytest.raises(ValueError, match="unknown scoring 'ours'"):
        evaluate_quad_suites(hover, "ood", scoring="ours")


def test_tasks_flown_apart_merge_into_one_suite() -> None:
    """Each task's metrics (one model per task) merge into the suite's: lists joined in
    order, the summary over every episode."""
    from sb3_repmt.harness.evaluation import evaluate_tasks, merge_suite_metrics

    hover = ConstantPolicy(np.zeros(4, np.float32))
    tasks = evaluation_suite("ood")[:3]
    whole, _ = evaluate_tasks(hover, tasks, "ood", episodes_per_task=2, env_kwargs=SHORT)
    # Task k flown alone from the seed its episodes had in the suite: the same episodes.
    parts = [
        evaluate_tasks(hover, tasks[[k]], "ood", episodes_per_task=2, seed=2 * k, env_kwargs=SHORT)[
            0
        ]
        for k in range(3)
    ]
    merged = merge_suite_metrics(parts)
    assert merged["records"] == whole["records"]
    for key in ("task_success", "task_reward"):
        assert merged[key] == whole[key]
    for key in ("episodes", "success_rate", "crash_rate", "mean_reward", "std_reward"):
        assert merged[key] == pytest.approx(whole[key], rel=1e-5), key  # from the records
    assert merged["records"]["task_index"] == whole["records"]["task_index"] == [0, 0, 1, 1, 2, 2]
    assert merged["records"]["tasks"] == whole["records"]["tasks"]
    with pytest.raises(ValueError, match="at least one"):
        merge_suite_metrics([])
    # ... and a suite's metrics restricted to some of its tasks are those of these tasks alone.
    from sb3_repmt.harness.evaluation import suite_subset

    assert suite_subset(whole, [1, 2])["records"] == merge_suite_metrics(parts[1:])["records"]
    assert suite_subset(whole, [0, 1, 2])["task_success"] == whole["task_success"]


def test_per_task_scores_group_the_episodes_task_by_task() -> None:
    """Consecutive groups of ``episodes_per_task`` episodes are one task's: their success rate
    and mean return, in order."""
    episodes = [_episode(1.0, True), _episode(3.0, False), _episode(0.5, True), _episode(0.0, True)]
    scores = per_task_scores(episodes, 2)
    assert scores == {"task_success": [0.5, 1.0], "task_reward": [4.0, 0.5]}
    assert per_task_scores(episodes, 1)["task_reward"] == [2.0, 6.0, 1.0, 0.0]


def test_bad_task_sets_and_episode_counts_are_refused_before_any_rollout() -> None:
    """An empty list, an unknown name (even after a good one) or a count of episodes that is
    not a positive integer raises ValueError naming the problem, with no episode run."""
    policy = ConstantPolicy(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match=r"at least one task set; accepted: \['source'"):
        evaluate_quad_suites(policy, [])
    with pytest.raises(ValueError, match=r"unknown task_set 'train'; accepted"):
        evaluate_quad_suites(policy, ["source", "train"])
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match=r"episodes_per_task must be an integer >= 1"):
            evaluate_quad_suites(policy, "source", episodes_per_task=bad)
    assert policy.calls == 0


def test_flatten_observation_follows_the_sorted_key_order() -> None:
    """Parts are concatenated in the Dict space's (sorted) key order, whatever the dict's own
    order, as float32; a batch flattens row by row."""
    obs = {"task": np.array([7.0, 8.0]), "state": np.array([[1.0, 2.0]]), "reference": np.ones(1)}
    flat = flatten_observation(obs)
    assert flat.dtype == np.float32
    np.testing.assert_array_equal(flat, [1.0, 1.0, 2.0, 7.0, 8.0])
    batch = {k: np.stack([v, 2 * v]) for k, v in obs.items()}
    flat_batch = flatten_observation(batch, batched=True)
    assert flat_batch.dtype == np.float32 and flat_batch.shape == (2, 5)
    np.testing.assert_array_equal(flat_batch, [flat, 2 * flat])


def test_flat_models_act_on_dict_observations_single_or_batched(
    dict_model: SAC, flat_model: SAC
) -> None:
    """A Box-observation model is wrapped and acts on Dict observations as on their flattened
    form: one observation gives one action, a batch of n (one included) n actions; a flat
    observation passes through. Dict-observation models are not wrapped."""
    assert as_dict_observation_policy(dict_model) is dict_model
    policy = as_dict_observation_policy(flat_model)
    assert isinstance(policy, FlattenedObservationPolicy) and policy.model is flat_model
    env = MultiTaskQuadEnv(**SHORT)
    obs, _ = env.reset(seed=1)
    second, *_ = env.step(env.action_space.sample())
    env.close()
    flat = flatten_observation(obs)
    expected = flat_model.predict(flat, deterministic=True)[0]
    assert expected.shape == (4,)
    np.testing.assert_array_equal(policy.predict(obs)[0], expected)
    np.testing.assert_array_equal(policy.predict(flat)[0], expected)
    for n in (1, 2):
        batch = {k: np.stack([obs[k], second[k]][:n]) for k in obs}
        actions = policy.predict(batch)[0]
        assert actions.shape == (n, 4)
        np.testing.assert_allclose(actions[0], expected, atol=1e-6)  # batched matmul


def test_value_estimates_of_a_flat_model_on_dict_and_flat_episodes(flat_model: SAC) -> None:
    """For a model on flat observations, ``q_s0`` is the twin-critic minimum at the
    deterministic action of the flattened first observations, the same whether the episodes
    kept Dict or flat observations; ``mc_return_s0`` is the mean discounted return."""
    _, episodes = evaluate_quad_suites(flat_model, "source", env_kwargs=SHORT, return_episodes=True)
    eps = episodes["source"]
    flat = np.stack([flatten_observation(e.first_observation) for e in eps])
    obs = th.as_tensor(flat)
    with th.no_grad():
        q = th.cat(flat_model.critic(obs, flat_model.actor(obs, deterministic=True)), dim=1)
    values = value_estimates(flat_model, eps)
    assert set(values) == {"q_s0", "mc_return_s0"}
    assert values["q_s0"] == pytest.approx(q.min(dim=1).values.mean().item(), rel=1e-5)
    gamma = flat_model.gamma
    returns = [np.sum(e.rewards * gamma ** np.arange(len(e.rewards))) for e in eps]
    assert values["mc_return_s0"] == pytest.approx(np.mean(returns))
    for e, row in zip(eps, flat, strict=True):
        e.first_observation = row
    assert value_estimates(flat_model, eps) == pytest.approx(values)


def test_value_estimates_of_tqc_is_the_mean_of_every_quantile() -> None:
    """TQC's critic gives quantiles: ``q_s0`` is their mean over critics and quantiles."""
    from sb3_contrib import TQC

    model = TQC("MultiInputPolicy", MultiTaskQuadEnv(**SHORT), device="cpu", **TINY)
    _, episodes = evaluate_quad_suites(model, "source", env_kwargs=SHORT, return_episodes=True)
    first = episodes["source"][0]
    obs, _ = model.policy.obs_to_tensor(first.first_observation)
    with th.no_grad():
        quantiles = model.critic(obs, model.actor(obs, deterministic=True))
    assert quantiles.ndim == 3
    q_s0 = value_estimates(model, [first])["q_s0"]
    assert q_s0 == pytest.approx(quantiles.mean().item(), rel=1e-5)


def test_value_estimates_need_first_observations(dict_model: SAC) -> None:
    """No episodes, or an episode without its first observation, raise ValueError naming it."""
    with pytest.raises(ValueError, match="kept their first observation"):
        value_estimates(dict_model, [])
    with pytest.raises(ValueError, match="kept their first observation"):
        value_estimates(dict_model, [_episode(1.0, True)])


def test_every_name_of_all_exists_and_model_loading_is_the_registrys() -> None:
    """Every name of ``__all__`` exists; model loading (``load_model``, ``detect_algorithm``,
    ``algorithm_classes``) is the registry's, :mod:`sb3_repmt.algorithms`, and no longer passes
    through here (1.0's ``sb3_repmt.evaluation`` still gives it, with a warning: test_moved.py)."""
    assert all(hasattr(evaluation, name) for name in evaluation.__all__)
    assert "evaluate_quad_suites" in evaluation.__all__
    for name in ("load_model", "detect_algorithm", "algorithm_classes", "evaluate"):
        assert not hasattr(evaluation, name)
