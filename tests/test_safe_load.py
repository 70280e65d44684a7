"""sb3_repmt/safe_load.py and load_model: model files load without unpickling anything, with
the parameters, predictions and hyperparameters of SB3's own (unpickling) load; a crafted file
runs nothing."""

import base64
import contextlib
import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import FlattenObservation
from payloads import Payload
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC
from toy_envs import SMALL, PointMassTasks, small_policy_kwargs

from sb3_repmt import CTRLSAC, RepMTSAC, load_model
from sb3_repmt.safe_load import UnsafeModelError, safe_custom_objects

DATA = Path(__file__).parent / "data"
# Attributes a safe load resets (run-time caches) and the pickled ones it rebuilds.
CACHES = ("_last_obs", "_last_original_obs", "_last_episode_starts", "ep_info_buffer")
SKIPPED = {
    *CACHES,
    "ep_success_buffer",
    "policy",
    "actor",
    "critic",
    "critic_target",
    "mu",
    "replay_buffer",
    "_logger",
    "lr_schedule",
    "representation_optimizer",
    "ent_coef_optimizer",
    "log_ent_coef",
    "ent_coef_tensor",
    "quantile_critic",  # (TQC's alias of its critic)
}


def _models(tmp_path: Path) -> dict[str, Path]:
    """A small saved model of every registered algorithm, some with settings that are pickled:
    a (frequency, unit) train_freq, an activation class, n-step returns."""
    made = {
        "repmt_sac": RepMTSAC(
            "MultiInputPolicy",
            PointMassTasks(),
            policy_kwargs={**small_policy_kwargs(RepMTSAC), "activation_fn": th.nn.Tanh},
            train_freq=(2, "episode"),
            n_steps=3,
            learning_starts=60,
            batch_size=16,
            seed=0,
        ),
        "ctrl_sac": CTRLSAC(
            "MultiInputPolicy", PointMassTasks(), policy_kwargs=SMALL, learning_starts=60, seed=0
        ),
        "sac": SAC("MultiInputPolicy", PointMassTasks(), learning_starts=60, seed=0),
        "tqc": TQC("MultiInputPolicy", PointMassTasks(), learning_starts=60, seed=0),
        "crossq": CrossQ("MlpPolicy", FlattenObservation(PointMassTasks()), learning_starts=60),
    }
    paths = {}
    for name, model in made.items():
        model.learn(120)
        paths[name] = tmp_path / f"{name}.zip"
        model.save(paths[name])
    return paths


def _observations(model, n=8):
    space = model.observation_space
    space.seed(0)
    samples = [space.sample() for _ in range(n)]
    if isinstance(samples[0], dict):
        return {key: np.stack([s[key] for s in samples]) for key in samples[0]}
    return np.stack(samples)


def _lists(value):
    if isinstance(value, tuple) and not hasattr(value, "_fields"):
        return [_lists(v) for v in value]
    if isinstance(value, dict):
        return {k: _lists(v) for k, v in value.items()}
    return value


def _same_model(trusted, safe) -> None:
    a, b = trusted.policy.state_dict(), safe.policy.state_dict()
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)
    obs = _observations(trusted)
    np.testing.assert_array_equal(
        trusted.predict(obs, deterministic=True)[0], safe.predict(obs, deterministic=True)[0]
    )
    assert type(safe.policy) is type(trusted.policy)
    assert type(safe.replay_buffer) is type(trusted.replay_buffer)
    for key, value in trusted.__dict__.items():
        if key not in SKIPPED:  # (tuples read from the file's JSON fields are lists)
            assert repr(_lists(safe.__dict__[key])) == repr(_lists(value)), key
    for key in CACHES:
        assert safe.__dict__[key] is None  # reset, as documented


@pytest.mark.slow
def test_every_algorithm_loads_safely_as_sb3_loads_it(tmp_path):
    for name, path in _models(tmp_path).items():
        trusted_algo, trusted = load_model(path, trusted=True, device="cpu")
        safe_algo, safe = load_model(path, device="cpu")
        assert trusted_algo == safe_algo == name
        _same_model(trusted, safe)
    _, safe = load_model(tmp_path / "repmt_sac.zip", env=PointMassTasks())
    assert safe.train_freq.frequency == 2 and safe.train_freq.unit.value == "episode"
    assert safe.policy_kwargs["activation_fn"] is th.nn.Tanh and safe.n_steps == 3
    safe.learn(60, reset_num_timesteps=False)  # and it trains on (the env reset, as documented)


@pytest.mark.parametrize(
    "file",
    [
        "repmt_sac_1.0.0.zip",
        "ctrl_sac_1.0.0.zip",
        "../../docs/results/phi_trained_250k/runs/repmt_sac_seed0/pretrained.zip",
    ],
)
def test_the_files_of_this_package_load_safely(file):
    _, trusted = load_model(DATA / file, trusted=True, device="cpu")
    _, safe = load_model(DATA / file, device="cpu")
    _same_model(trusted, safe)


def _craft(source: Path, target: Path, attribute: str, marker: Path) -> Path:
    """``source`` with the pickle of ``attribute`` replaced by a payload."""
    with zipfile.ZipFile(source) as archive:
        entries = {info.filename: archive.read(info) for info in archive.infolist()}
    data = json.loads(entries["data"])
    blob = base64.b64encode(pickle.dumps(Payload(marker))).decode()
    # (the readable fields kept: the file looks like the real one)
    kept = data.get(attribute) if isinstance(data.get(attribute), dict) else {}
    data[attribute] = {":type:": "<class 'object'>", **kept, ":serialized:": blob}
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    return target


@pytest.mark.parametrize(
    "attribute", ["lr_schedule", "policy_class", "observation_space", "train_freq"]
)
def test_a_payload_in_a_rebuilt_attribute_never_runs(tmp_path, attribute):
    marker = tmp_path / "ran"
    path = _craft(DATA / "repmt_sac_1.0.0.zip", tmp_path / "lr.zip", attribute, marker)
    if attribute == "train_freq":  # its pickle is read (never run): this one is not a TrainFreq
        with pytest.raises(UnsafeModelError, match="'train_freq'"):
            load_model(path)
    else:  # rebuilt from the readable fields, the algorithm and learning_rate
        _, model = load_model(path)
        assert type(model.policy).__name__ == "RepMTPolicy"
        assert model.lr_schedule(1.0) == model.learning_rate
    assert not marker.exists()
    with contextlib.suppress(Exception):  # (what the payload returns breaks the load after it)
        load_model(path, trusted=True)  # SB3's unpickling: the payload runs (the check can fail)
    assert marker.exists()


@pytest.mark.parametrize("attribute", ["action_noise", "a_callback"])
def test_a_payload_that_cannot_be_rebuilt_is_refused_in_one_line(tmp_path, attribute):
    marker = tmp_path / "ran"
    path = _craft(DATA / "ctrl_sac_1.0.0.zip", tmp_path / "bad.zip", attribute, marker)
    expected = rf"the attribute '{attribute}' .*trusted=True"
    with pytest.raises(UnsafeModelError, match=expected) as e:
        load_model(path)
    assert "\n" not in str(e.value) and "--trust-model" in str(e.value)
    assert not marker.exists()


def test_spaces_that_are_not_the_envs_are_refused():
    env = PointMassTasks()
    with pytest.raises(ValueError, match=r"observation_space .* is not the env's"):
        safe_custom_objects(DATA / "repmt_sac_1.0.0.zip", RepMTSAC, env=env)
