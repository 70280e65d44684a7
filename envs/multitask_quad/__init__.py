"""MultiTaskQuad: a PyBullet quadrotor that follows Legendre-polynomial reference trajectories.

Importing this package only registers ``MultiTaskQuad-v0`` with gymnasium; PyBullet is imported
when an environment is created (or when one of the names below is first used), so the import is
cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

from gymnasium.envs.registration import register, registry

ENV_ID = "MultiTaskQuad-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="multitask_quad.env:MultiTaskQuadEnv")

_LAZY = {
    "MultiTaskQuadEnv": "multitask_quad.env",
    "QuadConfig": "multitask_quad.config",
    "CascadedController": "multitask_quad.controller",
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
