"""sb3_repmt.wrappers: envs in the layout RepMT-SAC needs (a Dict with a task key), their
errors, and a transfer on the toy family through them (pretrain, freeze, fine-tune)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FilterObservation, FlattenObservation
from stable_baselines3.common.env_checker import check_env
from toy_envs import PointMassTasks

from sb3_repmt import RepMTSAC, fine_tune
from sb3_repmt.wrappers import (
    STATE_KEY,
    TASK_KEY,
    FlatToMultiTask,
    GoalConditionedToMultiTask,
    TaskDescriptorWrapper,
)

TINY: dict[str, Any] = dict(net_arch=[16], feature_dim=8)


def box(n: int, low: float = -np.inf, high: float = np.inf) -> spaces.Box:
    return spaces.Box(low, high, (n,), np.float32)


class ReachGoal(gym.Env):
    """A tiny goal-conditioned env (panda-gym's layout): a 2-D point pushed to a goal.

    :param move_goal_at: the step at which the desired goal jumps (None: never), to test the
        check that the task stays fixed for an episode
    """

    def __init__(self, move_goal_at: int | None = None):
        self.observation_space = spaces.Dict(
            {"observation": box(4), "achieved_goal": box(2), "desired_goal": box(2, -1.0, 1.0)}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.move_goal_at = move_goal_at

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": np.concatenate([self.p, self.v]).astype(np.float32),
            "achieved_goal": self.p.copy(),
            "desired_goal": self.goal.copy(),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.p = np.zeros(2, np.float32)
        self.v = np.zeros(2, np.float32)
        self.goal = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        self.t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray):
        self.v = (0.9 * self.v + 0.1 * np.clip(action, -1, 1)).astype(np.float32)
        self.p = (self.p + 0.1 * self.v).astype(np.float32)
        self.t += 1
        if self.t == self.move_goal_at:
            self.goal = self.goal + np.float32(0.5)
        reward = -float(np.linalg.norm(self.p - self.goal))
        return self._obs(), reward, False, self.t >= 20, {}


def flat_toy(goals=None, **kwargs: Any) -> gym.Env:
    """The toy as one vector (FlattenObservation sorts the keys: reference 0-1, state 2-5,
    task 6-7), a Meta-World-like layout with the task at known indices."""
    return FlattenObservation(PointMassTasks(goals=goals, **kwargs))


def task_free_toy(goals=None) -> gym.Env:
    """The toy without its task key (the goal is only in the env, as in many envs)."""
    return FilterObservation(PointMassTasks(goals=goals), ["state", "reference"])


def goal_of(env: gym.Env, info: dict) -> np.ndarray:
    return env.unwrapped._goal


def rollout(env: gym.Env, steps: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    env.action_space.seed(seed)
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        observations.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return observations


# ----------------------------------------------------------------------------------------------
# GoalConditionedToMultiTask
# ----------------------------------------------------------------------------------------------


def test_goal_conditioned_env_the_desired_goal_is_the_task():
    env = GoalConditionedToMultiTask(ReachGoal())
    check_env(env)
    assert set(env.observation_space.spaces) == {STATE_KEY, TASK_KEY}
    assert env.observation_space[STATE_KEY].shape == (4 + 2,)  # observation, achieved goal
    assert env.observation_space[TASK_KEY] == box(2, -1.0, 1.0)  # the goal's bounds kept
    obs, _ = env.reset(seed=0)
    inner = env.unwrapped._obs()
    np.testing.assert_array_equal(obs[TASK_KEY], inner["desired_goal"])
    np.testing.assert_array_equal(
        obs[STATE_KEY], np.concatenate([inner["observation"], inner["achieved_goal"]])
    )
    assert env.policy_kwargs(net_arch=[8]) == {
        "state_keys": ("state",),
        "task_keys": ("task",),
        "net_arch": [8],
    }
    without = GoalConditionedToMultiTask(ReachGoal(), include_achieved_goal=False)
    assert without.observation_space[STATE_KEY].shape == (4,)
    np.testing.assert_array_equal(without.reset(seed=0)[0][STATE_KEY], inner["observation"])


def test_goal_conditioned_env_errors_are_one_line():
    with pytest.raises(ValueError, match=r"exactly the keys \['observation', 'achieved_goal'"):
        GoalConditionedToMultiTask(PointMassTasks())
    with pytest.raises(ValueError, match="exactly the keys"):
        GoalConditionedToMultiTask(flat_toy())
    env = ReachGoal()
    env.observation_space = spaces.Dict(
        {**env.observation_space, "desired_goal": spaces.Discrete(3)}
    )
    with pytest.raises(ValueError, match=r"part 'desired_goal' is Discrete\(3\); accepted: .*Box"):
        GoalConditionedToMultiTask(env)


def test_a_goal_that_moves_within_an_episode_is_an_error_naming_the_step():
    env = GoalConditionedToMultiTask(ReachGoal(move_goal_at=3))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    env.step(env.action_space.sample())
    with pytest.raises(ValueError, match=r"the task changed at step 3 of the episode") as error:
        env.step(env.action_space.sample())
    assert "must stay fixed for an episode" in str(error.value)
    assert "\n" not in str(error.value)
    # a new episode may have another task
    env = GoalConditionedToMultiTask(ReachGoal())
    tasks = {tuple(obs[TASK_KEY]) for obs in rollout(env, 60)}
    assert len(tasks) == 4  # 60 steps: three episodes of 20 and the reset of a fourth


# ----------------------------------------------------------------------------------------------
# FlatToMultiTask
# ----------------------------------------------------------------------------------------------


def test_flat_observation_is_split_at_the_task_indices():
    env = FlatToMultiTask(flat_toy(), task_indices=[6, 7])
    check_env(env)
    assert env.observation_space[STATE_KEY].shape == (6,)
    assert env.observation_space[TASK_KEY].shape == (2,)
    obs, _ = env.reset(seed=0)
    for _ in range(60):
        inner = env.unwrapped._obs()
        assert obs[STATE_KEY].dtype == obs[TASK_KEY].dtype == np.float32
        np.testing.assert_array_equal(obs[TASK_KEY], inner["task"])
        np.testing.assert_array_equal(
            obs[STATE_KEY], np.concatenate([inner["reference"], inner["state"]])
        )
        obs, _, _, truncated, _ = env.step(env.action_space.sample())
        if truncated:
            obs, _ = env.reset()
    # negative indices and slices name the same entries; the task keeps the order given
    for indices in ([-2, -1], slice(6, 8), range(6, 8)):
        same = FlatToMultiTask(flat_toy(), task_indices=indices)
        np.testing.assert_array_equal(same.task_indices, [6, 7])
    swapped = FlatToMultiTask(flat_toy(), task_indices=[7, 6])
    obs, _ = swapped.reset(seed=0)
    np.testing.assert_array_equal(obs[TASK_KEY], swapped.unwrapped._goal[::-1])
    assert env.policy_kwargs() == {"state_keys": ("state",), "task_keys": ("task",)}


@pytest.mark.parametrize(
    "indices",
    [[8], [-9], [6, 6], [], list(range(8)), [6.0], [True], "67", 6],
    ids=["too_large", "too_small", "repeated", "none", "all", "float", "bool", "str", "int"],
)
def test_wrong_task_indices_are_a_one_line_error(indices):
    with pytest.raises(
        ValueError, match=r"task_indices must be distinct integers in \[-8, 8\)"
    ) as e:
        FlatToMultiTask(flat_toy(), task_indices=indices)
    assert "\n" not in str(e.value)


def test_flat_to_multi_task_needs_a_flat_box():
    with pytest.raises(ValueError, match=r"needs a flat \(1-D\) gymnasium\.spaces\.Box"):
        FlatToMultiTask(PointMassTasks(), task_indices=[0])
    image = PointMassTasks()
    image.observation_space = spaces.Box(0, 1, (2, 4), np.float32)
    with pytest.raises(ValueError, match="FlattenObservation"):
        FlatToMultiTask(image, task_indices=[0])


class OneHotThatFlips(gym.Env):
    """A flat observation with a one-hot task id that flips at step 2 (not a fixed task)."""

    observation_space = box(4)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.array([0, 0, 0, 1], np.float32), {}

    def step(self, action):
        self.t += 1
        task = [1, 0] if self.t >= 2 else [0, 1]
        return np.array([0, self.t, *task], np.float32), 0.0, False, False, {}


def test_a_task_id_that_changes_within_an_episode_is_an_error():
    env = FlatToMultiTask(OneHotThatFlips(), task_indices=[2, 3])
    env.reset()
    env.step(np.zeros(1, np.float32))
    with pytest.raises(
        ValueError, match=r"changed at step 2 .* from \[0\.0, 1\.0\] to \[1\.0, 0\.0\]"
    ):
        env.step(np.zeros(1, np.float32))


# ----------------------------------------------------------------------------------------------
# TaskDescriptorWrapper
# ----------------------------------------------------------------------------------------------


def test_a_fixed_descriptor_on_a_box_observation():
    env = TaskDescriptorWrapper(FlattenObservation(task_free_toy()), [0.5, -0.5])
    check_env(env)
    assert env.observation_space[STATE_KEY].shape == (6,)
    assert env.observation_space[TASK_KEY] == box(2)
    assert env.policy_kwargs() == {"state_keys": ("state",), "task_keys": ("task",)}
    for obs in rollout(env, 60):
        np.testing.assert_array_equal(obs[TASK_KEY], [0.5, -0.5])
    bounded = TaskDescriptorWrapper(flat_toy(), [1.0], task_space=box(1, 0.0, 1.0))
    assert bounded.observation_space[TASK_KEY] == box(1, 0.0, 1.0)


def test_a_callable_descriptor_gives_each_episode_its_task_and_keeps_dict_parts():
    env = TaskDescriptorWrapper(task_free_toy(), goal_of, task_space=2)
    check_env(env)
    assert list(env.observation_space.spaces) == ["reference", "state", "task"]
    assert env.state_keys == ("reference", "state")
    assert env.policy_kwargs()["state_keys"] == ("reference", "state")
    goals = set()
    obs, _ = env.reset(seed=0)
    for _ in range(200):  # four episodes of 50 steps
        inner = env.unwrapped
        np.testing.assert_array_equal(obs[TASK_KEY], inner._goal)
        np.testing.assert_array_equal(obs["reference"], inner._goal - inner._p)
        goals.add(tuple(obs[TASK_KEY]))
        obs, _, _, truncated, _ = env.step(env.action_space.sample())
        if truncated:
            obs, _ = env.reset()
    assert len(goals) > 1  # the toy samples one of three goals per episode


def test_task_descriptor_errors_are_one_line():
    cases = [
        (lambda: TaskDescriptorWrapper(PointMassTasks(), [1.0]), r"already has a key 'task'"),
        (
            lambda: TaskDescriptorWrapper(task_free_toy(), goal_of),
            r"callable descriptor needs task_space",
        ),
        (
            lambda: TaskDescriptorWrapper(task_free_toy(), 1.0),
            r"non-empty vector of finite numbers",
        ),
        (lambda: TaskDescriptorWrapper(task_free_toy(), [np.nan]), r"finite numbers"),
        (lambda: TaskDescriptorWrapper(task_free_toy(), "ab"), r"finite numbers"),
        (
            lambda: TaskDescriptorWrapper(task_free_toy(), [1.0], task_space=0),
            r"task_space must be",
        ),
        (lambda: TaskDescriptorWrapper(task_free_toy(), [1.0, 2.0], task_space=3), r"shape \(2,\)"),
    ]
    for make, message in cases:
        with pytest.raises(ValueError, match=message) as error:
            make()
        assert "\n" not in str(error.value)
    discrete = PointMassTasks()
    discrete.observation_space = spaces.Discrete(4)
    with pytest.raises(ValueError, match=r"part \(the whole observation\) is Discrete\(4\)"):
        TaskDescriptorWrapper(discrete, [1.0])
    mixed = task_free_toy()
    mixed.observation_space = spaces.Dict({"state": box(4), "mode": spaces.Discrete(2)})
    with pytest.raises(ValueError, match=r"part 'mode' is Discrete\(2\); accepted"):
        TaskDescriptorWrapper(mixed, [1.0])
    wrong = TaskDescriptorWrapper(task_free_toy(), lambda env, info: [1.0, 2.0, 3.0], task_space=2)
    with pytest.raises(ValueError, match=r"value of the descriptor callable has shape \(3,\)"):
        wrong.reset(seed=0)


# ----------------------------------------------------------------------------------------------
# With RepMT-SAC: the keys to pass, the Box error, a transfer through the wrappers
# ----------------------------------------------------------------------------------------------


def test_a_box_env_fails_and_the_wrapper_it_names_makes_it_work():
    with pytest.raises(ValueError, match=r"FlatToMultiTask\(env, task_indices\)"):
        RepMTSAC(flat_toy(), policy_kwargs=TINY)
    env = FlatToMultiTask(flat_toy(), task_indices=[6, 7])
    model = RepMTSAC(env, policy_kwargs=env.policy_kwargs(**TINY), learning_starts=20, batch_size=8)
    assert model.critic.phi_input.keys == ("state",) and model.critic.task_input.output_dim == 2
    model.learn(40)
    assert model._n_updates > 0


@pytest.mark.parametrize(
    "make",
    [
        lambda: GoalConditionedToMultiTask(ReachGoal()),
        lambda: FlatToMultiTask(flat_toy(), task_indices=[6, 7]),
        lambda: TaskDescriptorWrapper(task_free_toy(), goal_of, task_space=2),
    ],
    ids=["goal_conditioned", "flat", "descriptor"],
)
def test_each_wrapper_s_policy_kwargs_build_a_model_whose_heads_see_only_the_task(make):
    env = make()
    model = RepMTSAC("RepMTPolicy", env, policy_kwargs=env.policy_kwargs(**TINY), seed=0)
    assert model.critic.task_input.keys == ("task",)
    assert "task" not in model.critic.phi_input.keys
    obs, _ = env.reset(seed=0)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    other = {**obs_tensor, "task": obs_tensor["task"] + 1.0}
    actions = th.zeros(1, 2)
    with th.no_grad():
        assert th.equal(model.critic.phi(obs_tensor, actions), model.critic.phi(other, actions))
        assert not th.equal(model.critic.w(obs_tensor)[0][0], model.critic.w(other)[0][0])


SOURCE = [(0.5, 0.5), (-0.5, 0.5), (0.0, -0.5)]
NEW = [(0.5, -0.5)]


def flat_tasks(goals) -> gym.Env:
    return FlatToMultiTask(flat_toy(goals=goals, max_steps=25), task_indices=[6, 7])


def test_transfer_through_a_wrapper_keeps_phi_and_adapts_the_heads(tmp_path):
    """Pretrain on three source goals through FlatToMultiTask, freeze phi and mu, fine-tune on
    a new goal: phi and mu stay bit for bit the pretrained ones while the heads and the actor
    move, and the fine-tuned model saves and loads with the wrapper's keys."""
    env = flat_tasks(SOURCE)
    model = RepMTSAC(
        "RepMTPolicy",
        env,
        policy_kwargs=env.policy_kwargs(net_arch=[32, 32], feature_dim=16),
        learning_starts=100,
        batch_size=64,
        learning_rate=1e-3,
        gamma=0.9,
        seed=0,
    )
    model.learn(400)
    pretrained_phi = [p.detach().clone() for p in model.critic.phi_net.parameters()]
    model.freeze_representation()
    phi = {k: v.clone() for k, v in model.critic.phi_net.state_dict().items()}
    mu = {k: v.clone() for k, v in model.mu.state_dict().items()}
    heads = [p.detach().clone() for p in model.critic.w_heads.parameters()]
    actor = [p.detach().clone() for p in model.actor.parameters()]
    updates = model._n_updates

    fine_tune(model, flat_tasks(NEW), total_timesteps=300, learning_starts=100)
    assert model._n_updates > updates and model.representation_frozen
    for key, value in model.critic.phi_net.state_dict().items():
        assert th.equal(value, phi[key]), key
    for key, value in model.mu.state_dict().items():
        assert th.equal(value, mu[key]), key
    assert all(
        th.equal(a, b)
        for a, b in zip(pretrained_phi, model.critic.phi_net.parameters(), strict=True)
    )
    assert any(
        not th.equal(a, b) for a, b in zip(heads, model.critic.w_heads.parameters(), strict=True)
    )
    assert any(not th.equal(a, b) for a, b in zip(actor, model.actor.parameters(), strict=True))

    model.save(tmp_path / "finetuned.zip")
    loaded = RepMTSAC.load(tmp_path / "finetuned.zip")
    assert loaded.policy.state_keys == ("state",) and loaded.policy.task_keys == ("task",)
    obs, _ = flat_tasks(NEW).reset(seed=1)
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
