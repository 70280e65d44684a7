"""multitask_quad.observation: the observation dict's sizes, slices, scaling and sign convention,
encoded and decoded by hand (the env's own observations are checked in test_env.py)."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from gymnasium import spaces

from multitask_quad.config import ObservationScale, QuadConfig
from multitask_quad.observation import DecodedObservation, ObservationLayout

# Divisors unlike the defaults and unlike each other, so that a part scaled by another part's
# divisor shows.
SCALE = ObservationScale(
    position_m=2.0,
    velocity_m_s=4.0,
    rate_rad_s=8.0,
    waypoint_offset_m=0.5,
    reference_velocity_m_s=0.25,
)
WINDOW = 3


def physical(window: int = WINDOW) -> dict[str, np.ndarray]:
    """One state in physical units, every value distinct."""
    return dict(
        position_m=np.array([1.0, -2.0, 0.5]),
        velocity_m_s=np.array([0.4, 0.8, -1.2]),
        quaternion=np.array([0.1, -0.2, 0.3, np.sqrt(1.0 - 0.14)]),
        body_rates_rad_s=np.array([-4.0, 2.0, 8.0]),
        task=np.arange(7, dtype=np.float64) / 10,
        waypoint_offsets_m=np.arange(3 * window, dtype=np.float64).reshape(window, 3) / 100,
        reference_velocities_m_s=-np.arange(3 * window, dtype=np.float64).reshape(window, 3),
    )


@pytest.fixture
def layout() -> ObservationLayout:
    return ObservationLayout(WINDOW, SCALE)


def test_sizes_and_slices_of_the_layout(layout: ObservationLayout) -> None:
    """The state is 13 long (p, v, q, omega), the reference 6 N: N offsets, then N velocities;
    a config's layout has its window and scale."""
    assert ObservationLayout.STATE_SIZE == 13
    state = np.arange(13)
    parts = [ObservationLayout.POSITION, ObservationLayout.VELOCITY]
    parts += [ObservationLayout.QUATERNION, ObservationLayout.BODY_RATES]
    assert [len(state[s]) for s in parts] == [3, 3, 4, 3]
    np.testing.assert_array_equal(np.concatenate([state[s] for s in parts]), state)
    assert layout.reference_size == 18
    assert layout.waypoint_offsets == slice(0, 9)
    assert layout.reference_velocities == slice(9, 18)
    config = QuadConfig(window=4, obs_scale=SCALE)
    assert ObservationLayout.from_config(config) == ObservationLayout(4, SCALE)
    assert ObservationLayout.from_config(QuadConfig()).window == QuadConfig().window


def test_space_is_three_unbounded_float32_boxes(layout: ObservationLayout) -> None:
    """The space has the parts ``state`` (13), ``task`` (7) and ``reference`` (6 N), unbounded
    float32, and holds what ``encode`` makes."""
    space = layout.space()
    assert isinstance(space, spaces.Dict)
    assert {k: box.shape for k, box in space.spaces.items()} == {
        "reference": (18,),
        "state": (13,),
        "task": (7,),
    }
    for box in space.spaces.values():
        assert box.dtype == np.float32
        assert np.all(np.isneginf(box.low)) and np.all(np.isposinf(box.high))
    assert space.contains(layout.encode(**physical()))
    assert ObservationLayout(5, SCALE).space()["reference"].shape == (30,)


def test_encode_scales_each_part_by_its_own_divisor(layout: ObservationLayout) -> None:
    """Position, velocity, body rates, offsets and reference velocities are divided by their
    divisors, the quaternion and the task are not; waypoints are x y z each, in order."""
    x = physical()
    obs = layout.encode(**x)
    assert set(obs) == {"state", "task", "reference"}
    assert all(v.dtype == np.float32 for v in obs.values())
    expected_state = np.concatenate(
        [x["position_m"] / 2.0, x["velocity_m_s"] / 4.0, x["quaternion"], [-0.5, 0.25, 1.0]]
    )
    np.testing.assert_allclose(obs["state"], expected_state, rtol=1e-6)
    np.testing.assert_allclose(obs["task"], x["task"], rtol=1e-6)
    np.testing.assert_allclose(obs["reference"][:9], np.arange(9) / 100 / 0.5, rtol=1e-6)
    np.testing.assert_allclose(obs["reference"][9:], -np.arange(9) / 0.25, rtol=1e-6)
    # The second waypoint's offset is reference[3:6]: x y z per waypoint, not per axis.
    np.testing.assert_allclose(obs["reference"][3:6] * 0.5, x["waypoint_offsets_m"][1], atol=1e-7)


def test_encode_picks_the_quaternion_sign_with_w_non_negative(layout: ObservationLayout) -> None:
    """q and -q are the same rotation: a negative w is flipped, w >= 0 (0 included) is kept,
    and the caller's array is not changed."""
    x = physical()
    flipped = {**x, "quaternion": -x["quaternion"]}
    q = layout.encode(**flipped)["state"][6:10]
    np.testing.assert_allclose(q, x["quaternion"], rtol=1e-6)
    assert q[3] > 0
    np.testing.assert_array_equal(flipped["quaternion"], -x["quaternion"])  # left as given
    zero_w = np.array([0.0, -1.0, 0.0, 0.0])
    np.testing.assert_array_equal(
        layout.encode(**{**x, "quaternion": zero_w})["state"][6:10], zero_w
    )


def test_decode_gives_the_physical_values_back(layout: ObservationLayout) -> None:
    """``decode`` inverts ``encode`` (to float32 precision) into float64 arrays with the
    waypoints as (N, 3); the quaternion comes back with w >= 0."""
    x = physical()
    x["quaternion"] = -x["quaternion"]
    decoded = layout.decode(layout.encode(**x))
    assert isinstance(decoded, DecodedObservation)
    for name, value in dataclasses.asdict(decoded).items():
        assert value.dtype == np.float64, name
        expected = -x[name] if name == "quaternion" else x[name]
        assert value.shape == expected.shape, name
        np.testing.assert_allclose(value, expected, rtol=1e-6, atol=1e-7, err_msg=name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        decoded.task = np.zeros(7)  # type: ignore[misc]


def test_decode_keeps_the_leading_axes_of_a_batch(layout: ObservationLayout) -> None:
    """A (2, 3) batch of observations decodes part-wise, each entry as decoded alone."""
    rng = np.random.default_rng(0)
    sizes = {"state": 13, "task": 7, "reference": 18}
    singles = [
        {k: rng.normal(size=n).astype(np.float32) for k, n in sizes.items()} for _ in range(6)
    ]
    batch = {k: np.stack([o[k] for o in singles]).reshape(2, 3, -1) for k in singles[0]}
    decoded = layout.decode(batch)
    assert decoded.position_m.shape == (2, 3, 3)
    assert decoded.quaternion.shape == (2, 3, 4)
    assert decoded.task.shape == (2, 3, 7)
    assert (
        decoded.waypoint_offsets_m.shape == decoded.reference_velocities_m_s.shape == (2, 3, 3, 3)
    )
    one = layout.decode(singles[4])  # row 1, column 1
    for name, value in dataclasses.asdict(one).items():
        np.testing.assert_array_equal(getattr(decoded, name)[1, 1], value, err_msg=name)


def test_decode_refuses_parts_of_another_layout(layout: ObservationLayout) -> None:
    """A part of the wrong length (another window, a truncated state or task) raises ValueError
    naming the sizes found, the layout's and its window; a missing part raises KeyError."""
    good = layout.encode(**physical())
    other_window = ObservationLayout(5, SCALE).encode(**physical(window=5))
    with pytest.raises(ValueError, match=r"'reference': \(30,\).*'reference': \(18,\).*window=3"):
        layout.decode(other_window)
    for part, size in (("state", 12), ("task", 6)):
        with pytest.raises(ValueError, match=rf"'{part}': \({size},\).*window=3"):
            layout.decode({**good, part: good[part][:size]})
    with pytest.raises(KeyError, match="reference"):
        layout.decode({"state": good["state"], "task": good["task"]})


def test_encode_refuses_arguments_of_the_wrong_shape(layout: ObservationLayout) -> None:
    """An argument of the wrong shape (a window of another length, a 3-long quaternion, a flat
    waypoint array) raises ValueError naming it, its shape and the expected one."""
    bad = {
        "waypoint_offsets_m": (np.zeros((5, 3)), (3, 3)),
        "reference_velocities_m_s": (np.zeros((2, 3)), (3, 3)),
        "quaternion": (np.zeros(3), (4,)),
        "task": (np.zeros(6), (7,)),
        "position_m": (np.zeros(2), (3,)),
    }
    for name, (value, expected) in bad.items():
        match = re.escape(f"{name} has shape {value.shape}, expected {expected} (window=3)")
        with pytest.raises(ValueError, match=match):
            layout.encode(**{**physical(), name: value})
    with pytest.raises(ValueError, match=r"waypoint_offsets_m has shape \(9,\)"):
        layout.encode(**{**physical(), "waypoint_offsets_m": np.zeros(9)})
