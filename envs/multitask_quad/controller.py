"""Tracking controllers for MultiTaskQuad: the reference rows of the results tables.

Both read only the environment's observation and act only through its action space, with the
``predict`` signature of an SB3 model, so they check the physics, the observation scaling and the
success metric end to end, and run wherever a policy runs:

- :class:`CascadedController` is *observation-limited*: of the reference it uses the look-ahead
  window (0.02 s to 0.92 s ahead) and nothing else, never the task coefficients.
- :class:`PlanningController` has *full knowledge*: it reads the task coefficients, rebuilds the
  whole reference from them with the env's configuration, plans at the first step of an episode
  a catch-up trajectory within an acceleration and a jerk limit over the whole episode, and
  tracks that plan with differential-flatness feed-forward (acceleration into the thrust vector,
  jerk into body rates).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from multitask_quad.config import GRAVITY_M_S2, QuadConfig
from multitask_quad.observation import DecodedObservation, ObservationLayout
from multitask_quad.trajectories import config_reference

_Controller = TypeVar("_Controller", bound="TrackingController")


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the cascade (units 1/s^2, 1/s, 1/s, 1/s)."""

    position: float = 6.0
    velocity: float = 4.0
    attitude: float = 8.0
    rate: float = 30.0
    max_tilt_rad: float = 0.9


@dataclass(frozen=True)
class PlanningGains:
    """Limits of the plan and gains of the tracking loops of :class:`PlanningController`.

    :param accel_limit: largest horizontal acceleration of the plan, m/s^2 (the default
        vehicle's level-flight limit is 19.8: all thrust beyond the weight turned sideways).
    :param jerk_limit: largest jerk of the plan on each horizontal axis, m/s^3.
    :param velocity_weight: weight of the squared velocity error beside the squared position
        error in the plan's cost, s^2.
    :param smoothing: the jerk penalties tried, smallest first; the plan is the first whose
        acceleration and jerk are within the limits (the last one if none is).
    :param position: position feedback gain around the plan, 1/s^2.
    :param velocity: velocity feedback gain around the plan, 1/s.
    :param attitude: attitude gain, 1/s.
    :param rate: body-rate gain of the ``"thrust_torque"`` mode, 1/s.
    :param max_tilt_rad: largest commanded tilt.
    :param lead_steps: control steps ahead at which the plan's acceleration and jerk are fed
        forward (the lag of the attitude loop).
    """

    accel_limit: float = 19.0
    jerk_limit: float = 400.0
    velocity_weight: float = 0.05
    smoothing: tuple[float, ...] = field(default=tuple(np.logspace(-8, -2, 25).tolist()))
    position: float = 30.0
    velocity: float = 10.0
    attitude: float = 10.0
    rate: float = 30.0
    max_tilt_rad: float = 1.2
    lead_steps: int = 1


class TrackingController:
    """What the controllers share: the env's config and action mode, the attitude loop and the
    mapping to the env's action, and SB3's ``predict``.

    :param config: the environment's configuration (for the scaling and the vehicle).
    :param action_mode: the environment's action mode.
    :param gains: the controller's gains (its ``gains_type``; None: the defaults).
    """

    gains_type: type = ControllerGains

    def __init__(
        self, config: QuadConfig | None = None, action_mode: str = "thrust_rates", gains: Any = None
    ) -> None:
        self.config = config or QuadConfig()
        self.action_mode = action_mode
        self.gains = gains or self.gains_type()
        self.layout = ObservationLayout.from_config(self.config)

    @classmethod
    def for_env(cls: type[_Controller], env: Any, gains: Any = None) -> _Controller:
        """A controller matched to a (possibly wrapped) ``MultiTaskQuadEnv``: its config and
        action mode."""
        base = env.unwrapped
        return cls(base.config, base.action_mode, gains)

    def _act_at(self, obs: dict[str, np.ndarray], index: int) -> np.ndarray:
        """The action for one observation, of the ``index``-th env of a batch."""
        raise NotImplementedError

    def _action(
        self,
        thrust_vector: np.ndarray,
        rotation: np.ndarray,
        rates: np.ndarray,
        attitude_gain: float,
        feedforward_rates: np.ndarray | None = None,
    ) -> np.ndarray:
        """The env action that points the body z axis along ``thrust_vector`` (yaw held at zero)
        with the thrust's component along the current body z axis: a geometric attitude loop on
        SO(3) giving body rates (plus ``feedforward_rates``, body frame), then the action mode's
        thrust and rate or torque commands."""
        cfg, quad = self.config, self.config.quad
        collective = float(thrust_vector @ rotation[:, 2])
        z_des = thrust_vector / np.linalg.norm(thrust_vector)
        y_des = np.cross(z_des, np.array([1.0, 0.0, 0.0]))
        y_des /= np.linalg.norm(y_des)
        x_des = np.cross(y_des, z_des)
        rotation_des = np.stack([x_des, y_des, z_des], axis=1)
        error_matrix = rotation_des.T @ rotation - rotation.T @ rotation_des
        attitude_error = 0.5 * np.array(
            [error_matrix[2, 1], error_matrix[0, 2], error_matrix[1, 0]]
        )
        desired_rates = -attitude_gain * attitude_error
        if feedforward_rates is not None:
            desired_rates = feedforward_rates + desired_rates

        hover = quad.weight_n
        if collective >= hover:
            thrust_action = (collective - hover) / (quad.max_thrust_n - hover)
        else:
            thrust_action = collective / hover - 1.0
        if self.action_mode == "thrust_rates":
            body = desired_rates / np.asarray(cfg.rate_controller.max_rate_rad_s)
        else:
            inertia = np.asarray(quad.inertia_kg_m2)
            torque = inertia * self.gains.rate * (desired_rates - rates)
            torque += np.cross(rates, inertia * rates)
            body = torque / np.asarray(quad.max_torque_n_m)
        return np.clip(np.concatenate([[thrust_action], body]), -1.0, 1.0).astype(np.float32)

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3-style ``predict``: accepts one observation or a batch (leading axis)."""
        if np.asarray(observation["state"]).ndim == 1:
            return self._act_at(observation, 0), None
        batch = len(observation["state"])
        actions = [self._act_at({k: v[i] for k, v in observation.items()}, i) for i in range(batch)]
        return np.stack(actions), None


class CascadedController(TrackingController):
    """Position PD with reference feed-forward -> geometric attitude P -> body-rate P.

    Observation-limited: it reads the vehicle's state and the look-ahead window of the
    reference (the reference acceleration is the difference of the window's first two
    velocities), not the task coefficients.

    :param config: the environment's configuration (for the scaling and the vehicle).
    :param action_mode: the environment's action mode.
    :param gains: the controller gains.
    """

    gains_type = ControllerGains

    def __init__(
        self,
        config: QuadConfig | None = None,
        action_mode: str = "thrust_rates",
        gains: ControllerGains | None = None,
    ) -> None:
        super().__init__(config, action_mode, gains)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The action for one (unbatched) observation."""
        cfg, g = self.config, self.gains
        quad = cfg.quad
        decoded = self.layout.decode(obs)
        velocity = decoded.velocity_m_s
        qx, qy, qz, qw = decoded.quaternion
        rates = decoded.body_rates_rad_s
        offsets = decoded.waypoint_offsets_m
        ref_velocity = decoded.reference_velocities_m_s
        if cfg.window > 1:
            spacing_s = cfg.window_spacing_steps * cfg.control_dt
            ref_accel = (ref_velocity[1] - ref_velocity[0]) / spacing_s
        else:
            ref_accel = np.zeros(3)

        # Position loop: desired acceleration, then the thrust vector that produces it.
        accel = ref_accel + g.position * offsets[0] + g.velocity * (ref_velocity[0] - velocity)
        thrust_vector = quad.mass_kg * (accel + np.array([0.0, 0.0, GRAVITY_M_S2]))
        horizontal = np.linalg.norm(thrust_vector[:2])
        max_horizontal = np.tan(g.max_tilt_rad) * max(thrust_vector[2], 1e-6)
        if horizontal > max_horizontal:
            thrust_vector[:2] *= max_horizontal / horizontal
        rotation = _rotation_from_quaternion(qx, qy, qz, qw)
        return self._action(thrust_vector, rotation, rates, g.attitude)

    def _act_at(self, obs: dict[str, np.ndarray], index: int) -> np.ndarray:
        return self.act(obs)


@dataclass
class Plan:
    """A planned trajectory from control step ``start`` on, relative to the start of the
    reference (world frame): row i holds step ``start + i``.

    :param start: the control step of row 0 (the observation the plan was made from).
    :param task: the task coefficients it was planned for.
    :param position_m: planned positions, (n + 1, 3).
    :param velocity_m_s: planned velocities, (n + 1, 3).
    :param acceleration_m_s2: planned accelerations, (n + 1, 3).
    :param jerk_m_s3: planned jerks, (n + 1, 3) (the last row repeats the one before).
    :param smoothing: the jerk penalty of the plan.
    """

    start: int
    task: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    jerk_m_s3: np.ndarray
    smoothing: float
    last_step: int = -1


def jerk_integration(n: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities and accelerations at steps 1..n as linear maps (n x n) of the jerks
    j_0..j_(n-1), each constant over one step of ``dt`` (exact integration from rest at 0)."""
    k = np.arange(1, n + 1)[:, None]
    i = np.arange(n)[None, :]
    before = i < k
    m = (k - i - 1).astype(np.float64)  # whole steps between the end of jerk i and step k
    acceleration = np.where(before, dt, 0.0)
    velocity = np.where(before, dt**2 * (m + 0.5), 0.0)
    position = np.where(before, dt**3 * (m**2 / 2 + m / 2 + 1 / 6), 0.0)
    return position, velocity, acceleration


class PlanningController(TrackingController):
    """Full knowledge: plan the whole episode from the task, then track the plan.

    At the first step of an episode (and whenever the observations stop following on, e.g. a
    new task), it rebuilds the task's reference
    (:func:`~multitask_quad.trajectories.config_reference` of the observation's coefficients;
    the step is read from the first waypoint of the window) and plans jerk inputs of a triple
    integrator per axis that minimise the squared position error (plus ``velocity_weight``
    times the squared velocity error, plus a jerk penalty) over the rest of the episode: one
    linear solve per penalty of ``smoothing``, taking the smallest penalty whose horizontal
    acceleration and jerk stay within ``accel_limit`` and ``jerk_limit``. Then at each step:
    the plan's acceleration plus PD feedback on the plan gives the thrust vector, the plan's
    jerk gives the feed-forward body rates (the rotation of the thrust direction), and the
    attitude loop and the action mapping are the cascaded controller's. One plan is kept per
    env of a batch.

    :param config: the environment's configuration.
    :param action_mode: the environment's action mode.
    :param gains: the plan's limits and the loop gains (:class:`PlanningGains`).
    """

    gains_type = PlanningGains

    def __init__(
        self,
        config: QuadConfig | None = None,
        action_mode: str = "thrust_rates",
        gains: PlanningGains | None = None,
    ) -> None:
        super().__init__(config, action_mode, gains)
        g = self.gains
        if not g.smoothing or min(g.smoothing) < 0.0:
            raise ValueError(
                f"PlanningGains.smoothing must be a non-empty sequence of penalties >= 0, got "
                f"{g.smoothing!r}"
            )
        if not (g.accel_limit > 0.0 and g.jerk_limit > 0.0 and g.lead_steps >= 0):
            raise ValueError(
                "PlanningGains needs accel_limit > 0, jerk_limit > 0 and lead_steps >= 0, got "
                f"{g.accel_limit!r}, {g.jerk_limit!r}, {g.lead_steps!r}"
            )
        cfg = self.config
        self._reference_samples = (
            cfg.episode_steps + 2 + (cfg.window - 1) * cfg.window_spacing_steps
        )
        self._origin = np.array([0.0, 0.0, cfg.start_height_m])
        self._plans: dict[int, Plan] = {}
        self._systems: dict[int, tuple[np.ndarray, ...]] = {}

    def step_of(self, obs: dict[str, np.ndarray]) -> int:
        """The control step k of an observation (its first waypoint is the reference at k + 1)."""
        return self._step(self.layout.decode(obs))

    def _step(self, d: DecodedObservation) -> int:
        x_next = d.position_m[0] + d.waypoint_offsets_m[0, 0]
        cfg = self.config
        return round(float(x_next) / (cfg.speed_m_s * cfg.control_dt)) - 1

    def plan(
        self,
        task: np.ndarray,
        step: int,
        position_m: np.ndarray,
        velocity_m_s: np.ndarray,
        acceleration_m_s2: np.ndarray | None = None,
    ) -> Plan:
        """Plan from the state at control step ``step`` (position relative to the start of the
        reference) to the end of the episode."""
        cfg, g = self.config, self.gains
        reference = config_reference(task, cfg, self._reference_samples)
        n = max(cfg.episode_steps - step, 1)
        target_p = reference.position_m[step + 1 : step + 1 + n] - self._origin
        target_v = reference.velocity_m_s[step + 1 : step + 1 + n]
        p0 = np.asarray(position_m, dtype=np.float64)
        v0 = np.asarray(velocity_m_s, dtype=np.float64)
        a0 = np.zeros(3) if acceleration_m_s2 is None else np.asarray(acceleration_m_s2)
        positions, velocities, accelerations, eigenvalues, eigenvectors = self._system(n)
        t = np.arange(1, n + 1)[:, None] * cfg.control_dt
        free_p = p0 + v0 * t + 0.5 * a0 * t**2
        free_v = v0 + a0 * t
        rhs = positions.T @ (target_p - free_p) + g.velocity_weight * (
            velocities.T @ (target_v - free_v)
        )
        projected = eigenvectors.T @ rhs
        for smoothing in g.smoothing:  # (normal + smoothing I) jerk = rhs, in the eigenbasis
            jerk = eigenvectors @ (projected / (eigenvalues + smoothing)[:, None])
            accel = a0 + accelerations @ jerk
            if (
                np.linalg.norm(accel[:, :2], axis=1).max() <= g.accel_limit
                and np.abs(jerk[:, :2]).max() <= g.jerk_limit
            ):
                break
        return Plan(
            start=step,
            task=np.array(task, dtype=np.float64),
            position_m=np.vstack([p0, free_p + positions @ jerk]),
            velocity_m_s=np.vstack([v0, free_v + velocities @ jerk]),
            acceleration_m_s2=np.vstack([a0, accel]),
            jerk_m_s3=np.vstack([jerk, jerk[-1:]]),
            smoothing=float(smoothing),
        )

    def _system(self, n: int) -> tuple[np.ndarray, ...]:
        """The integration maps of an n-step plan and the eigendecomposition of its cost's
        normal matrix (cached for the last n)."""
        if n not in self._systems:
            positions, velocities, accelerations = jerk_integration(n, self.config.control_dt)
            normal = positions.T @ positions + self.gains.velocity_weight * (
                velocities.T @ velocities
            )
            eigenvalues, eigenvectors = np.linalg.eigh(normal)
            eigenvalues = np.maximum(eigenvalues, 0.0)  # PSD; rounding may leave -1e-12
            self._systems = {n: (positions, velocities, accelerations, eigenvalues, eigenvectors)}
        return self._systems[n]

    def act(self, obs: dict[str, np.ndarray], index: int = 0) -> np.ndarray:
        """The action for one (unbatched) observation; ``index`` names the env of a batch whose
        plan to follow (a new plan is made at its episode's first step)."""
        cfg, g = self.config, self.gains
        d = self.layout.decode(obs)
        step = self._step(d)
        plan = self._plans.get(index)
        if (
            plan is None
            or step == 0
            or step != plan.last_step + 1
            or not np.array_equal(plan.task, d.task)
        ):
            plan = self.plan(d.task, step, d.position_m, d.velocity_m_s)
            self._plans[index] = plan
        plan.last_step = step
        i = min(step - plan.start, len(plan.position_m) - 1)
        lead = min(i + g.lead_steps, len(plan.position_m) - 1)
        accel = (
            plan.acceleration_m_s2[lead]
            + g.position * (plan.position_m[i] - d.position_m)
            + g.velocity * (plan.velocity_m_s[i] - d.velocity_m_s)
        )
        quad = cfg.quad
        thrust_vector = quad.mass_kg * (accel + np.array([0.0, 0.0, GRAVITY_M_S2]))
        horizontal = np.linalg.norm(thrust_vector[:2])
        max_horizontal = np.tan(g.max_tilt_rad) * max(thrust_vector[2], 1e-6)
        if horizontal > max_horizontal:
            thrust_vector[:2] *= max_horizontal / horizontal
        rotation = _rotation_from_quaternion(*d.quaternion)
        # Flatness: the thrust direction z = f / |f| turns at z x dz/dt, dz/dt from df/dt = m j.
        size = np.linalg.norm(thrust_vector)
        z = thrust_vector / size
        f_dot = quad.mass_kg * plan.jerk_m_s3[lead]
        z_dot = (f_dot - z * (z @ f_dot)) / size
        feedforward = rotation.T @ np.cross(z, z_dot)
        return self._action(thrust_vector, rotation, d.body_rates_rad_s, g.attitude, feedforward)

    def _act_at(self, obs: dict[str, np.ndarray], index: int) -> np.ndarray:
        return self.act(obs, index)


def _rotation_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Body-to-world rotation matrix of a unit quaternion (x, y, z, w)."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
