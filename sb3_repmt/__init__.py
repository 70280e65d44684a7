"""sb3_repmt: RepMT-SAC, representation-based multi-task SAC, for Stable-Baselines3.

Importing the package registers ``MultiTaskQuad-v0`` with gymnasium (without importing
PyBullet). ``evaluate``, ``load_model`` and ``fine_tune`` are imported on first use, since they
need the simulator.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import multitask_quad  # noqa: F401  (registers MultiTaskQuad-v0)
from sb3_repmt.ctrl_sac import CTRLSAC, CTRLPolicy
from sb3_repmt.repmt_sac import RepMTPolicy, RepMTSAC

try:
    __version__ = version("sb3-repmt")  # the one version number is setup.cfg's
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"

_LAZY = {
    "evaluate": "sb3_repmt.harness.evaluation",
    "load_model": "sb3_repmt.algorithms",
    "fine_tune": "sb3_repmt.common.finetune",
    "RECIPES": "sb3_repmt.common.recipes",
}

__all__ = ["CTRLSAC", "CTRLPolicy", "RepMTPolicy", "RepMTSAC", "__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sb3_repmt' has no attribute {name!r}")
