"""RepMTSAC and RepMTPolicy (sb3_repmt/repmt_sac/).

What they share with CTRLSAC (run, save/load, determinism, freeze, fine-tune) is tested in
test_representation_sac.py.
"""

import math

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import FlattenObservation
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from toy_envs import SMALL, TOY_ENV_ID, PointMassTasks

from sb3_repmt import RepMTPolicy, RepMTSAC
from sb3_repmt.common.contrastive import contrastive_loss
from sb3_repmt.common.networks import KeysExtractor
from sb3_repmt.repmt_sac.policies import RepMTCritic


def small_model(env=None, **kwargs) -> RepMTSAC:
    kwargs = {"learning_starts": 50, "batch_size": 32, "buffer_size": 5_000, "seed": 0, **kwargs}
    kwargs.setdefault("policy_kwargs", SMALL)
    return RepMTSAC("RepMTPolicy", env if env is not None else PointMassTasks(), **kwargs)


def batch_of_observations(n: int = 8, seed: int = 0) -> dict[str, th.Tensor]:
    env = PointMassTasks()
    env.observation_space.seed(seed)
    obs = [env.observation_space.sample() for _ in range(n)]
    return {key: th.as_tensor(np.stack([o[key] for o in obs])) for key in obs[0]}


# ----------------------------------------------------------------------------------------------
# Construction: aliases, the one-liner, errors
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alias", ["RepMTPolicy", "MultiInputPolicy"])
def test_policy_aliases(alias):
    model = RepMTSAC(alias, PointMassTasks(), policy_kwargs=SMALL)
    assert type(model.policy) is RepMTPolicy
    assert isinstance(model.critic, RepMTCritic)


def test_sac_aliases_are_not_inherited():
    with pytest.raises(ValueError, match="Policy MlpPolicy unknown"):
        RepMTSAC("MlpPolicy", PointMassTasks())


def test_one_liner_with_a_registered_env_id():
    model = RepMTSAC(TOY_ENV_ID, learning_starts=50, batch_size=32, policy_kwargs=SMALL, seed=0)
    assert type(model.policy) is RepMTPolicy
    model.learn(100)
    assert model.num_timesteps == 100 and model._n_updates > 0


def test_one_liner_with_an_env_instance():
    model = RepMTSAC(PointMassTasks(), policy_kwargs=SMALL)
    assert type(model.policy) is RepMTPolicy


def test_one_liner_on_multitask_quad():
    pytest.importorskip("pybullet")
    pytest.importorskip("multitask_quad.env")
    model = RepMTSAC("MultiTaskQuad-v0")
    # The default keys match the env: phi sees state (13) + reference (60) + action (4), w only
    # the task (7 Legendre coefficients).
    assert model.critic.phi_input.keys == ("state", "reference")
    assert model.critic.phi_net[0].in_features == 13 + 60 + 4
    assert model.critic.task_input.keys == ("task",)
    assert model.critic.task_input.output_dim == 7
    assert model.mu.mu_input.output_dim == 13 + 60
    small = RepMTSAC("MultiTaskQuad-v0", learning_starts=40, batch_size=16, policy_kwargs=SMALL)
    small.learn(60)
    assert small._n_updates > 0


def test_box_observation_is_a_clear_error():
    with pytest.raises(ValueError, match=r"needs a gymnasium\.spaces\.Dict .*state_keys"):
        RepMTSAC("RepMTPolicy", FlattenObservation(PointMassTasks()))


def test_missing_keys_are_a_clear_error():
    kwargs = dict(SMALL, task_keys=("task", "goal"))
    with pytest.raises(ValueError, match=r"\['goal'\].*task_keys.*Available keys"):
        RepMTSAC("RepMTPolicy", PointMassTasks(), policy_kwargs=kwargs)
    with pytest.raises(ValueError, match=r"\['position'\].*state_keys"):
        RepMTSAC(
            "RepMTPolicy", PointMassTasks(), policy_kwargs=dict(SMALL, state_keys=["position"])
        )


def test_keys_are_configurable():
    # The default before task-only heads: the heads see the reference window too.
    model = small_model(
        policy_kwargs=dict(SMALL, state_keys=["state"], task_keys=["task", "reference"])
    )
    assert model.critic.phi_input.output_dim == 4
    assert model.critic.task_input.output_dim == 2 + 2
    assert model.mu.mu_input.keys == ("state",)
    model.learn(80)


def test_default_keys_give_heads_of_the_task_only():
    model = small_model()
    assert model.critic.phi_input.keys == ("state", "reference")
    assert model.critic.task_input.keys == ("task",)
    assert model.mu.mu_input.keys == ("state", "reference")


# ----------------------------------------------------------------------------------------------
# The critic Q_i(s, a; tau) = <phi(s, a), w_i(tau)> + b_i(tau)
# ----------------------------------------------------------------------------------------------


def test_phi_and_mu_see_only_the_state_and_w_only_the_task():
    model = small_model()  # default keys: phi and mu see state + reference, w only the task
    obs = batch_of_observations()
    actions = th.rand(8, 2) * 2 - 1
    other_task = {**obs, "task": obs["task"] + 1.0}
    other_state = {**obs, "state": obs["state"] + 1.0, "reference": obs["reference"] - 1.0}
    critic = model.critic
    with th.no_grad():
        assert th.equal(critic.phi(obs, actions), critic.phi(other_task, actions))
        assert th.equal(model.mu(obs), model.mu(other_task))
        assert not th.equal(critic.phi(obs, actions), critic.phi(other_state, actions))
        for (w, b), (w_state, b_state) in zip(critic.w(obs), critic.w(other_state), strict=True):
            assert th.equal(w, w_state) and th.equal(b, b_state)
        q, q_task = critic(obs, actions), critic(other_task, actions)
        assert not th.equal(q[0], q_task[0])


def test_q_is_the_inner_product_plus_task_bias():
    model = small_model()
    obs = batch_of_observations()
    actions = th.zeros(8, 2)
    with th.no_grad():
        phi = model.critic.phi(obs, actions)
        assert phi.shape == (2, 8, SMALL["feature_dim"])  # one phi_i per twin critic
        # LayerNorm'd output (before its affine part, initialised to identity)
        assert th.allclose(phi.mean(dim=2), th.zeros(2, 8), atol=1e-5)
        q = model.critic(obs, actions)
        assert len(q) == 2
        for i, (q_i, head) in enumerate(zip(q, model.critic.w_heads, strict=True)):
            out = head.net(model.critic.task_input(obs))
            w, b = out[:, :-1], out[:, -1:]
            assert th.allclose(q_i, (phi[i] * w).sum(dim=1, keepdim=True) + b, atol=1e-6)
        assert not th.equal(q[0], q[1])


def test_twin_critics_have_independent_phi_parameters():
    model = small_model()
    obs = batch_of_observations()
    actions = th.rand(8, 2) * 2 - 1
    critic = model.critic
    assert critic.independent_phi and critic.n_phi == 2
    with th.no_grad():
        phi = critic.phi(obs, actions)
        assert not th.allclose(phi[0], phi[1])  # initialised independently
        # Each phi_i is its own network: changing member 0's weights leaves phi_1 unchanged.
        for module in critic.phi_net:
            if hasattr(module, "weight"):
                module.weight[0].add_(0.5)
        changed = critic.phi(obs, actions)
    assert not th.allclose(changed[0], phi[0]) and th.equal(changed[1], phi[1])
    # A gradient of critic 1's Q alone reaches only phi_1 (and head 1).
    model = small_model()
    q = model.critic(obs, actions)
    q[1].sum().backward()
    for module in model.critic.phi_net:
        if hasattr(module, "weight"):
            assert module.weight.grad[0].abs().sum() == 0
            assert module.weight.grad[1].abs().sum() > 0


def test_shared_phi_option(tmp_path):
    model = small_model(policy_kwargs={**SMALL, "independent_phi": False})
    obs = batch_of_observations()
    actions = th.zeros(8, 2)
    with th.no_grad():
        phi = model.critic.phi(obs, actions)
        assert phi.shape == (1, 8, SMALL["feature_dim"])
        q = model.critic(obs, actions)
        for q_i, head in zip(q, model.critic.w_heads, strict=True):
            out = head.net(model.critic.task_input(obs))
            assert th.allclose(q_i, (phi[0] * out[:, :-1]).sum(1, keepdim=True) + out[:, -1:])
    model.learn(80)
    model.save(tmp_path / "shared.zip")
    assert not RepMTSAC.load(tmp_path / "shared.zip").critic.independent_phi


def test_phis_sharing_their_hidden_layers(tmp_path):
    """``shared_phi_layers``: the twins' phis share their first layers, differ after them."""
    layers = len(SMALL["net_arch"])
    model = small_model(policy_kwargs={**SMALL, "shared_phi_layers": layers})
    obs = batch_of_observations()
    actions = th.rand(8, 2) * 2 - 1
    critic = model.critic
    shared = [m for m in critic.phi_net if isinstance(m, th.nn.Linear)]
    assert len(shared) == layers  # every hidden layer is one network for both phis
    q = critic(obs, actions)
    q[1].sum().backward()  # critic 1 reaches the shared layers and only its own output member
    assert all(m.weight.grad.abs().sum() > 0 for m in shared)
    (member,) = [m for m in critic.phi_net if type(m).__name__ == "EnsembleLinear"]
    assert member.weight.grad[0].abs().sum() == 0 and member.weight.grad[1].abs().sum() > 0
    with th.no_grad():
        phi = critic.phi(obs, actions)
    assert phi.shape == (2, 8, SMALL["feature_dim"]) and not th.allclose(phi[0], phi[1])
    model.learn(80)
    model.save(tmp_path / "m.zip")
    assert RepMTSAC.load(tmp_path / "m.zip").policy.shared_phi_layers == layers
    for bad in (layers + 1, -1, 1.0):
        with pytest.raises(ValueError, match="shared_phi_layers"):
            small_model(policy_kwargs={**SMALL, "shared_phi_layers": bad})
    with pytest.raises(ValueError, match="needs independent_phi=True"):
        small_model(policy_kwargs={**SMALL, "shared_phi_layers": 1, "independent_phi": False})


@pytest.mark.parametrize("independent_phi", [True, False])
def test_phi_hidden_layer_norm_normalises_every_hidden_layer(independent_phi, tmp_path):
    """``phi_hidden_layer_norm``: what each hidden activation of phi receives is normalised per
    sample (mean 0, std 1 at initialisation); off (the default), it is not."""
    obs, actions = batch_of_observations(), th.rand(8, 2) * 2 - 1

    def activation_inputs(model: RepMTSAC) -> list[th.Tensor]:
        seen: list[th.Tensor] = []
        hooks = [
            m.register_forward_hook(lambda _m, args, _out: seen.append(args[0].detach()))
            for m in model.critic.phi_net
            if isinstance(m, th.nn.ReLU)
        ]
        with th.no_grad():
            model.critic.phi(obs, actions)
        for hook in hooks:
            hook.remove()
        return seen

    kwargs = {**SMALL, "independent_phi": independent_phi}
    on = small_model(policy_kwargs={**kwargs, "phi_hidden_layer_norm": True})
    inputs = activation_inputs(on)
    assert len(inputs) == len(SMALL["net_arch"])
    for x in inputs:
        assert th.allclose(x.mean(-1), th.zeros(()), atol=1e-5)
        assert th.allclose(x.std(-1, unbiased=False), th.ones(()), atol=1e-3)
    off = small_model(policy_kwargs=kwargs)
    assert not any(
        th.allclose(x.std(-1, unbiased=False), th.ones(())) for x in activation_inputs(off)
    )
    on.learn(80)
    phi = [p.detach().clone() for p in on.critic.phi_net.parameters()]
    on.fine_tune(PointMassTasks(), total_timesteps=100, learning_starts=20)
    # the LayerNorms' affine maps are part of phi: frozen with it
    assert all(th.equal(a, b) for a, b in zip(phi, on.critic.phi_net.parameters(), strict=True))
    on.save(tmp_path / "ln.zip")
    loaded = RepMTSAC.load(tmp_path / "ln.zip")
    assert loaded.policy.phi_hidden_layer_norm and loaded.representation_frozen
    with th.no_grad():
        assert th.equal(loaded.critic.phi(obs, actions), on.critic.phi(obs, actions))


def test_without_task_bias():
    model = small_model(policy_kwargs=dict(SMALL, task_bias=False, w_arch=[8]))
    head = model.critic.w_heads[0]
    assert head.net[-1].out_features == SMALL["feature_dim"]
    assert head.net[0].out_features == 8
    obs = batch_of_observations()
    with th.no_grad():
        _, b = model.critic.w(obs)[0]
        assert th.equal(b, th.zeros(8, 1))
    model.learn(80)


# ----------------------------------------------------------------------------------------------
# unique_task_heads: the heads run once per distinct task of the batch
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("policy_kwargs", [SMALL, dict(SMALL, state_block_dim=6)])
def test_unique_task_heads_give_the_values_and_gradients_of_every_row(policy_kwargs):
    on = small_model(policy_kwargs=policy_kwargs)
    off = small_model(policy_kwargs=dict(policy_kwargs, unique_task_heads=False))
    off.critic.load_state_dict(on.critic.state_dict())
    obs = batch_of_observations(12)
    obs["task"] = obs["task"][th.tensor([0, 1, 2] * 4)]  # three tasks, each four times
    actions = th.rand(12, 2) * 2 - 1
    values, grads = [], []
    for model in (on, off):
        model.critic.zero_grad()
        q = model.critic(obs, actions)
        sum(q_i.square().sum() for q_i in q).backward()
        values.append(th.cat(q, dim=1).detach())
        grads.append([p.grad.clone() for p in model.critic.w_heads.parameters()])
    assert th.allclose(values[0], values[1], atol=1e-6)
    for g_on, g_off in zip(*grads, strict=True):
        assert th.allclose(g_on, g_off, atol=1e-5)
    assert g_on.abs().sum() > 0
    assert on.policy.unique_task_heads and not off.policy.unique_task_heads


def test_unique_task_heads_is_saved_and_old_models_load_with_it(tmp_path):
    model = small_model(policy_kwargs=dict(SMALL, unique_task_heads=False))
    model.save(tmp_path / "off.zip")
    assert RepMTSAC.load(tmp_path / "off.zip").policy.unique_task_heads is False
    data = RepMTSAC("RepMTPolicy", PointMassTasks()).policy._get_constructor_parameters()
    data.pop("unique_task_heads")  # a model saved before the option existed
    assert RepMTPolicy(**data).unique_task_heads is True


# ----------------------------------------------------------------------------------------------
# actor_keys: an actor that reads only some observation keys
# ----------------------------------------------------------------------------------------------


def deterministic_actions(model: RepMTSAC, obs: dict[str, th.Tensor]) -> th.Tensor:
    with th.no_grad():
        return model.actor(obs, deterministic=True)


def test_actor_keys_give_an_actor_that_does_not_read_the_task(tmp_path):
    obs = batch_of_observations()
    other_task = {**obs, "task": obs["task"] + 1.0}
    default = small_model()
    assert not th.equal(
        deterministic_actions(default, obs), deterministic_actions(default, other_task)
    )

    model = small_model(policy_kwargs=dict(SMALL, actor_keys=("state", "reference")))
    assert model.actor.latent_pi[0].in_features == 4 + 2  # state + reference, no task
    before = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(300)
    assert any(not th.equal(a, p) for a, p in zip(before, model.actor.parameters(), strict=True))
    actions = deterministic_actions(model, obs)
    assert th.equal(actions, deterministic_actions(model, other_task))
    # the critic still reads the task through its heads
    q, q_task = model.critic(obs, actions), model.critic(other_task, actions)
    assert not th.equal(q[0], q_task[0])

    model.save(tmp_path / "actor_keys.zip")
    loaded = RepMTSAC.load(tmp_path / "actor_keys.zip")
    assert loaded.policy.actor_keys == ("state", "reference")
    assert th.equal(deterministic_actions(loaded, obs), actions)


def test_actor_keys_bad_options_are_clear_errors():
    with pytest.raises(ValueError, match=r"\['goal'\].*actor_keys"):
        small_model(policy_kwargs=dict(SMALL, actor_keys=("state", "goal")))
    with pytest.raises(ValueError, match="not both"):
        small_model(
            policy_kwargs=dict(SMALL, actor_keys=("state",), features_extractor_class=KeysExtractor)
        )


# ----------------------------------------------------------------------------------------------
# state_block_dim: a second phi block of the state alone, weighed by heads of task + reference
# ----------------------------------------------------------------------------------------------

BLOCK = dict(SMALL, state_block_dim=6)  # 10 features of (state, reference, a), 6 of (state, a)


def test_state_block_sees_only_the_state_and_its_heads_the_reference():
    model = small_model(policy_kwargs=BLOCK)
    critic = model.critic
    obs = batch_of_observations()
    actions = th.rand(8, 2) * 2 - 1
    other_reference = {**obs, "reference": obs["reference"] + 1.0}
    other_state = {**obs, "state": obs["state"] + 1.0}
    main, block = slice(0, 10), slice(10, 16)
    with th.no_grad():
        phi = critic.phi(obs, actions)
        assert phi.shape == (2, 8, 16)
        # each block LayerNorm'd on its own
        assert th.allclose(phi[..., main].mean(dim=2), th.zeros(2, 8), atol=1e-5)
        assert th.allclose(phi[..., block].mean(dim=2), th.zeros(2, 8), atol=1e-5)
        phi_ref = critic.phi(other_reference, actions)
        assert th.equal(phi_ref[..., block], phi[..., block])
        assert not th.allclose(phi_ref[..., main], phi[..., main])
        phi_state = critic.phi(other_state, actions)
        assert not th.allclose(phi_state[..., block], phi[..., block])
        phi_action = critic.phi(obs, -actions)
        assert not th.allclose(phi_action[..., block], phi[..., block])
        for (w, b), (w_ref, b_ref) in zip(critic.w(obs), critic.w(other_reference), strict=True):
            assert th.equal(w[:, main], w_ref[:, main]) and th.equal(b, b_ref)
            assert not th.allclose(w[:, block], w_ref[:, block])
        # Q_i = <phi_i, [w_i(task), w_s,i(task, reference)]> + b_i(task)
        for i, (q_i, head) in enumerate(zip(critic(obs, actions), critic.w_heads, strict=True)):
            out = head.main.net(obs["task"])
            w_s = head.block.net(th.cat([obs["task"], obs["reference"]], dim=1))
            expected = (phi[i, :, main] * out[:, :-1]).sum(1) + (phi[i, :, block] * w_s).sum(1)
            assert th.allclose(q_i[:, 0], expected + out[:, -1], atol=1e-6)


def test_state_block_trains_and_stays_frozen_through_fine_tuning_save_and_load(tmp_path):
    model = small_model(policy_kwargs=BLOCK)
    model.learn(120)
    model.save(tmp_path / "pretrained.zip")
    loaded = RepMTSAC.load(tmp_path / "pretrained.zip", env=PointMassTasks())
    assert loaded.policy.state_block_dim == 6
    assert loaded.policy.state_block_keys == ("state",)
    assert loaded.policy.state_block_task_keys == ("task", "reference")
    before, after = model.policy.state_dict(), loaded.policy.state_dict()
    assert all(th.equal(before[key], after[key]) for key in before)
    phi = [p.detach().clone() for p in loaded.critic.phi_net.state_dict().values()]
    heads = [p.detach().clone() for p in loaded.critic.w_heads.parameters()]
    loaded.fine_tune(PointMassTasks(goals=[(0.3, -0.3)]), 150, learning_starts=50)
    after = list(loaded.critic.phi_net.state_dict().values())
    assert all(th.equal(a, b) for a, b in zip(phi, after, strict=True))
    trained = loaded.critic.w_heads.parameters()
    assert not all(th.equal(a, b) for a, b in zip(heads, trained, strict=True))
    loaded.save(tmp_path / "finetuned.zip")
    again = RepMTSAC.load(tmp_path / "finetuned.zip")
    assert all(
        th.equal(a, b) for a, b in zip(phi, again.critic.phi_net.state_dict().values(), strict=True)
    )


def test_state_block_bad_options_are_clear_errors():
    with pytest.raises(ValueError, match=r"state_block_dim.*between 0 and 15"):
        small_model(policy_kwargs=dict(SMALL, state_block_dim=16))
    with pytest.raises(ValueError, match="state_block_dim"):
        small_model(policy_kwargs=dict(SMALL, state_block_dim=-1))
    with pytest.raises(ValueError, match=r"state_block_keys.*some of the observation keys"):
        small_model(policy_kwargs=dict(BLOCK, state_block_keys=("task",)))
    with pytest.raises(ValueError, match="state_block_task_keys"):
        small_model(policy_kwargs=dict(BLOCK, state_block_task_keys=("goal",)))
    model = small_model(policy_kwargs=BLOCK)
    model.learn(80)
    with pytest.raises(ValueError, match="closed-form head fit needs one linear output layer"):
        model.fit_task_heads()


def test_mu_is_bounded():
    model = small_model()
    with th.no_grad():
        mu = model.mu({k: 1e3 * v for k, v in batch_of_observations().items()})
    assert mu.abs().max() <= 1.0


# ----------------------------------------------------------------------------------------------
# The contrastive feature loss on a deterministic system
# ----------------------------------------------------------------------------------------------


def collect_transitions(n: int, seed: int = 0):
    env = PointMassTasks(max_steps=25)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    observations, actions, next_observations = [], [], []
    for _ in range(n):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        next_observations.append(next_obs)
        obs = env.reset()[0] if terminated or truncated else next_obs

    def stack(items):
        return {key: th.as_tensor(np.stack([o[key] for o in items])) for key in items[0]}

    return stack(observations), th.as_tensor(np.stack(actions)), stack(next_observations)


def test_contrastive_loss_is_log_batch_size_at_init_and_falls_with_training():
    th.manual_seed(0)
    model = small_model(policy_kwargs=dict(net_arch=[64, 64], feature_dim=32), learning_rate=1e-3)
    obs, actions, next_obs = collect_transitions(2_000)
    batch_size = 128
    gen = th.Generator().manual_seed(0)

    def loss_on_a_batch():
        idx = th.randint(0, 2_000, (batch_size,), generator=gen)
        batch = (
            {k: v[idx] for k, v in obs.items()},
            actions[idx],
            {k: v[idx] for k, v in next_obs.items()},
        )
        phi = model.critic.phi(batch[0], batch[1])
        return contrastive_loss(phi, model.mu(batch[2]))

    with th.no_grad():
        initial, initial_accuracy = loss_on_a_batch()
    assert initial.item() == pytest.approx(math.log(batch_size), rel=0.02)
    assert initial_accuracy.item() < 0.1

    for _ in range(300):
        loss, _ = loss_on_a_batch()
        model.representation_optimizer.zero_grad()
        loss.backward()
        model.representation_optimizer.step()
    with th.no_grad():
        final, final_accuracy = loss_on_a_batch()
    # The next state of a deterministic system is identifiable from (s, a).
    assert final.item() < 0.4 * math.log(batch_size)
    assert final_accuracy.item() > 0.5


# ----------------------------------------------------------------------------------------------
# Learning
# ----------------------------------------------------------------------------------------------


def evaluate(model, goals, episodes: int = 10) -> float:
    env = Monitor(PointMassTasks(goals=goals, max_steps=30))
    env.reset(seed=123)
    mean_return, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    return float(mean_return)


def test_learns_an_easy_task():
    """One goal, 30-step episodes: after 2,500 steps the return clearly beats the untrained one.

    Untrained, the deterministic policy barely moves (return ~4-5 of at most 30); trained runs
    reach ~15-20. Broken learning (actor, critic or target) stays near the untrained return.
    """
    goals = [(0.5, 0.5)]
    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(goals=goals, max_steps=30),
        learning_rate=1e-3,
        learning_starts=300,
        batch_size=128,
        policy_kwargs=dict(net_arch=[64, 64], feature_dim=32),
        seed=0,
    )
    untrained = evaluate(model, goals)
    model.learn(2_500)
    trained = evaluate(model, goals)
    assert trained > untrained + 5.0, (untrained, trained)
    assert trained > 2 * untrained, (untrained, trained)
