"""sb3_repmt: RepMT-SAC, representation-based multi-task SAC, for Stable-Baselines3.

Importing the package registers ``MultiTaskQuad-v0`` with gymnasium (without importing
PyBullet). ``load_model``, ``fine_tune`` and ``RECIPES`` are imported on first use.

This package is the plugin: the algorithms, their registry (:mod:`sb3_repmt.algorithms`), the
rl-zoo3 integration (:mod:`sb3_repmt.zoo`), the wrappers and the ``train``, ``finetune`` and
``enjoy`` commands. The experiment harness that measures it (the paper's protocol, the report, the
suite evaluation, the benchmarks and the ``sb3-repmt`` program) is :mod:`sb3_repmt.harness`. 1.0's
``sb3_repmt.evaluate`` is :func:`sb3_repmt.harness.evaluation.evaluate_quad_suites`; the old name
still works for the 1.x series, with a ``DeprecationWarning``.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import multitask_quad  # noqa: F401  (registers MultiTaskQuad-v0)
from sb3_repmt._moved import resolve, warn_moved
from sb3_repmt.ctrl_sac import CTRLSAC, CTRLPolicy
from sb3_repmt.repmt_sac import RepMTPolicy, RepMTSAC

try:
    __version__ = version("sb3-repmt")  # the one version number is setup.cfg's
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"

_LAZY = {
    "load_model": "sb3_repmt.algorithms",
    "fine_tune": "sb3_repmt.common.finetune",
    "RECIPES": "sb3_repmt.common.recipes",
}

# 1.0 names that moved to the experiment harness (old name -> "module:new name").
_MOVED = {"evaluate": "sb3_repmt.harness.evaluation:evaluate_quad_suites"}

__all__ = ["CTRLSAC", "CTRLPolicy", "RepMTPolicy", "RepMTSAC", "__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _MOVED:
        value = resolve(_MOVED[name])
        warn_moved(f"sb3_repmt.{name}", _MOVED[name])
        return value
    raise AttributeError(f"module 'sb3_repmt' has no attribute {name!r}")
