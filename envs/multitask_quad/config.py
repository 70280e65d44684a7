"""Typed configuration of the quadrotor, the simulation, the reward and the observation scaling.

Every physical constant and every reward weight of the environment lives here, with its unit.
Every numeric field carries its accepted :class:`Range` (in the field's metadata), and
:meth:`QuadConfig.validate` checks all of them, nested sections included, so a bad value fails
when the environment is built, with the field's name and accepted range in the message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

GRAVITY_M_S2 = 9.81
# The reference is sampled at every control step of an episode plus the look-ahead window; more
# samples than this would take gigabytes at reset.
MAX_REFERENCE_STEPS = 1_000_000


@dataclass(frozen=True)
class Range:
    """The accepted values of one numeric configuration field.

    :param low: lower bound (``low_open`` excludes it).
    :param high: upper bound, included.
    :param low_open: whether the value must be strictly above ``low``.
    :param integer: a Python or numpy integer (``bool`` and ``float`` are refused); otherwise a
        finite real number (int or float, numpy scalars too; ``bool`` is refused).
    :param length: the field is a sequence of this many values, each in the range.
    :param optional: ``None`` is accepted as well.
    """

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    integer: bool = False
    length: int | None = None
    optional: bool = False

    def describe(self) -> str:
        """The accepted values in words, e.g. ``"a finite number > 0"``."""
        kind = "integer" if self.integer else "finite number"
        bounds = []
        if self.low > -math.inf:
            bounds.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high < math.inf:
            bounds.append(f"<= {self.high:g}")
        condition = " and ".join(bounds)
        if self.length is None:
            text = f"{'an' if self.integer else 'a'} {kind} {condition}".rstrip()
        else:
            text = f"a sequence of {self.length} {kind}s {condition}".rstrip()
        if self.integer:
            text += " (a Python or numpy int, not a bool or a float)"
        return f"None or {text}" if self.optional else text

    def check(self, name: str, value: Any) -> None:
        """Raise ``ValueError`` naming ``name`` and the accepted range if ``value`` is outside."""
        if value is None and self.optional:
            return
        if self.length is None:
            ok = self._accepts(value)
        else:
            ok = (
                not isinstance(value, (str, bytes))
                and hasattr(value, "__len__")
                and len(value) == self.length
                and all(self._accepts(v) for v in value)
            )
        if not ok:
            raise ValueError(f"{name} must be {self.describe()}, got {value!r}")

    def _accepts(self, value: Any) -> bool:
        if isinstance(value, (bool, np.bool_)):
            return False
        if self.integer:
            if not isinstance(value, (int, np.integer)):
                return False
        elif not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(
            value
        ):
            return False
        above = value > self.low if self.low_open else value >= self.low
        return bool(above and value <= self.high)


POSITIVE = Range(low=0.0, low_open=True)
NON_NEGATIVE = Range(low=0.0)
POSITIVE_3 = Range(low=0.0, low_open=True, length=3)


def _num(default: Any, accepted: Range) -> Any:
    """A dataclass field with its accepted range in the metadata."""
    return field(default=default, metadata={"range": accepted})


def validate_fields(obj: Any, prefix: str = "") -> None:
    """Check every field of the config dataclass ``obj`` (and of its sections) against its range.

    :raises ValueError: naming the first bad field (``prefix`` + name) and its accepted range.
    """
    for f in fields(obj):
        name = prefix + f.name
        value = getattr(obj, f.name)
        if "section" in f.metadata:
            section = f.metadata["section"]
            if not isinstance(value, section):
                raise ValueError(f"{name} must be a {section.__name__}, got {value!r}")
            validate_fields(value, prefix=f"{name}.")
        elif "range" in f.metadata:
            f.metadata["range"].check(name, value)
        else:  # a new field without a range: a bug of this module, found by the tests
            raise TypeError(f"config field {name} declares no accepted Range")


@dataclass(frozen=True)
class QuadrotorParams:
    """A Crazyflie-2.x-like quadrotor (constants of gym-pybullet-drones' cf2x model).

    The simulation applies a collective thrust along the body z axis and a body torque directly
    to the rigid body; there is no motor model and no per-motor saturation. The torque limits
    below are deliberately below what the four motors could give (about 8e-3 N m on roll and
    pitch): they keep the angular acceleration of a full-scale action at about 70 rad/s^2, which
    is ample for every reference in the benchmark and keeps random exploration survivable.
    """

    mass_kg: float = _num(0.027, POSITIVE)
    arm_m: float = _num(0.0397, POSITIVE)
    inertia_kg_m2: tuple[float, float, float] = _num((1.4e-5, 1.4e-5, 2.17e-5), POSITIVE_3)
    # Above 1: the thrust action maps [-1, 0, 1] to [0, hover, maximum] thrust.
    thrust_to_weight: float = _num(2.25, Range(low=1.0, low_open=True))
    max_torque_n_m: tuple[float, float, float] = _num((1.0e-3, 1.0e-3, 3.0e-4), POSITIVE_3)
    collision_radius_m: float = _num(0.06, POSITIVE)

    @property
    def weight_n(self) -> float:
        """Weight mass * g in N, which is also the hover thrust."""
        return self.mass_kg * GRAVITY_M_S2

    @property
    def max_thrust_n(self) -> float:
        """Largest collective thrust in N."""
        return self.thrust_to_weight * self.weight_n


@dataclass(frozen=True)
class RateControllerParams:
    """Inner body-rate loop of the ``"thrust_rates"`` action mode (runs at physics rate).

    torque = inertia * gain * (omega_desired - omega), clipped to ``max_torque_n_m``.
    """

    max_rate_rad_s: tuple[float, float, float] = _num((8.0, 8.0, 3.0), POSITIVE_3)
    gain_1_s: float = _num(30.0, POSITIVE)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the per-step cost c; the reward is exp(-c), in (0, 1]::

        c = position * |p - p_ref|^2 + velocity * |v - v_ref|^2
            + rate * |omega|^2 + action_change * |a - a_prev|^2

    with p in m, v in m/s, omega in rad/s and a the normalised action in [-1, 1]^4. The last two
    terms are the paper's h(s, a). A sharp position term (5 / m^2: reward 0.95 at 10 cm, 0.61 at
    32 cm, position error alone) makes precision pay; exp(-2|e|^2) barely changes below 0.3 m.
    """

    position: float = _num(5.0, NON_NEGATIVE)
    velocity: float = _num(0.2, NON_NEGATIVE)
    rate: float = _num(0.01, NON_NEGATIVE)
    action_change: float = _num(0.02, NON_NEGATIVE)


@dataclass(frozen=True)
class ObservationScale:
    """Fixed divisors that bring every observation part to O(1) (no running statistics)."""

    position_m: float = _num(2.5, POSITIVE)
    velocity_m_s: float = _num(2.0, POSITIVE)
    rate_rad_s: float = _num(10.0, POSITIVE)
    waypoint_offset_m: float = _num(0.5, POSITIVE)
    reference_velocity_m_s: float = _num(2.0, POSITIVE)


@dataclass(frozen=True)
class QuadConfig:
    """Everything that defines a MultiTaskQuad environment apart from its tasks.

    :param control_hz: agent decisions per second.
    :param physics_hz: physics steps per second; ``None`` picks 100 Hz for ``"thrust_torque"``
        and 200 Hz for ``"thrust_rates"`` (the inner rate loop needs the faster rate). Must be a
        multiple of ``control_hz`` and at least 100 Hz.
    :param episode_s: episode duration T in s (500 control steps at the defaults).
    :param speed_m_s: reference speed v along x in m/s; the path length is L = v T.
    :param start_height_m: altitude z of the reference (and of the start) in m.
    :param window: number N of future reference waypoints in the observation.
    :param window_spacing_steps: control steps between two waypoints of the window.
    :param crash_distance_m: position error that ends the episode as a crash; ``None``: no
        position-error termination (the episode then ends only on the other crashes or at its
        end, as in the paper authors' env, whose success is survival).
    :param max_rate_rad_s: body-rate norm that ends the episode as a crash.
    :param success_rms_m: RMS position error below which a full episode is a success.
    :param init_position_noise_m: half-width of the uniform start-position perturbation.
    :param init_velocity_noise_m_s: half-width of the uniform start-velocity perturbation.
    """

    quad: QuadrotorParams = field(
        default_factory=QuadrotorParams, metadata={"section": QuadrotorParams}
    )
    rate_controller: RateControllerParams = field(
        default_factory=RateControllerParams, metadata={"section": RateControllerParams}
    )
    reward: RewardWeights = field(
        default_factory=RewardWeights, metadata={"section": RewardWeights}
    )
    obs_scale: ObservationScale = field(
        default_factory=ObservationScale, metadata={"section": ObservationScale}
    )
    control_hz: int = _num(50, Range(low=1, integer=True))
    physics_hz: int | None = _num(None, Range(low=100, integer=True, optional=True))
    episode_s: float = _num(10.0, POSITIVE)
    speed_m_s: float = _num(0.5, POSITIVE)
    start_height_m: float = _num(1.0, POSITIVE)
    window: int = _num(10, Range(low=1, integer=True))
    window_spacing_steps: int = _num(5, Range(low=1, integer=True))
    crash_distance_m: float | None = _num(1.0, Range(low=0.0, low_open=True, optional=True))
    max_rate_rad_s: float = _num(28.0, POSITIVE)
    success_rms_m: float = _num(0.15, POSITIVE)
    init_position_noise_m: float = _num(0.02, NON_NEGATIVE)
    init_velocity_noise_m_s: float = _num(0.05, NON_NEGATIVE)

    @property
    def control_dt(self) -> float:
        """Control period in s."""
        return 1.0 / self.control_hz

    @property
    def episode_steps(self) -> int:
        """Control steps per episode."""
        return round(self.episode_s * self.control_hz)

    def physics_rate(self, action_mode: str) -> int:
        """Physics rate in Hz for an action mode (``physics_hz`` or the mode's default)."""
        if self.physics_hz is not None:
            return self.physics_hz
        return 200 if action_mode == "thrust_rates" else 100

    def validate(self, action_mode: str) -> None:
        """Raise ``ValueError`` if the configuration cannot be simulated.

        Every field (nested sections included) is checked against its :class:`Range`: type,
        finiteness, sign. Then the checks across fields: ``physics_hz`` a multiple of
        ``control_hz``, and an episode of at least 1 and at most :data:`MAX_REFERENCE_STEPS`
        control steps (look-ahead window included).
        """
        validate_fields(self)
        hz = self.physics_rate(action_mode)
        if hz < 100 or hz % self.control_hz != 0:
            raise ValueError(
                f"physics_hz={hz} must be at least 100 and a multiple of "
                f"control_hz={self.control_hz}"
            )
        steps = self.episode_s * self.control_hz
        look_ahead = (self.window - 1) * self.window_spacing_steps
        if steps < 1.0 - 1e-9:
            raise ValueError(
                f"episode_s={self.episode_s!r} gives fewer than 1 control step at "
                f"control_hz={self.control_hz}; accepted: episode_s >= 1 / control_hz = "
                f"{1.0 / self.control_hz:g} s"
            )
        if look_ahead > MAX_REFERENCE_STEPS or steps + look_ahead > MAX_REFERENCE_STEPS:
            raise ValueError(
                f"episode_s * control_hz + (window - 1) * window_spacing_steps (the reference "
                f"samples of an episode) must be at most {MAX_REFERENCE_STEPS}, got "
                f"episode_s={self.episode_s!r}, control_hz={self.control_hz}, "
                f"window={self.window}, window_spacing_steps={self.window_spacing_steps}; "
                f"accepted at these rates: episode_s <= "
                f"{MAX_REFERENCE_STEPS / self.control_hz:g} s less the look-ahead"
            )

    def with_overrides(self, **overrides: Any) -> QuadConfig:
        """A copy with top-level fields replaced; unknown names raise ``ValueError``."""
        known = set(self.__dataclass_fields__)
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown QuadConfig field(s) {unknown}; accepted: {sorted(known)}")
        return replace(self, **overrides)
