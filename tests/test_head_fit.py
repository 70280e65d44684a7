"""sb3_repmt.common.head_fit: the closed-form (ridge LSTD-Q) fit of the critic heads."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from toy_envs import PointMassTasks

from sb3_repmt import CTRLSAC, RepMTSAC
from sb3_repmt.common.head_fit import _features, replay_transitions


def random_transitions(n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)

    def observations() -> dict:
        return {
            "state": rng.standard_normal((n, 4)).astype(np.float32),
            "task": rng.standard_normal((n, 2)).astype(np.float32),
            "reference": rng.standard_normal((n, 2)).astype(np.float32),
        }

    return {
        "observations": observations(),
        "next_observations": observations(),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "dones": (rng.uniform(size=n) < 0.1).astype(np.float32),
    }


def linear_mdp_rewards(model, data: dict, theta: th.Tensor, critic_index: int = 0) -> np.ndarray:
    """Rewards under which Q(s, a) = z(s, a)^T theta exactly, for the deterministic policy:
    r = z^T theta - gamma (1 - d) z(s', pi(s'))^T theta."""
    critic = model.critic
    with th.no_grad():
        obs, _ = model.policy.obs_to_tensor(data["observations"])
        next_obs, _ = model.policy.obs_to_tensor(data["next_observations"])
        z = _features(critic, critic_index, critic.phi(obs, th.as_tensor(data["actions"])), obs)
        next_actions = model.actor(next_obs, deterministic=True)
        z_next = _features(critic, critic_index, critic.phi(next_obs, next_actions), next_obs)
        continues = 1 - th.as_tensor(data["dones"]).double()
        return (z @ theta - model.gamma * continues * (z_next @ theta)).numpy()


def q_of(model, data: dict) -> list[np.ndarray]:
    with th.no_grad():
        obs, _ = model.policy.obs_to_tensor(data["observations"])
        return [
            q.squeeze(1).double().numpy() for q in model.critic(obs, th.as_tensor(data["actions"]))
        ]


@pytest.mark.parametrize(
    ("keys", "task_dim"),
    [
        ({}, 2),  # the default: the heads see the task only
        (dict(state_keys=("state",), task_keys=("task", "reference")), 2 + 2),
    ],
)
def test_recovers_the_true_heads_of_a_linear_mdp(keys: dict, task_dim: int):
    # A head without hidden layer on a shared phi: both critics have the same features
    # z = [phi; 1] x [task keys, 1], so one reward function fixes both exactly.
    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(),
        policy_kwargs=dict(net_arch=[32], feature_dim=4, w_arch=[], independent_phi=False, **keys),
        seed=0,
    )
    # (phi's LayerNorm fixes sum_j (phi_j - beta_j) / gamma_j = 0, so [phi; 1] has one linear
    # dependency and theta is identified up to it: what the fit recovers exactly is Q.)
    model.freeze_representation()
    data = random_transitions(300)
    dim = model.critic.head_dimension(0)
    assert dim == (4 + 1) * (task_dim + 1)
    theta = th.tensor(np.random.default_rng(1).standard_normal(dim))
    data["rewards"] = linear_mdp_rewards(model, data, theta)
    phi = [p.detach().clone() for p in model.critic.phi_net.parameters()]

    report = model.fit_task_heads(data, ridge=1e-10, n_action_samples=0)

    assert report["form"] == "primal" and report["n_transitions"] == 300
    assert max(report["td_rmse"]) < 1e-4
    z_theta = linear_mdp_rewards(model, {**data, "dones": np.ones(300)}, theta)  # = z^T theta
    for q in q_of(model, data):
        assert np.allclose(q, z_theta, atol=1e-4)
    # The target heads got the same parameters; phi did not move.
    for head, target in zip(model.critic.w_heads, model.critic_target.w_heads, strict=True):
        for p, p_target in zip(head.parameters(), target.parameters(), strict=True):
            assert th.equal(p, p_target)
    assert all(th.equal(a, b) for a, b in zip(phi, model.critic.phi_net.parameters(), strict=True))


def test_ctrl_sac_heads_and_independent_phi():
    model = CTRLSAC(
        "CTRLPolicy",
        PointMassTasks(),
        policy_kwargs=dict(net_arch=[32], feature_dim=6, independent_phi=True),
        seed=0,
    )
    data = random_transitions(200)
    theta = th.tensor(np.random.default_rng(2).standard_normal(7))
    data["rewards"] = linear_mdp_rewards(model, data, theta, critic_index=1)
    report = model.fit_task_heads(data, ridge=1e-10, n_action_samples=0)
    assert report["n_parameters"] == 7 and report["td_rmse"][1] < 1e-4
    z_theta = linear_mdp_rewards(model, {**data, "dones": np.ones(200)}, theta, critic_index=1)
    assert np.allclose(q_of(model, data)[1], z_theta, atol=1e-4)


def test_dual_form_with_fewer_transitions_than_parameters():
    # 12 transitions, 5 x 17 parameters: the dual (12 x 12) system; with a tiny ridge the fit
    # satisfies the Bellman equation on every transition.
    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(),
        policy_kwargs=dict(net_arch=[32], feature_dim=4, w_arch=[16]),
        seed=0,
    )
    data = random_transitions(12)
    data["rewards"] = np.random.default_rng(3).uniform(0, 1, 12)
    report = model.fit_task_heads(data, ridge=1e-9, n_action_samples=0)
    assert report["form"] == "dual" and report["n_parameters"] == 5 * 17
    assert max(report["td_rmse"]) < 1e-3


def test_fit_from_the_models_own_replay_buffer():
    # Two envs: the buffer's (step, env) layout must be flattened consistently.
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(PointMassTasks, n_envs=2, seed=0)
    model = RepMTSAC(
        "RepMTPolicy",
        env,
        policy_kwargs=dict(net_arch=[32], feature_dim=4, w_arch=[], independent_phi=False),
        learning_starts=1000,
        gamma=0.9,  # the buffer stores float32 rewards: 1 / (1 - gamma) scales their rounding
        seed=0,
    )
    model.learn(300)  # warm-up only: 150 steps x 2 envs, 6 time-limit truncations
    buffer = model.replay_buffer
    data = replay_transitions(buffer)
    assert len(data["rewards"]) == 300 and data["dones"].sum() == 0  # truncations are no ends
    assert np.array_equal(data["actions"][1], buffer.actions[0, 1])  # step 0 of env 1
    # Replace the env's rewards with those of a linear MDP in the model's features.
    theta = th.tensor(np.random.default_rng(4).standard_normal(model.critic.head_dimension(0)))
    rewards = linear_mdp_rewards(model, data, theta)
    buffer.rewards[:150] = rewards.reshape(150, 2)
    z_theta = linear_mdp_rewards(model, {**data, "dones": np.ones(300)}, theta)
    assert all(np.abs(q - z_theta).max() > 0.5 for q in q_of(model, data))  # before the fit
    model.fit_task_heads(ridge=1e-10, n_action_samples=0)
    for q in q_of(model, data):  # (up to the float32 rounding of the stored rewards)
        assert np.abs(q - z_theta).max() < 5e-3
    # The soft fit (sampled next actions and SAC's entropy bonus) runs on the same buffer.
    assert np.isfinite(model.fit_task_heads()["td_rmse"]).all()


def test_bad_input_is_a_clear_error():
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), policy_kwargs=dict(net_arch=[8]), seed=0)
    with pytest.raises(ValueError, match="replay buffer is empty"):
        model.fit_task_heads()
    with pytest.raises(ValueError, match="ridge"):
        model.fit_task_heads(random_transitions(4), ridge=0.0)
    with pytest.raises(ValueError, match="n_action_samples"):
        model.fit_task_heads(random_transitions(4), n_action_samples=-1)
    with pytest.raises(ValueError, match="lacks"):
        model.fit_task_heads(random_transitions(4))  # no rewards
    from sb3_repmt.common.head_fit import fit_task_heads

    sac = SAC("MultiInputPolicy", PointMassTasks(), policy_kwargs=dict(net_arch=[8]))
    with pytest.raises(ValueError, match="RepMTSAC and CTRLSAC"):
        fit_task_heads(sac)
