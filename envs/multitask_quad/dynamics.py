"""The quadrotor rigid body in its own PyBullet physics client.

Frames: the world frame is z-up with gravity along -z. The body frame has z along the thrust
axis. Quaternions are in PyBullet's order (x, y, z, w) and rotate body vectors into the world
frame. Angular velocity is reported in the body frame (body rates), not in PyBullet's world frame.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from multitask_quad.config import GRAVITY_M_S2, QuadrotorParams


@dataclass
class RigidBodyState:
    """Position (m, world), velocity (m/s, world), quaternion (xyzw), body rates (rad/s)."""

    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    body_rates: np.ndarray
    rotation: np.ndarray  # 3x3 body-to-world rotation matrix

    def as_vector(self) -> np.ndarray:
        """The 13-d state [p, v, q, omega]."""
        return np.concatenate([self.position, self.velocity, self.quaternion, self.body_rates])


class QuadrotorSim:
    """A single quadrotor body simulated by PyBullet in its own client.

    The vehicle receives a collective thrust along its body z axis and a body torque at every
    physics step (PyBullet clears external forces after each step). PyBullet's default linear
    and angular damping are removed, and the body has no collision shape: nothing in the scene
    is there to collide with, and a crash is decided by the environment.

    :param params: physical constants of the vehicle.
    :param physics_hz: physics steps per second.
    :param gui: open PyBullet's GUI instead of the headless DIRECT mode.
    """

    def __init__(self, params: QuadrotorParams, physics_hz: int, gui: bool = False) -> None:
        self.params = params
        self.physics_dt = 1.0 / physics_hz
        self.client = -1
        client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if client < 0:
            raise RuntimeError(
                f"could not connect to a PyBullet {'GUI' if gui else 'DIRECT'} physics server"
            )
        self.client = client
        try:
            self._build(params)
        except BaseException:
            self.close()
            raise

    def _build(self, params: QuadrotorParams) -> None:
        cid = self.client
        pb.setGravity(0.0, 0.0, -GRAVITY_M_S2, physicsClientId=cid)
        pb.setTimeStep(self.physics_dt, physicsClientId=cid)
        visual = pb.createVisualShape(
            pb.GEOM_BOX,
            halfExtents=[params.arm_m, params.arm_m, 0.008],
            rgbaColor=[0.15, 0.15, 0.2, 1.0],
            physicsClientId=cid,
        )
        self.body = pb.createMultiBody(
            baseMass=params.mass_kg,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=visual,
            basePosition=[0.0, 0.0, 1.0],
            physicsClientId=cid,
        )
        pb.changeDynamics(
            self.body,
            -1,
            linearDamping=0.0,
            angularDamping=0.0,
            localInertiaDiagonal=list(params.inertia_kg_m2),
            physicsClientId=cid,
        )
        self.inertia = np.asarray(params.inertia_kg_m2, dtype=np.float64)
        self.max_torque = np.asarray(params.max_torque_n_m, dtype=np.float64)

    def reset(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        quaternion: np.ndarray | None = None,
        body_rates: np.ndarray | None = None,
    ) -> None:
        """Place the body (level and at rest by default); ``body_rates`` are in the body frame."""
        cid = self.client
        quaternion = np.array([0.0, 0.0, 0.0, 1.0]) if quaternion is None else quaternion
        body_rates = np.zeros(3) if body_rates is None else body_rates
        pb.resetBasePositionAndOrientation(
            self.body, list(position), list(quaternion), physicsClientId=cid
        )
        rotation = np.array(pb.getMatrixFromQuaternion(list(quaternion))).reshape(3, 3)
        pb.resetBaseVelocity(
            self.body, list(velocity), list(rotation @ body_rates), physicsClientId=cid
        )

    def state(self) -> RigidBodyState:
        """The current state of the body."""
        cid = self.client
        position, quaternion = pb.getBasePositionAndOrientation(self.body, physicsClientId=cid)
        velocity, omega_world = pb.getBaseVelocity(self.body, physicsClientId=cid)
        rotation = np.array(pb.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
        return RigidBodyState(
            np.array(position),
            np.array(velocity),
            np.array(quaternion),
            rotation.T @ np.array(omega_world),
            rotation,
        )

    def body_rates(self) -> np.ndarray:
        """Angular velocity in the body frame, rad/s (cheaper than a full ``state()``)."""
        cid = self.client
        _, quaternion = pb.getBasePositionAndOrientation(self.body, physicsClientId=cid)
        _, omega_world = pb.getBaseVelocity(self.body, physicsClientId=cid)
        rotation = np.array(pb.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
        return rotation.T @ np.array(omega_world)

    def step(self, thrust_n: float, torque_body_n_m: np.ndarray) -> None:
        """Advance one physics step with a body-z thrust (N) and a body torque (N m)."""
        cid = self.client
        pb.applyExternalForce(
            self.body, -1, (0.0, 0.0, thrust_n), (0.0, 0.0, 0.0), pb.LINK_FRAME, physicsClientId=cid
        )
        pb.applyExternalTorque(
            self.body, -1, tuple(torque_body_n_m), pb.LINK_FRAME, physicsClientId=cid
        )
        pb.stepSimulation(physicsClientId=cid)

    def save_state(self) -> bytes:
        """The whole physics state, as PyBullet's ``.bullet`` file bytes.

        Unlike reading the pose and velocities and writing them back with ``resetBase*``, which
        continues within 1e-16 but not bit for bit, :meth:`restore_state` of these bytes continues
        exactly as this simulation would (what resuming a training run needs).
        """
        fd, name = tempfile.mkstemp(suffix=".bullet")
        os.close(fd)
        try:
            pb.saveBullet(name, physicsClientId=self.client)
            with open(name, "rb") as f:
                return f.read()
        finally:
            os.unlink(name)

    def restore_state(self, data: bytes) -> None:
        """Restore a state of :meth:`save_state` (of a simulation built with the same params)."""
        if not isinstance(data, bytes) or not data:
            raise ValueError("restore_state needs the non-empty bytes that save_state returned")
        fd, name = tempfile.mkstemp(suffix=".bullet")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            pb.restoreState(fileName=name, physicsClientId=self.client)
        finally:
            os.unlink(name)

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        client = getattr(self, "client", -1)  # -1 if __init__ failed before connecting
        if client >= 0:
            self.client = -1
            with contextlib.suppress(pb.error):  # already disconnected by PyBullet
                pb.disconnect(physicsClientId=client)

    def __del__(self) -> None:
        # A sim dropped without close() still holds its client (about 27 MiB). Errors are
        # swallowed: at interpreter shutdown pybullet may already be torn down.
        try:  # noqa: SIM105
            self.close()
        except Exception:
            pass
