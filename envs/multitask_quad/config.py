"""Typed configuration of the quadrotor, the simulation, the reward and the observation scaling.

Every physical constant and every reward weight of the environment lives here, with its unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class QuadrotorParams:
    """A Crazyflie-2.x-like quadrotor (constants of gym-pybullet-drones' cf2x model).

    The simulation applies a collective thrust along the body z axis and a body torque directly
    to the rigid body; there is no motor model and no per-motor saturation. The torque limits
    below are deliberately below what the four motors could give (about 8e-3 N m on roll and
    pitch): they keep the angular acceleration of a full-scale action at about 70 rad/s^2, which
    is ample for every reference in the benchmark and keeps random exploration survivable.
    """

    mass_kg: float = 0.027
    arm_m: float = 0.0397
    inertia_kg_m2: tuple[float, float, float] = (1.4e-5, 1.4e-5, 2.17e-5)
    thrust_to_weight: float = 2.25
    max_torque_n_m: tuple[float, float, float] = (1.0e-3, 1.0e-3, 3.0e-4)
    collision_radius_m: float = 0.06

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

    max_rate_rad_s: tuple[float, float, float] = (8.0, 8.0, 3.0)
    gain_1_s: float = 30.0


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the per-step cost c; the reward is exp(-c), in (0, 1].

    c = position * |p - p_ref|^2 + velocity * |v - v_ref|^2
        + rate * |omega|^2 + action_change * |a - a_prev|^2
    with p in m, v in m/s, omega in rad/s and a the normalised action in [-1, 1]^4. The last two
    terms are the paper's h(s, a). A sharp position term (5 / m^2: reward 0.95 at 1 cm, 0.61 at
    10 cm) makes precision pay; exp(-2|e|^2) barely changes below 0.3 m.
    """

    position: float = 5.0
    velocity: float = 0.2
    rate: float = 0.01
    action_change: float = 0.02


@dataclass(frozen=True)
class ObservationScale:
    """Fixed divisors that bring every observation part to O(1) (no running statistics)."""

    position_m: float = 2.5
    velocity_m_s: float = 2.0
    rate_rad_s: float = 10.0
    waypoint_offset_m: float = 0.5
    reference_velocity_m_s: float = 2.0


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
    :param crash_distance_m: position error that ends the episode as a crash.
    :param max_rate_rad_s: body-rate norm that ends the episode as a crash.
    :param success_rms_m: RMS position error below which a full episode is a success.
    :param init_position_noise_m: half-width of the uniform start-position perturbation.
    :param init_velocity_noise_m_s: half-width of the uniform start-velocity perturbation.
    """

    quad: QuadrotorParams = field(default_factory=QuadrotorParams)
    rate_controller: RateControllerParams = field(default_factory=RateControllerParams)
    reward: RewardWeights = field(default_factory=RewardWeights)
    obs_scale: ObservationScale = field(default_factory=ObservationScale)
    control_hz: int = 50
    physics_hz: int | None = None
    episode_s: float = 10.0
    speed_m_s: float = 0.5
    start_height_m: float = 1.0
    window: int = 10
    window_spacing_steps: int = 5
    crash_distance_m: float = 1.0
    max_rate_rad_s: float = 28.0
    success_rms_m: float = 0.15
    init_position_noise_m: float = 0.02
    init_velocity_noise_m_s: float = 0.05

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
        """Raise ``ValueError`` if the configuration cannot be simulated."""
        hz = self.physics_rate(action_mode)
        if self.control_hz <= 0 or hz < 100 or hz % self.control_hz != 0:
            raise ValueError(
                f"physics_hz={hz} must be at least 100 and a multiple of "
                f"control_hz={self.control_hz}"
            )
        for name in ("episode_s", "speed_m_s", "start_height_m", "success_rms_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if self.window < 1 or self.window_spacing_steps < 1:
            raise ValueError(
                f"window ({self.window}) and window_spacing_steps ({self.window_spacing_steps}) "
                "must be at least 1"
            )

    def with_overrides(self, **overrides: Any) -> QuadConfig:
        """A copy with top-level fields replaced; unknown names raise ``ValueError``."""
        known = set(self.__dataclass_fields__)
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown QuadConfig field(s) {unknown}; accepted: {sorted(known)}")
        return replace(self, **overrides)
