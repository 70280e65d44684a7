"""Model files of earlier versions: 1.0.0 files load and act as they did; 0.1 files are refused
in one line that names the commit which loads them.

``tests/data/*_1.0.0.zip`` were written at commit 785e5cd (version 1.0.0) by
``tests/data/make_1_0_0_models.py``, with ``*_expected.npz`` beside them: observations of
MultiTaskQuad-v0 and the deterministic actions 1.0.0 took on them. The RepMT-SAC file holds no
observation keys (1.0.0 wrote none when its user gave none): it loads with 1.0.0's defaults.
``tests/data/repmt_sac_0.1_frozen.zip`` was written by sb3-repmt 0.1.
"""

import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from sb3_repmt import CTRLSAC, RepMTSAC, load_model

DATA = Path(__file__).parent / "data"
FILES_1_0_0 = {"repmt_sac_1.0.0": RepMTSAC, "ctrl_sac_1.0.0": CTRLSAC}


def expected(name: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    with np.load(DATA / f"{name}_expected.npz") as saved:
        obs = {key[len("obs_") :]: saved[key] for key in saved.files if key.startswith("obs_")}
        return obs, saved["actions"]


@pytest.mark.parametrize("name", FILES_1_0_0)
def test_a_1_0_0_file_loads_and_acts_as_it_did(name):
    algo = FILES_1_0_0[name]
    with zipfile.ZipFile(DATA / f"{name}.zip") as archive:
        saved = json.loads(archive.read("data"))
    assert "state_keys" not in saved["policy_kwargs"]  # what 1.0.0 wrote
    for model in (
        algo.load(DATA / f"{name}.zip", device="cpu"),
        load_model(DATA / f"{name}.zip")[1],
    ):
        assert type(model) is algo
        obs, actions = expected(name)
        np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], actions)
        assert (model.batch_size, model.learning_starts, model.num_timesteps) == (32, 100, 300)
        assert model.recipe is None and model.awac_temperature is None  # 1.0.0 recorded none
    if algo is RepMTSAC:  # with the keys 1.0.0 defaulted to
        assert model.policy.state_keys == ("state", "reference")
        assert model.policy.task_keys == ("task",)


def test_a_1_0_0_file_fine_tunes_and_saves_as_today(tmp_path):
    model = RepMTSAC.load(DATA / "repmt_sac_1.0.0.zip", device="cpu")
    model.fine_tune("MultiTaskQuad-v0", 120, learning_starts=100)
    model.save(tmp_path / "again.zip")
    with zipfile.ZipFile(tmp_path / "again.zip") as archive:
        saved = json.loads(archive.read("data"))
    assert saved["policy_kwargs"]["state_keys"] == ["state", "reference"]  # resolved, written
    assert saved["recipe"] == "frozen_awac"
    assert RepMTSAC.load(tmp_path / "again.zip").representation_frozen


@pytest.mark.parametrize("loader", ["RepMTSAC.load", "load_model"])
def test_a_0_1_file_is_refused_in_one_line_naming_the_commit(loader):
    path = DATA / "repmt_sac_0.1_frozen.zip"
    message = re.escape(
        f"{str(path)!r} was saved by sb3-repmt 0.1, which this version does not load; the "
        "version that does: git checkout a271630"
    )
    with pytest.raises(ValueError, match=f"^{message}$"):
        if loader == "RepMTSAC.load":
            RepMTSAC.load(path)
        else:
            load_model(path)
    with pytest.raises(ValueError, match=r"sb3-repmt 0\.1"):
        CTRLSAC.load(path)  # (checked before the class: the version is the cause)
