"""Training checkpoints (sb3_repmt.harness.checkpoint): a run stopped at a checkpoint and resumed
in fresh objects continues bit for bit as the uninterrupted run, for every algorithm."""

import numpy as np
import pytest
import torch as th
from payloads import Payload
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_repmt import algorithms
from sb3_repmt.harness.checkpoint import has_checkpoint, load_checkpoint, save_checkpoint
from sb3_repmt.zoo import model_settings

TINY = dict(learning_starts=30, buffer_size=400, batch_size=16, device="cpu")
# narrower networks than the shipped ones, which are what makes a test slow, not what it tests
NARROW = {
    "repmt_sac": dict(
        net_arch=[32, 32], feature_dim=16, state_keys=("state", "reference"), task_keys=("task",)
    ),
    "ctrl_sac": dict(net_arch=[32, 32], feature_dim=16),
    "sac": dict(net_arch=[32, 32]),
    "tqc": dict(net_arch=[32, 32], n_critics=2, n_quantiles=5),
    "crossq": dict(net_arch=dict(pi=[32, 32], qf=[64, 64])),
}
STEPS, STOP = 160, 80  # env steps of the whole run (2 envs), and where it is stopped


def _env(name, seed=0):
    return make_vec_env(
        "MultiTaskQuad-v0",
        n_envs=2,
        seed=seed,
        env_kwargs={"episode_s": 0.5},  # several episode ends within the run
        wrapper_class=algorithms.get(name).env_wrapper(),
    )


def _model(name, seed=0):
    settings = model_settings(name)
    spec = algorithms.get(name)
    kwargs = {**settings["model_kwargs"], **TINY, "policy_kwargs": NARROW[name]}
    return spec.algorithm_class()(settings["policy"], _env(name, seed), seed=seed, **kwargs)


def _parameters(model):
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


@pytest.mark.parametrize("name", algorithms.names())
def test_a_resumed_run_is_the_uninterrupted_run_bit_for_bit(name, tmp_path):
    whole = _model(name)
    whole.learn(STEPS)

    first = _model(name)
    first.learn(STOP)
    save_checkpoint(first, tmp_path / "ckpt", extra={"note": "at 80"})
    del first  # what a new process has: fresh objects; the generators are restored from disk
    th.manual_seed(999)
    np.random.seed(999)
    spec = algorithms.get(name)
    resumed, extra = load_checkpoint(spec.algorithm_class(), tmp_path / "ckpt", _env(name, seed=7))
    assert extra == {"note": "at 80"}
    assert resumed.num_timesteps == STOP
    resumed.learn(STEPS - STOP, reset_num_timesteps=False)

    assert resumed.num_timesteps == whole.num_timesteps
    assert resumed._n_updates == whole._n_updates > 0
    expected, got = _parameters(whole), _parameters(resumed)
    assert expected.keys() == got.keys()
    for key in expected:
        assert th.equal(expected[key], got[key]), f"{name}: {key} differs"
    np.testing.assert_array_equal(whole.replay_buffer.actions, resumed.replay_buffer.actions)


def test_checkpoint_replaces_the_previous_one_and_refuses_what_it_cannot_resume(tmp_path):
    model = _model("sac")
    model.learn(60)
    save_checkpoint(model, tmp_path / "ckpt")
    model.learn(20, reset_num_timesteps=False)
    save_checkpoint(model, tmp_path / "ckpt")
    assert has_checkpoint(tmp_path / "ckpt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no partial or old folder left
    loaded, _ = load_checkpoint(SAC, tmp_path / "ckpt", _env("sac"))
    assert loaded.num_timesteps == 80
    assert loaded.replay_buffer.pos == 40  # 80 steps of 2 envs

    with pytest.raises(ValueError, match="checkpoint of SAC, not of TQC"):
        load_checkpoint(algorithms.get("tqc").algorithm_class(), tmp_path / "ckpt", _env("sac"))
    three = make_vec_env("MultiTaskQuad-v0", n_envs=3, env_kwargs={"episode_s": 0.5})
    with pytest.raises(ValueError, match="ran 2 envs, the env given has 3"):
        load_checkpoint(SAC, tmp_path / "ckpt", three)
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        load_checkpoint(SAC, tmp_path / "missing", _env("sac"))


def test_a_save_killed_between_its_renames_still_resumes(tmp_path):
    model = _model("sac")
    model.learn(60)
    save_checkpoint(model, tmp_path / "ckpt")
    # the state a kill between "move the old one aside" and "move the new one in" leaves
    (tmp_path / "ckpt").rename(tmp_path / ".ckpt.old")
    assert has_checkpoint(tmp_path / "ckpt")
    loaded, _ = load_checkpoint(SAC, tmp_path / "ckpt", _env("sac"))
    assert loaded.num_timesteps == 60


def test_envs_in_other_processes_are_refused_with_the_reason(tmp_path):
    env = make_vec_env("multitask_quad:MultiTaskQuad-v0", n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        model = SAC("MultiInputPolicy", env, **TINY)
        with pytest.raises(TypeError, match="support a DummyVecEnv"):
            save_checkpoint(model, tmp_path / "ckpt")
    finally:
        env.close()
    assert not has_checkpoint(tmp_path / "ckpt")


def test_vec_env_wrappers_state_is_resumed_too(tmp_path):
    """VecNormalize's running statistics are part of the run: without them the rewards the
    resumed run learns from would differ."""
    from stable_baselines3.common.vec_env import VecNormalize

    def model():
        env = VecNormalize(_env("sac"), norm_obs=False, norm_reward=True)
        return SAC("MultiInputPolicy", env, seed=0, policy_kwargs=NARROW["sac"], **TINY)

    whole = model()
    whole.learn(STEPS)
    first = model()
    first.learn(STOP)
    save_checkpoint(first, tmp_path / "ckpt")
    env = VecNormalize(_env("sac"), norm_obs=False, norm_reward=True)
    resumed, _ = load_checkpoint(SAC, tmp_path / "ckpt", env)
    assert resumed.get_env().ret_rms.count == first.get_env().ret_rms.count
    resumed.learn(STEPS - STOP, reset_num_timesteps=False)
    for key, value in _parameters(whole).items():
        assert th.equal(value, _parameters(resumed)[key]), key
    with pytest.raises(ValueError, match="had 1 wrappers, this one has 0"):
        load_checkpoint(SAC, tmp_path / "ckpt", _env("sac"))


def test_the_state_files_are_json_and_arrays_and_load_without_unpickling(tmp_path):
    import json

    model = _model("sac")
    model.learn(60)
    save_checkpoint(model, tmp_path / "ckpt", extra={"steps": 60, "pair": (1, 2.5)})
    folder = tmp_path / "ckpt"
    assert sorted(p.name for p in folder.iterdir()) == [
        "meta.json",
        "model.zip",
        "replay.npz",
        "state.json",
        "state.npz",
    ]
    json.loads((folder / "state.json").read_text())  # plain JSON
    with np.load(folder / "state.npz", allow_pickle=False) as arrays:  # no object arrays
        assert all(arrays[name].dtype != object for name in arrays.files)
    _, extra = load_checkpoint(SAC, folder, _env("sac"))
    assert extra == {"steps": 60, "pair": (1, 2.5)}

    # a state file naming another class (here one whose construction runs a command) is
    # refused before anything is made of it
    marker = tmp_path / "ran"
    state = json.loads((folder / "state.json").read_text())
    state["extra"] = {
        "__kind__": "object",
        "class": "subprocess.Popen",
        "attributes": {"args": ["touch", str(marker)]},
    }
    (folder / "state.json").write_text(json.dumps(state))
    with pytest.raises(ValueError, match=r"class 'subprocess\.Popen'; the state files hold"):
        load_checkpoint(SAC, folder, _env("sac"))
    assert not marker.exists()


def test_a_state_of_a_type_the_files_do_not_hold_is_refused_when_saving(tmp_path):
    model = _model("sac")
    model.learn(40)
    with pytest.raises(TypeError, match=r"cannot save extra\['curve'\]: a builtins.set"):
        save_checkpoint(model, tmp_path / "ckpt", extra={"curve": {1, 2}})
    assert not has_checkpoint(tmp_path / "ckpt")


def test_a_pickled_checkpoint_of_version_1_is_refused_and_not_unpickled(tmp_path):
    """Version 1 pickled the env states: such a checkpoint is refused, its pickle never read."""
    import json
    import pickle

    model = _model("sac")
    model.learn(40)
    folder = tmp_path / "ckpt"
    save_checkpoint(model, folder)
    marker = tmp_path / "ran"
    for name in ("state.json", "state.npz"):
        (folder / name).unlink()
    (folder / "state.pkl").write_bytes(pickle.dumps(Payload(marker)))
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "version": 1}))
    assert has_checkpoint(folder)  # found, so that the refusal says why
    with pytest.raises(ValueError, match="version 1, whose env states are a pickle"):
        load_checkpoint(SAC, folder, _env("sac"))
    assert not marker.exists()
    pickle.loads((folder / "state.pkl").read_bytes())  # the payload works when unpickled
    assert marker.exists()
