"""Deprecated path of :mod:`sb3_repmt.hyperparams.reader` (1.0), kept for the 1.x series."""

import warnings

from sb3_repmt.hyperparams.reader import (  # noqa: F401
    UnsafeConfigError,
    read_zoo_config,
    safe_load_yaml,
    safe_policy_kwargs,
)

warnings.warn(
    "sb3_repmt.common.config_files moved to sb3_repmt.hyperparams.reader; the old path goes in 2.0",
    DeprecationWarning,
    stacklevel=2,
)
