"""``MultiTaskQuad-v0``: quadrotor trajectory following with Legendre-polynomial tasks.

Observation, a ``spaces.Dict`` (all float32, each part divided by a fixed constant of
:class:`~multitask_quad.config.ObservationScale`; the layout is written and read back by
:class:`~multitask_quad.observation.ObservationLayout`, ``env.observation_layout``):

- ``"state"`` (13): the task-invariant state [p, v, q, omega] of the paper.
  p: position in the world frame (z up), relative to the start of the reference
  (0, 0, start height), / 2.5 m; v: velocity in the world frame, / 2 m/s; q: orientation
  quaternion (x, y, z, w), body to world, sign chosen so that w >= 0; omega: body rates in the
  body frame, / 10 rad/s.
- ``"task"`` (7): the Legendre coefficients c_0..c_6, unscaled.
- ``"reference"`` (6 N, N = ``window``): the next N reference waypoints, at the control steps
  k+1, k+1+s, ..., k+1+(N-1) s (s = ``window_spacing_steps``, 5 steps = 0.1 s by default:
  waypoints 0.02 s to 0.92 s ahead), first as offsets p_ref - p in the world frame / 0.5 m
  (3 N values, x y z per waypoint), then as reference velocities in the world frame / 2 m/s
  (3 N values). The first waypoint is the one the next reward compares the position with.

Action, ``Box(-1, 1, (4,))``; out-of-range values are clipped, a wrong shape or NaN raises:

- a[0], collective thrust: 0 is hover thrust; +1 is the maximum (thrust-to-weight 2.25),
  -1 is zero thrust (piecewise linear).
- ``action_mode="thrust_rates"`` (default): a[1:] are desired body rates, times
  ``max_rate_rad_s`` (8, 8, 3 rad/s), tracked by a proportional rate loop at physics rate.
- ``action_mode="thrust_torque"``: a[1:] are body torques, times ``max_torque_n_m``.

Reward: exp(-c) with c the paper's cost (see :class:`~multitask_quad.config.RewardWeights`);
every surviving step earns something in (0, 1]. A crash (position error > 1 m, body up-vector
below the horizon, body-rate norm > 28 rad/s, non-finite state) sets ``terminated``; the end of
the episode (500 steps = 10 s) sets ``truncated``. At the last step ``info`` holds
``is_success`` (no crash and RMS position error < 0.15 m), ``rms_error``, ``max_error``,
``task``, ``crashed`` and ``crash_reason``. ``step()`` after that raises :class:`ResetNeeded`
until ``reset()`` is called.

Bad arguments fail at construction with a ``ValueError`` that names the argument and its
accepted values (every numeric config field is checked, see
:meth:`~multitask_quad.config.QuadConfig.validate`); ``render_mode="human"`` without a display
raises :class:`NoDisplayError` instead of hanging in PyBullet's GUI. ``close()`` releases the
PyBullet client (about 27 MiB); an environment that is garbage-collected unclosed releases it
too.
"""

from __future__ import annotations

import copy
import math
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from multitask_quad.config import GRAVITY_M_S2, QuadConfig
from multitask_quad.dynamics import QuadrotorSim
from multitask_quad.observation import ObservationLayout
from multitask_quad.trajectories import (
    MAX_ABS_COEFF,
    NUM_COEFFS,
    Reference,
    config_reference,
    sample_task,
    validate_task,
    validate_task_set,
)

ACTION_MODES = ("thrust_rates", "thrust_torque")
TASK_SAMPLING = ("random", "cycle")
RESET_OPTIONS = ("task",)
# Observation bounds that the worst-case task may reach must stay this far below float32's max.
_FLOAT32_HEADROOM = 1e3
# The layout of get_state()'s snapshot.
_STATE_VERSION = 1
_STATE_KEYS = frozenset(
    (
        "physics",
        "task",
        "reference",
        "step",
        "episode_over",
        "prev_action",
        "sq_error_sum",
        "max_error",
        "position",
        "cycle_index",
        "np_random",
        "np_random_seed",
        "markers",
    )
)


class ResetNeeded(gym.error.ResetNeeded, RuntimeError):
    """``step()`` before the first ``reset()`` or after the episode ended."""


class NoDisplayError(gym.error.Error, RuntimeError):
    """``render_mode="human"`` (PyBullet's GUI) on a machine without a display."""


def display_available() -> bool:
    """Whether PyBullet's GUI can open a window: on Linux and other X11/Wayland systems, whether
    ``DISPLAY`` or ``WAYLAND_DISPLAY`` is set; always true on macOS and Windows."""
    if sys.platform in ("darwin", "win32", "cygwin"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class MultiTaskQuadEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """A quadrotor that follows the Legendre reference of its task (observation, action,
    reward and episode end: :mod:`multitask_quad.env`).

    :param task_set: ``"source"`` (default), ``"id"`` or ``"ood"``: the family a task is drawn
        from at every reset. Not allowed together with ``tasks``.
    :param tasks: user tasks, a sequence of 7-coefficient vectors, used instead of a task set.
    :param task_sampling: ``"random"`` draws a task of ``tasks`` (or of the set) at every reset;
        ``"cycle"`` walks through ``tasks`` in order (for fixed evaluation suites).
    :param action_mode: ``"thrust_rates"`` or ``"thrust_torque"``.
    :param render_mode: ``None``, ``"rgb_array"`` (camera image, headless) or ``"human"``
        (PyBullet GUI; needs a display, else :class:`NoDisplayError`).
    :param config: the simulation, reward and scaling constants.
    :param config_overrides: top-level :class:`QuadConfig` fields to replace, e.g.
        ``episode_s=4.0`` or ``speed_m_s=0.3``.

    ``reset(options={"task": c})`` runs one episode on the task ``c`` whatever the task source;
    ``options`` must be ``None`` or a dict with keys among :data:`RESET_OPTIONS`.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 50}
    # Every step earns exp(-cost) in (0, 1]: the range of the reward, for code that bounds returns.
    reward_bounds: ClassVar[tuple[float, float]] = (0.0, 1.0)

    def __init__(
        self,
        task_set: str | None = None,
        tasks: Sequence[Sequence[float]] | np.ndarray | None = None,
        task_sampling: str = "random",
        action_mode: str = "thrust_rates",
        render_mode: str | None = None,
        config: QuadConfig | None = None,
        **config_overrides: Any,
    ) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {action_mode!r}; accepted: {list(ACTION_MODES)}")
        if task_sampling not in TASK_SAMPLING:
            raise ValueError(
                f"unknown task_sampling {task_sampling!r}; accepted: {list(TASK_SAMPLING)}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; accepted: None, "
                f"{self.metadata['render_modes']}"
            )
        if render_mode == "human" and not display_available():
            raise NoDisplayError(
                'render_mode="human" opens PyBullet\'s GUI, which needs a display, but no display '
                "was found (neither DISPLAY nor WAYLAND_DISPLAY is set); use "
                'render_mode="rgb_array" for camera images without a display, or render_mode=None'
            )
        if tasks is not None and task_set is not None:
            raise ValueError("give either task_set or tasks, not both")
        self.task_set = None if tasks is not None else validate_task_set(task_set or "source")
        if tasks is not None:
            if isinstance(tasks, (str, bytes)) or not hasattr(tasks, "__iter__"):
                raise ValueError(
                    f"tasks must be a sequence of {NUM_COEFFS}-coefficient vectors, got {tasks!r}"
                )
            task_list = [validate_task(t) for t in tasks]
            if not task_list:
                raise ValueError("tasks must hold at least one 7-coefficient vector")
            self.tasks: np.ndarray | None = np.stack(task_list)
        else:
            self.tasks = None
        self.task_sampling = task_sampling
        self.action_mode = action_mode
        self.render_mode = render_mode
        self.config = (config or QuadConfig()).with_overrides(**config_overrides)
        self.config.validate(action_mode)

        cfg = self.config
        self._substeps = cfg.physics_rate(action_mode) // cfg.control_hz
        self._n_steps = cfg.episode_steps
        offsets = np.arange(cfg.window) * cfg.window_spacing_steps
        self._window_offsets = offsets
        self._n_ref = self._n_steps + 2 + int(offsets[-1])
        self._origin = np.array([0.0, 0.0, cfg.start_height_m])
        quad = cfg.quad
        self._hover_thrust = quad.weight_n
        self._max_thrust = quad.max_thrust_n
        self._max_torque = np.asarray(quad.max_torque_n_m)
        self._max_rate = np.asarray(cfg.rate_controller.max_rate_rad_s)
        self._rate_gain = np.asarray(quad.inertia_kg_m2) * cfg.rate_controller.gain_1_s
        self._check_observation_range()

        self.observation_layout = ObservationLayout.from_config(cfg)
        self.observation_space = self.observation_layout.space()
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

        self.sim = QuadrotorSim(quad, cfg.physics_rate(action_mode), gui=render_mode == "human")
        self._markers: list[int] = []
        self._trail_markers: list[int] = []
        self._trail: list[np.ndarray] = []
        self._cycle_index = 0
        self.task = np.zeros(NUM_COEFFS)
        self.reference: Reference | None = None
        self._step = 0
        self._episode_over = False
        self._prev_action = np.zeros(4)
        self._sq_error_sum = 0.0
        self._max_error = 0.0
        self.position = np.zeros(3)  # vehicle position in m (world frame), kept for rollouts

    def _check_observation_range(self) -> None:
        """Raise ``ValueError`` if the largest tasks could overflow the float32 observation.

        With ``|c_i| <= MAX_ABS_COEFF`` this only happens for extreme config values (speeds,
        durations, tiny ``obs_scale`` divisors), so they fail here rather than as inf later.
        """
        cfg, scale = self.config, self.config.obs_scale
        worst = config_reference(np.full(NUM_COEFFS, MAX_ABS_COEFF), cfg, self._n_ref)
        with np.errstate(over="ignore", invalid="ignore"):
            extent = float(np.max(np.abs(worst.position_m - self._origin))) + self._max_drift_m()
            speed = float(np.max(np.abs(worst.velocity_m_s)))
            bounds = {  # the largest observation value, by the obs_scale divisor it has
                "position_m": extent / scale.position_m,
                "waypoint_offset_m": 2.0 * extent / scale.waypoint_offset_m,
                "reference_velocity_m_s": speed / scale.reference_velocity_m_s,
                "rate_rad_s": cfg.max_rate_rad_s / scale.rate_rad_s,
            }
        limit = float(np.finfo(np.float32).max) / _FLOAT32_HEADROOM
        for divisor, bound in bounds.items():
            if not bound <= limit:
                raise ValueError(
                    f"observations could reach {bound:.3g} (tasks with |c_i| <= "
                    f"{MAX_ABS_COEFF:g}), beyond float32; accepted: at most {limit:.3g}. Lower "
                    f"speed_m_s={cfg.speed_m_s!r}, episode_s={cfg.episode_s!r}, "
                    f"start_height_m={cfg.start_height_m!r}, "
                    f"crash_distance_m={cfg.crash_distance_m!r} or max_rate_rad_s="
                    f"{cfg.max_rate_rad_s!r}, or raise "
                    f"obs_scale.{divisor}={getattr(scale, divisor)!r}"
                )

    def _max_drift_m(self) -> float:
        """How far the vehicle can be from the reference before the episode ends: the crash
        distance, or without one, what full thrust plus gravity covers from rest in an episode."""
        cfg = self.config
        if cfg.crash_distance_m is not None:
            return float(cfg.crash_distance_m)
        return 0.5 * GRAVITY_M_S2 * (1.0 + cfg.quad.thrust_to_weight) * cfg.episode_s**2

    # ----------------------------------------------------------------- tasks
    @staticmethod
    def _check_options(options: Any) -> Mapping[str, Any]:
        if options is None:
            return {}
        if not isinstance(options, Mapping):
            raise ValueError(
                f"reset options must be a dict or None, got {type(options).__name__} "
                f"{options!r}; accepted keys: {list(RESET_OPTIONS)}"
            )
        unknown = [key for key in options if key not in RESET_OPTIONS]
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {unknown}; accepted keys: {list(RESET_OPTIONS)}"
            )
        return options

    def _next_task(self, options: Mapping[str, Any]) -> np.ndarray:
        if options.get("task") is not None:
            return validate_task(options["task"])
        if self.tasks is None:
            assert self.task_set is not None
            return sample_task(self.task_set, self.np_random)
        if self.task_sampling == "cycle":
            task = self.tasks[self._cycle_index % len(self.tasks)]
            self._cycle_index += 1
            return task.copy()
        return self.tasks[self.np_random.integers(len(self.tasks))].copy()

    # ------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode on a new task; the simulation is reused, only the body is reset."""
        options = self._check_options(options)
        super().reset(seed=seed)
        cfg = self.config
        self.task = self._next_task(options)
        self.reference = config_reference(self.task, cfg, self._n_ref)
        rng = self.np_random
        position = self.reference.position_m[0] + rng.uniform(
            -cfg.init_position_noise_m, cfg.init_position_noise_m, 3
        )
        velocity = rng.uniform(-cfg.init_velocity_noise_m_s, cfg.init_velocity_noise_m_s, 3)
        self.sim.reset(position, velocity)
        self._step = 0
        self._episode_over = False
        self._prev_action = np.zeros(4)
        self._sq_error_sum = 0.0
        self._max_error = 0.0
        if self.render_mode == "human" or self._markers:
            # "rgb_array" places them at its first render(): SB3's make_vec_env builds every
            # training env with that mode, and 101 bodies in the world slow each step about 2x.
            self._place_markers()
        state = self.sim.state()
        self.position = state.position
        return self._observation(state), {"task": self.task.copy()}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one action for one control period (``physics_hz / control_hz`` substeps)."""
        if self.reference is None:
            raise ResetNeeded("call reset() before step()")
        if self._episode_over:
            raise ResetNeeded(
                "the episode has ended (step() returned terminated or truncated = True); "
                "call reset() before step()"
            )
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise ValueError(
                f"action must have shape (4,) [thrust, 3 x torque or body rate], got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        a = np.clip(a, -1.0, 1.0)
        thrust = self._thrust(a[0])
        sim = self.sim
        if self.action_mode == "thrust_torque":
            torque = a[1:] * self._max_torque
            for _ in range(self._substeps):
                sim.step(thrust, torque)
        else:
            desired_rates = a[1:] * self._max_rate
            for _ in range(self._substeps):
                torque = self._rate_gain * (desired_rates - sim.body_rates())
                sim.step(thrust, np.clip(torque, -self._max_torque, self._max_torque))

        self._step += 1
        state = sim.state()
        self.position = state.position
        ref = self.reference
        pos_error = state.position - ref.position_m[self._step]
        vel_error = state.velocity - ref.velocity_m_s[self._step]
        w = self.config.reward
        distance = float(math.sqrt(pos_error @ pos_error))
        costs = {
            "cost_position": w.position * distance**2,
            "cost_velocity": w.velocity * float(vel_error @ vel_error),
            "cost_rate": w.rate * float(state.body_rates @ state.body_rates),
            "cost_action_change": w.action_change * float(np.sum((a - self._prev_action) ** 2)),
        }
        self._prev_action = a
        reward = math.exp(-sum(costs.values()))
        self._sq_error_sum += distance**2
        self._max_error = max(self._max_error, distance)

        crash_reason = self._crash_reason(state.as_vector(), state.rotation, distance)
        terminated = crash_reason is not None
        truncated = not terminated and self._step >= self._n_steps
        self._episode_over = terminated or truncated
        info: dict[str, Any] = {"position_error": distance, **costs}
        if terminated or truncated:
            rms = math.sqrt(self._sq_error_sum / self._step)
            info.update(
                is_success=bool(truncated and rms < self.config.success_rms_m),
                rms_error=rms,
                max_error=self._max_error,
                task=self.task.copy(),
                crashed=terminated,
                crash_reason=crash_reason,
                episode_steps=self._step,
            )
        if self.render_mode == "human":
            self.render()
        return self._observation(state), reward, terminated, truncated, info

    # ------------------------------------------------------------- snapshots
    def get_state(self) -> dict[str, Any]:
        """A snapshot of the episode in progress, for :meth:`set_state`.

        It holds the physics state (bit for bit), the task and its reference, the step counter
        and the running episode statistics, and the random generator, so that an env of the same
        arguments given this snapshot continues exactly as this one would: the same
        observations, rewards and next tasks for the same actions. Plain values, arrays, bytes,
        a numpy generator and a ``Reference``: what training checkpoints
        (:mod:`sb3_repmt.harness.checkpoint`) save. The physics state holds the render markers
        once a render placed them, so such a snapshot restores into an env that has not rendered
        (``set_state`` places them) or that has, and one taken before any render only into an env
        that has not rendered either.
        """
        return {
            "version": _STATE_VERSION,
            "physics": self.sim.save_state(),
            "task": self.task.copy(),
            "reference": self.reference,
            "step": self._step,
            "episode_over": self._episode_over,
            "prev_action": self._prev_action.copy(),
            "sq_error_sum": self._sq_error_sum,
            "max_error": self._max_error,
            "position": self.position.copy(),
            "cycle_index": self._cycle_index,
            "np_random": copy.deepcopy(self._np_random),
            "np_random_seed": getattr(self, "_np_random_seed", None),
            "markers": bool(self._markers),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Continue from a snapshot of :meth:`get_state` (taken from an env of the same
        arguments); raises ``ValueError`` for anything else."""
        if not isinstance(state, Mapping) or state.get("version") != _STATE_VERSION:
            raise ValueError(
                "set_state needs a snapshot of MultiTaskQuadEnv.get_state() (a dict with "
                f"version {_STATE_VERSION}), got {type(state).__name__}"
            )
        missing = sorted(_STATE_KEYS - set(state))
        if missing:
            raise ValueError(f"the snapshot lacks {missing}; it must come from get_state()")
        reference = state["reference"]
        if reference is not None and len(reference.position_m) != self._n_ref:
            raise ValueError(
                f"the snapshot's reference has {len(reference.position_m)} samples, this env's "
                f"has {self._n_ref}: it was taken from an env with another episode length or "
                "window"
            )
        if self._markers and not state["markers"]:
            raise ValueError(
                "this env has rendered (its world holds the render markers) and the snapshot's "
                "had not: restore it into an env that has not rendered yet"
            )
        self.task = np.array(state["task"], dtype=float)
        self.reference = reference
        if state["markers"] and not self._markers and reference is not None:
            self._place_markers()  # the snapshot's world has them (restore needs the same bodies)
        self.sim.restore_state(state["physics"])
        self._step = int(state["step"])
        self._episode_over = bool(state["episode_over"])
        self._prev_action = np.array(state["prev_action"], dtype=float)
        self._sq_error_sum = float(state["sq_error_sum"])
        self._max_error = float(state["max_error"])
        self.position = np.array(state["position"], dtype=float)
        self._cycle_index = int(state["cycle_index"])
        self._np_random = copy.deepcopy(state["np_random"])
        if hasattr(self, "_np_random_seed"):
            self._np_random_seed = state["np_random_seed"]

    # ------------------------------------------------------------- helpers
    def _thrust(self, a0: float) -> float:
        """Collective thrust in N: a0 = 0 hovers, +1 is the maximum, -1 is zero thrust."""
        if a0 >= 0.0:
            return self._hover_thrust + a0 * (self._max_thrust - self._hover_thrust)
        return self._hover_thrust * (1.0 + a0)

    def _crash_reason(self, x: np.ndarray, rotation: np.ndarray, distance: float) -> str | None:
        if not np.all(np.isfinite(x)):
            return "non-finite state"
        limit = self.config.crash_distance_m
        if limit is not None and distance > limit:
            return "position error"
        if rotation[2, 2] < 0.0:
            return "upside down"
        if float(np.sqrt(x[10:13] @ x[10:13])) > self.config.max_rate_rad_s:
            return "body rate"
        return None

    def _observation(self, state: Any) -> dict[str, np.ndarray]:
        idx = self._step + 1 + self._window_offsets
        assert self.reference is not None
        return self.observation_layout.encode(
            position_m=state.position - self._origin,
            velocity_m_s=state.velocity,
            quaternion=state.quaternion,
            body_rates_rad_s=state.body_rates,
            task=self.task,
            waypoint_offsets_m=self.reference.position_m[idx] - state.position,
            reference_velocities_m_s=self.reference.velocity_m_s[idx],
        )

    # ------------------------------------------------------------ rendering
    def _place_markers(self, n_markers: int = 40, n_trail: int = 60) -> None:
        """Render-only scenery (visible in camera images, no collision): a textured ground, small
        red spheres along the reference, and a pool of green spheres for the flown trail."""
        import os

        import pybullet as pb
        import pybullet_data

        cid = self.sim.client
        if not self._markers:
            ground = pb.loadURDF(
                os.path.join(pybullet_data.getDataPath(), "plane.urdf"), physicsClientId=cid
            )
            # Seen by the camera, felt by nothing: the physics is the same with rendering on.
            pb.setCollisionFilterGroupMask(ground, -1, 0, 0, physicsClientId=cid)
            shape = pb.createVisualShape(
                pb.GEOM_SPHERE, radius=0.015, rgbaColor=[0.9, 0.2, 0.1, 1.0], physicsClientId=cid
            )
            self._markers = [
                pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape, physicsClientId=cid)
                for _ in range(n_markers)
            ]
            trail = pb.createVisualShape(
                pb.GEOM_SPHERE, radius=0.012, rgbaColor=[0.1, 0.7, 0.2, 1.0], physicsClientId=cid
            )
            self._trail_markers = [
                pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=trail, physicsClientId=cid)
                for _ in range(n_trail)
            ]
        assert self.reference is not None
        idx = np.linspace(0, self._n_steps, len(self._markers)).astype(int)
        for body, point in zip(self._markers, self.reference.position_m[idx], strict=True):
            pb.resetBasePositionAndOrientation(body, list(point), [0, 0, 0, 1], physicsClientId=cid)
        self._trail: list[np.ndarray] = []
        for body in self._trail_markers:  # out of sight until the trail reaches them
            pb.resetBasePositionAndOrientation(body, [0, 0, -50], [0, 0, 0, 1], physicsClientId=cid)

    def _draw_trail(self) -> None:
        """Move the trail spheres onto the positions flown so far (evenly spread over them)."""
        import pybullet as pb

        self._trail.append(np.array(self.position, dtype=float))
        n = min(len(self._trail), len(self._trail_markers))
        idx = np.linspace(0, len(self._trail) - 1, n).astype(int)
        for body, i in zip(self._trail_markers, idx, strict=False):
            pb.resetBasePositionAndOrientation(
                body, list(self._trail[i]), [0, 0, 0, 1], physicsClientId=self.sim.client
            )

    def _overlay(self, image: np.ndarray) -> np.ndarray:
        """Time, tracking error and task written in the image's top-left corner."""
        from PIL import Image, ImageDraw

        assert self.reference is not None
        error = float(np.linalg.norm(self.position - self.reference.position_m[self._step]))
        task = " ".join(f"{c:+.2f}" for c in self.task)
        lines = [
            f"t {self._step * self.config.control_dt:4.1f} s   error {error:.3f} m",
            f"task {task}",
        ]
        picture = Image.fromarray(image)
        draw = ImageDraw.Draw(picture)
        draw.rectangle([0, 0, image.shape[1], 12 * len(lines) + 4], fill=(255, 255, 255))
        for row, text in enumerate(lines):
            draw.text((4, 2 + 12 * row), text, fill=(0, 0, 0))
        return np.asarray(picture)

    def render(self) -> np.ndarray | None:
        """``"rgb_array"``: a 320x240 chase-camera image of the vehicle over a checkered ground,
        the reference (red dots), the path flown so far (green dots) and a text overlay (time,
        tracking error, task coefficients)."""
        if self.render_mode != "rgb_array":
            return None
        import pybullet as pb

        if self.reference is None:
            raise ResetNeeded("call reset() before render()")
        cid = self.sim.client
        if not self._markers:
            self._place_markers()
        self._draw_trail()
        width, height = 320, 240
        view = pb.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=list(self.position),
            distance=1.2,
            yaw=-60.0,
            pitch=-35.0,
            roll=0.0,
            upAxisIndex=2,
            physicsClientId=cid,
        )
        proj = pb.computeProjectionMatrixFOV(
            fov=60.0, aspect=width / height, nearVal=0.05, farVal=20.0, physicsClientId=cid
        )
        _, _, rgba, _, _ = pb.getCameraImage(
            width,
            height,
            viewMatrix=view,
            projectionMatrix=proj,
            renderer=pb.ER_TINY_RENDERER,
            physicsClientId=cid,
        )
        image = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()
        return self._overlay(image)

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        sim = getattr(self, "sim", None)  # None if __init__ failed before creating it
        if sim is not None:
            sim.close()

    def __del__(self) -> None:
        # Release the PyBullet client of an environment dropped without close(). Errors are
        # swallowed (no module globals used here): at interpreter shutdown the modules close()
        # needs may already be gone.
        try:  # noqa: SIM105
            self.close()
        except Exception:
            pass
