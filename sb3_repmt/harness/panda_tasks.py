"""panda-gym's ``PandaReachDense-v3`` as a multi-task env: goal regions and fixed goal suites.

A task is the goal position (the desired goal): every task has the same dynamics (the arm) and
its own reward (minus the distance of the end effector to the goal). The task sets are regions
of goals inside panda-gym's default goal box ``x, y in [-0.15, 0.15]``, ``z in [0, 0.3]``:

- ``source``: ``y in [-0.15, -0.05]`` (x and z as the default box), where models pretrain;
- ``ood``: ``y in [0.05, 0.15]``, where they are evaluated zero-shot and fine-tuned;
- ``default``: the whole box (panda-gym's own goals).

:func:`make_env` builds the env (``GoalRegion``, ``EpisodeReplay`` for checkpoints, then
``GoalConditionedToMultiTask``: the observation is ``{"state": observation + achieved goal (9),
"task": desired goal (3)}``),
:func:`suite_goals` the fixed evaluation goals, :func:`evaluate_suite` runs one deterministic
episode per goal. The benchmark (:mod:`sb3_repmt.harness.panda_transfer`, run as
``benchmarks/panda_transfer.py``) and ``examples/panda_reach.py`` import this module.

panda-gym quirks handled here: its ``reset`` reseeds the task's goal sampler from the OS at
every reset without a seed (goals would not repeat between two runs of one seed), so
:class:`GoalRegion` draws the goals itself from the env's own seeded generator; and pybullet
prints ``argv[0]=...`` lines to the process's stdout (from C) whenever an env connects, which
:func:`make_env` silences.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import os
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

ENV_ID = "PandaReachDense-v3"
#: The goal regions: name -> (low, high) corners of the box of goal positions, in metres.
REGIONS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "default": ((-0.15, -0.15, 0.0), (0.15, 0.15, 0.3)),
    "source": ((-0.15, -0.15, 0.0), (0.15, -0.05, 0.3)),
    "ood": ((-0.15, 0.05, 0.0), (0.15, 0.15, 0.3)),
}
#: The seed of the fixed evaluation suites (the same for every method and seed).
SUITE_SEED = 2024
#: Goals per evaluation suite.
SUITE_SIZE = 10
# The stream of each region's suite: default_rng([SUITE_SEED, index]).
_SUITE_STREAM = {"default": 0, "source": 1, "ood": 2}


def region_box(region: str) -> tuple[np.ndarray, np.ndarray]:
    """The ``(low, high)`` corners of a goal region, as float64 arrays.

    :raises ValueError: for an unknown region (the message lists the accepted ones).
    """
    if region not in REGIONS:
        raise ValueError(f"unknown goal region {region!r}; accepted: {list(REGIONS)}")
    low, high = REGIONS[region]
    return np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)


def suite_goals(region: str, size: int = SUITE_SIZE) -> np.ndarray:
    """The fixed evaluation goals of ``region``: ``size`` goals drawn uniformly from its box with
    ``numpy.random.default_rng([SUITE_SEED, <region's index>])``, shape ``(size, 3)``. The first
    ``n`` goals of a suite are the suite of size ``n``."""
    low, high = region_box(region)
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 1:
        raise ValueError(f"suite size must be an integer >= 1, got {size!r}")
    rng = np.random.default_rng([SUITE_SEED, _SUITE_STREAM[region]])
    return rng.uniform(low, high, size=(int(size), 3))


class GoalRegion(gym.Wrapper):
    """
    Goals of a panda-gym reach env drawn from a region, or placed where a reset asks.

    Sets the task's ``goal_range_low`` / ``goal_range_high`` to the region (so panda-gym's own
    sampler keeps to it too), and at every reset draws the goal from the env's seeded generator
    (``env.unwrapped.np_random``: a seed given to the first reset makes the whole sequence of
    goals repeat), moves the target marker there and returns the observation of that goal.
    ``reset(options={"goal": g})`` puts the goal at ``g`` instead (any finite 3-vector: the
    evaluation suites use it).

    :param env: a panda-gym ``PandaReach*-v3`` env (``gym.make`` of it)
    :param region: a name of :data:`REGIONS`
    :raises ValueError: for an unknown region, or an env without a reach task
    """

    def __init__(self, env: gym.Env[Any, Any], region: str = "default"):
        super().__init__(env)
        self.region = region
        self.low, self.high = region_box(region)
        task = getattr(env.unwrapped, "task", None)
        if task is None or not hasattr(task, "goal_range_low"):
            raise ValueError(
                f"GoalRegion needs a panda-gym reach env (env.unwrapped.task.goal_range_low), "
                f"got {env.unwrapped}"
            )
        task.goal_range_low = self.low.copy()
        task.goal_range_high = self.high.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        options = dict(options or {})
        fixed = options.pop("goal", None)
        _, info = self.env.reset(seed=seed, options=options or None)
        base = self.env.unwrapped
        if fixed is None:
            goal = base.np_random.uniform(self.low, self.high)
        else:
            goal = np.asarray(fixed, dtype=np.float64)
            if goal.shape != (3,) or not np.all(np.isfinite(goal)):
                raise ValueError(
                    f"reset(options={{'goal': ...}}) needs a goal position of 3 finite numbers "
                    f"(x, y, z in metres), got {fixed!r}"
                )
        base.task.goal = goal.copy()
        with base.sim.no_rendering():
            base.sim.set_base_pose("target", goal, np.array([0.0, 0.0, 0.0, 1.0]))
        # As RobotTaskEnv.reset builds them, for the new goal (the arm's reset does not
        # depend on the goal).
        observation = base._get_obs()
        info = {
            **info,
            "is_success": base.task.is_success(observation["achieved_goal"], base.task.get_goal()),
        }
        return observation, info


class EpisodeReplay(gym.Wrapper):
    """
    Keeps what it takes to rebuild the episode in progress: the env's generator state before
    the episode's reset, the reset's arguments and the actions since. ``get_state()`` returns
    them and ``set_state()`` replays them on a fresh env of the same make, which puts every
    layer inside this one (the arm, the goal, the time limit, the generator) where it was, bit
    for bit. A training checkpoint (``sb3_repmt.harness.checkpoint``) uses it to resume a run
    mid-episode: pybullet's own ``restoreState`` does not restore panda-gym's observation bit
    for bit (the link frames it reads are those of the last simulation step).

    :param env: the env to record (:class:`GoalRegion` of a panda-gym env in :func:`make_env`)
    """

    def __init__(self, env: gym.Env[Any, Any]):
        super().__init__(env)
        self._reset: dict[str, Any] | None = None
        self._actions: list[np.ndarray] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        generator = self.env.unwrapped.np_random  # (made now if it was not yet)
        self._reset = {
            "seed": seed,
            "options": copy.deepcopy(options),
            "generator": copy.deepcopy(generator.bit_generator.state),
        }
        self._actions = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        self._actions.append(np.array(action, copy=True))
        return self.env.step(action)

    def get_state(self) -> dict[str, Any]:
        """The episode in progress: its reset and its actions (plain values and arrays)."""
        return {"reset": copy.deepcopy(self._reset), "actions": [a.copy() for a in self._actions]}

    def set_state(self, state: dict[str, Any]) -> None:
        """Replay the episode of :meth:`get_state` (an env made as the recorded one was)."""
        recorded = state["reset"]
        if recorded is None:  # nothing was reset yet
            self._reset, self._actions = None, []
            return
        self.env.unwrapped.np_random.bit_generator.state = copy.deepcopy(recorded["generator"])
        self.reset(seed=recorded["seed"], options=copy.deepcopy(recorded["options"]))
        for action in state["actions"]:
            self.step(action)


def _flush_c_stdout() -> None:
    """Flush the C library's stdout buffer (pybullet prints through it)."""
    # (no C library to reach, as on Windows: nothing is buffered there)
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Send the process's stdout (file descriptor 1, where pybullet's C code prints its
    ``argv[0]=...`` lines) to /dev/null meanwhile."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 (an embedded interpreter): nothing to silence
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        sys.stdout.flush()
        _flush_c_stdout()  # what C code buffered meanwhile goes to /dev/null too
        os.dup2(saved, 1)
        os.close(saved)


def make_env(region: str = "default", multitask: bool = True) -> gym.Env[Any, Any]:
    """``PandaReachDense-v3`` (end-effector control, 3-D action, 50-step episodes, reward minus
    the distance to the goal; an episode also ends at success, distance < 5 cm) with goals in
    ``region``, wrapped with ``GoalConditionedToMultiTask`` unless ``multitask=False``.

    :param region: a name of :data:`REGIONS`
    :param multitask: the RepMT-SAC layout (``state``: 9, ``task``: 3) or panda-gym's own
    """
    from sb3_repmt.wrappers import GoalConditionedToMultiTask

    region_box(region)  # the region is checked before pybullet starts
    with quiet_stdout():
        import panda_gym  # noqa: F401  (registers the envs; pybullet prints its build time)

        env: gym.Env[Any, Any] = EpisodeReplay(GoalRegion(gym.make(ENV_ID), region))
    return GoalConditionedToMultiTask(env) if multitask else env


def evaluate_suite(model: Any, env: gym.Env[Any, Any], goals: Sequence[Any]) -> dict[str, Any]:
    """One episode per goal with deterministic actions; success is ``info["is_success"]`` at the
    episode's last step.

    :param model: anything with SB3's ``predict(observation, deterministic=True)``
    :param env: an env of :func:`make_env` (its region does not matter: the goals are placed)
    :param goals: goal positions, shape ``(n, 3)``
    :return: ``success_rate``, ``mean_return``, ``mean_final_distance`` and per goal (in the
        order of ``goals``) ``goal_success`` (0/1), ``goal_return``, ``goal_final_distance``
        (metres) and ``goal_steps``
    """
    base = env.unwrapped
    success, returns, distances, steps = [], [], [], []
    for goal in goals:
        observation, info = env.reset(options={"goal": np.asarray(goal)})
        total, done, n = 0.0, False, 0
        while not done:
            action, _ = model.predict(observation, deterministic=True)
            observation, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            n += 1
            done = terminated or truncated
        gap = np.linalg.norm(base.task.get_achieved_goal() - base.task.get_goal())
        success.append(float(bool(info["is_success"])))
        returns.append(total)
        distances.append(float(gap))
        steps.append(n)
    return {
        "success_rate": float(np.mean(success)),
        "mean_return": float(np.mean(returns)),
        "mean_final_distance": float(np.mean(distances)),
        "goal_success": success,
        "goal_return": returns,
        "goal_final_distance": distances,
        "goal_steps": steps,
    }
