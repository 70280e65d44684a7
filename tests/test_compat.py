"""Model files of sb3-repmt 0.1 (sb3_repmt/common/compat.py).

A 0.1 file holds, besides what 1.0 saves, the attributes of the options 1.0 removed and, in its
``policy_kwargs``, the removed policy options it was built with. The files here are 1.0 files
whose zip ``data`` entry (SB3's JSON of the saved attributes, ``policy_kwargs`` included as a
plain JSON object when it holds only JSON values) is rewritten to hold them: at the 0.1 defaults
they load as the 1.0 model; at any other value the load fails with one line naming the option.
"""

import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from toy_envs import PointMassTasks, small_policy_kwargs

from sb3_repmt import CTRLSAC, RepMTSAC
from sb3_repmt.common.compat import (
    LAST_COMMIT_WITH_REMOVED_OPTIONS,
    REMOVED_ATTRIBUTES,
    REMOVED_POLICY_OPTIONS,
    drop_removed_attributes,
    drop_removed_policy_options,
)

ALGOS = [RepMTSAC, CTRLSAC]
TINY = dict(net_arch=[8], feature_dim=4)

# What a file saved by 0.1 (commit a271630) at its defaults holds beyond a 1.0 file: the
# attributes of the removed constructor options (and two private ones), exactly as 0.1 wrote them.
OLD_ATTRIBUTES = {
    "td_updates_phi": True,
    "contrastive_temperature": 1.0,
    "q_target_bounds": None,
    "max_grad_norm": None,
    "policy_delay": 1,
    "feature_interval": 1,
    "actor_learning_rate": None,
    "actor_loss": "sac",
    "awac_temperature": 1.0,  # (unused with actor_loss="sac")
    "awac_advantage": "q",
    "_trainable_phi_layers": 0,
    "_reward_bounds": None,
}
# The removed policy options of each policy at their 0.1 defaults (a 0.1 file holds those its
# user passed).
OLD_POLICY_OPTIONS = {
    RepMTSAC: {
        "mu_arch": None,
        "w_arch": None,
        "task_bias": True,
        "shared_phi_layers": 0,
        "phi_hidden_layer_norm": False,
        "state_block_dim": 0,
        "state_block_keys": ["state"],
        "state_block_task_keys": ["task", "reference"],
        "unique_task_heads": True,
        "actor_keys": None,
    },
    CTRLSAC: {
        "mu_arch": None,
        "shared_phi_layers": 0,
        "phi_hidden_layer_norm": False,
        "actor_keys": None,
    },
}

# (attribute, a value other than 0.1's default), as the JSON of a 0.1 file holds it
CHANGED_ATTRIBUTES = [
    ("td_updates_phi", False),
    ("contrastive_temperature", 0.5),
    ("q_target_bounds", [0.0, 10.0]),
    ("max_grad_norm", 10.0),
    ("policy_delay", 2),
    ("feature_interval", 2),
    ("actor_learning_rate", 1e-4),
    ("actor_loss", "awac"),
    ("_trainable_phi_layers", 1),
]
CHANGED_POLICY_OPTIONS = [
    ("mu_arch", [64, 64]),
    ("w_arch", [8]),
    ("task_bias", False),
    ("shared_phi_layers", 1),
    ("phi_hidden_layer_norm", True),
    ("state_block_dim", 6),
    ("unique_task_heads", False),
    ("actor_keys", ["state", "reference"]),
]


def observations(n: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    space = PointMassTasks().observation_space
    space.seed(seed)
    return {key: np.stack([space[key].sample() for _ in range(n)]) for key in space}


def behaviour(model) -> tuple[np.ndarray, th.Tensor]:
    """Deterministic actions and critic values on fixed inputs."""
    obs = observations()
    actions = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (32, 2)), dtype=th.float32)
    obs_tensor, _ = model.policy.obs_to_tensor(obs)
    with th.no_grad():
        q = th.cat(model.critic(obs_tensor, actions), dim=1)
    return model.predict(obs, deterministic=True)[0], q


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A small 1.0 model file of each algorithm, with its behaviour and saved data."""
    folder = tmp_path_factory.mktemp("compat")
    files = {}
    for algo in ALGOS:
        model = algo(
            "MultiInputPolicy",
            PointMassTasks(),
            learning_starts=30,
            batch_size=16,
            buffer_size=1_000,
            policy_kwargs=small_policy_kwargs(algo),
            seed=0,
        )
        model.learn(50)
        path = folder / f"{algo.algo_name}.zip"
        model.save(path)
        files[algo] = (path, behaviour(model))
    return files


def read_data(path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def as_old_file(source, target, attributes=None, policy_options=None, remove=()) -> None:
    """Copy the model file ``source`` to ``target`` with ``attributes`` added to its saved data,
    ``policy_options`` to its saved ``policy_kwargs``, and the attributes ``remove`` removed."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            content = old.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                # SB3 stores JSON-serialisable policy_kwargs as they are (not pickled)
                assert ":serialized:" not in data["policy_kwargs"]
                for name in remove:
                    del data[name]
                data.update(attributes or {})
                data["policy_kwargs"].update(policy_options or {})
                content = json.dumps(data, indent=4).encode()
            new.writestr(item, content)


def test_the_lists_of_this_file_are_the_compat_module_s():
    """Every removed option of compat.py is exercised here at its default and another value."""
    removed = set(REMOVED_ATTRIBUTES) - {"temperature"}  # (its older name: its own test)
    assert removed | {"actor_loss", "awac_temperature", "awac_advantage", "_reward_bounds"} == set(
        OLD_ATTRIBUTES
    )
    assert {name for name, _ in CHANGED_ATTRIBUTES} == removed | {"actor_loss"}
    assert {name for name, _ in CHANGED_POLICY_OPTIONS} == set(REMOVED_POLICY_OPTIONS)
    assert set(OLD_POLICY_OPTIONS[RepMTSAC]) >= set(REMOVED_POLICY_OPTIONS)
    assert LAST_COMMIT_WITH_REMOVED_OPTIONS == "a271630"


@pytest.mark.parametrize("algo", ALGOS)
def test_a_file_of_0_1_at_the_defaults_loads_as_the_same_model(algo, saved, tmp_path):
    path, (actions, q) = saved[algo]
    policy_kwargs = read_data(path)["policy_kwargs"]
    as_old_file(path, tmp_path / "old.zip", OLD_ATTRIBUTES, OLD_POLICY_OPTIONS[algo])
    data = read_data(tmp_path / "old.zip")
    assert data["policy_delay"] == 1 and data["actor_loss"] == "sac"
    assert data["policy_kwargs"]["mu_arch"] is None

    loaded = algo.load(tmp_path / "old.zip", env=PointMassTasks())
    loaded_actions, loaded_q = behaviour(loaded)
    np.testing.assert_array_equal(loaded_actions, actions)
    assert th.equal(loaded_q, q)
    assert loaded.awac_temperature is None  # actor_loss="sac": SAC's actor step
    assert not (set(OLD_ATTRIBUTES) - {"awac_temperature"}) & set(loaded.__dict__)
    assert loaded.policy_kwargs == policy_kwargs
    # it trains, and saves as a 1.0 file
    updates = loaded._n_updates
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded._n_updates > updates
    loaded.save(tmp_path / "resaved.zip")
    resaved = read_data(tmp_path / "resaved.zip")
    assert not (set(OLD_ATTRIBUTES) - {"awac_temperature"}) & set(resaved)
    assert resaved["awac_temperature"] is None
    assert resaved["policy_kwargs"] == policy_kwargs


@pytest.mark.parametrize(
    "attributes",
    [
        {"temperature": 1.0},  # the older name of contrastive_temperature
        {"_reward_bounds": [0.0, 1.0]},  # a cache: dropped whatever it holds
        {"actor_loss": "sac", "awac_advantage": "target", "awac_temperature": 0.3},
    ],
    ids=["temperature", "reward_bounds", "sac_actor_with_other_awac_settings"],
)
def test_other_0_1_attributes_that_load(attributes, saved, tmp_path):
    path, (actions, _) = saved[RepMTSAC]
    old = {k: v for k, v in OLD_ATTRIBUTES.items() if k != "contrastive_temperature"}
    as_old_file(path, tmp_path / "old.zip", {**old, **attributes})
    loaded = RepMTSAC.load(tmp_path / "old.zip")
    np.testing.assert_array_equal(behaviour(loaded)[0], actions)
    assert loaded.awac_temperature is None
    assert not {"temperature", "_reward_bounds", "awac_advantage"} & set(loaded.__dict__)


@pytest.mark.parametrize("algo", ALGOS)
def test_the_state_block_keys_are_ignored_without_a_state_block(algo, saved, tmp_path):
    path, (actions, _) = saved[algo]
    options = {"state_block_dim": 0, "state_block_keys": ["reference"], "state_block_task_keys": []}
    as_old_file(path, tmp_path / "old.zip", OLD_ATTRIBUTES, options)
    loaded = algo.load(tmp_path / "old.zip")
    np.testing.assert_array_equal(behaviour(loaded)[0], actions)
    assert not {"state_block_keys", "state_block_task_keys"} & set(loaded.policy_kwargs)


def assert_one_line_naming(error: pytest.ExceptionInfo, where: str, option: str) -> None:
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith(f"{where}: {option}")
    assert "sb3-repmt 1.0 removed" in message and LAST_COMMIT_WITH_REMOVED_OPTIONS in message


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("name, value", CHANGED_ATTRIBUTES)
def test_a_removed_option_at_another_value_fails_naming_it(algo, name, value, saved, tmp_path):
    path, _ = saved[algo]
    as_old_file(path, tmp_path / "old.zip", {**OLD_ATTRIBUTES, name: value})
    with pytest.raises(ValueError, match=re.escape(f"{name}={value!r}")) as error:
        algo.load(tmp_path / "old.zip")
    assert_one_line_naming(error, algo.__name__, f"{name}={value!r}")


def test_the_older_temperature_name_at_another_value_fails_naming_it(saved, tmp_path):
    path, _ = saved[CTRLSAC]
    old = {k: v for k, v in OLD_ATTRIBUTES.items() if k != "contrastive_temperature"}
    as_old_file(path, tmp_path / "old.zip", {**old, "temperature": 0.5})
    with pytest.raises(ValueError, match=re.escape("temperature=0.5")) as error:
        CTRLSAC.load(tmp_path / "old.zip")
    assert_one_line_naming(error, "CTRLSAC", "temperature=0.5")


@pytest.mark.parametrize("name, value", CHANGED_POLICY_OPTIONS)
def test_a_removed_policy_option_at_another_value_fails_naming_it(name, value, saved, tmp_path):
    path, _ = saved[RepMTSAC]
    as_old_file(
        path, tmp_path / "old.zip", OLD_ATTRIBUTES, {**OLD_POLICY_OPTIONS[RepMTSAC], name: value}
    )
    option = f"policy_kwargs[{name!r}]={value!r}"
    with pytest.raises(ValueError, match=re.escape(option)) as error:
        RepMTSAC.load(tmp_path / "old.zip")
    assert_one_line_naming(error, "RepMTSAC", option)


def test_a_ctrl_sac_file_with_a_removed_policy_option_fails_naming_it(saved, tmp_path):
    path, _ = saved[CTRLSAC]
    as_old_file(path, tmp_path / "old.zip", OLD_ATTRIBUTES, {"shared_phi_layers": 1})
    with pytest.raises(ValueError, match=re.escape("policy_kwargs['shared_phi_layers']=1")):
        CTRLSAC.load(tmp_path / "old.zip")


# ----------------------------------------------------------------------------------------------
# The two functions, directly
# ----------------------------------------------------------------------------------------------


def test_drop_removed_policy_options():
    given = {"net_arch": [32], "feature_dim": 8, **OLD_POLICY_OPTIONS[RepMTSAC]}
    kept = drop_removed_policy_options(given, "RepMTSAC")
    assert kept == {"net_arch": [32], "feature_dim": 8}
    assert "mu_arch" in given  # a new dict: the argument is left as it was
    assert drop_removed_policy_options({}, "RepMTSAC") == {}
    with pytest.raises(ValueError) as error:
        drop_removed_policy_options({"feature_dim": 8, "state_block_dim": 6}, "CTRLSAC")
    assert_one_line_naming(error, "CTRLSAC", "policy_kwargs['state_block_dim']=6")
    assert "policy_kwargs['state_block_dim']=0" in str(error.value)  # what 1.0 computes


def test_drop_removed_attributes():
    attributes = {"batch_size": 32, **OLD_ATTRIBUTES, "temperature": 1.0}
    drop_removed_attributes(attributes, "RepMTSAC")
    assert attributes == {"batch_size": 32, "awac_temperature": None}
    attributes = {"batch_size": 32}
    drop_removed_attributes(attributes, "RepMTSAC")
    assert attributes == {"batch_size": 32}  # a 1.0 model's attributes are left alone
    with pytest.raises(ValueError) as error:
        drop_removed_attributes({"actor_loss": "awac", "awac_temperature": 1.0}, "CTRLSAC")
    assert_one_line_naming(error, "CTRLSAC", "actor_loss='awac'")


# ----------------------------------------------------------------------------------------------
# Files of 0.1 and 1.0.0 without the observation keys, which the policy's defaults then gave
# ----------------------------------------------------------------------------------------------


def without_policy_keys(source, target, keys) -> None:
    """Copy the model file ``source`` to ``target`` with ``keys`` removed from its saved
    ``policy_kwargs`` (a file of a version whose user relied on the default keys)."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            content = old.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                for key in keys:
                    del data["policy_kwargs"][key]
                content = json.dumps(data, indent=4).encode()
            new.writestr(item, content)


def test_new_files_name_the_resolved_keys(saved, tmp_path):
    """A model built with state_keys=None saves the keys that None meant."""
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), policy_kwargs=dict(task_keys="task", **TINY))
    model.save(tmp_path / "m.zip")
    policy_kwargs = read_data(tmp_path / "m.zip")["policy_kwargs"]
    assert policy_kwargs["state_keys"] == ["reference", "state"]
    assert policy_kwargs["task_keys"] == "task"  # as given
    # CTRL-SAC's None (the whole observation) is saved as it is
    assert read_data(saved[CTRLSAC][0])["policy_kwargs"]["state_keys"] is None


@pytest.mark.parametrize(
    "keys",
    [("state_keys", "task_keys"), ("task_keys",), ("state_keys",)],
    ids=["both", "task", "state"],
)
def test_a_file_without_the_keys_loads_with_the_old_defaults(keys, saved, tmp_path):
    """RepMTPolicy defaulted to state_keys=("state", "reference"), task_keys=("task",) up to
    1.0.0; a file saved then without them in policy_kwargs loads with those keys and acts as
    it did. The toy model of the fixture was built with exactly those keys."""
    path, (actions, q) = saved[RepMTSAC]
    assert read_data(path)["policy_kwargs"]["state_keys"] == ["state", "reference"]
    without_policy_keys(path, tmp_path / "old.zip", keys)
    assert not set(keys) & set(read_data(tmp_path / "old.zip")["policy_kwargs"])

    loaded = RepMTSAC.load(tmp_path / "old.zip")
    assert loaded.policy.state_keys == ("state", "reference")
    assert loaded.policy.task_keys == ("task",)
    loaded_actions, loaded_q = behaviour(loaded)
    np.testing.assert_array_equal(loaded_actions, actions)
    assert th.equal(loaded_q, q)
    # saved again, the file names the keys
    loaded.save(tmp_path / "resaved.zip")
    resaved = read_data(tmp_path / "resaved.zip")["policy_kwargs"]
    assert resaved["state_keys"] == ["state", "reference"] and resaved["task_keys"] == ["task"]


def test_a_ctrl_sac_file_without_state_keys_loads_with_the_whole_observation(saved, tmp_path):
    path, (actions, _) = saved[CTRLSAC]
    without_policy_keys(path, tmp_path / "old.zip", ["state_keys"])
    loaded = CTRLSAC.load(tmp_path / "old.zip")
    assert loaded.policy.state_keys is None
    np.testing.assert_array_equal(behaviour(loaded)[0], actions)


def test_a_new_model_gets_today_s_defaults_not_the_old_ones():
    """The old defaults are for files only: a new model's state keys are every key but the
    task key, sorted (not the old ("state", "reference"))."""
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), policy_kwargs=TINY)
    assert model.policy_kwargs["task_keys"] == ("task",)
    assert model.policy_kwargs["state_keys"] == ("reference", "state")


DATA = Path(__file__).parent / "data"


def test_real_0_1_files_load_or_name_their_removed_option():
    """Files written by sb3-repmt 0.1 itself (commit a271630, toy env, tiny networks): a frozen
    model at 0.1's defaults loads frozen and acts as it did; one trained with a removed option
    at another value fails with one line naming it."""
    model = RepMTSAC.load(DATA / "repmt_sac_0.1_frozen.zip")
    assert model.representation_frozen and model.awac_temperature is None
    # the file holds no keys: 0.1's defaults
    assert model.policy.state_keys == ("state", "reference") and model.policy.task_keys == ("task",)
    obs, _ = PointMassTasks().reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, np.load(DATA / "repmt_sac_0.1_frozen_action.npy"))
    for name, option in (("policy_delay2", "policy_delay=2"), ("state_block", "state_block_dim")):
        with pytest.raises(ValueError, match=re.escape(option)) as error:
            RepMTSAC.load(DATA / f"repmt_sac_0.1_{name}.zip")
        assert "\n" not in str(error.value) and "a271630" in str(error.value)
