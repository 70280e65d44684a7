"""Gymnasium wrappers that give an env the observation layout RepMT-SAC needs.

RepMT-SAC's critic ``Q(s, a; tau) = phi(s, a)^T w(tau) + b(tau)`` needs a ``spaces.Dict``
observation in which the task descriptor tau has its own key(s). Each wrapper here returns a
Dict observation with the key ``"task"`` (the descriptor, fixed for an episode) and state
key(s), and tells which keys to pass: ``wrapper.policy_kwargs()`` is
``dict(state_keys=..., task_keys=("task",))``, to which other policy options may be added::

    env = FlatToMultiTask(gym.make("SomeEnv-v0"), task_indices=range(39, 49))
    model = RepMTSAC("RepMTPolicy", env, policy_kwargs=env.policy_kwargs(net_arch=[256, 256]))

- :class:`GoalConditionedToMultiTask`: a goal-conditioned Dict env (keys ``observation``,
  ``achieved_goal``, ``desired_goal``, as panda-gym and gymnasium-robotics envs): the desired
  goal is the task.
- :class:`FlatToMultiTask`: a flat Box observation whose task id or descriptor sits at known
  indices (Meta-World's multi-task form, a one-hot task id after the state).
- :class:`TaskDescriptorWrapper`: any Box or Dict observation, plus a task descriptor that you
  supply (a fixed vector, or a function of the env and the reset info).

Every part must be a ``spaces.Box``. The wrappers check in ``step`` that the task stays what it
was at ``reset``: a task that changes within an episode raises a ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "STATE_KEY",
    "TASK_KEY",
    "FlatToMultiTask",
    "GoalConditionedToMultiTask",
    "TaskDescriptorWrapper",
]

# The keys the wrappers write: the state (seen by phi and mu) and the task (seen by w).
STATE_KEY = "state"
TASK_KEY = "task"

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")

Observation = dict[str, np.ndarray]


def _check_box(owner: str, name: str, space: spaces.Space) -> spaces.Box:
    """``space`` if it is a Box; otherwise one line naming the part and what is accepted."""
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"{owner}: the observation part {name} is {space}; accepted: gymnasium.spaces.Box "
            "(a real-valued array), for every part"
        )
    return space


def _flat_box(parts: Sequence[spaces.Box]) -> spaces.Box:
    """The Box of the parts flattened and concatenated (bounds and dtype kept)."""
    dtype = np.result_type(*(part.dtype for part in parts))
    low = np.concatenate([np.asarray(part.low, dtype).ravel() for part in parts])
    high = np.concatenate([np.asarray(part.high, dtype).ravel() for part in parts])
    return spaces.Box(low, high, dtype=dtype)  # type: ignore[arg-type]


class _MultiTaskWrapper(gym.ObservationWrapper[Observation, Any, Any]):
    """Shared part of the wrappers: the Dict observation with the task key, the check that the
    task stays fixed for an episode, and :meth:`policy_kwargs`."""

    observation_space: spaces.Dict
    #: the keys phi and mu see
    state_keys: tuple[str, ...] = (STATE_KEY,)
    #: the keys the task heads w see
    task_keys: ClassVar[tuple[str, ...]] = (TASK_KEY,)

    def __init__(self, env: gym.Env[Any, Any]):
        super().__init__(env)
        self._episode_task: np.ndarray | None = None
        self._episode_steps = 0

    def policy_kwargs(self, **options: Any) -> dict[str, Any]:
        """The ``policy_kwargs`` of a ``RepMTSAC`` on this env: its ``state_keys`` and
        ``task_keys``, plus the other policy ``options`` given (``net_arch``, ...)."""
        return {"state_keys": self.state_keys, "task_keys": self.task_keys, **options}

    def _start_episode(self, observation: Any, info: dict[str, Any]) -> None:
        """Called after the env's ``reset``, before :meth:`observation` (subclasses' hook)."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        self._start_episode(observation, info)
        wrapped = self.observation(observation)
        self._episode_task = wrapped[TASK_KEY].copy()
        self._episode_steps = 0
        return wrapped, info

    def step(self, action: Any) -> tuple[Observation, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        wrapped = self.observation(observation)
        self._episode_steps += 1
        task = wrapped[TASK_KEY]
        if self._episode_task is None:  # (stepped without a reset: the env's own business)
            self._episode_task = task.copy()
        elif not np.array_equal(task, self._episode_task):
            raise ValueError(
                f"{type(self).__name__}: the task changed at step {self._episode_steps} of the "
                f"episode, from {self._episode_task.tolist()} to {task.tolist()}; the task must "
                "stay fixed for an episode (RepMT-SAC's heads w(tau) see one task per episode): "
                "put what changes within an episode in the state"
            )
        return wrapped, reward, terminated, truncated, info


class GoalConditionedToMultiTask(_MultiTaskWrapper):
    """
    A goal-conditioned env as a multi-task env: the desired goal is the task.

    The env's observation is a Dict with the Box parts ``observation``, ``achieved_goal`` and
    ``desired_goal`` (the layout of panda-gym and gymnasium-robotics). The wrapper returns
    ``{"state": ..., "task": desired_goal}``, with ``state`` the observation, flattened, and,
    unless ``include_achieved_goal=False``, the achieved goal after it: the reward compares the
    achieved goal with the desired one, so phi should see it (it is often part of the
    observation already, then the copy costs a few inputs). The goal must stay fixed for an
    episode, as it does in those envs.

    Keys to pass: ``policy_kwargs()`` is ``dict(state_keys=("state",), task_keys=("task",))``.

    :param env: the goal-conditioned env
    :param include_achieved_goal: append ``achieved_goal`` to ``state``
    :raises ValueError: when the observation is not such a Dict, or a part is not a Box
    """

    def __init__(self, env: gym.Env[Any, Any], include_achieved_goal: bool = True):
        super().__init__(env)
        owner = type(self).__name__
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or set(space.spaces) != set(GOAL_KEYS):
            found = list(space.spaces) if isinstance(space, spaces.Dict) else space
            raise ValueError(
                f"{owner} needs a Dict observation space with exactly the keys "
                f"{list(GOAL_KEYS)} (a goal-conditioned env), got {found}; for another layout "
                "use TaskDescriptorWrapper or FlatToMultiTask"
            )
        for key in GOAL_KEYS:
            _check_box(owner, repr(key), space[key])
        self.include_achieved_goal = bool(include_achieved_goal)
        self._state_parts = ("observation", "achieved_goal")[: 1 + self.include_achieved_goal]
        self.observation_space = spaces.Dict(
            {
                STATE_KEY: _flat_box([space[key] for key in self._state_parts]),  # type: ignore[misc]
                TASK_KEY: _flat_box([space["desired_goal"]]),  # type: ignore[list-item]
            }
        )

    def observation(self, observation: dict[str, Any]) -> Observation:
        state_space = self.observation_space[STATE_KEY]
        state = np.concatenate([np.asarray(observation[key]).ravel() for key in self._state_parts])
        task = np.asarray(observation["desired_goal"]).ravel()
        return {
            STATE_KEY: state.astype(state_space.dtype, copy=False),
            TASK_KEY: task.astype(self.observation_space[TASK_KEY].dtype, copy=False),
        }


class FlatToMultiTask(_MultiTaskWrapper):
    """
    A flat Box observation whose task id or descriptor sits at known indices, split into
    ``{"state": the other entries, "task": the entries at task_indices}``.

    Meta-World's multi-task benchmarks (MT10, MT50) append a one-hot task id to the 39 entries
    of the state: ``FlatToMultiTask(env, task_indices=range(39, 49))`` for MT10. Both parts keep
    the order of the vector (``task`` in the order of ``task_indices``) and its bounds and dtype.
    The task entries must stay fixed for an episode.

    Keys to pass: ``policy_kwargs()`` is ``dict(state_keys=("state",), task_keys=("task",))``.

    :param env: an env whose observation space is a 1-D ``spaces.Box``
    :param task_indices: the positions of the task entries in the vector: distinct integers in
        ``[-n, n)`` (negative ones count from the end) or a ``slice``; at least one, and at
        least one entry must be left for the state
    :raises ValueError: for another observation space or wrong indices
    """

    def __init__(self, env: gym.Env[Any, Any], task_indices: Sequence[int] | slice):
        super().__init__(env)
        owner = type(self).__name__
        space = env.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(
                f"{owner} needs a flat (1-D) gymnasium.spaces.Box observation space, got "
                f"{space}; flatten it first (gymnasium.wrappers.FlattenObservation), or use "
                "TaskDescriptorWrapper"
            )
        size = space.shape[0]
        self.task_indices = self._check_indices(task_indices, size)
        self.state_indices = np.setdiff1d(np.arange(size), self.task_indices)
        self.observation_space = spaces.Dict(
            {
                STATE_KEY: spaces.Box(
                    space.low[self.state_indices],
                    space.high[self.state_indices],
                    dtype=space.dtype,  # type: ignore[arg-type]
                ),
                TASK_KEY: spaces.Box(
                    space.low[self.task_indices],
                    space.high[self.task_indices],
                    dtype=space.dtype,  # type: ignore[arg-type]
                ),
            }
        )

    @classmethod
    def _check_indices(cls, task_indices: Any, size: int) -> np.ndarray:
        """``task_indices`` as an array of distinct indices in ``[0, size)`` (one line if not)."""
        accepted = (
            f"{cls.__name__}: task_indices must be distinct integers in [-{size}, {size}) or a "
            f"slice of the observation vector of size {size}, at least one and not all of them"
        )
        if isinstance(task_indices, slice):
            indices = np.arange(size)[task_indices]
        else:
            try:
                values = list(task_indices)
            except TypeError:
                raise ValueError(f"{accepted}; got {task_indices!r}") from None
            if not all(
                isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)
                for v in values
            ):
                raise ValueError(f"{accepted}; got {task_indices!r}")
            indices = np.asarray(values, dtype=np.int64)
            if np.any((indices < -size) | (indices >= size)):
                raise ValueError(f"{accepted}; got {values} (out of range)")
            indices = indices % size
        if len(indices) == 0 or len(indices) == size or len(set(indices.tolist())) < len(indices):
            raise ValueError(f"{accepted}; got {task_indices!r}")
        return indices

    def observation(self, observation: np.ndarray) -> Observation:
        observation = np.asarray(observation)
        return {
            STATE_KEY: observation[self.state_indices],
            TASK_KEY: observation[self.task_indices],
        }


# The descriptor of TaskDescriptorWrapper: a fixed vector, or a function of the env and the
# reset info that gives the episode's vector.
Descriptor = Sequence[float] | np.ndarray | Callable[[gym.Env[Any, Any], dict[str, Any]], Any]


class TaskDescriptorWrapper(_MultiTaskWrapper):
    """
    An env plus a task descriptor you supply: the env's observation as the state, and the
    descriptor under ``"task"``.

    The output is ``{"state": observation, "task": descriptor}`` for a Box observation, and the
    env's own Box parts plus ``"task"`` for a Dict observation (``state_keys`` are then the
    env's keys). ``descriptor`` is either

    - a fixed vector: the env is one task; several tasks are several wrapped envs in one vector
      env (``DummyVecEnv([lambda: TaskDescriptorWrapper(make(goal), goal) for goal in goals])``
      with each ``goal`` bound), or
    - a callable ``descriptor(env, info)`` of the wrapped env and the reset info, called after
      each ``reset``, giving the episode's vector, e.g. ``lambda env, info: env.unwrapped.goal``.
      ``task_space`` (its size, or a Box) is then required.

    The descriptor is held for the episode (a task that must change within an episode belongs
    in the state).

    Keys to pass: ``policy_kwargs()`` is ``dict(state_keys=..., task_keys=("task",))``, with
    ``state_keys`` ``("state",)`` or the env's Dict keys.

    :param env: an env with a Box observation, or a Dict one of Box parts (without a key
        ``"task"``)
    :param descriptor: the task descriptor: a vector, or a callable of (env, reset info)
    :param task_space: the descriptor's space: a Box, or its size for an unbounded float32 Box
        (None: an unbounded float32 Box of the fixed vector's shape; required with a callable)
    :raises ValueError: for a non-Box part, a missing or wrong ``task_space``, or a descriptor
        whose shape is not the task space's
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        descriptor: Descriptor,
        task_space: spaces.Box | int | None = None,
    ):
        super().__init__(env)
        owner = type(self).__name__
        space = env.observation_space
        if isinstance(space, spaces.Dict):
            if TASK_KEY in space.spaces:
                raise ValueError(
                    f"{owner}: the env's observation already has a key {TASK_KEY!r}; if it is "
                    "the task descriptor, use the env as it is with "
                    f"policy_kwargs=dict(task_keys=({TASK_KEY!r},))"
                )
            parts = {key: _check_box(owner, repr(key), part) for key, part in space.items()}
        else:
            parts = {STATE_KEY: _check_box(owner, "(the whole observation)", space)}
        self._dict_observation = isinstance(space, spaces.Dict)
        self._descriptor: Callable[[gym.Env[Any, Any], dict[str, Any]], Any] | None = None
        self._fixed: np.ndarray | None = None
        if callable(descriptor):
            if task_space is None:
                raise ValueError(
                    f"{owner}: a callable descriptor needs task_space (the size of the vector "
                    "it returns, or a gymnasium.spaces.Box)"
                )
            self._descriptor = descriptor
        else:
            try:
                fixed = np.asarray(descriptor, dtype=np.float32)
            except (TypeError, ValueError):
                fixed = np.full((), np.nan)
            if fixed.ndim == 0 or fixed.size == 0 or not np.all(np.isfinite(fixed)):
                raise ValueError(
                    f"{owner}: descriptor must be a non-empty vector of finite numbers or a "
                    f"callable (env, reset info) -> vector, got {descriptor!r}"
                )
            if task_space is None:
                task_space = spaces.Box(-np.inf, np.inf, fixed.shape, np.float32)
            self._fixed = fixed
        self.task_space = self._check_task_space(task_space)
        self._task = np.zeros(self.task_space.shape, self.task_space.dtype)
        if self._fixed is not None:
            self._task = self._checked(self._fixed, "descriptor")
        self.observation_space = spaces.Dict({**parts, TASK_KEY: self.task_space})
        # (in the order of the Dict space, which sorts the keys)
        self.state_keys = tuple(key for key in self.observation_space.spaces if key != TASK_KEY)

    def _check_task_space(self, task_space: Any) -> spaces.Box:
        if isinstance(task_space, spaces.Box):
            return task_space
        if (
            isinstance(task_space, int | np.integer)
            and not isinstance(task_space, bool)
            and (task_space >= 1)
        ):
            return spaces.Box(-np.inf, np.inf, (int(task_space),), np.float32)
        raise ValueError(
            f"{type(self).__name__}: task_space must be a gymnasium.spaces.Box or a size "
            f"(an integer >= 1), got {task_space!r}"
        )

    def _checked(self, value: Any, what: str) -> np.ndarray:
        """``value`` as an array of the task space (one line if its shape is not the space's)."""
        task = np.asarray(value, dtype=self.task_space.dtype)
        if task.shape != self.task_space.shape:
            raise ValueError(
                f"{type(self).__name__}: the {what} has shape {task.shape}, the task space "
                f"{self.task_space} has shape {self.task_space.shape}"
            )
        return task

    def _start_episode(self, observation: Any, info: dict[str, Any]) -> None:
        if self._descriptor is not None:
            value = self._descriptor(self.env, info)
            self._task = self._checked(value, "value of the descriptor callable")

    def observation(self, observation: Any) -> Observation:
        if self._dict_observation:
            parts = {key: np.asarray(observation[key]) for key in self.state_keys}
        else:
            parts = {STATE_KEY: np.asarray(observation)}
        return {**parts, TASK_KEY: self._task.copy()}
