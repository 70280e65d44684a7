"""CTRLSAC and CTRLPolicy (sb3_repmt/ctrl_sac/).

What they share with RepMTSAC (run, save/load, determinism, freeze, fine-tune) is tested in
test_representation_sac.py.
"""

import inspect

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import FlattenObservation
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from toy_envs import SMALL, TOY_ENV_ID, PointMassTasks

from sb3_repmt import CTRLSAC, CTRLPolicy, RepMTPolicy, RepMTSAC
from sb3_repmt.common.policies import RepresentationSACPolicy
from sb3_repmt.ctrl_sac.policies import CTRLCritic


def batch_of_observations(n: int = 8, seed: int = 0) -> dict[str, th.Tensor]:
    space = PointMassTasks().observation_space
    space.seed(seed)
    obs = [space.sample() for _ in range(n)]
    return {key: th.as_tensor(np.stack([o[key] for o in obs])) for key in obs[0]}


@pytest.mark.parametrize("alias", ["CTRLPolicy", "MultiInputPolicy"])
def test_policy_aliases(alias):
    model = CTRLSAC(alias, PointMassTasks(), policy_kwargs=SMALL)
    assert type(model.policy) is CTRLPolicy
    assert isinstance(model.critic, CTRLCritic)


def test_one_liner_with_a_registered_env_id():
    model = CTRLSAC(TOY_ENV_ID, learning_starts=50, batch_size=32, policy_kwargs=SMALL, seed=0)
    assert type(model.policy) is CTRLPolicy
    model.learn(100)
    assert model._n_updates > 0


def test_same_hyperparameter_names_as_repmt_sac():
    assert inspect.signature(CTRLSAC.__init__) == inspect.signature(RepMTSAC.__init__)
    for name in ("feature_coef", "feature_steps", "contrastive_members", "n_steps"):
        assert f":param {name}:" in CTRLSAC.__doc__
    # RepMT-SAC's policy adds the task keys to the arguments both policies share
    assert set(inspect.signature(CTRLPolicy.__init__).parameters) == set(
        inspect.signature(RepresentationSACPolicy.__init__).parameters
    )
    assert "task_keys" in inspect.signature(RepMTPolicy.__init__).parameters
    assert "task_keys" not in inspect.signature(CTRLPolicy.__init__).parameters


def test_ctrl_policy_arguments_are_saved_and_loaded(tmp_path):
    model = CTRLSAC(
        "CTRLPolicy",
        PointMassTasks(),
        policy_kwargs=dict(SMALL, state_keys=["state", "task"], independent_phi=True),
    )
    model.save(tmp_path / "ctrl.zip")
    loaded = CTRLSAC.load(tmp_path / "ctrl.zip")
    assert loaded.policy.state_keys == ("state", "task") and loaded.critic.n_phi == 2
    assert loaded.critic.phi_net[0].in_features == 4 + 2 + 2  # state, task and the action
    obs, actions = batch_of_observations(), th.rand(8, 2) * 2 - 1
    with th.no_grad():
        for q, q_loaded in zip(
            model.critic(obs, actions), loaded.critic(obs, actions), strict=True
        ):
            assert th.equal(q, q_loaded)


def test_phi_and_mu_see_the_whole_observation():
    model = CTRLSAC("CTRLPolicy", PointMassTasks(), policy_kwargs=SMALL)
    assert set(model.critic.phi_input.keys) == {"state", "task", "reference"}
    assert model.critic.phi_net[0].in_features == 4 + 2 + 2 + 2  # all keys + action
    assert set(model.mu.mu_input.keys) == {"state", "task", "reference"}
    obs = batch_of_observations()
    other_task = {**obs, "task": obs["task"] + 1.0}
    actions = th.zeros(8, 2)
    with th.no_grad():
        assert not th.equal(model.critic.phi(obs, actions), model.critic.phi(other_task, actions))
        assert not th.equal(model.mu(obs), model.mu(other_task))


def test_heads_are_task_agnostic_linear_maps_of_phi():
    model = CTRLSAC("CTRLPolicy", PointMassTasks(), policy_kwargs=SMALL)
    obs = batch_of_observations()
    actions = th.rand(8, 2) * 2 - 1
    with th.no_grad():
        phi = model.critic.phi(obs, actions)
        for q_i, head in zip(model.critic(obs, actions), model.critic.w_heads, strict=True):
            assert isinstance(head, th.nn.Linear) and head.out_features == 1
            assert th.allclose(q_i, head(phi[0]), atol=1e-6)


def test_box_observations_are_accepted():
    env = FlattenObservation(PointMassTasks())
    model = CTRLSAC("MlpPolicy", env, learning_starts=50, batch_size=32, policy_kwargs=SMALL)
    assert model.critic.phi_input.keys is None
    assert model.critic.phi_net[0].in_features == 8 + 2
    model.learn(100)
    assert model._n_updates > 0


def test_state_keys_select_what_phi_and_mu_see():
    model = CTRLSAC("CTRLPolicy", PointMassTasks(), policy_kwargs=dict(SMALL, state_keys=["state"]))
    assert model.critic.phi_input.keys == ("state",) and model.mu.mu_input.keys == ("state",)
    with pytest.raises(ValueError, match=r"\['goal'\].*Available keys"):
        CTRLSAC("CTRLPolicy", PointMassTasks(), policy_kwargs=dict(SMALL, state_keys=["goal"]))
    with pytest.raises(ValueError, match="state_keys=None"):
        CTRLSAC(
            "MlpPolicy",
            FlattenObservation(PointMassTasks()),
            policy_kwargs=dict(state_keys=["state"]),
        )


# One goal, five steps of 0.5 s: a short horizon learned in a few hundred updates (return <= 5).
EASY_TASK = dict(goals=[(0.5, 0.5)], max_steps=5, dt=0.5)


@pytest.mark.slow
def test_learns_an_easy_task():
    """After 800 steps (700 updates) the return clearly beats the untrained one (untrained
    ~0.4-0.9 over seeds 0-4, trained ~3.7-4.1)."""
    model = CTRLSAC(
        "CTRLPolicy",
        PointMassTasks(**EASY_TASK),
        learning_rate=3e-3,
        learning_starts=100,
        batch_size=64,
        gamma=0.8,
        policy_kwargs=SMALL,
        seed=0,
    )

    def evaluate() -> float:
        env = Monitor(PointMassTasks(**EASY_TASK))
        env.reset(seed=123)
        return float(evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)[0])

    untrained = evaluate()
    model.learn(800)
    trained = evaluate()
    assert trained > untrained + 2.0, (untrained, trained)
    assert trained > 3 * untrained, (untrained, trained)
