"""sb3_repmt.common.buffers: n-step samples for Dict observations."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import (
    NStepReplayBuffer,
)
from stable_baselines3.common.logger import configure
from toy_envs import SMALL_REPMT, PointMassTasks

from sb3_repmt import RepMTSAC
from sb3_repmt.common.buffers import DictNStepReplayBuffer

GAMMA = 0.9
OBS = spaces.Dict({"a": spaces.Box(-10, 10, (2,)), "b": spaces.Box(-10, 10, (1,))})
FLAT = spaces.Box(-10, 10, (3,))
ACT = spaces.Box(-1, 1, (1,))


def fill(buffers, steps, n_envs, seed=0):
    """The same random transitions (with terminations and time-limit truncations) into a Dict
    buffer and a flat one."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        a, b = rng.normal(size=(n_envs, 2)), rng.normal(size=(n_envs, 1))
        na, nb = rng.normal(size=(n_envs, 2)), rng.normal(size=(n_envs, 1))
        action = rng.uniform(-1, 1, size=(n_envs, 1))
        reward = rng.normal(size=n_envs)
        done = rng.random(n_envs) < 0.15
        timeout = done & (rng.random(n_envs) < 0.4)
        infos = [{"TimeLimit.truncated": bool(x)} for x in timeout]
        dict_buffer, flat_buffer = buffers
        dict_buffer.add({"a": a, "b": b}, {"a": na, "b": nb}, action, reward, done, infos)
        flat_buffer.add(np.c_[a, b], np.c_[na, nb], action, reward, done, infos)


@pytest.mark.parametrize("steps", [7, 23])  # not full, and wrapped around (buffer of 10 per env)
@pytest.mark.parametrize("n_steps", [1, 3, 5])
def test_dict_n_step_samples_equal_sb3_n_step_samples_of_the_same_data(steps, n_steps):
    kwargs = {"device": "cpu", "n_envs": 2, "n_steps": n_steps, "gamma": GAMMA}
    dict_buffer = DictNStepReplayBuffer(20, OBS, ACT, **kwargs)
    flat_buffer = NStepReplayBuffer(20, FLAT, ACT, **kwargs)
    fill((dict_buffer, flat_buffer), steps, 2)
    upper = dict_buffer.buffer_size if dict_buffer.full else dict_buffer.pos
    inds = np.arange(upper)
    np.random.seed(1)
    ours = dict_buffer._get_samples(inds)
    np.random.seed(1)
    sb3 = flat_buffer._get_samples(inds)
    obs = np.c_[ours.observations["a"].numpy(), ours.observations["b"].numpy()]
    next_obs = np.c_[ours.next_observations["a"].numpy(), ours.next_observations["b"].numpy()]
    np.testing.assert_allclose(obs, sb3.observations.numpy())
    np.testing.assert_allclose(next_obs, sb3.next_observations.numpy())
    for field in ("actions", "rewards", "dones", "discounts"):
        np.testing.assert_allclose(
            getattr(ours, field).numpy(), getattr(sb3, field).numpy(), rtol=1e-6, err_msg=field
        )


def test_n_step_returns_by_hand():
    # One env: rewards 1, 2, 4, 8, 16; step 2 (reward 4) terminates; then a new episode.
    buffer = DictNStepReplayBuffer(10, OBS, ACT, device="cpu", n_steps=3, gamma=0.5)
    for t, (reward, done) in enumerate([(1, 0), (2, 0), (4, 1), (8, 0), (16, 0)]):
        obs = {"a": np.full((1, 2), t), "b": np.full((1, 1), t)}
        nxt = {"a": np.full((1, 2), t + 0.5), "b": np.full((1, 1), t + 0.5)}
        buffer.add(obs, nxt, np.zeros((1, 1)), np.array([reward]), np.array([done]), [{}])
    samples = buffer._get_samples(np.arange(5))
    # t=0: 1 + 0.5*2 + 0.25*4, ends at the termination (step 2): done, next obs of step 2
    # t=1: 2 + 0.5*4, done; t=2: 4, done; t=3: 8 + 0.5*16, stops at the newest step: bootstrap
    # t=4: 16, the newest step: bootstrap with gamma^1
    np.testing.assert_allclose(samples.rewards.numpy().ravel(), [3.0, 4.0, 4.0, 16.0, 16.0])
    np.testing.assert_allclose(samples.dones.numpy().ravel(), [1, 1, 1, 0, 0])
    np.testing.assert_allclose(samples.discounts.numpy().ravel(), [0.125, 0.25, 0.5, 0.25, 0.5])
    np.testing.assert_allclose(
        samples.next_observations["b"].numpy().ravel(), [2.5, 2.5, 2.5, 4.5, 4.5]
    )


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1, got 0"):
        DictNStepReplayBuffer(10, OBS, ACT, device="cpu", n_steps=0)
    with pytest.raises(ValueError, match="gamma"):
        DictNStepReplayBuffer(10, OBS, ACT, device="cpu", gamma=1.5)


def test_repmt_sac_learns_from_dict_n_step_samples():
    """Given as the replay buffer class, DictNStepReplayBuffer feeds RepMT-SAC's updates: the TD
    target of each sample is its n-step return plus its own discount gamma^m times the target
    critic's soft value."""
    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(),
        replay_buffer_class=DictNStepReplayBuffer,
        replay_buffer_kwargs={"n_steps": 3, "gamma": 0.9},
        gamma=0.9,
        ent_coef=0.0,
        learning_starts=50,
        batch_size=32,
        policy_kwargs=SMALL_REPMT,
        seed=0,
    )
    heads = [p.detach().clone() for p in model.critic.w_heads.parameters()]
    model.learn(100)
    assert model._n_updates == 50
    trained = model.critic.w_heads.parameters()
    assert any(not th.equal(a, b) for a, b in zip(heads, trained, strict=True))
    m = np.log(model.replay_buffer.sample(256).discounts.numpy()) / np.log(0.9)
    assert set(np.round(m).ravel()) <= {1, 2, 3} and (np.round(m) == 3).mean() > 0.5

    # A target critic that says about 1e3 everywhere: the targets follow each sample's discount
    # (not gamma = 0.9); with discounts 0 they are the summed rewards (at most 1 + 0.9 + 0.81).
    with th.no_grad():
        for head in model.critic_target.w_heads:
            head.net[-1].bias.fill_(1e3)
    model.set_logger(configure(None, []))
    sample = model.replay_buffer.sample
    for discount, low, high in ((0.5, 480, 520), (0.0, 0.0, 2.71 + 1e-4)):

        def with_discount(*args, _discount=discount, **kwargs):
            samples = sample(*args, **kwargs)
            return samples._replace(discounts=th.full_like(samples.discounts, _discount))

        model.replay_buffer.sample = with_discount
        model.train(gradient_steps=1, batch_size=32)
        assert low <= model.logger.name_to_value["train/q_target_max"] <= high, discount
