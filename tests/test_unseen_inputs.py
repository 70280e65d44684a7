"""sb3_repmt.common.unseen_inputs: never-trained input weights, found and zeroed."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from toy_envs import PointMassTasks

from sb3_repmt import RepMTSAC
from sb3_repmt.common.unseen_inputs import input_columns, unseen_dims, zero_unseen_inputs

# Pretraining goals on the x axis: the task's second coordinate is 0 in every observation.
ON_AXIS = [(0.5, 0.0), (-0.5, 0.0)]


def make(algo):
    kwargs = dict(batch_size=32, learning_starts=50, seed=0)
    if algo is SAC:
        return SAC(
            "MultiInputPolicy",
            PointMassTasks(goals=ON_AXIS),
            **kwargs,
            policy_kwargs={"net_arch": [32, 32]},
        )
    return RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(goals=ON_AXIS),
        **kwargs,
        policy_kwargs={"net_arch": [32, 32], "feature_dim": 16},
    )


def outputs(model, observation):
    obs, _ = model.policy.obs_to_tensor(observation)
    with th.no_grad():
        action = model.actor(obs, deterministic=True)
        q = th.cat(model.critic(obs, action), dim=1)
        q_target = th.cat(model.critic_target(obs, action), dim=1)
    return action, q, q_target


def observation(goal_y):
    return {
        "state": np.array([[0.3, -0.2, 0.1, 0.0]], np.float32),
        "task": np.array([[0.5, goal_y]], np.float32),
        "reference": np.array([[0.2, goal_y]], np.float32),
    }


@pytest.mark.parametrize("algo", [SAC, RepMTSAC])
def test_weights_of_an_input_that_was_always_zero_never_train(algo):
    """The premise: the column of the unseen task input keeps its initial value bit for bit,
    while the seen one trains."""
    model = make(algo)
    columns = input_columns(model, {"task": [0, 1]})
    layers = dict(model.policy.named_modules())
    before = {name: layers[name].weight.detach().clone() for name in columns}
    model.learn(300)
    for name, found in columns.items():
        weight = layers[name].weight.detach()
        seen, unseen = found[("task", 0)], found[("task", 1)]
        if name.startswith("critic_target"):  # Polyak averaging of equal values: rounding only
            assert th.allclose(weight[:, unseen], before[name][:, unseen], rtol=1e-5, atol=0)
        else:
            assert th.equal(weight[:, unseen], before[name][:, unseen]), name
        assert not th.allclose(weight[:, seen], before[name][:, seen], rtol=1e-3), name


@pytest.mark.parametrize("algo", [SAC, RepMTSAC])
def test_zeroing_keeps_the_model_on_seen_inputs_and_ignores_the_unseen_one(algo):
    model = make(algo)
    model.learn(200)
    on_axis, off_axis = outputs(model, observation(0.0)), outputs(model, observation(0.7))
    assert not th.equal(on_axis[0], off_axis[0])  # the random weights act on the new task
    report = zero_unseen_inputs(model, model.replay_buffer)
    assert report["unseen"] == {"task": [1]}
    # The actor's first layer, both critics' and both target critics' layers that read the task.
    networks = {name.split(".")[0] for name in report["zeroed"]}
    assert networks == {"actor", "critic", "critic_target"}
    assert all(n == 1 for n in report["zeroed"].values())
    after_on, after_off = outputs(model, observation(0.0)), outputs(model, observation(0.7))
    for a, b in zip(on_axis, after_on, strict=True):
        assert th.equal(a, b)  # exactly the same function where the input was seen (0)
    # Off the axis only the reference differs now (the task's y no longer enters).
    moved_reference = observation(0.0)
    moved_reference["reference"][0, 1] = 0.7
    for a, b in zip(outputs(model, moved_reference), after_off, strict=True):
        assert th.allclose(a, b, atol=1e-6)


def test_the_repmt_heads_and_the_actor_are_the_layers_that_read_the_task():
    model = make(RepMTSAC)
    columns = input_columns(model, {"task": [1]})
    assert sorted(columns) == [
        "actor.latent_pi.0",
        "critic.w_heads.0.net.0",
        "critic.w_heads.1.net.0",
        "critic_target.w_heads.0.net.0",
        "critic_target.w_heads.1.net.0",
    ]
    # the heads read the task alone: (task_x, task_y) are their columns 0 and 1
    assert columns["critic.w_heads.0.net.0"] == {("task", 1): 1}


def test_an_actor_that_does_not_read_the_task_has_no_task_columns():
    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(goals=ON_AXIS),
        policy_kwargs={
            "net_arch": [32, 32],
            "feature_dim": 16,
            "actor_keys": ("state", "reference"),
        },
    )
    assert sorted(input_columns(model, {"task": [1]})) == [
        "critic.w_heads.0.net.0",
        "critic.w_heads.1.net.0",
        "critic_target.w_heads.0.net.0",
        "critic_target.w_heads.1.net.0",
    ]


def test_unseen_dims_of_arrays_and_tolerance():
    seen = {"task": [[1.0, 0.0, 1e-9], [0.0, 0.0, -1e-9]], "reference": np.ones((2, 3))}
    assert {k: v.tolist() for k, v in unseen_dims(seen).items()} == {
        "task": [1],
        "reference": [],
    }
    assert unseen_dims(seen, atol=1e-6)["task"].tolist() == [1, 2]


def test_bad_input_is_a_clear_error():
    model = make(RepMTSAC)
    with pytest.raises(ValueError, match="replay buffer is empty"):
        zero_unseen_inputs(model, model.replay_buffer)
    with pytest.raises(ValueError, match="unknown observation key 'goal'"):
        zero_unseen_inputs(model, {"goal": [[0.0]]})
    with pytest.raises(ValueError, match="holds no observations"):
        zero_unseen_inputs(model, {"task": np.zeros((0, 2))})
    with pytest.raises(ValueError, match="must map observation keys"):
        zero_unseen_inputs(model, [[0.0, 0.0]])
    flat = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10)
    with pytest.raises(ValueError, match="needs a model with Dict observations"):
        zero_unseen_inputs(flat, {"obs": [[0.0, 0.0, 0.0]]})
