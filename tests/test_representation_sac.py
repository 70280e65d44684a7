"""Behaviour RepMTSAC and CTRLSAC share (sb3_repmt/common/representation_sac.py).

Mirrors SB3's own algorithm tests (run, save/load, determinism), plus SAC's parameters, the
frozen representation, fine-tuning, the training step and the logged values.
"""

import inspect
import json
import os
import re
import zipfile

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import FlattenObservation, TimeLimit
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from toy_envs import SMALL, SMALL_REPMT, PointMassTasks, small_policy_kwargs

from sb3_repmt import CTRLSAC, RepMTSAC

ALGOS = [RepMTSAC, CTRLSAC]


def make_model(algo, env=None, **kwargs):
    kwargs = {
        "learning_starts": 50,
        "batch_size": 32,
        "buffer_size": 5_000,
        "seed": 0,
        "policy_kwargs": small_policy_kwargs(algo),
        **kwargs,
    }
    return algo("MultiInputPolicy", env if env is not None else PointMassTasks(), **kwargs)


def snapshot(module: th.nn.Module) -> list[th.Tensor]:
    return [p.detach().clone() for p in module.state_dict().values()]


def unchanged(module: th.nn.Module, before: list[th.Tensor]) -> bool:
    return all(th.equal(a, b) for a, b in zip(snapshot(module), before, strict=True))


def assert_equal_nested(a, b):
    """Equal state dicts, including optimizer states (nested dicts and lists of tensors)."""
    if isinstance(a, th.Tensor):
        assert th.equal(a.cpu(), b.cpu())
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_equal_nested(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_equal_nested(x, y)
    else:
        assert a == b


def sample_observations(n: int = 16, seed: int = 0) -> dict[str, np.ndarray]:
    env = PointMassTasks()
    env.reset(seed=seed)
    env.observation_space.seed(seed)
    return {
        key: np.stack([env.observation_space[key].sample() for _ in range(n)])
        for key in env.observation_space
    }


# ----------------------------------------------------------------------------------------------
# SAC's parameters, and the algorithms' own
# ----------------------------------------------------------------------------------------------

SAC_PARAMETERS = [name for name in inspect.signature(SAC.__init__).parameters if name != "self"]
OWN_PARAMETERS = ["feature_coef", "feature_steps", "contrastive_members"]


@pytest.mark.parametrize("algo", ALGOS)
def test_every_sac_parameter_is_accepted_with_sacs_default_and_at_most_six_are_added(algo):
    parameters = inspect.signature(algo.__init__).parameters
    names = [name for name in parameters if name != "self"]
    assert set(SAC_PARAMETERS) <= set(names)
    added = [name for name in names if name not in SAC_PARAMETERS]
    assert len(added) <= 6
    assert added == OWN_PARAMETERS  # (a new one is an API change: add it here)
    # in SAC's order, so that positional arguments mean what they mean for SAC
    assert [name for name in names if name in SAC_PARAMETERS] == SAC_PARAMETERS
    sac = inspect.signature(SAC.__init__).parameters
    for name in SAC_PARAMETERS:
        if name not in ("policy", "env"):  # optional here: Algo("EnvId-v0")
            assert parameters[name].default == sac[name].default, name
    for name in (*SAC_PARAMETERS, *OWN_PARAMETERS):
        if not name.startswith("_"):
            assert f":param {name}:" in algo.__doc__, name


@pytest.mark.parametrize("algo", ALGOS)
def test_sacs_parameters_reach_the_model_as_they_reach_sac(algo, tmp_path):
    noise = NormalActionNoise(np.zeros(2), 0.1 * np.ones(2))
    kwargs = dict(
        learning_rate=1e-3,
        buffer_size=2_000,
        learning_starts=20,
        batch_size=16,
        tau=0.02,
        gamma=0.9,
        train_freq=(2, "step"),
        gradient_steps=3,
        action_noise=noise,
        replay_buffer_kwargs={"handle_timeout_termination": False},
        ent_coef=0.05,
        target_update_interval=2,
        target_entropy=-1.5,
        use_sde=True,
        sde_sample_freq=4,
        use_sde_at_warmup=True,
        stats_window_size=7,
        tensorboard_log=str(tmp_path),
        verbose=0,
        seed=3,
        device="cpu",
    )
    ours = algo(
        "MultiInputPolicy", PointMassTasks(), policy_kwargs=small_policy_kwargs(algo), **kwargs
    )
    sac = SAC("MultiInputPolicy", PointMassTasks(), **kwargs)
    attributes = {"stats_window_size": "_stats_window_size"}  # (SB3's attribute names)
    for name in ["train_freq", "replay_buffer_class", "action_noise", "target_entropy"] + [
        name for name in kwargs if name not in ("train_freq", "device", "replay_buffer_kwargs")
    ]:
        name = attributes.get(name, name)
        assert getattr(ours, name) == getattr(sac, name), name
    assert ours.device == sac.device == th.device("cpu")
    assert not ours.replay_buffer.handle_timeout_termination
    assert ours.actor.use_sde
    assert float(ours.ent_coef_tensor) == pytest.approx(0.05) and ours.ent_coef_optimizer is None
    ours.learn(40)
    assert ours._n_updates == 3 * (40 - 20) // 2  # gradient_steps per train_freq after the warm-up


@pytest.mark.parametrize("algo", ALGOS)
def test_n_steps_on_dict_observations(algo):
    model = make_model(algo, n_steps=3, gamma=0.9)
    model.learn(100)
    assert model._n_updates > 0
    assert model.replay_buffer.n_steps == 3


def test_n_steps_on_box_observations():
    """n_steps=3 sets up SB3's n-step buffer, and the model learns from its samples (the use of
    each sample's discount gamma^m: test_buffers.py)."""
    env = FlattenObservation(PointMassTasks())
    model = CTRLSAC(
        "MlpPolicy",
        env,
        n_steps=3,
        gamma=0.9,
        learning_starts=50,
        batch_size=32,
        policy_kwargs=SMALL,
        seed=0,
    )
    assert model.n_steps == 3
    assert isinstance(model.replay_buffer, NStepReplayBuffer) and model.replay_buffer.n_steps == 3
    critic = snapshot(model.critic)
    model.learn(120)
    assert model._n_updates == 120 - 50 and not unchanged(model.critic, critic)
    discounts = model.replay_buffer.sample(256).discounts.numpy().ravel()
    m = np.log(discounts) / np.log(0.9)  # the number of rewards each sample sums
    assert np.allclose(m, np.round(m), atol=1e-4) and set(np.round(m)) <= {1, 2, 3}
    assert (np.round(m) == 3).mean() > 0.5  # most windows end neither an episode nor the data


# (a removed option, a value): the lean API refuses them like any unknown argument.
REMOVED_OPTIONS = [
    ("td_updates_phi", False),
    ("contrastive_temperature", 0.5),
    ("temperature", 0.5),
    ("q_target_bounds", (0.0, 10.0)),
    ("actor_loss", "awac"),
    ("awac_temperature", 1.0),
    ("awac_advantage", "target"),
    ("max_grad_norm", 10.0),
    ("policy_delay", 2),
    ("feature_interval", 2),
    ("actor_learning_rate", 1e-4),
]


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name, value", REMOVED_OPTIONS)
def test_removed_constructor_options_are_unknown_arguments(algo, name, value):
    with pytest.raises(TypeError, match=rf"unexpected keyword argument '{name}'"):
        make_model(algo, **{name: value})


# ----------------------------------------------------------------------------------------------
# test_run (as SB3)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("ent_coef", ["auto", 0.01, "auto_0.1"])
def test_run_ent_coef(algo, ent_coef):
    model = make_model(algo, ent_coef=ent_coef)
    model.learn(total_timesteps=70)
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize(
    "train_freq, gradient_steps",
    [(4, 2), ((1, "episode"), -1), ((2, "step"), 1)],
)
def test_run_train_freq(algo, train_freq, gradient_steps):
    env = PointMassTasks(max_steps=20)  # episodes end at 20, 40, 60 steps
    model = make_model(algo, env, train_freq=train_freq, gradient_steps=gradient_steps)
    model.learn(total_timesteps=70)
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
def test_run_n_envs(algo):
    env = make_vec_env(PointMassTasks, n_envs=2, seed=0)
    model = make_model(algo, env, train_freq=2, gradient_steps=2)
    model.learn(total_timesteps=120)
    assert model.num_timesteps == 120
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
def test_learning_starts(algo):
    model = make_model(algo, learning_starts=100)
    model.learn(total_timesteps=80)
    assert model._n_updates == 0
    model.learn(total_timesteps=40, reset_num_timesteps=False)
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
def test_callbacks_progress_bar_tensorboard(algo, tmp_path):
    model = make_model(algo, tensorboard_log=str(tmp_path / "tb"))
    eval_env = TimeLimit(PointMassTasks(max_steps=10), 10)
    callbacks = [
        EvalCallback(eval_env, eval_freq=50, n_eval_episodes=2, log_path=str(tmp_path / "eval")),
        CheckpointCallback(save_freq=80, save_path=str(tmp_path / "ckpt")),
    ]
    model.learn(total_timesteps=100, callback=callbacks, progress_bar=True)
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    assert list((tmp_path / "ckpt").glob("*.zip"))
    runs = os.listdir(tmp_path / "tb")
    assert runs == [f"{algo.__name__}_1"]
    assert any(name.startswith("events.out") for name in os.listdir(tmp_path / "tb" / runs[0]))


@pytest.mark.parametrize("algo", ALGOS)
def test_logged_values(algo, tmp_path):
    model = make_model(algo, PointMassTasks(max_steps=20))  # logs at every episode's end
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(total_timesteps=70, log_interval=1)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in [
        "train/feature_loss",
        "train/feature_accuracy",
        "train/phi_spread",
        "train/critic_loss",
        "train/q_target_max",
        "train/q_pi",
        "train/policy_std",
        "train/actor_loss",
        "train/ent_coef",
        "train/ent_coef_loss",
    ]:
        assert key in header
    # the removed options' logs are gone
    assert not [key for key in header if "grad_norm" in key or "q_target_clipped" in key]


def test_q_target_max_is_the_largest_td_target_of_the_batch():
    """Nothing bounds the TD targets: a target critic that overestimates wildly (every next Q
    about 1e3) shows in the logged maximum."""
    model = make_model(RepMTSAC, gamma=0.9, ent_coef=0.0)
    model.learn(total_timesteps=60)
    with th.no_grad():
        for head in model.critic_target.w_heads:
            head.net[-1].bias.fill_(1e3)
    model.set_logger(configure(None, []))
    model.train(gradient_steps=1, batch_size=16)
    logged = model.logger.name_to_value
    assert 0.9 * 1e3 - 50 < logged["train/q_target_max"] < 0.9 * 1e3 + 50
    assert logged["train/policy_std"] > 0


NAN, INF = float("nan"), float("inf")

# (hyperparameter, a value it refuses): every class of bad input of the constructor.
BAD_HYPERPARAMETERS = [
    # finite floats, in range
    ("feature_coef", NAN),
    ("feature_coef", INF),
    ("feature_coef", -0.5),
    ("tau", -0.1),
    ("tau", 1.5),
    ("tau", NAN),
    ("gamma", 1.01),
    ("gamma", NAN),
    ("learning_rate", -1e-3),
    ("learning_rate", INF),
    ("ent_coef", -0.1),
    ("ent_coef", NAN),
    ("ent_coef", "auto_-1"),
    ("ent_coef", "auto_inf"),
    ("ent_coef", "fixed"),
    ("target_entropy", INF),
    ("target_entropy", "high"),
    # integers: in range, not float, not bool, not str
    ("feature_steps", -1),
    ("feature_steps", 1.5),
    ("feature_steps", 2.0),
    ("feature_steps", True),
    ("feature_steps", "1"),
    ("batch_size", 0),
    ("batch_size", 1),  # no negative for the contrastive loss
    ("batch_size", 32.0),
    ("buffer_size", 0),
    ("learning_starts", -1),
    ("learning_starts", 10.5),
    ("gradient_steps", -2),
    ("train_freq", 0),
    ("train_freq", 1.5),
    ("train_freq", (0, "step")),
    ("train_freq", (1, "epoch")),
    ("n_steps", 0),
    ("n_steps", 3.0),
    ("target_update_interval", 0),
    ("sde_sample_freq", -2),
    ("stats_window_size", 0),
    # choices
    ("contrastive_members", "two"),
]


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name, value", BAD_HYPERPARAMETERS)
def test_bad_hyperparameters_are_refused_at_construction(algo, name, value):
    with pytest.raises(ValueError, match=re.escape(name)) as error:
        make_model(algo, **{name: value})
    message = str(error.value)
    assert "must" in message and "got" in message  # the accepted range and the value


def test_bad_hyperparameter_messages_name_the_value_and_the_range():
    cases = [
        ({"feature_coef": INF}, "feature_coef must be a finite number >= 0, got inf"),
        ({"feature_steps": 1.5}, "feature_steps must be an integer >= 0, got 1.5"),
        ({"batch_size": 0}, "batch_size must be an integer >= 1, got 0"),
        ({"tau": 2.0}, "tau must be a finite number in [0, 1], got 2.0"),
        ({"gradient_steps": -2}, "gradient_steps must be an integer >= 0 or -1, got -2"),
        ({"contrastive_members": "two"}, "contrastive_members must be one of ['all', 'one']"),
    ]
    for kwargs, expected in cases:
        with pytest.raises(ValueError, match=re.escape(expected)):
            make_model(RepMTSAC, **kwargs)


BAD_POLICY_KWARGS = [
    ("feature_dim", 0),
    ("feature_dim", -4),
    ("feature_dim", 16.5),
    ("feature_dim", 16.0),
    ("feature_dim", True),
    ("n_critics", 0),
    ("net_arch", [32, 0]),
    ("net_arch", [32.5]),
    ("net_arch", "big"),
    ("net_arch", {"pi": [32]}),
    ("net_arch", {"pi": [32], "qf": [-1]}),
    ("log_std_init", NAN),
    ("clip_mean", INF),
]


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name, value", BAD_POLICY_KWARGS)
def test_bad_policy_kwargs_are_refused_at_construction(algo, name, value):
    policy = algo.default_policy
    with pytest.raises(ValueError, match=rf"{policy}: policy_kwargs\['{name}'\].* must .*got"):
        make_model(algo, policy_kwargs={**small_policy_kwargs(algo), name: value})


@pytest.mark.parametrize("algo", ALGOS)
def test_removed_policy_kwargs_are_refused_at_construction(algo):
    # an unknown key, or one that 0.1 had, is the policy's TypeError naming it
    for name, value in [("no_such_option", 1), ("state_block_dim", 6), ("mu_arch", None)]:
        with pytest.raises(TypeError, match=f"unexpected keyword argument '{name}'"):
            make_model(algo, policy_kwargs={**small_policy_kwargs(algo), name: value})


@pytest.mark.parametrize("algo", ALGOS)
def test_numpy_and_edge_values_are_accepted(algo):
    model = make_model(
        algo,
        batch_size=np.int64(32),
        buffer_size=np.int32(5_000),
        learning_starts=np.int64(50),
        feature_steps=np.int64(2),
        feature_coef=np.float32(0.5),
        tau=1.0,
        gamma=0.0,
        train_freq=[np.int64(2), "step"],  # a yaml list
        gradient_steps=-1,
        ent_coef="auto_0.5",
        target_entropy=np.float32(-1.0),
        policy_kwargs={
            **small_policy_kwargs(algo),
            "feature_dim": np.int64(8),
            "net_arch": (16,),
            "n_critics": 3,
        },
    )
    assert type(model.batch_size) is int and model.feature_steps == 2
    assert model.train_freq.frequency == 2 and type(model.train_freq.frequency) is int
    assert model.critic.feature_dim == 8 and len(model.critic.w_heads) == 3
    model.learn(total_timesteps=70)
    assert model._n_updates > 0


# ----------------------------------------------------------------------------------------------
# save / load (as SB3)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_save_load(algo, tmp_path):
    model = make_model(algo)
    model.learn(total_timesteps=80)
    obs = sample_observations()
    actions, _ = model.predict(obs, deterministic=True)
    params = model.get_parameters()
    assert "policy.representation_optimizer" in params
    assert params["policy.representation_optimizer"]["state"]  # Adam moments are saved

    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")
    assert loaded.device == th.device("cpu")
    assert_equal_nested(loaded.get_parameters(), params)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    # The module aliases are not pickled a second time into the zip's data.
    assert loaded.mu is loaded.policy.mu
    assert loaded.representation_optimizer is loaded.policy.representation_optimizer

    # set_env, then training goes on with the restored optimizer states.
    loaded.set_env(PointMassTasks())
    loaded.learn(total_timesteps=40, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates


def critic_values(model, obs: dict[str, np.ndarray], actions: np.ndarray) -> th.Tensor:
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with th.no_grad():
        actions_tensor = th.as_tensor(actions)
        return th.cat(
            [
                *model.critic(obs_tensor, actions_tensor),
                *model.critic_target(obs_tensor, actions_tensor),
            ],
            dim=1,
        )


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("fine_tuned", [False, True], ids=["pretrained", "fine_tuned"])
def test_a_saved_and_loaded_model_predicts_the_same(algo, fine_tuned, tmp_path):
    """The loaded model acts as the saved one (deterministic actions, and stochastic ones from
    the same seed), its critics and target critics give the same values, and its own
    hyperparameters and frozen state are the saved ones; again after a second save."""
    model = make_model(algo, feature_coef=0.5, feature_steps=2, contrastive_members="all")
    model.learn(total_timesteps=80)
    if fine_tuned:
        model.fine_tune(PointMassTasks(goals=[(0.3, -0.3)]), 80, learning_starts=50)
    obs = sample_observations(64, seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (64, 2)).astype(np.float32)

    def behaviour(m):
        th.manual_seed(5)
        stochastic = m.predict(obs, deterministic=False)[0]
        return m.predict(obs, deterministic=True)[0], stochastic, critic_values(m, obs, actions)

    expected = behaviour(model)
    model.save(tmp_path / "first.zip")
    loaded = algo.load(tmp_path / "first.zip")
    loaded.save(tmp_path / "second.zip")
    for again in (loaded, algo.load(tmp_path / "second.zip")):
        deterministic, stochastic, q = behaviour(again)
        np.testing.assert_array_equal(deterministic, expected[0])
        np.testing.assert_array_equal(stochastic, expected[1])
        assert th.equal(q, expected[2])
        assert (again.feature_coef, again.feature_steps, again.contrastive_members) == (
            0.5,
            2,
            "all",
        )
        assert again.representation_frozen is fine_tuned
        recipe = (algo.default_recipe if fine_tuned else None, again.recipe)
        assert recipe[0] == recipe[1]  # the recipe applied, saved
        awac = 0.1 if fine_tuned and algo is RepMTSAC else None
        assert again.awac_temperature == awac
    assert not np.array_equal(expected[0], expected[1])  # the stochastic actions are sampled


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory):
    """One small saved model file of each algorithm, learned for a few updates."""
    folder = tmp_path_factory.mktemp("models")
    paths = {}
    for name, model in [
        ("repmt_sac", make_model(RepMTSAC)),
        ("ctrl_sac", make_model(CTRLSAC)),
        (
            "sac",
            SAC(
                "MultiInputPolicy",
                PointMassTasks(),
                buffer_size=1_000,
                seed=0,
                policy_kwargs=dict(net_arch=[32, 32]),
            ),
        ),
    ]:
        model.learn(total_timesteps=60)
        model.save(folder / f"{name}.zip")
        paths[name] = folder / f"{name}.zip"
    return paths


@pytest.mark.parametrize(
    "algo, held, load_with",
    [
        (RepMTSAC, "ctrl_sac", "sb3_repmt.CTRLSAC.load"),
        (CTRLSAC, "repmt_sac", "sb3_repmt.RepMTSAC.load"),
        (RepMTSAC, "sac", "stable_baselines3.SAC.load"),
        (CTRLSAC, "sac", "stable_baselines3.SAC.load"),
    ],
)
@pytest.mark.parametrize("suffix", [True, False])
def test_load_of_another_algorithm_names_the_class_to_use(
    algo, held, load_with, suffix, saved_models
):
    path = saved_models[held] if suffix else saved_models[held].with_suffix("")  # SB3 adds .zip
    with pytest.raises(
        ValueError, match=re.escape(f"holds a {held} model; load it with {load_with}")
    ):
        algo.load(path if suffix else str(path))


@pytest.mark.parametrize("algo", ALGOS)
def test_load_of_its_own_files_and_file_objects(algo, saved_models):
    name = {RepMTSAC: "repmt_sac", CTRLSAC: "ctrl_sac"}[algo]
    path = saved_models[name]
    for source in (path, str(path), str(path.with_suffix(""))):
        assert type(algo.load(source)) is algo
    with open(path, "rb") as file:  # a file object: SB3's load, unchecked
        assert type(algo.load(file)) is algo

    class Subclass(algo):
        pass

    assert type(Subclass.load(path)) is Subclass  # a subclass loads its base's files


@pytest.mark.parametrize("algo", ALGOS)
def test_load_validates_the_hyperparameters_it_replaces(algo, saved_models):
    name = {RepMTSAC: "repmt_sac", CTRLSAC: "ctrl_sac"}[algo]
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1, got 0"):
        algo.load(saved_models[name], batch_size=0)
    with pytest.raises(ValueError, match="feature_coef must be a finite number >= 0"):
        algo.load(saved_models[name], feature_coef=NAN)
    assert algo.load(saved_models[name], batch_size=np.int64(8)).batch_size == 8


def saved_data(path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


@pytest.mark.parametrize("algo", ALGOS)
def test_get_set_parameters(algo):
    model = make_model(algo)
    model.learn(total_timesteps=70)
    other = make_model(algo, seed=1)
    obs = sample_observations()
    assert not np.array_equal(
        other.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
    other.set_parameters(model.get_parameters(), exact_match=True)
    np.testing.assert_array_equal(
        other.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )
    assert_equal_nested(other.get_parameters(), model.get_parameters())


@pytest.mark.parametrize("algo", ALGOS)
def test_policy_save_load(algo, tmp_path):
    model = make_model(algo)
    model.learn(total_timesteps=70)
    obs = sample_observations()
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    np.testing.assert_array_equal(
        policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
    )


# ----------------------------------------------------------------------------------------------
# determinism (as SB3)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_deterministic_training(algo):
    results = []
    for _ in range(2):
        model = make_model(algo, seed=7)
        model.learn(total_timesteps=80)
        env = PointMassTasks()
        obs, _ = env.reset(seed=0)
        actions = [model.predict(obs, deterministic=False)[0] for _ in range(5)]
        results.append((snapshot(model.policy), actions))
    (params_a, actions_a), (params_b, actions_b) = results
    assert all(th.equal(a, b) for a, b in zip(params_a, params_b, strict=True))
    np.testing.assert_array_equal(actions_a, actions_b)


# ----------------------------------------------------------------------------------------------
# freeze_representation (Algorithm 2)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_frozen_representation_stays_frozen(algo, tmp_path):
    model = make_model(algo)
    model.learn(total_timesteps=70)
    assert not unchanged(model.critic_target.phi_net, snapshot(model.critic.phi_net))  # lags phi

    model.freeze_representation()
    assert model.representation_frozen
    assert unchanged(model.critic_target.phi_net, snapshot(model.critic.phi_net))  # set to phi
    frozen = {
        "phi": snapshot(model.critic.phi_net),
        "mu": snapshot(model.mu),
        "phi_target": snapshot(model.critic_target.phi_net),
    }
    trained = {
        "w": (model.critic.w_heads, snapshot(model.critic.w_heads)),
        "w_target": (model.critic_target.w_heads, snapshot(model.critic_target.w_heads)),
        "actor": (model.actor, snapshot(model.actor)),
    }
    updates = model._n_updates
    model.learn(total_timesteps=70, reset_num_timesteps=False)
    assert model._n_updates > updates
    assert unchanged(model.critic.phi_net, frozen["phi"])
    assert unchanged(model.mu, frozen["mu"])
    assert unchanged(model.critic_target.phi_net, frozen["phi_target"])
    for name, (module, before) in trained.items():
        assert not unchanged(module, before), f"{name} did not train"

    # The flag survives save/load (requires_grad is not saved: it is re-applied).
    model.save(tmp_path / "frozen.zip")
    loaded = algo.load(tmp_path / "frozen.zip", env=PointMassTasks())
    assert loaded.representation_frozen
    assert not any(p.requires_grad for p in loaded.critic.phi_net.parameters())
    assert not any(p.requires_grad for p in loaded.mu.parameters())
    loaded.learn(total_timesteps=60)
    assert unchanged(loaded.critic.phi_net, frozen["phi"])
    assert unchanged(loaded.mu, frozen["mu"])
    assert unchanged(loaded.critic_target.phi_net, frozen["phi_target"])

    loaded.unfreeze_representation()
    assert all(p.requires_grad for p in loaded.critic.phi_net.parameters())
    loaded.learn(total_timesteps=60)
    assert not unchanged(loaded.critic.phi_net, frozen["phi"])
    assert not unchanged(loaded.mu, frozen["mu"])
    assert not unchanged(loaded.critic_target.phi_net, frozen["phi_target"])


@pytest.mark.parametrize("algo", ALGOS)
def test_frozen_representation_turns_the_feature_loss_off(algo):
    model = make_model(algo)
    model.learn(total_timesteps=60)
    model.freeze_representation()
    model.set_logger(configure(None, []))
    model.train(gradient_steps=2, batch_size=16)
    logged = model.logger.name_to_value
    assert "train/critic_loss" in logged
    assert "train/phi_spread" in logged
    assert "train/feature_loss" not in logged


# ----------------------------------------------------------------------------------------------
# fine_tune
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_fine_tune_after_load_gets_fresh_warmup(algo, tmp_path):
    model = make_model(algo, learning_starts=60)
    model.learn(total_timesteps=100)
    model.save(tmp_path / "pretrained.zip")

    new_tasks = PointMassTasks(goals=[(1.0, -1.0)])
    loaded = algo.load(tmp_path / "pretrained.zip", env=new_tasks)
    # What SB3 leaves: an empty buffer, but num_timesteps already past learning_starts.
    assert loaded.replay_buffer.size() == 0 and loaded.num_timesteps > loaded.learning_starts
    phi = snapshot(loaded.critic.phi_net)
    updates = loaded._n_updates

    loaded.fine_tune(None, total_timesteps=90, learning_starts=70)  # the default recipe
    assert loaded.representation_frozen
    assert loaded.num_timesteps == 90
    assert loaded.replay_buffer.size() == 90
    assert loaded._n_updates - updates == 90 - 70  # one update per step after the warm-up
    assert loaded.learning_starts == 60  # restored
    assert unchanged(loaded.critic.phi_net, phi)
    assert np.all(
        loaded.replay_buffer.observations["task"][:90] == np.array([1.0, -1.0], np.float32)
    )


def test_fine_tune_warmup_is_the_policy_acting():
    model = make_model(RepMTSAC)
    model.learn(total_timesteps=60)
    calls = []
    predict = model.predict
    model.predict = lambda *args, **kwargs: calls.append(1) or predict(*args, **kwargs)
    model.fine_tune(PointMassTasks(), total_timesteps=40, learning_starts=40)
    assert len(calls) == 40  # every warm-up action comes from the pretrained policy
    assert type(model) is RepMTSAC  # the warm-up subclass is gone again


def test_fine_tune_new_env_resets_buffer_and_allows_other_n_envs():
    model = make_model(RepMTSAC)
    model.learn(total_timesteps=60)
    model.fine_tune(
        make_vec_env(PointMassTasks, n_envs=2),
        total_timesteps=80,
        learning_starts=50,
        recipe="trained_awac",
    )
    assert model.n_envs == 2
    assert not model.representation_frozen
    assert model.replay_buffer.size() == 40  # 80 steps in 2 envs
    with pytest.raises(ValueError, match=r"unknown fine-tuning recipe 'expert'.*frozen_awac"):
        model.fine_tune(None, total_timesteps=10, recipe="expert")


def test_a_fine_tuning_refused_for_its_env_leaves_the_model_as_it_was():
    model = make_model(RepMTSAC)
    with pytest.raises(Exception, match="NoSuchEnv"):
        model.fine_tune("NoSuchEnv-v0", total_timesteps=100)
    assert model.awac_temperature is None and not model.representation_frozen


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("recipe", ["frozen_awac", "frozen_sac"])
def test_frozen_recipes_keep_the_representation_bit_identical(algo, recipe, tmp_path):
    model = make_model(algo, learning_starts=50)
    model.learn(total_timesteps=70)
    model.save(tmp_path / "pretrained.zip")
    loaded = algo.load(tmp_path / "pretrained.zip", env=PointMassTasks(goals=[(1.0, -1.0)]))
    frozen = {
        "phi": snapshot(loaded.critic.phi_net),
        "mu": snapshot(loaded.mu),
        "phi_target": snapshot(loaded.critic.phi_net),
    }
    heads = snapshot(loaded.critic.w_heads)
    actor = snapshot(loaded.actor)
    loaded.fine_tune(None, total_timesteps=90, recipe=recipe, learning_starts=60)
    assert loaded.awac_temperature == (0.1 if recipe == "frozen_awac" else None)  # kept
    assert not unchanged(loaded.critic.w_heads, heads) and not unchanged(loaded.actor, actor)
    loaded.save(tmp_path / "finetuned.zip")
    reloaded = algo.load(tmp_path / "finetuned.zip")
    for model_ in (loaded, reloaded):
        assert model_.representation_frozen
        assert unchanged(model_.critic.phi_net, frozen["phi"])
        assert unchanged(model_.mu, frozen["mu"])
        assert unchanged(model_.critic_target.phi_net, frozen["phi_target"])


# ----------------------------------------------------------------------------------------------
# The training step
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_without_the_feature_loss_phi_learns_from_the_td_loss_alone(algo):
    """feature_steps=0: the TD loss still trains phi (and the heads); mu, trained by the
    contrastive loss only, does not move, and no feature loss is logged."""
    model = make_model(algo, feature_steps=0)
    model.learn(total_timesteps=50)  # fill the buffer, no update yet
    phi, mu, w = (
        snapshot(model.critic.phi_net),
        snapshot(model.mu),
        snapshot(model.critic.w_heads),
    )
    model.set_logger(configure(None, []))
    model.train(gradient_steps=5, batch_size=32)
    assert not unchanged(model.critic.phi_net, phi)
    assert unchanged(model.mu, mu)
    assert not unchanged(model.critic.w_heads, w)
    assert "train/feature_loss" not in model.logger.name_to_value


@pytest.mark.parametrize("feature_steps", [1, 3])
def test_feature_steps_per_gradient_step(feature_steps):
    model = make_model(RepMTSAC, feature_steps=feature_steps)
    model.learn(total_timesteps=50)
    model.train(gradient_steps=4, batch_size=32)
    mu_weight = next(model.mu.parameters())
    assert model.representation_optimizer.state[mu_weight]["step"].item() == 4 * feature_steps


@pytest.mark.parametrize("members", ["all", "one"])
def test_contrastive_members(members, monkeypatch):
    """With one phi per critic, "all" fits every phi at each step, "one" one phi per step, in
    turn (the TD loss trains every phi at every step either way)."""
    from sb3_repmt.common import representation_sac

    model = make_model(RepMTSAC, contrastive_members=members)
    assert model.critic.n_phi == 2
    model.learn(total_timesteps=50)  # fill the buffer, no update yet
    seen = []
    original = representation_sac.contrastive_loss

    def spy(phi, mu):
        with th.no_grad():  # the (n_phi, B, d) features of this step's batch
            full = model.critic.phi(batch["obs"], batch["actions"])
        if phi.shape == full.shape:
            seen.append("all" if th.equal(phi, full) else None)
        else:
            seen.append([k for k in range(2) if th.equal(phi, full[k])])
        return original(phi, mu)

    batch = {}
    sample = model.replay_buffer.sample

    def record(*args, **kwargs):
        samples = sample(*args, **kwargs)
        batch.update(obs=samples.observations, actions=samples.actions)
        return samples

    model.replay_buffer.sample = record
    monkeypatch.setattr(representation_sac, "contrastive_loss", spy)
    for _ in range(4):
        model.train(gradient_steps=1, batch_size=32)
    if members == "all":
        assert seen == ["all"] * 4
    else:
        assert seen == [[0], [1], [0], [1]]


def test_contrastive_members_has_no_effect_with_a_shared_phi(monkeypatch):
    from sb3_repmt.common import representation_sac

    model = make_model(
        RepMTSAC,
        contrastive_members="one",
        policy_kwargs={**SMALL_REPMT, "independent_phi": False},
    )
    assert model.critic.n_phi == 1
    model.learn(total_timesteps=50)  # fill the buffer, no update yet
    shapes = []
    original = representation_sac.contrastive_loss

    def spy(phi, mu):
        shapes.append(tuple(phi.shape))
        return original(phi, mu)

    monkeypatch.setattr(representation_sac, "contrastive_loss", spy)
    model.train(gradient_steps=3, batch_size=32)
    # every step fits the one shared phi, (1, batch, features): no member is picked out of it
    assert shapes == [(1, 32, model.critic.feature_dim)] * 3


def test_learning_rate_schedule_reaches_every_optimizer():
    model = make_model(RepMTSAC, learning_rate=lambda progress: 1e-3 * progress)
    model.learn(total_timesteps=70)
    for optimizer in (
        model.actor.optimizer,
        model.critic.optimizer,
        model.representation_optimizer,
        model.ent_coef_optimizer,
    ):
        assert optimizer.param_groups[0]["lr"] < 1e-3


def test_one_batch_per_gradient_step():
    """The feature, TD, actor and temperature losses of a gradient step share one sample."""
    model = make_model(RepMTSAC, feature_steps=2)
    model.learn(total_timesteps=50)
    sample = model.replay_buffer.sample
    calls = []
    model.replay_buffer.sample = lambda *args, **kwargs: calls.append(1) or sample(*args, **kwargs)
    model.train(gradient_steps=3, batch_size=32)
    assert len(calls) == 3
    assert isinstance(model, SAC)


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("algo", ALGOS)
def test_cuda(algo, tmp_path):
    model = make_model(algo, device="cuda")
    model.learn(total_timesteps=70)
    assert model.critic.phi_net[0].weight.is_cuda and model.mu.mu_net[0].weight.is_cuda
    model.save(tmp_path / "cuda.zip")
    loaded = algo.load(tmp_path / "cuda.zip", device="cpu")
    np.testing.assert_allclose(
        loaded.predict(sample_observations(), deterministic=True)[0],
        model.predict(sample_observations(), deterministic=True)[0],
        atol=1e-5,
    )


# ----------------------------------------------------------------------------------------------
# The AWAC actor step (awac_temperature, set by the fine-tuning recipes)
# ----------------------------------------------------------------------------------------------


def awac_gap_after_training(rewards: tuple[float, float]) -> tuple[float, dict]:
    """One state, two replay actions that end the episode with the given rewards; after 20 AWAC
    steps (temperature 1, a frozen representation, the critic's learning rate 0), the
    log-likelihood of the second action minus that of the first, and the last logs."""
    model = make_model(RepMTSAC, learning_rate=1e-2)
    model.learn(total_timesteps=60)
    model.freeze_representation()
    model.awac_temperature = 1.0
    obs = sample_observations(1)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    first, second = th.tensor([[0.5, 0.5]]), th.tensor([[-0.5, -0.5]])
    buffer = model.replay_buffer
    buffer.reset()
    for action, reward in zip((first, second), rewards, strict=True):
        buffer.add(obs, obs, action.numpy(), np.array([reward]), np.ones(1), [{}])
    model.set_logger(configure(None, []))
    model._update_learning_rate = lambda optimizers: None  # (lr 1e-2 for every network)
    for group in model.critic.optimizer.param_groups:
        group["lr"] = 0.0
    critic = snapshot(model.critic)
    np.random.seed(0)  # the same minibatches for every call
    for _ in range(20):
        model.train(gradient_steps=1, batch_size=2)
    assert unchanged(model.critic, critic)
    with th.no_grad():
        mean, log_std, kwargs = model.actor.get_action_dist_params(obs_tensor)
        dist = model.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
        gap = (dist.log_prob(second) - dist.log_prob(first)).item()
    return gap, dict(model.logger.name_to_value)


def test_awac_ranks_replay_actions_by_what_they_earned(monkeypatch):
    # Rewards (0, 3) against (3, 0) for the same two terminal replay actions: the advantage is
    # the TD target (here the reward) minus min_i Q_i(s, a_pi), so the rewarded action gains
    # likelihood whatever the (fixed) critic thinks of it. (Unclipped weights: with both at the
    # clip, AWAC would be plain behaviour cloning of the two actions.)
    from sb3_repmt.common import recipes

    monkeypatch.setattr(recipes, "AWAC_MAX_WEIGHT", 1e12)
    second_rewarded, logs = awac_gap_after_training((0.0, 3.0))
    first_rewarded, _ = awac_gap_after_training((3.0, 0.0))
    assert second_rewarded > first_rewarded + 1.0
    assert "train/awac_weight" in logs and "train/advantage" in logs


def test_awac_weights_are_clipped():
    from sb3_repmt.common.recipes import AWAC_MAX_WEIGHT

    model = make_model(RepMTSAC)
    model.learn(total_timesteps=60)
    model.awac_temperature = 1e-6  # every positive advantage would give an enormous weight
    model.set_logger(configure(None, []))
    model.train(gradient_steps=1, batch_size=32)
    weight = model.logger.name_to_value["train/awac_weight"]
    assert 0 <= weight <= AWAC_MAX_WEIGHT and np.isfinite(
        model.logger.name_to_value["train/actor_loss"]
    )


def test_the_sac_actor_step_is_used_without_an_awac_temperature(monkeypatch):
    model = make_model(RepMTSAC)
    assert model.awac_temperature is None
    model.learn(total_timesteps=50)
    from sb3_repmt.common import representation_sac

    calls = []
    monkeypatch.setattr(representation_sac, "awac_weights", lambda *args: calls.append(1))
    model.set_logger(configure(None, []))
    model.train(gradient_steps=2, batch_size=32)
    assert calls == [] and "train/awac_weight" not in model.logger.name_to_value


@pytest.mark.parametrize("algo", [*ALGOS, SAC])
def test_gradient_steps_zero_collects_without_training_as_in_sb3(algo):
    """SB3's gradient_steps=0: the model collects transitions and makes no update."""
    if algo is SAC:
        model = SAC("MultiInputPolicy", PointMassTasks(), learning_starts=10, gradient_steps=0)
    else:
        model = make_model(algo, learning_starts=10, gradient_steps=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(60)
    assert model.replay_buffer.size() == 60 and model._n_updates == 0
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


@pytest.mark.parametrize("algo", ALGOS)
def test_load_takes_the_policy_kwargs_given_to_the_constructor_as_sb3s_sac_does(algo, tmp_path):
    """SB3's load(policy_kwargs=...) accepts the model's own: for SAC the dict given to its
    constructor is that (SAC writes use_sde into it); here too, though the model resolved its
    observation keys into a copy and the file holds them as lists."""
    sac_kwargs = {"net_arch": [16]}
    sac = SAC("MultiInputPolicy", PointMassTasks(), policy_kwargs=sac_kwargs, learning_starts=10)
    sac.learn(20)
    sac.save(tmp_path / "sac.zip")
    SAC.load(tmp_path / "sac.zip", env=PointMassTasks(), policy_kwargs=sac_kwargs)
    given = dict(small_policy_kwargs(algo))  # (the toy's keys as tuples, for RepMT-SAC)
    model = make_model(algo, policy_kwargs=given)
    model.learn(60)
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", env=PointMassTasks(), policy_kwargs=given)
    assert loaded.policy.feature_dim == model.policy.feature_dim
    with pytest.raises(ValueError, match="do not equal the stored policy kwargs"):
        algo.load(tmp_path / "model.zip", policy_kwargs={**given, "feature_dim": 4})
