"""A cascaded position -> attitude -> rate tracking controller for MultiTaskQuad.

It reads only the environment's observation and acts only through its action space, so it
checks the physics, the observation scaling and the success metric end to end, and serves as a
classical baseline. It has the ``predict`` signature of an SB3 model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from multitask_quad.config import GRAVITY_M_S2, QuadConfig
from multitask_quad.observation import ObservationLayout


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the cascade (units 1/s^2, 1/s, 1/s, 1/s)."""

    position: float = 6.0
    velocity: float = 4.0
    attitude: float = 8.0
    rate: float = 30.0
    max_tilt_rad: float = 0.9


class CascadedController:
    """Position PD with reference feed-forward -> geometric attitude P -> body-rate P.

    :param config: the environment's configuration (for the scaling and the vehicle).
    :param action_mode: the environment's action mode.
    :param gains: the controller gains.
    """

    def __init__(
        self,
        config: QuadConfig | None = None,
        action_mode: str = "thrust_rates",
        gains: ControllerGains | None = None,
    ) -> None:
        self.config = config or QuadConfig()
        self.action_mode = action_mode
        self.gains = gains or ControllerGains()
        self.layout = ObservationLayout.from_config(self.config)

    @classmethod
    def for_env(cls, env: Any, gains: ControllerGains | None = None) -> CascadedController:
        """A controller matched to a (possibly wrapped) ``MultiTaskQuadEnv``."""
        base = env.unwrapped
        return cls(base.config, base.action_mode, gains)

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
        collective = float(thrust_vector @ rotation[:, 2])

        # Attitude loop on SO(3): body z along the thrust vector, yaw held at zero.
        z_des = thrust_vector / np.linalg.norm(thrust_vector)
        y_des = np.cross(z_des, np.array([1.0, 0.0, 0.0]))
        y_des /= np.linalg.norm(y_des)
        x_des = np.cross(y_des, z_des)
        rotation_des = np.stack([x_des, y_des, z_des], axis=1)
        error_matrix = rotation_des.T @ rotation - rotation.T @ rotation_des
        attitude_error = 0.5 * np.array(
            [error_matrix[2, 1], error_matrix[0, 2], error_matrix[1, 0]]
        )
        desired_rates = -g.attitude * attitude_error

        hover = quad.weight_n
        if collective >= hover:
            thrust_action = (collective - hover) / (quad.max_thrust_n - hover)
        else:
            thrust_action = collective / hover - 1.0
        if self.action_mode == "thrust_rates":
            body = desired_rates / np.asarray(cfg.rate_controller.max_rate_rad_s)
        else:
            inertia = np.asarray(quad.inertia_kg_m2)
            torque = inertia * g.rate * (desired_rates - rates)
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
            return self.act(observation), None
        batch = len(observation["state"])
        actions = [self.act({k: v[i] for k, v in observation.items()}) for i in range(batch)]
        return np.stack(actions), None


def _rotation_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Body-to-world rotation matrix of a unit quaternion (x, y, z, w)."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
