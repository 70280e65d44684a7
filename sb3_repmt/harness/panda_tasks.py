"""panda-gym's ``PandaReachDense-v3`` and ``PandaPushDense-v3`` as multi-task envs: goal
regions and fixed goal suites.

A task is the goal position (the desired goal): every task has the same dynamics (the arm, and
for push the cube on the table) and its own reward (minus the distance to the goal of the end
effector, for push of the cube). The task sets are regions of goals inside panda-gym's default
goal box, split along y (:data:`TASKS`):

- reach: the box ``x, y in [-0.15, 0.15]``, ``z in [0, 0.3]``; ``source``: ``y in [-0.15,
  -0.05]`` (x and z as the default box), where models pretrain; ``ood``: ``y in [0.05, 0.15]``,
  where they are evaluated zero-shot and fine-tuned; ``default``: the whole box (panda-gym's own
  goals);
- push: the same split of the table's box ``x, y in [-0.15, 0.15]`` at the cube's resting
  height (``z = 0.02``); the cube starts where panda-gym samples it (uniform over ``x, y in
  [-0.15, 0.15]`` on the table, the same in every region), drawn from the env's seeded
  generator after the goal; so a start within the 5 cm success distance of the goal is
  possible (an episode that begins solved), as in panda-gym.

:func:`make_env` builds the env (``GoalRegion``, ``EpisodeReplay`` for checkpoints, then
``GoalConditionedToMultiTask``: the observation is ``{"state": observation + achieved goal (9
for reach, 21 for push), "task": desired goal (3)}``), :func:`suite_goals` the fixed evaluation
goals (and :func:`suite_objects` push's cube starts), :func:`evaluate_suite` runs one
deterministic episode per goal. The benchmark (:mod:`sb3_repmt.harness.panda_transfer`, run as
``benchmarks/panda_transfer.py``) and ``examples/panda_reach.py`` import this module.

panda-gym quirks handled here: its ``reset`` reseeds the task's goal sampler from the OS at
every reset without a seed (goals would not repeat between two runs of one seed), so
:class:`GoalRegion` draws the goals (and push's cube starts) itself from the env's own seeded
generator; and pybullet
prints ``argv[0]=...`` lines to the process's stdout (from C) whenever an env connects, which
:func:`make_env` silences.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import dataclasses
import os
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

ENV_ID = "PandaReachDense-v3"
#: The goal regions of the reach task: name -> (low, high) corners of the box of goal
#: positions, in metres.
REGIONS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "default": ((-0.15, -0.15, 0.0), (0.15, 0.15, 0.3)),
    "source": ((-0.15, -0.15, 0.0), (0.15, -0.05, 0.3)),
    "ood": ((-0.15, 0.05, 0.0), (0.15, 0.15, 0.3)),
}
#: The cube's resting height on the table in the push task (its half size), metres.
PUSH_HEIGHT = 0.02
#: The goal regions of the push task: the reach task's split along y, on the table.
PUSH_REGIONS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "default": ((-0.15, -0.15, PUSH_HEIGHT), (0.15, 0.15, PUSH_HEIGHT)),
    "source": ((-0.15, -0.15, PUSH_HEIGHT), (0.15, -0.05, PUSH_HEIGHT)),
    "ood": ((-0.15, 0.05, PUSH_HEIGHT), (0.15, 0.15, PUSH_HEIGHT)),
}
#: Where the push task's cube starts: panda-gym's own range (``obj_xy_range`` 0.3), every region.
PUSH_OBJECT_BOX: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (-0.15, -0.15, PUSH_HEIGHT),
    (0.15, 0.15, PUSH_HEIGHT),
)


@dataclasses.dataclass(frozen=True)
class PandaTask:
    """One panda-gym task as a multi-task benchmark."""

    #: the gymnasium id of the dense-reward env
    env_id: str
    #: region name -> (low, high) corners of its box of goals (metres)
    regions: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]
    #: the (low, high) corners of the box the object starts in; None: the task has no object
    object_box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    #: the first stream of its suites' generators (see :func:`suite_goals`)
    suite_stream: int = 0


#: The tasks, by name.
TASKS: dict[str, PandaTask] = {
    "reach": PandaTask(ENV_ID, REGIONS),
    "push": PandaTask("PandaPushDense-v3", PUSH_REGIONS, PUSH_OBJECT_BOX, suite_stream=10),
}
#: The seed of the fixed evaluation suites (the same for every method and seed).
SUITE_SEED = 2024
#: Goals per evaluation suite.
SUITE_SIZE = 10
# The stream of each region's suite: default_rng([SUITE_SEED, task's suite_stream + index]),
# and of the push task's object starts: its suite_stream + 10 + index.
_SUITE_STREAM = {"default": 0, "source": 1, "ood": 2}


def get_task(task: str) -> PandaTask:
    """The :class:`PandaTask` named ``task``.

    :raises ValueError: for an unknown name (the message lists the accepted ones).
    """
    if task not in TASKS:
        raise ValueError(f"unknown panda task {task!r}; accepted: {list(TASKS)}")
    return TASKS[task]


def region_box(region: str, task: str = "reach") -> tuple[np.ndarray, np.ndarray]:
    """The ``(low, high)`` corners of a goal region of ``task``, as float64 arrays.

    :raises ValueError: for an unknown region or task (the message lists the accepted ones).
    """
    regions = get_task(task).regions
    if region not in regions:
        raise ValueError(f"unknown goal region {region!r}; accepted: {list(regions)}")
    low, high = regions[region]
    return np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)


def _check_size(size: Any) -> int:
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 1:
        raise ValueError(f"suite size must be an integer >= 1, got {size!r}")
    return int(size)


def suite_goals(region: str, size: int = SUITE_SIZE, task: str = "reach") -> np.ndarray:
    """The fixed evaluation goals of ``region``: ``size`` goals drawn uniformly from its box with
    ``numpy.random.default_rng([SUITE_SEED, <task's suite_stream + region's index>])``, shape
    ``(size, 3)``. The first ``n`` goals of a suite are the suite of size ``n``."""
    low, high = region_box(region, task)
    size = _check_size(size)
    rng = np.random.default_rng([SUITE_SEED, get_task(task).suite_stream + _SUITE_STREAM[region]])
    return rng.uniform(low, high, size=(size, 3))


def suite_objects(region: str, size: int = SUITE_SIZE, task: str = "reach") -> np.ndarray | None:
    """The object starts of ``region``'s suite (one per goal of :func:`suite_goals`), drawn
    uniformly from the task's object box with their own generator
    (``default_rng([SUITE_SEED, <suite_stream + 10 + region's index>])``), shape ``(size, 3)``;
    None for a task without an object (reach)."""
    region_box(region, task)
    size = _check_size(size)
    spec = get_task(task)
    if spec.object_box is None:
        return None
    rng = np.random.default_rng([SUITE_SEED, spec.suite_stream + 10 + _SUITE_STREAM[region]])
    low, high = (np.array(corner, dtype=np.float64) for corner in spec.object_box)
    return rng.uniform(low, high, size=(size, 3))


def _position(value: Any, what: str, key: str) -> np.ndarray:
    position = np.asarray(value, dtype=np.float64)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise ValueError(
            f"reset(options={{'{key}': ...}}) needs {what} of 3 finite numbers "
            f"(x, y, z in metres), got {value!r}"
        )
    return position


class GoalRegion(gym.Wrapper):
    """
    Goals of a panda-gym reach env drawn from a region, or placed where a reset asks.

    Sets the task's ``goal_range_low`` / ``goal_range_high`` to the region (so panda-gym's own
    sampler keeps to it too), and at every reset draws the goal from the env's seeded generator
    (``env.unwrapped.np_random``: a seed given to the first reset makes the whole sequence of
    goals repeat), moves the target marker there and returns the observation of that goal.
    ``reset(options={"goal": g})`` puts the goal at ``g`` instead (any finite 3-vector: the
    evaluation suites use it). For a task with an object (push), the object's start is drawn
    next from the same generator, from the task's object box, and ``options={"object": o}``
    places it at ``o`` instead.

    :param env: a panda-gym ``PandaReach*-v3`` or ``PandaPush*-v3`` env (``gym.make`` of it)
    :param region: a region name of the task (:data:`TASKS`)
    :param task: ``"reach"`` or ``"push"``, the task of ``env``
    :raises ValueError: for an unknown region or task, or an env without that panda-gym task
    """

    def __init__(self, env: gym.Env[Any, Any], region: str = "default", task: str = "reach"):
        super().__init__(env)
        self.region = region
        self.low, self.high = region_box(region, task)
        spec = get_task(task)
        base_task = getattr(env.unwrapped, "task", None)
        has_object = hasattr(base_task, "obj_range_low")
        if not hasattr(base_task, "goal_range_low") or has_object != (spec.object_box is not None):
            raise ValueError(
                f"GoalRegion(task={task!r}) needs a panda-gym {spec.env_id} env "
                f"(env.unwrapped.task.goal_range_low), got {env.unwrapped}"
            )
        self.object_box = (
            None
            if spec.object_box is None
            else tuple(np.array(corner, dtype=np.float64) for corner in spec.object_box)
        )
        # panda-gym's own samplers add the cube's height to their ranges
        offset = np.zeros(3) if self.object_box is None else np.array([0.0, 0.0, PUSH_HEIGHT])
        base_task.goal_range_low = self.low - offset
        base_task.goal_range_high = self.high - offset

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        options = dict(options or {})
        fixed = options.pop("goal", None)
        fixed_object = options.pop("object", None)
        if fixed is not None:
            fixed = _position(fixed, "a goal position", "goal")
        if self.object_box is not None:
            if fixed_object is not None:
                fixed_object = _position(fixed_object, "an object position", "object")
            return self._reset_with_object(seed, options, fixed, fixed_object)
        if fixed_object is not None:
            raise ValueError("reset(options={'object': ...}): this task has no object (reach)")
        _, info = self.env.reset(seed=seed, options=options or None)
        base = self.env.unwrapped
        goal = base.np_random.uniform(self.low, self.high) if fixed is None else fixed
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

    def _reset_with_object(
        self,
        seed: int | None,
        options: dict[str, Any],
        goal: np.ndarray | None,
        start: np.ndarray | None,
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A reset of a task with an object: panda-gym's own reset places the goal and the
        object, its samplers replaced meanwhile by draws from the env's seeded generator (goal
        first, then object) or by the positions given. (Placing them after panda-gym's reset,
        as for reach, would first put the cube where panda-gym's unseeded generator drew it:
        this way nothing of that generator reaches the simulation.)"""
        base = self.env.unwrapped
        task = base.task

        def sample_goal() -> np.ndarray:
            return base.np_random.uniform(self.low, self.high) if goal is None else goal.copy()

        def sample_object() -> np.ndarray:
            box = self.object_box
            return base.np_random.uniform(*box) if start is None else start.copy()

        task._sample_goal, task._sample_object = sample_goal, sample_object
        try:
            return self.env.reset(seed=seed, options=options or None)
        finally:
            del task._sample_goal, task._sample_object


class EpisodeReplay(gym.Wrapper):
    """
    Keeps what it takes to rebuild the env where it is: the env's generator state before each
    reset, the reset's arguments and the actions since. ``get_state()`` returns them and
    ``set_state()`` replays them on a fresh env of the same make, which puts every layer inside
    this one (the arm, the goal, the time limit, the generator) where it was, bit for bit. A
    training checkpoint (``sb3_repmt.harness.checkpoint``) uses it to resume a run mid-episode:
    pybullet's own ``restoreState`` does not restore panda-gym's observation bit for bit (the
    link frames it reads are those of the last simulation step).

    With ``history="episode"`` (reach) it keeps the episode in progress only: the arm alone
    moves the same after a reset whatever came before. With ``history="all"`` (push) it keeps
    every episode since the env was made and replays them all (27 s per 10,000 steps on a
    loaded 2-core machine): pybullet's contact solver carries state from one episode into the
    next (a cube pushed after other episodes moves millimetres apart from one pushed in a fresh
    world), so only the whole history puts a fresh env where the recorded one was.

    :param env: the env to record (:class:`GoalRegion` of a panda-gym env in :func:`make_env`)
    :param history: ``"episode"`` or ``"all"``
    :raises ValueError: for another ``history``
    """

    def __init__(self, env: gym.Env[Any, Any], history: str = "episode"):
        super().__init__(env)
        if history not in ("episode", "all"):
            raise ValueError(f"history must be 'episode' or 'all', got {history!r}")
        self.history = history
        # per episode: (its reset's arguments and generator state, its actions)
        self._episodes: list[tuple[dict[str, Any], list[np.ndarray]]] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        generator = self.env.unwrapped.np_random  # (made now if it was not yet)
        recorded = {
            "seed": seed,
            "options": copy.deepcopy(options),
            "generator": copy.deepcopy(generator.bit_generator.state),
        }
        if self.history == "episode":
            self._episodes = []
        self._episodes.append((recorded, []))
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self._episodes:
            self._episodes[-1][1].append(np.array(action, copy=True))
        return self.env.step(action)

    def get_state(self) -> dict[str, Any]:
        """The recorded episodes (plain values and arrays): for ``history="episode"`` the one in
        progress (``reset``, ``actions``), else every one (``resets``, the ``actions`` of all
        of them in one array and each one's ``lengths``)."""
        if self.history == "episode":
            if not self._episodes:
                return {"reset": None, "actions": []}
            recorded, actions = self._episodes[-1]
            return {"reset": copy.deepcopy(recorded), "actions": [a.copy() for a in actions]}
        every = [a for _, actions in self._episodes for a in actions]
        space = self.env.action_space
        return {
            "resets": [copy.deepcopy(recorded) for recorded, _ in self._episodes],
            "actions": np.stack(every) if every else np.zeros((0, *space.shape), space.dtype),
            "lengths": [len(actions) for _, actions in self._episodes],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Replay the episodes of :meth:`get_state` (on an env made as the recorded one was and,
        for ``history="all"``, never reset or stepped since)."""
        if self.history == "episode":
            episodes = [] if state["reset"] is None else [(state["reset"], state["actions"])]
        else:
            ends = np.cumsum([0, *state["lengths"]])
            episodes = [
                (recorded, state["actions"][ends[k] : ends[k + 1]])
                for k, recorded in enumerate(state["resets"])
            ]
        self._episodes = []
        for recorded, actions in episodes:
            self.env.unwrapped.np_random.bit_generator.state = copy.deepcopy(recorded["generator"])
            self.reset(seed=recorded["seed"], options=copy.deepcopy(recorded["options"]))
            for action in actions:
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


def make_env(
    region: str = "default", multitask: bool = True, task: str = "reach"
) -> gym.Env[Any, Any]:
    """``PandaReachDense-v3`` (end-effector control, 3-D action, 50-step episodes, reward minus
    the distance to the goal; an episode also ends at success, distance < 5 cm) or, for
    ``task="push"``, ``PandaPushDense-v3`` (the same arm with its gripper closed, a 4 cm cube to
    push on the table; reward minus the cube's distance to the goal, success at 5 cm), with goals
    in ``region``, wrapped with ``GoalConditionedToMultiTask`` unless ``multitask=False``.

    :param region: a region name of the task (:data:`TASKS`)
    :param multitask: the RepMT-SAC layout (``state``: observation and achieved goal, 9 entries
        for reach and 21 for push; ``task``: the desired goal, 3) or panda-gym's own
    :param task: ``"reach"`` or ``"push"``
    """
    from sb3_repmt.wrappers import GoalConditionedToMultiTask

    region_box(region, task)  # the region is checked before pybullet starts
    with quiet_stdout():
        import panda_gym  # noqa: F401  (registers the envs; pybullet prints its build time)

        made = gym.make(get_task(task).env_id)
        history = "episode" if get_task(task).object_box is None else "all"
        env: gym.Env[Any, Any] = EpisodeReplay(GoalRegion(made, region, task), history)
    return GoalConditionedToMultiTask(env) if multitask else env


def evaluate_suite(
    model: Any,
    env: gym.Env[Any, Any],
    goals: Sequence[Any],
    objects: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """One episode per goal with deterministic actions; success is ``info["is_success"]`` at the
    episode's last step.

    :param model: anything with SB3's ``predict(observation, deterministic=True)``
    :param env: an env of :func:`make_env` (its region does not matter: the goals are placed)
    :param goals: goal positions, shape ``(n, 3)``
    :param objects: for a task with an object, its start in each episode, shape ``(n, 3)``
        (:func:`suite_objects`)
    :return: ``success_rate``, ``mean_return``, ``mean_final_distance`` and per goal (in the
        order of ``goals``) ``goal_success`` (0/1), ``goal_return``, ``goal_final_distance``
        (metres) and ``goal_steps``
    """
    base = env.unwrapped
    success, returns, distances, steps = [], [], [], []
    if objects is not None and len(objects) != len(goals):
        raise ValueError(f"{len(objects)} object starts for {len(goals)} goals: give one per goal")
    for k, goal in enumerate(goals):
        options = {"goal": np.asarray(goal)}
        if objects is not None:
            options["object"] = np.asarray(objects[k])
        observation, info = env.reset(options=options)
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
