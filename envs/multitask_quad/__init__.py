"""MultiTaskQuad: a PyBullet quadrotor that follows Legendre-polynomial reference trajectories.

Importing this package only registers ``MultiTaskQuad-v0`` with gymnasium; PyBullet is imported
when an environment is created (or when one of the names below is first used), so the import is
cheap.

Which id each client needs (a process finds ``"MultiTaskQuad-v0"`` in gymnasium's registry only
after it imported this package; ``"multitask_quad:MultiTaskQuad-v0"`` makes ``gym.make`` import
it first):

- ``gym.make``: ``"MultiTaskQuad-v0"`` after ``import multitask_quad`` (or ``import sb3_repmt``),
  or ``"multitask_quad:MultiTaskQuad-v0"`` with no import.
- SB3 ``make_vec_env`` with ``DummyVecEnv`` (the default): the same ids as ``gym.make``, the
  constant :data:`ENV_ID`, or the class ``MultiTaskQuadEnv`` (a callable env id).
- SB3 ``make_vec_env`` with ``SubprocVecEnv``: ``"multitask_quad:MultiTaskQuad-v0"``,
  ``multitask_quad.ENV_ID`` (the constant: a ``str`` whose unpickling in the worker imports this
  package) or ``MultiTaskQuadEnv``, under every start method. The literal string
  ``"MultiTaskQuad-v0"`` works only where the worker imports the package itself: with
  ``start_method="fork"``, or from a script that imports it at module level (spawn and
  forkserver workers re-import the main script); not from ``python -c``, notebooks or pytest.
- rl-zoo3: ``--gym-packages multitask_quad --env MultiTaskQuad-v0`` (rl-zoo3 checks the id in
  the main process and pickles the env spec, so ``--vec-env subproc`` works too). The
  ``sb3-repmt`` command imports the package itself.
"""

from __future__ import annotations

import importlib
from typing import Any

from gymnasium.envs.registration import register, registry


class _EnvId(str):
    """An env id that, unpickled in a fresh process, imports ``multitask_quad`` (registering it).

    SB3's ``make_vec_env`` sends a closure holding the env id to each ``SubprocVecEnv`` worker;
    with this ``str`` subclass as the id, the worker imports this package while unpickling it,
    before it calls ``gym.make``. In every other respect it is the plain string.
    """

    __slots__ = ()

    def __reduce__(self) -> tuple[Any, ...]:
        return (_EnvId, (str(self),))


#: ``"MultiTaskQuad-v0"``, as a ``str`` whose unpickling imports this package: the id to give
#: SB3's ``make_vec_env`` with ``SubprocVecEnv`` workers (see above).
ENV_ID: str = _EnvId("MultiTaskQuad-v0")

if ENV_ID not in registry:
    register(id=str(ENV_ID), entry_point="multitask_quad.env:MultiTaskQuadEnv")

_LAZY = {
    "MultiTaskQuadEnv": "multitask_quad.env",
    "QuadConfig": "multitask_quad.config",
    "ObservationLayout": "multitask_quad.observation",
    "CascadedController": "multitask_quad.controller",
    "PlanningController": "multitask_quad.controller",
    "evaluation_suite": "multitask_quad.trajectories",
    "sample_task": "multitask_quad.trajectories",
    "fit_legendre": "multitask_quad.trajectories",
    "TASK_SETS": "multitask_quad.trajectories",
    "Episode": "multitask_quad.rollout",
    "run_episode": "multitask_quad.rollout",
    "evaluate_suite": "multitask_quad.rollout",
    "plot_episodes": "multitask_quad.plotting",
}

__all__ = ["ENV_ID", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'multitask_quad' has no attribute {name!r}")
