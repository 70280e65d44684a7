"""The layout of MultiTaskQuad's observation dict, written and read back in this one place.

The environment builds its observations with :meth:`ObservationLayout.encode` and its
observation space with :meth:`ObservationLayout.space`; the classical controller (or any code
that needs physical quantities back) reads them with :meth:`ObservationLayout.decode`. Every
part is float32 and divided by a fixed constant of
:class:`~multitask_quad.config.ObservationScale`:

- ``"state"`` (13): the task-invariant state [p, v, q, omega] of the paper.
  ``[0:3]`` p: position in the world frame (z up), relative to the start of the reference
  (0, 0, start height), / ``position_m``; ``[3:6]`` v: velocity in the world frame,
  / ``velocity_m_s``; ``[6:10]`` q: orientation quaternion (x, y, z, w), body to world, sign
  chosen so that w >= 0; ``[10:13]`` omega: body rates in the body frame, / ``rate_rad_s``.
- ``"task"`` (7): the Legendre coefficients c_0..c_6, unscaled.
- ``"reference"`` (6 N, N = ``window``): the next N reference waypoints, first as offsets
  p_ref - p in the world frame / ``waypoint_offset_m`` (``[0:3N]``, x y z per waypoint), then
  as reference velocities in the world frame / ``reference_velocity_m_s`` (``[3N:6N]``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from multitask_quad.config import ObservationScale, QuadConfig
from multitask_quad.trajectories import NUM_COEFFS

_UNBOUNDED = np.float32(np.inf)


@dataclass(frozen=True)
class DecodedObservation:
    """An observation in physical units (float64; a batch keeps its leading axes).

    :param position_m: position relative to the start of the reference, world frame, (..., 3).
    :param velocity_m_s: velocity, world frame, (..., 3).
    :param quaternion: orientation (x, y, z, w), body to world, w >= 0, (..., 4).
    :param body_rates_rad_s: angular velocity in the body frame, (..., 3).
    :param task: the Legendre coefficients, (..., 7).
    :param waypoint_offsets_m: p_ref - p of the N window waypoints, world frame, (..., N, 3).
    :param reference_velocities_m_s: reference velocities of the waypoints, (..., N, 3).
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    quaternion: np.ndarray
    body_rates_rad_s: np.ndarray
    task: np.ndarray
    waypoint_offsets_m: np.ndarray
    reference_velocities_m_s: np.ndarray


@dataclass(frozen=True)
class ObservationLayout:
    """Sizes, slices and scaling of the observation dict (described in
    :mod:`multitask_quad.observation`).

    :param window: number N of reference waypoints.
    :param scale: the fixed divisors of the parts.
    """

    window: int
    scale: ObservationScale

    STATE_SIZE: ClassVar[int] = 13
    POSITION: ClassVar[slice] = slice(0, 3)
    VELOCITY: ClassVar[slice] = slice(3, 6)
    QUATERNION: ClassVar[slice] = slice(6, 10)
    BODY_RATES: ClassVar[slice] = slice(10, 13)

    @classmethod
    def from_config(cls, config: QuadConfig) -> ObservationLayout:
        """The layout of an environment built with ``config``."""
        return cls(config.window, config.obs_scale)

    @property
    def reference_size(self) -> int:
        """Length 6 N of the ``"reference"`` part."""
        return 6 * self.window

    @property
    def waypoint_offsets(self) -> slice:
        """Slice of the waypoint offsets in ``"reference"`` (x y z per waypoint)."""
        return slice(0, 3 * self.window)

    @property
    def reference_velocities(self) -> slice:
        """Slice of the reference velocities in ``"reference"`` (x y z per waypoint)."""
        return slice(3 * self.window, 6 * self.window)

    def space(self) -> spaces.Dict:
        """The observation space (unbounded float32 boxes)."""
        return spaces.Dict(
            {
                "state": spaces.Box(-_UNBOUNDED, _UNBOUNDED, (self.STATE_SIZE,), np.float32),
                "task": spaces.Box(-_UNBOUNDED, _UNBOUNDED, (NUM_COEFFS,), np.float32),
                "reference": spaces.Box(
                    -_UNBOUNDED, _UNBOUNDED, (self.reference_size,), np.float32
                ),
            }
        )

    def encode(
        self,
        *,
        position_m: np.ndarray,
        velocity_m_s: np.ndarray,
        quaternion: np.ndarray,
        body_rates_rad_s: np.ndarray,
        task: np.ndarray,
        waypoint_offsets_m: np.ndarray,
        reference_velocities_m_s: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """The observation dict of one state (the arguments as in :class:`DecodedObservation`;
        the quaternion may have either sign, it is flipped to w >= 0 here).

        :raises ValueError: if an argument does not have its shape in this layout (e.g. a
            window of another length).
        """
        shapes = {
            "position_m": (np.shape(position_m), (3,)),
            "velocity_m_s": (np.shape(velocity_m_s), (3,)),
            "quaternion": (np.shape(quaternion), (4,)),
            "body_rates_rad_s": (np.shape(body_rates_rad_s), (3,)),
            "task": (np.shape(task), (NUM_COEFFS,)),
            "waypoint_offsets_m": (np.shape(waypoint_offsets_m), (self.window, 3)),
            "reference_velocities_m_s": (np.shape(reference_velocities_m_s), (self.window, 3)),
        }
        for name, (shape, expected) in shapes.items():
            if shape != expected:
                raise ValueError(
                    f"{name} has shape {shape}, expected {expected} (window={self.window})"
                )
        scale = self.scale
        q = quaternion if quaternion[3] >= 0.0 else -quaternion
        offsets = waypoint_offsets_m / scale.waypoint_offset_m
        velocities = reference_velocities_m_s / scale.reference_velocity_m_s
        return {
            "state": np.concatenate(
                [
                    position_m / scale.position_m,
                    velocity_m_s / scale.velocity_m_s,
                    q,
                    body_rates_rad_s / scale.rate_rad_s,
                ]
            ).astype(np.float32),
            "task": task.astype(np.float32),
            "reference": np.concatenate([offsets.ravel(), velocities.ravel()]).astype(np.float32),
        }

    def decode(self, observation: Mapping[str, Any]) -> DecodedObservation:
        """An observation dict (one, or a batch along leading axes) in physical units.

        :raises ValueError: if the parts do not have this layout's sizes (e.g. an observation of
            an environment with another ``window``).
        """
        scale, n = self.scale, self.window
        state = np.asarray(observation["state"], dtype=np.float64)
        task = np.asarray(observation["task"], dtype=np.float64)
        ref = np.asarray(observation["reference"], dtype=np.float64)
        sizes = {"state": state.shape[-1:], "task": task.shape[-1:], "reference": ref.shape[-1:]}
        expected = {
            "state": (self.STATE_SIZE,),
            "task": (NUM_COEFFS,),
            "reference": (self.reference_size,),
        }
        if sizes != expected:
            raise ValueError(
                f"observation part sizes {sizes} do not match the layout {expected} "
                f"(window={n}); was it made by an environment with another config?"
            )
        batch = ref.shape[:-1]
        return DecodedObservation(
            position_m=state[..., self.POSITION] * scale.position_m,
            velocity_m_s=state[..., self.VELOCITY] * scale.velocity_m_s,
            quaternion=state[..., self.QUATERNION],
            body_rates_rad_s=state[..., self.BODY_RATES] * scale.rate_rad_s,
            task=task,
            waypoint_offsets_m=ref[..., self.waypoint_offsets].reshape(*batch, n, 3)
            * scale.waypoint_offset_m,
            reference_velocities_m_s=ref[..., self.reference_velocities].reshape(*batch, n, 3)
            * scale.reference_velocity_m_s,
        )
