"""RepMTSAC and RepMTPolicy (sb3_repmt/repmt_sac/).

What they share with CTRLSAC (run, save/load, determinism, freeze, fine-tune) is tested in
test_representation_sac.py.
"""

import inspect
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.sac.policies import SACPolicy
from toy_envs import SMALL_REPMT, TOY_ENV_ID, TOY_KEYS, PointMassTasks

from sb3_repmt import RepMTPolicy, RepMTSAC
from sb3_repmt.common.contrastive import contrastive_loss
from sb3_repmt.common.policies import RepresentationSACPolicy
from sb3_repmt.repmt_sac.policies import RepMTCritic


def small_model(env=None, **kwargs) -> RepMTSAC:
    kwargs = {"learning_starts": 50, "batch_size": 32, "buffer_size": 5_000, "seed": 0, **kwargs}
    kwargs.setdefault("policy_kwargs", SMALL_REPMT)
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
    model = RepMTSAC(alias, PointMassTasks(), policy_kwargs=SMALL_REPMT)
    assert type(model.policy) is RepMTPolicy
    assert isinstance(model.critic, RepMTCritic)


def test_sac_aliases_are_not_inherited():
    with pytest.raises(ValueError, match="Policy MlpPolicy unknown"):
        RepMTSAC("MlpPolicy", PointMassTasks())


def test_one_liner_with_a_registered_env_id():
    model = RepMTSAC(
        TOY_ENV_ID, learning_starts=50, batch_size=32, policy_kwargs=SMALL_REPMT, seed=0
    )
    assert type(model.policy) is RepMTPolicy
    model.learn(100)
    assert model.num_timesteps == 100 and model._n_updates > 0


def test_one_liner_with_an_env_instance():
    model = RepMTSAC(PointMassTasks(), policy_kwargs=SMALL_REPMT)
    assert type(model.policy) is RepMTPolicy


def test_one_liner_on_multitask_quad():
    pytest.importorskip("pybullet")
    pytest.importorskip("multitask_quad.env")
    # No default names the quadrotor's own keys: the task is the key "task" (the convention of
    # the wrappers), the state every other key, sorted.
    model = RepMTSAC("MultiTaskQuad-v0")
    # phi sees reference (60) + state (13) + action (4), w only the task (7 Legendre
    # coefficients).
    assert model.critic.phi_input.keys == ("reference", "state")
    assert model.policy_kwargs["state_keys"] == ("reference", "state")
    assert model.policy_kwargs["task_keys"] == ("task",)


def test_an_observation_without_a_task_key_must_name_its_task_keys():
    env = gym.wrappers.TransformObservation(
        PointMassTasks(),
        lambda obs: {"goal": obs["task"], "state": obs["state"], "reference": obs["reference"]},
        spaces.Dict(
            {
                "goal": PointMassTasks().observation_space["task"],
                "state": PointMassTasks().observation_space["state"],
                "reference": PointMassTasks().observation_space["reference"],
            }
        ),
    )
    with pytest.raises(ValueError, match=r"no key 'task', the default task key") as error:
        small_model(env, policy_kwargs=dict(net_arch=[32], feature_dim=8))
    assert "policy_kwargs=dict(task_keys=(...))" in str(error.value)
    assert "['goal', 'reference', 'state']" in str(error.value)
    model = small_model(env, policy_kwargs=dict(net_arch=[32], feature_dim=8, task_keys="goal"))
    assert model.policy.task_keys == ("goal",)


# ----------------------------------------------------------------------------------------------
# The critic Q_i(s, a; tau) = <phi(s, a), w_i(tau)> + b_i(tau)
# ----------------------------------------------------------------------------------------------


def test_phi_and_mu_see_only_the_state_and_w_only_the_task():
    model = small_model()  # toy keys: phi and mu see state + reference, w only the task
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
        assert phi.shape == (2, 8, SMALL_REPMT["feature_dim"])  # one phi_i per twin critic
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
    model = small_model(policy_kwargs={**SMALL_REPMT, "independent_phi": False})
    obs = batch_of_observations()
    actions = th.zeros(8, 2)
    with th.no_grad():
        phi = model.critic.phi(obs, actions)
        assert phi.shape == (1, 8, SMALL_REPMT["feature_dim"])
        q = model.critic(obs, actions)
        for q_i, head in zip(q, model.critic.w_heads, strict=True):
            out = head.net(model.critic.task_input(obs))
            assert th.allclose(q_i, (phi[0] * out[:, :-1]).sum(1, keepdim=True) + out[:, -1:])
    model.learn(80)
    model.save(tmp_path / "shared.zip")
    assert not RepMTSAC.load(tmp_path / "shared.zip").critic.independent_phi


def test_each_head_has_one_hidden_layer_half_as_wide_as_phis_first():
    model = small_model(policy_kwargs=dict(SMALL_REPMT, net_arch=[32, 24]))
    for head in model.critic.w_heads:
        linears = [m for m in head.net if isinstance(m, th.nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [
            (2, 16),  # the task (2) -> half of phi's first width
            (16, SMALL_REPMT["feature_dim"] + 1),  # -> w (d) and the bias b
        ]


def test_heads_run_once_per_distinct_task_with_the_values_and_gradients_of_every_row():
    """A batch of three tasks, each four times: the heads see 3 rows, and Q and the heads'
    gradients are those of the heads run on every row."""
    model = small_model()
    obs = batch_of_observations(12)
    obs["task"] = obs["task"][th.tensor([0, 1, 2] * 4)]
    actions = th.rand(12, 2) * 2 - 1
    critic = model.critic
    rows_seen = []
    hooks = [
        head.net.register_forward_hook(lambda _m, args, _out: rows_seen.append(len(args[0])))
        for head in critic.w_heads
    ]
    critic.zero_grad()
    q = critic(obs, actions)
    for hook in hooks:
        hook.remove()
    assert rows_seen == [3, 3]
    sum(q_i.square().sum() for q_i in q).backward()
    grads = [p.grad.clone() for p in critic.w_heads.parameters()]

    critic.zero_grad()
    phi = critic.phi(obs, actions)
    tau = critic.task_input(obs)
    reference = []
    for i, head in enumerate(critic.w_heads):
        out = head.net(tau)  # every row, no deduplication
        reference.append((phi[i] * out[:, :-1]).sum(dim=1, keepdim=True) + out[:, -1:])
    sum(q_i.square().sum() for q_i in reference).backward()
    assert th.allclose(th.cat(q, dim=1), th.cat(reference, dim=1).detach(), atol=1e-6)
    for g, g_reference in zip(grads, critic.w_heads.parameters(), strict=True):
        assert th.allclose(g, g_reference.grad, atol=1e-5)
    assert all(g.abs().sum() > 0 for g in grads)


# ----------------------------------------------------------------------------------------------
# policy_kwargs: SAC's policy arguments, plus the keys, the feature size and independent_phi
# ----------------------------------------------------------------------------------------------

OWN_POLICY_ARGUMENTS = {"state_keys", "task_keys", "feature_dim", "independent_phi"}


def test_policy_arguments_are_sacs_and_four_of_its_own():
    sac = set(inspect.signature(SACPolicy.__init__).parameters)
    base = set(inspect.signature(RepresentationSACPolicy.__init__).parameters)
    assert base == (sac - {"share_features_extractor"}) | (OWN_POLICY_ARGUMENTS - {"task_keys"})
    own = inspect.signature(RepMTPolicy.__init__).parameters
    assert {name for name in own if name not in ("self", "args", "kwargs")} == {
        "state_keys",
        "task_keys",
        "independent_phi",
    }
    assert (own["state_keys"].default, own["task_keys"].default) == (None, None)
    assert own["independent_phi"].default is True  # the base class's (CTRL-SAC's) is False
    # every argument of the base class reaches it through **kwargs
    model = small_model(
        policy_kwargs=dict(
            SMALL_REPMT,
            n_critics=3,
            log_std_init=-1.0,
            activation_fn=th.nn.Tanh,
            optimizer_kwargs={"eps": 1e-5},
        )
    )
    assert len(model.critic.w_heads) == 3 and model.critic.n_phi == 3
    assert any(isinstance(m, th.nn.Tanh) for m in model.critic.phi_net)
    assert model.representation_optimizer.defaults["eps"] == 1e-5


def test_policy_arguments_are_saved_and_loaded(tmp_path):
    kwargs = dict(
        SMALL_REPMT, state_keys=["state"], task_keys=["task", "reference"], independent_phi=False
    )
    model = small_model(policy_kwargs=kwargs)
    saved = model.policy._get_constructor_parameters()
    assert {name: saved[name] for name in OWN_POLICY_ARGUMENTS} == {
        "state_keys": ("state",),
        "task_keys": ("task", "reference"),
        "feature_dim": SMALL_REPMT["feature_dim"],
        "independent_phi": False,
    }
    assert "share_features_extractor" not in saved
    model.save(tmp_path / "m.zip")
    loaded = RepMTSAC.load(tmp_path / "m.zip")
    assert loaded.policy.state_keys == ("state",)
    assert loaded.policy.task_keys == ("task", "reference")
    assert loaded.critic.task_input.output_dim == 4 and loaded.critic.n_phi == 1
    obs, actions = batch_of_observations(), th.rand(8, 2) * 2 - 1
    with th.no_grad():
        for q, q_loaded in zip(
            model.critic(obs, actions), loaded.critic(obs, actions), strict=True
        ):
            assert th.equal(q, q_loaded)
    policy = type(model.policy)(**saved)  # the saved parameters rebuild the same networks
    assert policy.state_dict().keys() == model.policy.state_dict().keys()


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
    model = small_model(
        policy_kwargs=dict(TOY_KEYS, net_arch=[64, 64], feature_dim=32), learning_rate=1e-3
    )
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


# One goal, five steps of 0.5 s: a short horizon that SAC-style learning gets in a few hundred
# updates (the return is at most 5).
EASY_TASK = dict(goals=[(0.5, 0.5)], max_steps=5, dt=0.5)


def evaluate(model, episodes: int = 10) -> float:
    env = Monitor(PointMassTasks(**EASY_TASK))
    env.reset(seed=123)
    mean_return, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    return float(mean_return)


@pytest.mark.slow
def test_learns_an_easy_task():
    """After 800 steps (700 updates) the return clearly beats the untrained one.

    Untrained, the deterministic policy barely moves (return ~0.4-0.9 of at most 5 over seeds
    0-4); trained runs reach ~3.7-4.2. Broken learning (actor, critic or target) stays near the
    untrained return.
    """
    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(**EASY_TASK),
        learning_rate=3e-3,
        learning_starts=100,
        batch_size=64,
        gamma=0.8,
        policy_kwargs=SMALL_REPMT,
        seed=0,
    )
    untrained = evaluate(model)
    model.learn(800)
    trained = evaluate(model)
    assert trained > untrained + 2.0, (untrained, trained)
    assert trained > 3 * untrained, (untrained, trained)


class ChangingTask(gym.Wrapper):
    """The toy env with its task entry changed at step ``at`` of each episode."""

    def __init__(self, env: gym.Env, at: int):
        super().__init__(env)
        self.at, self.steps = at, 0

    def reset(self, **kwargs):
        self.steps = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, *rest = self.env.step(action)
        self.steps += 1
        if self.steps >= self.at:
            obs = {**obs, "task": obs["task"] + 1.0}
        return (obs, *rest)


def test_a_task_that_changes_within_an_episode_is_one_line_error():
    model = small_model(ChangingTask(PointMassTasks(), at=3), learning_starts=10)
    with pytest.raises(ValueError, match=r"task key 'task' of env 0 changed within an episode"):
        model.learn(20)
    # The same env with a fixed task learns.
    small_model(ChangingTask(PointMassTasks(), at=10_000), learning_starts=10).learn(20)


def test_vec_frame_stack_which_sac_accepts_is_refused_at_construction_naming_the_task_key():
    """VecFrameStack stacks the task key too, padded with zeros at each episode's start: SAC
    trains on it, RepMT-SAC refuses it when built (and in set_env and load) rather than stopping
    with the mid-episode error; gymnasium's FrameStackObservation inside the env trains."""
    from gymnasium.wrappers import FrameStackObservation
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    def stacked():
        return VecFrameStack(DummyVecEnv([PointMassTasks]), n_stack=3)

    SAC("MultiInputPolicy", stacked(), learning_starts=10, buffer_size=100).learn(20)
    message = r"RepMTSAC: the env is wrapped in VecFrameStack, .* the task key\(s\) 'task' too"
    with pytest.raises(ValueError, match=message) as error:
        RepMTSAC(stacked(), buffer_size=100, policy_kwargs=SMALL_REPMT)
    assert "\n" not in str(error.value) and "FrameStackObservation" in str(error.value)
    model = small_model(FrameStackObservation(PointMassTasks(), 3), learning_starts=10)
    model.learn(40)  # the stack pads with the reset observation: the task stays fixed
    with pytest.raises(ValueError, match=message):
        model.set_env(stacked())
