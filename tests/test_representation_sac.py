"""Behaviour RepMTSAC and CTRLSAC share (sb3_repmt/common/representation_sac.py).

Mirrors SB3's own algorithm tests (run, save/load, determinism), plus the frozen representation,
fine-tuning, the training-step options and the logged values.
"""

import json
import os
import re
import zipfile

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from toy_envs import SMALL, PointMassTasks

from sb3_repmt import CTRLSAC, RepMTSAC

ALGOS = [RepMTSAC, CTRLSAC]


def make_model(algo, env=None, **kwargs):
    kwargs = {
        "learning_starts": 50,
        "batch_size": 32,
        "buffer_size": 5_000,
        "seed": 0,
        "policy_kwargs": SMALL,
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
# test_run (as SB3)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("ent_coef", ["auto", 0.01, "auto_0.1"])
def test_run_ent_coef(algo, ent_coef):
    model = make_model(algo, ent_coef=ent_coef)
    model.learn(total_timesteps=150)
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize(
    "train_freq, gradient_steps",
    [(4, 2), ((1, "episode"), -1), ((2, "step"), 1)],
)
def test_run_train_freq(algo, train_freq, gradient_steps):
    model = make_model(algo, train_freq=train_freq, gradient_steps=gradient_steps)
    model.learn(total_timesteps=150)
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
def test_run_n_envs(algo):
    env = make_vec_env(PointMassTasks, n_envs=2, seed=0)
    model = make_model(algo, env, train_freq=2, gradient_steps=2)
    model.learn(total_timesteps=200)
    assert model.num_timesteps == 200
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
def test_learning_starts(algo):
    model = make_model(algo, learning_starts=200)
    model.learn(total_timesteps=150)
    assert model._n_updates == 0
    model.learn(total_timesteps=100, reset_num_timesteps=False)
    assert model._n_updates > 0


@pytest.mark.parametrize("algo", ALGOS)
def test_callbacks_progress_bar_tensorboard(algo, tmp_path):
    model = make_model(algo, tensorboard_log=str(tmp_path / "tb"))
    eval_env = TimeLimit(PointMassTasks(max_steps=10), 10)
    callbacks = [
        EvalCallback(eval_env, eval_freq=60, n_eval_episodes=2, log_path=str(tmp_path / "eval")),
        CheckpointCallback(save_freq=100, save_path=str(tmp_path / "ckpt")),
    ]
    model.learn(total_timesteps=120, callback=callbacks, progress_bar=True)
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    assert list((tmp_path / "ckpt").glob("*.zip"))
    runs = os.listdir(tmp_path / "tb")
    assert runs == [f"{algo.__name__}_1"]
    assert any(name.startswith("events.out") for name in os.listdir(tmp_path / "tb" / runs[0]))


@pytest.mark.parametrize("algo", ALGOS)
def test_logged_values(algo, tmp_path):
    model = make_model(algo)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(total_timesteps=150, log_interval=1)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in [
        "train/feature_loss",
        "train/feature_accuracy",
        "train/phi_spread",
        "train/critic_loss",
        "train/actor_loss",
        "train/ent_coef",
        "train/ent_coef_loss",
    ]:
        assert key in header


NAN, INF = float("nan"), float("inf")

# (hyperparameter, a value it refuses): every class of bad input of the constructor.
BAD_HYPERPARAMETERS = [
    # finite floats, in range
    ("contrastive_temperature", NAN),
    ("contrastive_temperature", INF),
    ("contrastive_temperature", 0.0),
    ("contrastive_temperature", -1.0),
    ("feature_coef", NAN),
    ("feature_coef", INF),
    ("feature_coef", -0.5),
    ("awac_temperature", NAN),
    ("awac_temperature", 0.0),
    ("awac_advantage", "mc"),
    ("max_grad_norm", 0.0),
    ("max_grad_norm", -1.0),
    ("max_grad_norm", NAN),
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
    ("gradient_steps", 0),
    ("gradient_steps", -2),
    ("train_freq", 0),
    ("train_freq", 1.5),
    ("train_freq", (0, "step")),
    ("train_freq", (1, "epoch")),
    ("target_update_interval", 0),
    ("policy_delay", 0),
    ("policy_delay", 2.0),
    ("feature_interval", 0),
    ("feature_interval", 1.5),
    ("sde_sample_freq", -2),
    ("stats_window_size", 0),
    # choices and ranges
    ("actor_loss", "ppo"),
    ("contrastive_members", "two"),
    ("q_target_bounds", (1.0, 0.0)),
    ("q_target_bounds", (NAN, 1.0)),
    ("q_target_bounds", "tight"),
]


@pytest.mark.parametrize("algo", ALGOS)
def test_max_grad_norm_clips_what_each_optimizer_steps_with(algo):
    """Every optimizer steps with gradients of norm <= max_grad_norm, and the norms before
    clipping (above it here: the bound is tiny) are logged; without the option they are larger."""

    def step_norms(model):
        norms = {}
        for name, optimizer in (
            ("critic", model.critic.optimizer),
            ("representation", model.representation_optimizer),
            ("actor", model.actor.optimizer),
        ):
            original = optimizer.step

            def step(*args, _name=name, _opt=optimizer, _original=original, **kwargs):
                grads = [
                    p.grad for g in _opt.param_groups for p in g["params"] if p.grad is not None
                ]
                norms.setdefault(_name, []).append(
                    th.linalg.vector_norm(
                        th.stack([th.linalg.vector_norm(g) for g in grads])
                    ).item()
                )
                return _original(*args, **kwargs)

            optimizer.step = step
        model.learn(120)
        return norms

    bound = 1e-3
    clipped_model = make_model(algo, max_grad_norm=bound)
    clipped = step_norms(clipped_model)
    free = step_norms(make_model(algo))
    for name in ("critic", "representation", "actor"):
        assert clipped[name] and max(clipped[name]) <= bound * (1 + 1e-4), name
        assert max(free[name]) > 10 * bound, name
    clipped_model.train(gradient_steps=1, batch_size=32)
    for name in ("critic", "representation", "actor"):
        assert clipped_model.logger.name_to_value[f"train/grad_norm_{name}"] > bound, name


@pytest.mark.parametrize("algo", ALGOS)
def test_policy_delay_updates_the_actor_once_every_k_critic_steps(algo, tmp_path):
    """policy_delay=3: the critic and phi/mu step at every gradient step, the actor and alpha at
    every third (counted across train() calls); the setting survives save and load."""
    model = make_model(algo, policy_delay=3)
    model.learn(60)  # fills the buffer past learning_starts
    counts = {"critic": 0, "representation": 0, "actor": 0, "ent_coef": 0}
    optimizers = {
        "critic": model.critic.optimizer,
        "representation": model.representation_optimizer,
        "actor": model.actor.optimizer,
        "ent_coef": model.ent_coef_optimizer,
    }
    for name, optimizer in optimizers.items():
        original = optimizer.step

        def step(*args, _name=name, _original=original, **kwargs):
            counts[_name] += 1
            return _original(*args, **kwargs)

        optimizer.step = step
    start = model._n_updates
    for _ in range(4):
        model.train(gradient_steps=3, batch_size=32)
    assert counts["critic"] == counts["representation"] == 12
    assert counts["actor"] == counts["ent_coef"] == 4
    assert model._n_updates == start + 12
    actor_before = snapshot(model.actor)
    # one gradient step off the actor's turn: the actor does not move, the critic does
    model._n_updates = 3 * (model._n_updates // 3) + 1
    critic_before = snapshot(model.critic)
    model.train(gradient_steps=1, batch_size=32)
    assert unchanged(model.actor, actor_before) and not unchanged(model.critic, critic_before)
    model.save(tmp_path / "model.zip")
    assert algo.load(tmp_path / "model.zip").policy_delay == 3


@pytest.mark.parametrize("algo", ALGOS)
def test_feature_interval_fits_the_contrastive_loss_once_every_k_steps(algo, tmp_path):
    """feature_interval=2: mu moves and the contrastive loss is fitted at every second gradient
    step (counted across train() calls), phi and the heads at every step; the phis take their
    contrastive turns in order over those steps; the setting survives save and load."""
    model = make_model(algo, feature_interval=2)
    model.learn(60)  # fills the buffer past learning_starts
    moved = []
    members = []
    original = model._contrastive_member

    def member(update, _original=original):
        members.append(_original(update))
        return members[-1]

    model._contrastive_member = member
    model._n_updates = 0
    for _ in range(6):
        mu_before, phi_before = snapshot(model.mu), snapshot(model.critic.phi_net)
        model.train(gradient_steps=1, batch_size=32)
        assert not unchanged(model.critic.phi_net, phi_before)
        moved.append(not unchanged(model.mu, mu_before))
    assert moved == [True, False, True, False, True, False]
    if model.critic.n_phi > 1 and model.contrastive_members == "one":
        # the next phi's turn at each contrastive step, not the same phi every time
        assert members[0] != members[2] and members[2] != members[4]
    model.save(tmp_path / "model.zip")
    assert algo.load(tmp_path / "model.zip").feature_interval == 2


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name, value", BAD_HYPERPARAMETERS)
def test_bad_hyperparameters_are_refused_at_construction(algo, name, value):
    with pytest.raises(ValueError, match=re.escape(name)) as error:
        make_model(algo, **{name: value})
    message = str(error.value)
    assert "must" in message and "got" in message  # the accepted range and the value


def test_bad_hyperparameter_messages_name_the_value_and_the_range():
    cases = [
        (
            {"contrastive_temperature": NAN},
            "contrastive_temperature must be a finite number > 0, got nan",
        ),
        ({"feature_coef": INF}, "feature_coef must be a finite number >= 0, got inf"),
        ({"feature_steps": 1.5}, "feature_steps must be an integer >= 0, got 1.5"),
        ({"batch_size": 0}, "batch_size must be an integer >= 1, got 0"),
        ({"tau": 2.0}, "tau must be a finite number in [0, 1], got 2.0"),
        ({"gradient_steps": 0}, "gradient_steps must be an integer >= 1 or -1, got 0"),
    ]
    for kwargs, expected in cases:
        with pytest.raises(ValueError, match=re.escape(expected)):
            make_model(RepMTSAC, **kwargs)


def test_auto_q_target_bounds_need_gamma_below_one():
    with pytest.raises(ValueError, match=r"q_target_bounds='auto'.*gamma < 1, got gamma=1.0"):
        make_model(RepMTSAC, q_target_bounds="auto", gamma=1.0)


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
    ("mu_arch", [0]),
    ("log_std_init", NAN),
    ("clip_mean", INF),
]


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name, value", BAD_POLICY_KWARGS)
def test_bad_policy_kwargs_are_refused_at_construction(algo, name, value):
    policy = algo.default_policy
    with pytest.raises(ValueError, match=rf"{policy}: policy_kwargs\['{name}'\].* must .*got"):
        make_model(algo, policy_kwargs={**SMALL, name: value})


def test_bad_w_arch_is_refused():
    with pytest.raises(ValueError, match=r"RepMTPolicy: policy_kwargs\['w_arch'\] must"):
        make_model(RepMTSAC, policy_kwargs={**SMALL, "w_arch": [16, 0]})


@pytest.mark.parametrize("algo", ALGOS)
def test_numpy_and_edge_values_are_accepted(algo):
    model = make_model(
        algo,
        batch_size=np.int64(32),
        buffer_size=np.int32(5_000),
        learning_starts=np.int64(50),
        feature_steps=np.int64(2),
        feature_coef=np.float32(0.5),
        contrastive_temperature=np.float64(0.5),
        tau=1.0,
        gamma=0.0,
        train_freq=[np.int64(2), "step"],  # a yaml list
        gradient_steps=-1,
        ent_coef="auto_0.5",
        target_entropy=np.float32(-1.0),
        q_target_bounds=(-INF, 1e6),
        policy_kwargs={**SMALL, "feature_dim": np.int64(8), "net_arch": (16,), "n_critics": 3},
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
    model.learn(total_timesteps=150)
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
    loaded.learn(total_timesteps=60, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates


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
    with pytest.raises(ValueError, match="contrastive_temperature must be a finite number > 0"):
        algo.load(saved_models[name], contrastive_temperature=NAN)
    assert algo.load(saved_models[name], batch_size=np.int64(8)).batch_size == 8


# ----------------------------------------------------------------------------------------------
# temperature -> contrastive_temperature (the deprecated name)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_deprecated_temperature_argument(algo):
    with pytest.warns(DeprecationWarning, match="use contrastive_temperature"):
        model = make_model(algo, temperature=0.5)
    assert model.contrastive_temperature == 0.5
    with pytest.warns(DeprecationWarning, match="use contrastive_temperature"):
        assert model.temperature == 0.5
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="give contrastive_te"):
        make_model(algo, temperature=0.5, contrastive_temperature=0.2)
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="contrastive_temp"):
        make_model(algo, temperature=NAN)


def saved_data(path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


@pytest.mark.parametrize("algo", ALGOS)
def test_model_saved_before_the_rename_loads_and_trains(algo, tmp_path, monkeypatch):
    from sb3_repmt.common import representation_sac

    model = make_model(algo, contrastive_temperature=0.5)
    model.learn(total_timesteps=60)
    model.save(tmp_path / "new.zip")
    assert "contrastive_temperature" in saved_data(tmp_path / "new.zip")
    assert "temperature" not in saved_data(tmp_path / "new.zip")
    # A file written before the rename: its attributes hold "temperature".
    model.__dict__["temperature"] = model.__dict__.pop("contrastive_temperature")
    model.save(tmp_path / "old.zip")
    assert saved_data(tmp_path / "old.zip")["temperature"] == 0.5
    assert "contrastive_temperature" not in saved_data(tmp_path / "old.zip")

    loaded = algo.load(tmp_path / "old.zip", env=PointMassTasks())
    assert loaded.contrastive_temperature == 0.5
    assert "temperature" not in loaded.__dict__
    used = []
    original = representation_sac.contrastive_loss
    monkeypatch.setattr(
        representation_sac,
        "contrastive_loss",
        lambda phi, mu, temperature: used.append(temperature) or original(phi, mu, temperature),
    )
    updates = loaded._n_updates
    loaded.learn(total_timesteps=20, reset_num_timesteps=False)
    assert loaded._n_updates > updates and set(used) == {0.5}
    loaded.save(tmp_path / "resaved.zip")
    assert saved_data(tmp_path / "resaved.zip")["contrastive_temperature"] == 0.5
    assert "temperature" not in saved_data(tmp_path / "resaved.zip")

    # load(..., temperature=...) is the deprecated name too; the given value wins.
    with pytest.warns(DeprecationWarning, match="use contrastive_temperature"):
        assert algo.load(tmp_path / "old.zip", temperature=0.25).contrastive_temperature == 0.25
    assert (
        algo.load(tmp_path / "old.zip", contrastive_temperature=0.2).contrastive_temperature == 0.2
    )


def test_model_saved_before_contrastive_members_keeps_fitting_every_phi(tmp_path):
    """A file without the attribute was trained with the contrastive loss on every phi: it
    loads with "all", whatever the constructor's default; a file with it keeps its value."""
    model = make_model(RepMTSAC, contrastive_members="one")
    model.learn(total_timesteps=60)
    model.save(tmp_path / "new.zip")
    assert RepMTSAC.load(tmp_path / "new.zip").contrastive_members == "one"
    del model.__dict__["contrastive_members"]
    model.save(tmp_path / "old.zip")
    assert "contrastive_members" not in saved_data(tmp_path / "old.zip")
    loaded = RepMTSAC.load(tmp_path / "old.zip", env=PointMassTasks())
    assert loaded.contrastive_members == "all"
    loaded.learn(total_timesteps=20, reset_num_timesteps=False)
    assert RepMTSAC.load(tmp_path / "old.zip", contrastive_members="one").contrastive_members == (
        "one"
    )


@pytest.mark.parametrize("algo", ALGOS)
def test_get_set_parameters(algo):
    model = make_model(algo)
    model.learn(total_timesteps=100)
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
    model.learn(total_timesteps=100)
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
        model.learn(total_timesteps=150)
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
    model.learn(total_timesteps=100)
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
    model.learn(total_timesteps=150, reset_num_timesteps=False)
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
    loaded.learn(total_timesteps=100)
    assert unchanged(loaded.critic.phi_net, frozen["phi"])
    assert unchanged(loaded.mu, frozen["mu"])
    assert unchanged(loaded.critic_target.phi_net, frozen["phi_target"])

    loaded.unfreeze_representation()
    assert all(p.requires_grad for p in loaded.critic.phi_net.parameters())
    loaded.learn(total_timesteps=100)
    assert not unchanged(loaded.critic.phi_net, frozen["phi"])
    assert not unchanged(loaded.mu, frozen["mu"])
    assert not unchanged(loaded.critic_target.phi_net, frozen["phi_target"])


@pytest.mark.parametrize("algo", ALGOS)
def test_frozen_representation_turns_the_feature_loss_off(algo):
    model = make_model(algo)
    model.learn(total_timesteps=100)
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
    model = make_model(algo, learning_starts=100)
    model.learn(total_timesteps=200)
    model.save(tmp_path / "pretrained.zip")

    new_tasks = PointMassTasks(goals=[(1.0, -1.0)])
    loaded = algo.load(tmp_path / "pretrained.zip", env=new_tasks)
    # What SB3 leaves: an empty buffer, but num_timesteps already past learning_starts.
    assert loaded.replay_buffer.size() == 0 and loaded.num_timesteps > loaded.learning_starts
    phi = snapshot(loaded.critic.phi_net)
    updates = loaded._n_updates

    loaded.fine_tune(None, total_timesteps=150, learning_starts=120)
    assert loaded.representation_frozen
    assert loaded.num_timesteps == 150
    assert loaded.replay_buffer.size() == 150
    assert loaded._n_updates - updates == 150 - 120  # one update per step after the warm-up
    assert loaded.learning_starts == 100  # restored
    assert unchanged(loaded.critic.phi_net, phi)
    assert np.all(
        loaded.replay_buffer.observations["task"][:150] == np.array([1.0, -1.0], np.float32)
    )


@pytest.mark.parametrize("warmup, expected_predict_calls", [("policy", 40), ("random", 0)])
def test_fine_tune_warmup_actor(warmup, expected_predict_calls):
    model = make_model(RepMTSAC)
    model.learn(total_timesteps=60)
    calls = []
    predict = model.predict
    model.predict = lambda *args, **kwargs: calls.append(1) or predict(*args, **kwargs)
    model.fine_tune(PointMassTasks(), total_timesteps=40, learning_starts=40, warmup=warmup)
    assert len(calls) == expected_predict_calls
    assert type(model) is RepMTSAC  # the warm-up subclass is gone again


def test_fine_tune_new_env_resets_buffer_and_allows_other_n_envs():
    model = make_model(RepMTSAC)
    model.learn(total_timesteps=100)
    model.fine_tune(
        make_vec_env(PointMassTasks, n_envs=2),
        total_timesteps=100,
        learning_starts=50,
        freeze=False,
    )
    assert model.n_envs == 2
    assert not model.representation_frozen
    assert model.replay_buffer.size() == 50  # 100 steps in 2 envs
    with pytest.raises(ValueError, match="warmup"):
        model.fine_tune(None, total_timesteps=10, warmup="expert")


# ----------------------------------------------------------------------------------------------
# Training-step options
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_td_updates_phi(algo):
    """Without the feature loss, phi learns only through the TD loss, and only if allowed."""
    for td_updates_phi in (False, True):
        model = make_model(algo, feature_steps=0, td_updates_phi=td_updates_phi)
        model.learn(total_timesteps=50)  # fill the buffer, no update yet
        phi, mu, w = (
            snapshot(model.critic.phi_net),
            snapshot(model.mu),
            snapshot(model.critic.w_heads),
        )
        model.train(gradient_steps=5, batch_size=32)
        assert unchanged(model.critic.phi_net, phi) is not td_updates_phi
        assert unchanged(model.mu, mu)  # mu is trained by the contrastive loss only
        assert not unchanged(model.critic.w_heads, w)


@pytest.mark.parametrize("algo", ALGOS)
def test_stop_gradient_keeps_td_out_of_phi(algo):
    """td_updates_phi=False: only the contrastive loss (here weighted 0) updates phi."""
    model = make_model(algo, feature_coef=0.0, td_updates_phi=False)
    model.learn(total_timesteps=50)
    phi = snapshot(model.critic.phi_net)
    model.train(gradient_steps=5, batch_size=32)
    assert unchanged(model.critic.phi_net, phi)


@pytest.mark.parametrize("feature_steps", [1, 3])
def test_feature_steps_per_gradient_step(feature_steps):
    model = make_model(RepMTSAC, feature_steps=feature_steps)
    model.learn(total_timesteps=50)
    model.train(gradient_steps=4, batch_size=32)
    mu_weight = next(model.mu.parameters())
    assert model.representation_optimizer.state[mu_weight]["step"].item() == 4 * feature_steps


@pytest.mark.parametrize("members", ["all", "one"])
def test_contrastive_members(members):
    """With one phi per critic, "all" fits every phi at each step, "one" one phi per step in
    turn (the TD loss is kept out of phi so that only the contrastive loss moves it)."""
    model = make_model(RepMTSAC, td_updates_phi=False, contrastive_members=members)
    assert model.critic.n_phi == 2
    model.learn(total_timesteps=50)  # fill the buffer, no update yet
    weight = model.critic.phi_net[0].weight  # (members, in, out)
    moved = []
    for _ in range(2):
        before = weight.detach().clone()
        model.train(gradient_steps=1, batch_size=32)
        moved.append([not th.equal(weight[k], before[k]) for k in range(2)])
    if members == "all":
        assert moved == [[True, True], [True, True]]
    else:
        # step 1: only phi_0 (its Adam state of phi_1 is still zero); step 2: phi_1 moves, and
        # phi_0 too, by Adam's momentum from step 1
        assert moved[0] == [True, False] and moved[1][1]


def test_learning_rate_schedule_reaches_every_optimizer():
    model = make_model(RepMTSAC, learning_rate=lambda progress: 1e-3 * progress)
    model.learn(total_timesteps=100)
    for optimizer in (
        model.actor.optimizer,
        model.critic.optimizer,
        model.representation_optimizer,
    ):
        assert optimizer.param_groups[0]["lr"] < 1e-3


def test_actor_learning_rate_reaches_the_actor_only(tmp_path):
    """``actor_learning_rate`` (a number or a schedule) is the actor's; every other optimizer
    keeps ``learning_rate``; it is logged, saved, loaded, and checked."""
    model = make_model(RepMTSAC, actor_learning_rate=lambda progress: 1e-4 * (1 + progress))
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    model.learn(total_timesteps=100)
    actor_lr = model.actor.optimizer.param_groups[0]["lr"]
    assert 1e-4 <= actor_lr < 1.1e-4  # the schedule, at the progress of the last update
    for optimizer in (model.critic.optimizer, model.representation_optimizer):
        assert optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    assert model.ent_coef_optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    model.logger.dump(model.num_timesteps)
    log = (tmp_path / "log" / "progress.csv").read_text()
    assert "train/actor_learning_rate" in log.splitlines()[0]

    model = make_model(RepMTSAC, actor_learning_rate=2e-5)
    model.learn(total_timesteps=60)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(2e-5)
    model.save(tmp_path / "model.zip")
    loaded = RepMTSAC.load(tmp_path / "model.zip", env=PointMassTasks())
    loaded.learn(total_timesteps=60, reset_num_timesteps=False)
    assert loaded.actor_learning_rate == 2e-5
    assert loaded.actor.optimizer.param_groups[0]["lr"] == pytest.approx(2e-5)
    assert loaded.critic.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    with pytest.raises(ValueError, match="actor_learning_rate must be a finite number >= 0"):
        make_model(RepMTSAC, actor_learning_rate=-1e-4)


def test_a_model_without_actor_learning_rate_trains_every_network_at_learning_rate():
    """Model files saved before the option existed do not hold the attribute."""
    model = make_model(RepMTSAC)
    del model.actor_learning_rate
    model.learn(total_timesteps=60)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)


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
    model.learn(total_timesteps=100)
    assert model.critic.phi_net[0].weight.is_cuda and model.mu.mu_net[0].weight.is_cuda
    model.save(tmp_path / "cuda.zip")
    loaded = algo.load(tmp_path / "cuda.zip", device="cpu")
    np.testing.assert_allclose(
        loaded.predict(sample_observations(), deterministic=True)[0],
        model.predict(sample_observations(), deterministic=True)[0],
        atol=1e-5,
    )


# ----------------------------------------------------------------------------------------------
# TD-target bounds, q_pi, the AWAC actor loss
# ----------------------------------------------------------------------------------------------


def inflate_critic_target(model, bias: float = 1e3) -> None:
    """Make the target critic overestimate wildly: every next Q is about ``bias``."""
    with th.no_grad():
        for head in model.critic_target.w_heads:
            output = head.net[-1] if hasattr(head, "net") else head
            output.bias.fill_(bias)


@pytest.mark.parametrize("bounds", [(0.0, 10.0), "auto"])
def test_q_target_bounds_hold(bounds):
    env = PointMassTasks()
    env.reward_bounds = (0.0, 1.0)  # the toy's reward is exp(-error) in (0, 1]
    model = make_model(RepMTSAC, env=env, q_target_bounds=bounds, gamma=0.9)
    unbounded = make_model(RepMTSAC, env=PointMassTasks(), gamma=0.9)
    for m in (model, unbounded):
        m.learn(total_timesteps=60)
        inflate_critic_target(m)
        m.set_logger(configure(None, []))
        m.train(gradient_steps=1, batch_size=16)
    # Without a bound the targets follow the inflated critic far above any possible return.
    assert unbounded.logger.name_to_value["train/q_target_max"] > 100
    logged = model.logger.name_to_value
    if bounds == "auto":
        # (r_max + gamma alpha |A| log 2) / (1 - gamma), with this step's alpha
        alpha = logged["train/ent_coef"]
        high = (1.0 + 0.9 * alpha * 2 * np.log(2.0)) / (1 - 0.9)
    else:
        high = 10.0
    assert logged["train/q_target_max"] <= high + 1e-4
    assert logged["train/q_target_clipped"] == 1.0
    assert "train/q_pi" in logged
    assert logged["train/policy_std"] > 0


def test_q_target_bounds_validation():
    with pytest.raises(ValueError, match="q_target_bounds"):
        make_model(RepMTSAC, q_target_bounds=(5.0, 1.0))
    with pytest.raises(ValueError, match="q_target_bounds"):
        make_model(RepMTSAC, q_target_bounds="tight")
    model = make_model(RepMTSAC, q_target_bounds="auto")  # the toy has no reward_bounds
    with pytest.raises(ValueError, match="reward_bounds"):
        model.learn(total_timesteps=60)


def test_actor_loss_validation():
    with pytest.raises(ValueError, match="actor_loss"):
        make_model(RepMTSAC, actor_loss="ppo")
    with pytest.raises(ValueError, match="awac_temperature"):
        make_model(RepMTSAC, awac_temperature=0.0)
    with pytest.raises(ValueError, match="actor_loss"):
        make_model(RepMTSAC).fine_tune(None, total_timesteps=10, actor_loss="ppo")


def two_actions_by_critic(model):
    """One observation, and the actions (0.5, 0.5) and (-0.5, -0.5) ordered by the critic
    (preferred first), with the gap of their min_i Q_i."""
    obs = sample_observations(1)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    good, bad = th.tensor([[0.5, 0.5]]), th.tensor([[-0.5, -0.5]])
    with th.no_grad():
        q_good = min(q.item() for q in model.critic(obs_tensor, good))
        q_bad = min(q.item() for q in model.critic(obs_tensor, bad))
    order = (good, bad) if q_good > q_bad else (bad, good)
    return obs, obs_tensor, order, abs(q_good - q_bad)


def test_awac_actor_moves_towards_high_advantage_replay_actions(monkeypatch):
    # One state, two replay actions, a critic held fixed: AWAC raises the likelihood of the
    # action the critic prefers, relative to the other. (Unclipped weights: with both weights at
    # the clip, AWAC would be plain behaviour cloning of the two actions.)
    from sb3_repmt.common import representation_sac

    monkeypatch.setattr(representation_sac, "AWAC_MAX_WEIGHT", 1e12)
    model = make_model(RepMTSAC, actor_loss="awac", learning_rate=1e-2)
    model.learn(total_timesteps=60)
    model.freeze_representation()
    for group in model.critic.optimizer.param_groups:
        group["lr"] = 0.0  # (_update_learning_rate resets it: see below)
    obs, obs_tensor, (better, worse), q_gap = two_actions_by_critic(model)
    # A temperature that makes the weights of the two actions differ by a factor e^3.
    model.awac_temperature = q_gap / 3

    def log_likelihood(action: th.Tensor) -> float:
        with th.no_grad():
            mean, log_std, kwargs = model.actor.get_action_dist_params(obs_tensor)
            dist = model.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
            return dist.log_prob(action).item()

    gap = log_likelihood(better) - log_likelihood(worse)
    buffer = model.replay_buffer
    buffer.reset()
    for action in (better, worse):
        buffer.add(obs, obs, action.numpy(), np.zeros(1), np.zeros(1), [{}])
    model.set_logger(configure(None, []))
    critic = snapshot(model.critic)
    model._update_learning_rate = lambda optimizers: None  # keep the critic's lr at 0
    for _ in range(20):
        model.train(gradient_steps=1, batch_size=2)
    assert unchanged(model.critic, critic)
    assert log_likelihood(better) - log_likelihood(worse) > gap
    assert "train/awac_weight" in model.logger.name_to_value


def awac_gap_after_training(awac_advantage: str, rewards: tuple[float, float]) -> float:
    """One state, two replay actions (the one the frozen critic prefers first) that end the
    episode with the given rewards; after 20 AWAC steps with the critic held fixed, the
    log-likelihood of the second action minus that of the first."""
    model = make_model(
        RepMTSAC,
        actor_loss="awac",
        awac_advantage=awac_advantage,
        awac_temperature=1.0,
        learning_rate=1e-2,
    )
    model.learn(total_timesteps=60)
    model.freeze_representation()
    obs, obs_tensor, (preferred, other), _ = two_actions_by_critic(model)
    buffer = model.replay_buffer
    buffer.reset()
    for action, reward in zip((preferred, other), rewards, strict=True):
        buffer.add(obs, obs, action.numpy(), np.array([reward]), np.ones(1), [{}])
    model.set_logger(configure(None, []))
    model._update_learning_rate = lambda optimizers: None  # (lr 1e-2 for every network)
    for group in model.critic.optimizer.param_groups:
        group["lr"] = 0.0
    np.random.seed(0)  # the same minibatches for every call
    for _ in range(20):
        model.train(gradient_steps=1, batch_size=2)
    with th.no_grad():
        mean, log_std, kwargs = model.actor.get_action_dist_params(obs_tensor)
        dist = model.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
        return (dist.log_prob(other) - dist.log_prob(preferred)).item()


@pytest.mark.parametrize("awac_advantage", ["q", "target"])
def test_target_advantage_ranks_replay_actions_by_what_they_earned(monkeypatch, awac_advantage):
    # Rewards (0, 3) against (3, 0) for the same two replay actions (weights e^3 apart): with
    # awac_advantage="target" the rewarded action gains likelihood; with "q" AWAC only sees the
    # (fixed) critic, so the rewards change nothing.
    from sb3_repmt.common import representation_sac

    monkeypatch.setattr(representation_sac, "AWAC_MAX_WEIGHT", 1e12)
    other_rewarded = awac_gap_after_training(awac_advantage, (0.0, 3.0))
    preferred_rewarded = awac_gap_after_training(awac_advantage, (3.0, 0.0))
    if awac_advantage == "target":
        assert other_rewarded > preferred_rewarded + 1.0
    else:
        assert other_rewarded == preferred_rewarded


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize(
    "actor_loss, fit_heads, extra",
    [
        ("awac", True, {}),
        ("awac", False, {}),
        ("sac", True, {}),
        ("awac", False, {"awac_advantage": "target", "n_steps": 3}),
    ],
)
def test_new_fine_tuning_paths_keep_the_representation_bit_identical(
    algo, actor_loss, fit_heads, extra, tmp_path
):
    model = make_model(algo, learning_starts=50)
    model.learn(total_timesteps=100)
    model.save(tmp_path / "pretrained.zip")
    loaded = algo.load(tmp_path / "pretrained.zip", env=PointMassTasks(goals=[(1.0, -1.0)]))
    frozen = {
        "phi": snapshot(loaded.critic.phi_net),
        "mu": snapshot(loaded.mu),
        "phi_target": snapshot(loaded.critic.phi_net),
    }
    heads = snapshot(loaded.critic.w_heads)
    actor = snapshot(loaded.actor)
    loaded.fine_tune(
        None,
        total_timesteps=120,
        learning_starts=60,
        actor_loss=actor_loss,
        fit_heads=fit_heads,
        **extra,
    )
    assert loaded.actor_loss == "sac"  # the model's own setting is restored
    assert (getattr(loaded, "head_fit_report", None) is not None) is fit_heads
    assert not unchanged(loaded.critic.w_heads, heads) and not unchanged(loaded.actor, actor)
    loaded.save(tmp_path / "finetuned.zip")
    reloaded = algo.load(tmp_path / "finetuned.zip")
    for model_ in (loaded, reloaded):
        assert unchanged(model_.critic.phi_net, frozen["phi"])
        assert unchanged(model_.mu, frozen["mu"])
        assert unchanged(model_.critic_target.phi_net, frozen["phi_target"])
