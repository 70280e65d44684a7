"""The MultiTaskQuad-v0 gymnasium environment."""

import dataclasses
import gc
import re
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pybullet as pb
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

import multitask_quad
import sb3_repmt  # noqa: F401
from multitask_quad.config import ObservationScale, QuadConfig, QuadrotorParams, RewardWeights
from multitask_quad.env import ACTION_MODES, MultiTaskQuadEnv, NoDisplayError, ResetNeeded
from multitask_quad.trajectories import MAX_ABS_COEFF, one_hot

QUIET = {"init_position_noise_m": 0.0, "init_velocity_noise_m_s": 0.0}


@pytest.fixture
def make():
    envs = []

    def _make(**kwargs):
        env = MultiTaskQuadEnv(**kwargs)
        envs.append(env)
        return env

    yield _make
    for env in envs:
        env.close()


def test_registration_does_not_import_pybullet():
    code = (
        "import sys, sb3_repmt, gymnasium as g; g.spec('MultiTaskQuad-v0'); "
        "print('pybullet' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_make_by_id_and_by_module_path_and_vec_env():
    for env_id in ("MultiTaskQuad-v0", "multitask_quad:MultiTaskQuad-v0"):
        env = gym.make(env_id, task_set="id")
        assert isinstance(env.unwrapped, MultiTaskQuadEnv)
        env.close()
    vec = make_vec_env("MultiTaskQuad-v0", n_envs=2, env_kwargs={"action_mode": "thrust_torque"})
    obs = vec.reset()
    assert obs["state"].shape == (2, 13)
    vec.close()


@pytest.mark.parametrize("action_mode", ACTION_MODES)
def test_checkers_pass(make, action_mode):
    gym_check_env(make(action_mode=action_mode), skip_render_check=True)
    sb3_check_env(make(action_mode=action_mode), warn=True)


def test_observation_layout(make):
    env = make(tasks=[one_hot(2)], **QUIET)
    obs, _ = env.reset(seed=0)
    assert {k: v.shape for k, v in obs.items()} == {
        "state": (13,),
        "task": (7,),
        "reference": (60,),
    }
    assert all(v.dtype == np.float32 for v in obs.values())
    np.testing.assert_array_equal(obs["task"], one_hot(2))
    np.testing.assert_allclose(obs["state"][:6], 0.0, atol=1e-7)  # at the start, at rest
    np.testing.assert_allclose(obs["state"][6:10], [0, 0, 0, 1])
    ref = env.reference
    scale = env.config.obs_scale
    idx = 1 + np.arange(10) * 5
    offsets = obs["reference"][:30].reshape(10, 3) * scale.waypoint_offset_m
    np.testing.assert_allclose(offsets, ref.position_m[idx] - ref.position_m[0], atol=1e-6)
    velocities = obs["reference"][30:].reshape(10, 3) * scale.reference_velocity_m_s
    np.testing.assert_allclose(velocities, ref.velocity_m_s[idx], atol=1e-6)


def test_hover_action_holds_altitude(make):
    env = make(action_mode="thrust_torque", speed_m_s=0.01, **QUIET)
    env.reset(seed=0)
    for _ in range(50):
        obs, *_ = env.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(obs["state"][:6], 0.0, atol=1e-6)


@pytest.mark.parametrize("action_mode", ACTION_MODES)
def test_rate_action_tracks_body_rate(make, action_mode):
    env = make(action_mode=action_mode, speed_m_s=0.01, **QUIET)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.0, 0.0, 0.0, 0.5], np.float32))  # yaw only
    rates = obs["state"][10:13] * env.config.obs_scale.rate_rad_s
    assert rates[2] > 0.1 and abs(rates[0]) < 1e-6 and abs(rates[1]) < 1e-6
    if action_mode == "thrust_rates":
        for _ in range(20):
            obs, *_ = env.step(np.array([0.0, 0.0, 0.0, 0.5], np.float32))
        rates = obs["state"][10:13] * env.config.obs_scale.rate_rad_s
        desired = 0.5 * env.config.rate_controller.max_rate_rad_s[2]
        assert rates[2] == pytest.approx(desired, rel=0.05)


def test_crash_terminates_and_reports(make):
    env = make()
    env.reset(seed=0)
    steps = 0
    while True:
        _, reward, terminated, truncated, info = env.step(np.array([-1.0, 0, 0, 0], np.float32))
        steps += 1
        assert 0.0 < reward <= 1.0
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert steps < 50
    assert info["crashed"] and info["crash_reason"] == "position error"
    assert info["is_success"] is False
    assert {"rms_error", "max_error", "task", "cost_position", "cost_velocity"} <= set(info)


def test_without_a_crash_distance_the_episode_runs_on_far_from_the_reference(make):
    """``crash_distance_m=None`` (the paper authors' env) has no position-error termination:
    a falling vehicle flies on until it ends by time, several m from the reference."""
    env = make(crash_distance_m=None, episode_s=2.0)
    env.reset(seed=0)
    while True:
        _, reward, terminated, truncated, info = env.step(np.array([-1.0, 0, 0, 0], np.float32))
        assert 0.0 <= reward <= 1.0  # exp(-cost) reaches 0.0 far from the reference
        if terminated or truncated:
            break
    assert truncated and not terminated and not info["crashed"]
    assert info["max_error"] > 5.0 and info["episode_steps"] == 100
    assert info["is_success"] is False  # the RMS error is far above the threshold


def test_upside_down_is_a_crash(make):
    env = make(action_mode="thrust_torque", speed_m_s=0.01, **QUIET)
    env.reset(seed=0)
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.array([0.0, 1.0, 0.0, 0.0], np.float32))
        if terminated:
            break
    assert terminated and info["crash_reason"] in {"upside down", "body rate"}


def test_time_limit_is_truncation_and_success(make):
    from multitask_quad.controller import CascadedController

    env = make(episode_s=2.0, tasks=[one_hot(1)])
    controller = CascadedController.for_env(env)
    obs, _ = env.reset(seed=0)
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(controller.act(obs))
        steps += 1
        if terminated or truncated:
            break
    assert steps == 100 and truncated and not terminated
    assert info["is_success"] is True and info["rms_error"] < 0.15


def test_same_seed_same_trajectory_and_envs_do_not_interfere(make):
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (40, 4)).astype(np.float32)

    def run(env, seed):
        obs, _ = env.reset(seed=seed)
        out = [obs["state"]]
        for a in actions:
            obs, *_ = env.step(a)
            out.append(obs["state"])
        return np.array(out)

    a, b = make(task_set="id"), make(task_set="id")
    first = run(a, 7)
    np.testing.assert_array_equal(first, run(b, 7))
    # Interleaved stepping of two envs gives the same trajectories as stepping each alone.
    a.reset(seed=7)
    b.reset(seed=8)
    trajectories = {0: [], 1: []}
    for action in actions:
        for i, env in enumerate((a, b)):
            trajectories[i].append(env.step(action)[0]["state"])
    np.testing.assert_array_equal(np.array(trajectories[0]), first[1:])
    assert not np.array_equal(np.array(trajectories[1]), first[1:])


def test_task_sources(make):
    env = make(tasks=[one_hot(3), one_hot(4)], task_sampling="cycle")
    seen = [env.reset(seed=i)[0]["task"].argmax() for i in range(4)]
    assert seen == [3, 4, 3, 4]
    obs, _ = env.reset(options={"task": one_hot(6)})
    assert obs["task"].argmax() == 6
    env = make(task_set="ood")
    assert all(np.any(env.reset(seed=i)[0]["task"][3:] != 0) for i in range(10))


def test_reset_rebuilds_nothing(make):
    env = make()
    env.reset(seed=0)
    body, client = env.sim.body, env.sim.client
    env.reset(seed=1)
    assert (env.sim.body, env.sim.client) == (body, client)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"task_set": "hard"}, "accepted"),
        ({"tasks": [[1.0, 0.0, 0.0]]}, "7 Legendre coefficients"),
        ({"tasks": [[np.inf] + [0.0] * 6]}, "finite"),
        ({"tasks": []}, "at least one"),
        ({"task_set": "id", "tasks": [one_hot(0)]}, "not both"),
        ({"action_mode": "rpm"}, "accepted"),
        ({"task_sampling": "roundrobin"}, "accepted"),
        ({"render_mode": "ascii"}, "accepted"),
        ({"physics_hz": 75}, "physics_hz"),
        ({"episode_len": 3}, "unknown QuadConfig field"),
        ({"tasks": [[1e39] + [0.0] * 6]}, r"\|c_i\| <= 1000"),
        ({"tasks": [["a"] * 7]}, "7 Legendre coefficients"),
        ({"tasks": 3}, "sequence of 7-coefficient vectors"),
        # Fewer than one control step per episode.
        ({"episode_s": 0.01}, r"episode_s=0.01 gives fewer than 1 control step.*>= .*0.02 s"),
        ({"episode_s": 1e9}, r"at most 1000000.*episode_s <= 20000 s"),
        # Values that used to pass validation and break later.
        ({"crash_distance_m": -1.0}, "crash_distance_m must be None or a finite number > 0"),
        ({"crash_distance_m": np.nan}, "crash_distance_m must be None or a finite number > 0"),
        ({"max_rate_rad_s": -28.0}, "max_rate_rad_s must be a finite number > 0"),
        ({"max_rate_rad_s": np.nan}, "max_rate_rad_s must be a finite number > 0"),
        ({"init_position_noise_m": -0.02}, "init_position_noise_m must be a finite number >= 0"),
        ({"init_velocity_noise_m_s": np.nan}, "init_velocity_noise_m_s must be a finite number"),
        ({"physics_hz": 200.0}, "physics_hz must be None or an integer >= 100"),
        ({"window": 2.5}, "window must be an integer >= 1"),
        ({"window": True}, "window must be an integer >= 1 .*not a bool"),
        ({"control_hz": np.float64(50.0)}, "control_hz must be an integer >= 1"),
        ({"episode_s": "10"}, "episode_s must be a finite number > 0"),
        ({"speed_m_s": 1e37}, "beyond float32.*speed_m_s=1e\\+37"),
        ({"quad": {"mass_kg": 1.0}}, "quad must be a QuadrotorParams"),
        ({"config": QuadConfig(quad=QuadrotorParams(mass_kg=-1.0))}, "quad.mass_kg must be"),
        ({"config": QuadConfig(reward=RewardWeights(rate=np.nan))}, "reward.rate must be"),
        (
            {"config": QuadConfig(obs_scale=ObservationScale(position_m=1e-40))},
            r"beyond float32.*obs_scale.position_m",
        ),
        (
            {"config": QuadConfig(quad=QuadrotorParams(inertia_kg_m2=(1e-5, 1e-5)))},
            "quad.inertia_kg_m2 must be a sequence of 3 finite numbers > 0",
        ),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MultiTaskQuadEnv(**kwargs)


def _leaf_fields(obj, prefix=""):
    """(dotted name, Range) of every numeric field of a config dataclass, sections included."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaf_fields(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f.metadata["range"]  # KeyError: a field without a Range


def _replace(config, dotted, value):
    head, _, rest = dotted.partition(".")
    if rest:
        value = _replace(getattr(config, head), rest, value)
    return dataclasses.replace(config, **{head: value})


def _bad_values(accepted):
    if accepted.length is not None:
        return [(np.nan,) * accepted.length, (1.0,) * (accepted.length - 1), 1.0]
    values = [True, "1", None] if not accepted.optional else [True, "1"]
    if accepted.integer:
        return [*values, 2.5, np.float64(200.0), accepted.low - 1]
    return [*values, np.nan, np.inf, -np.inf, accepted.low - 1.0]


def test_every_numeric_config_field_is_validated():
    leaves = dict(_leaf_fields(QuadConfig()))
    assert len(leaves) == 29 and "quad.inertia_kg_m2" in leaves and "physics_hz" in leaves
    for name, accepted in leaves.items():
        for bad in _bad_values(accepted):
            config = _replace(QuadConfig(), name, bad)
            with pytest.raises(ValueError, match=re.escape(f"{name} must be")):
                config.validate("thrust_rates")
    # Numpy integers are integers, numpy floats are numbers.
    QuadConfig(
        control_hz=np.int64(50), physics_hz=np.int32(200), episode_s=np.float32(2.0)
    ).validate("thrust_rates")
    QuadConfig(control_hz=np.int64(50), window=np.int16(3)).validate("thrust_torque")


def test_largest_task_coefficients_keep_observations_finite(make):
    env = make(tasks=[np.full(7, MAX_ABS_COEFF)], episode_s=1.0)
    obs, _ = env.reset(seed=0)
    obs2, *_ = env.step(np.zeros(4))
    assert all(np.all(np.isfinite(v)) for o in (obs, obs2) for v in o.values())
    with pytest.raises(ValueError, match=r"\|c_i\| <= 1000"):
        env.reset(options={"task": [0.0] * 6 + [1e39]})


def test_step_after_the_episode_ended_needs_reset(make):
    env = make(episode_s=0.04, tasks=[one_hot(0)], **QUIET)  # 2 control steps
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(4))
    env.reset(seed=0)
    assert env.step(np.zeros(4))[3] is False
    assert env.step(np.zeros(4))[3] is True  # truncated
    for _ in range(2):
        with pytest.raises(RuntimeError, match=r"episode has ended.*call reset\(\)"):
            env.step(np.zeros(4))
    env.reset(seed=1)
    assert env.step(np.zeros(4))[3] is False
    # The same after a crash (terminated); the error is gymnasium's ResetNeeded too.
    env = make()
    env.reset(seed=0)
    while not env.step(np.array([-1.0, 0.0, 0.0, 0.0]))[2]:
        pass
    with pytest.raises(gym.error.ResetNeeded, match=r"call reset\(\)"):
        env.step(np.zeros(4))


def test_one_control_step_episode(make):
    env = make(episode_s=0.02, tasks=[one_hot(0)])
    env.reset(seed=0)
    _, _, terminated, truncated, info = env.step(np.zeros(4))
    assert truncated and not terminated and info["episode_steps"] == 1


def test_reset_options_must_be_a_dict_with_known_keys(make):
    env = make()
    with pytest.raises(ValueError, match=r"dict or None, got list .*accepted keys: \['task'\]"):
        env.reset(options=[one_hot(1)])
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['tasks'\].*\['task'\]"):
        env.reset(options={"tasks": one_hot(1)})
    assert env.reset(options={})[0]["task"].shape == (7,)
    assert env.reset(options={"task": None})[0]["task"].shape == (7,)


@pytest.mark.parametrize("platform", ["linux", "freebsd14"])
def test_human_render_without_display_fails_fast(monkeypatch, platform):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", platform)
    match = r"no display was found.*render_mode=\"rgb_array\""
    with pytest.raises(NoDisplayError, match=match) as caught:
        MultiTaskQuadEnv(render_mode="human")
    assert isinstance(caught.value, RuntimeError) and isinstance(caught.value, gym.error.Error)
    with pytest.raises(NoDisplayError, match=match):
        gym.make("MultiTaskQuad-v0", render_mode="human")
    # gymnasium's full check_env makes one env per declared render mode: it now stops at once
    # on "human" instead of hanging in PyBullet's GUI.
    env = gym.make("MultiTaskQuad-v0", render_mode="rgb_array")
    with pytest.raises(NoDisplayError):
        gym_check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_full_gymnasium_check_env_with_render_check(make, render_mode):
    # Without a registry spec check_env renders only the env's own mode (no GUI is opened).
    gym_check_env(make(render_mode=render_mode, episode_s=1.0))


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_garbage_collected_env_releases_its_pybullet_client():
    env = MultiTaskQuadEnv()
    cid = env.sim.client
    assert pb.isConnected(physicsClientId=cid)
    del env
    gc.collect()
    assert not pb.isConnected(physicsClientId=cid)
    # Also through gym.make's wrappers.
    env = gym.make("MultiTaskQuad-v0")
    cid = env.unwrapped.sim.client
    del env
    gc.collect()
    assert not pb.isConnected(physicsClientId=cid)
    # close() twice, then garbage collection, is fine; so is a half-constructed env.
    env = MultiTaskQuadEnv()
    env.close()
    env.close()
    del env
    with pytest.raises(ValueError):
        MultiTaskQuadEnv(action_mode="rpm")
    with pytest.raises(ValueError):
        MultiTaskQuadEnv(window=0)
    gc.collect()


def test_unclosed_env_at_interpreter_exit_is_quiet():
    code = (
        "from multitask_quad.env import MultiTaskQuadEnv; "
        "env = MultiTaskQuadEnv(); env.reset(seed=0); other = MultiTaskQuadEnv()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "Exception ignored" not in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize(
    "env_id",
    ["multitask_quad:MultiTaskQuad-v0", multitask_quad.ENV_ID, MultiTaskQuadEnv],
    ids=["module-id", "ENV_ID", "class"],
)
def test_subproc_vec_env_with_spawn(env_id):
    # Spawned workers start without this package imported; each id form must still find it.
    vec = make_vec_env(
        env_id,
        n_envs=2,
        vec_env_cls=SubprocVecEnv,
        vec_env_kwargs={"start_method": "spawn"},
        env_kwargs={"episode_s": 0.06, "tasks": [[1.0] + [0.0] * 6]},
    )
    try:
        obs = vec.reset()
        assert obs["state"].shape == (2, 13)
        for _ in range(4):  # past the 3-step episode end: SB3 resets the workers itself
            obs, _, dones, _ = vec.step(np.zeros((2, 4), np.float32))
        assert obs["reference"].shape == (2, 60) and dones.shape == (2,)
    finally:
        vec.close()


def test_env_id_constant_is_the_plain_id():
    import pickle

    assert multitask_quad.ENV_ID == "MultiTaskQuad-v0"
    assert gym.spec(multitask_quad.ENV_ID).id == "MultiTaskQuad-v0"
    assert type(gym.spec(multitask_quad.ENV_ID).id) is str
    assert pickle.loads(pickle.dumps(multitask_quad.ENV_ID)) == "MultiTaskQuad-v0"
    # Unpickled in a fresh interpreter, the constant registers the env there.
    code = (
        "import pickle, sys, gymnasium as g; pickle.loads(sys.stdin.buffer.read()); "
        "print(g.spec('MultiTaskQuad-v0').id)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        input=pickle.dumps(multitask_quad.ENV_ID),
        capture_output=True,
        check=True,
    )
    assert out.stdout.decode().strip() == "MultiTaskQuad-v0"


def test_decoding_an_observation_gives_the_internal_state_back(make):
    env = make(task_set="ood", window=4, window_spacing_steps=3)
    layout = env.observation_layout
    assert layout.space() == env.observation_space
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(10):
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, 4))
    decoded = layout.decode(obs)
    state = env.sim.state()
    q = state.quaternion if state.quaternion[3] >= 0 else -state.quaternion
    idx = env._step + 1 + np.arange(4) * 3
    close = {"rtol": 1e-6, "atol": 1e-7}
    np.testing.assert_allclose(decoded.position_m, state.position - [0, 0, 1.0], **close)
    np.testing.assert_allclose(decoded.velocity_m_s, state.velocity, **close)
    np.testing.assert_allclose(decoded.quaternion, q, **close)
    np.testing.assert_allclose(decoded.body_rates_rad_s, state.body_rates, **close)
    np.testing.assert_allclose(decoded.task, env.task, **close)
    offsets = env.reference.position_m[idx] - state.position
    np.testing.assert_allclose(decoded.waypoint_offsets_m, offsets, **close)
    np.testing.assert_allclose(decoded.reference_velocities_m_s, env.reference.velocity_m_s[idx])
    # Encoding the decoded values gives the observation back; a batch decodes part-wise.
    again = layout.encode(**dataclasses.asdict(decoded))
    for key in obs:
        np.testing.assert_allclose(again[key], obs[key], rtol=1e-6)
    batch = layout.decode({k: np.stack([v, v]) for k, v in obs.items()})
    assert batch.waypoint_offsets_m.shape == (2, 4, 3)
    np.testing.assert_array_equal(batch.waypoint_offsets_m[1], decoded.waypoint_offsets_m)
    with pytest.raises(ValueError, match="window=10"):
        make().observation_layout.decode(obs)


def test_bad_reset_task_and_actions(make):
    env = make()
    with pytest.raises(ValueError, match="7 Legendre"):
        env.reset(options={"task": [1.0]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))


def test_out_of_range_actions_are_clipped(make):
    a, b = make(**QUIET), make(**QUIET)
    a.reset(seed=0)
    b.reset(seed=0)
    obs_a, *_ = a.step(np.array([5.0, -3.0, 2.0, 1.5]))
    obs_b, *_ = b.step(np.array([1.0, -1.0, 1.0, 1.0]))
    np.testing.assert_array_equal(obs_a["state"], obs_b["state"])


def test_rgb_array_render(make):
    env = make(render_mode="rgb_array", task_set="ood")
    env.reset(seed=0)
    env.step(np.zeros(4))
    image = env.render()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert image.std() > 1.0  # not a blank frame
    assert make().render() is None


def test_config_is_typed_and_overridable():
    cfg = QuadConfig().with_overrides(episode_s=4.0)
    assert cfg.episode_steps == 200
    assert cfg.physics_rate("thrust_rates") == 200
    assert cfg.physics_rate("thrust_torque") == 100
    assert cfg.quad.max_thrust_n == pytest.approx(2.25 * cfg.quad.weight_n)


def test_render_draws_scenery_without_touching_the_physics():
    """rgb_array frames show the trail and the overlay; the rendered episode is the same episode
    (the ground and the dots are visual only)."""
    task = [0, 0, 0, 1, 0, 0, 0]
    plain = MultiTaskQuadEnv(episode_s=1.0)
    shown = MultiTaskQuadEnv(episode_s=1.0, render_mode="rgb_array")
    obs_plain, _ = plain.reset(seed=4, options={"task": task})
    obs_shown, _ = shown.reset(seed=4, options={"task": task})
    first = shown.render()
    action = np.array([-1.0, 0.0, 0.0, 0.0])  # no thrust: it falls towards the ground
    for _ in range(50):
        obs_plain, r_plain, t_plain, tr_plain, _ = plain.step(action)
        obs_shown, r_shown, t_shown, tr_shown, _ = shown.step(action)
        assert (r_plain, t_plain, tr_plain) == (r_shown, t_shown, tr_shown)
        for key in obs_plain:
            np.testing.assert_array_equal(obs_plain[key], obs_shown[key])
        if t_plain or tr_plain:
            break
        frame = shown.render()
    assert frame.shape == first.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert (frame[:14] != first[:14]).any()  # the overlay's time and error changed
    assert (frame[:14] < 100).any()  # dark text on the white overlay band
    plain.close()
    shown.close()


def _run(env, actions):
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info.get("is_success")))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append((obs, None, None, None, None))
    return out


def test_get_state_and_set_state_continue_the_episode_bit_for_bit(make):
    """A fresh env given a mid-episode snapshot continues exactly: observations, rewards, the
    end of the episode and the next task drawn (what resuming a training run relies on)."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.15, 0.15, (400, 4))
    actions[:, 0] += 0.05
    env = make(episode_s=2.0)
    env.reset(seed=4)
    _run(env, actions[:60])
    snapshot = env.get_state()
    expected = _run(env, actions[60:])
    assert sum(r[1] is None for r in expected) >= 2  # two resets, hence two drawn tasks
    other = make(episode_s=2.0)
    other.reset(seed=123)
    _run(other, actions[:7])
    other.set_state(snapshot)
    got = _run(other, actions[60:])
    assert len(got) == len(expected)
    for (obs_a, *rest_a), (obs_b, *rest_b) in zip(expected, got, strict=True):
        for key in obs_a:
            np.testing.assert_array_equal(obs_a[key], obs_b[key])
        assert rest_a == rest_b
    # the snapshot is not consumed: a second restore gives the same again
    other.set_state(snapshot)
    assert _run(other, actions[60:65])[-1][1] == expected[4][1]


def test_set_state_rejects_what_get_state_did_not_make(make):
    env = make()
    env.reset(seed=0)
    snapshot = env.get_state()
    with pytest.raises(ValueError, match=r"snapshot of MultiTaskQuadEnv\.get_state"):
        env.set_state({"step": 3})
    with pytest.raises(ValueError, match="lacks"):
        env.set_state({k: v for k, v in snapshot.items() if k != "physics"})
    with pytest.raises(ValueError, match="another episode length"):
        make(episode_s=2.0).set_state(snapshot)


def test_rgb_array_envs_add_the_render_markers_at_their_first_render_only(make):
    """SB3's make_vec_env builds every training env with render_mode="rgb_array": its world keeps
    the vehicle alone (each step about 1.8x cheaper than with the 101 render-only bodies) until
    something renders, and a snapshot restores only into an env whose world matches."""
    venv = make_vec_env("MultiTaskQuad-v0", n_envs=1, env_kwargs={"episode_s": 0.2})
    env = venv.envs[0].unwrapped
    assert env.render_mode == "rgb_array"
    venv.reset()
    for _ in range(15):  # past an episode end and its reset
        venv.step(np.zeros((1, 4)))
    client = env.sim.client
    assert pb.getNumBodies(physicsClientId=client) == 1
    unrendered = env.get_state()
    assert env.render().shape == (240, 320, 3)
    assert pb.getNumBodies(physicsClientId=client) == 102  # ground, 40 + 60 dots, vehicle
    rendered = env.get_state()
    venv.step(np.zeros((1, 4)))
    assert pb.getNumBodies(physicsClientId=client) == 102  # kept, and moved, at later resets
    other = make(episode_s=0.2, render_mode="rgb_array")
    other.set_state(rendered)  # places the markers first, as the snapshot's world had them
    assert pb.getNumBodies(physicsClientId=other.sim.client) == 102
    with pytest.raises(ValueError, match="has rendered"):
        other.set_state(unrendered)
    venv.close()
