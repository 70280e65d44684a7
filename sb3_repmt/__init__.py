"""sb3_repmt: RepMT-SAC, representation-based multi-task SAC, for Stable-Baselines3.

Importing the package registers ``MultiTaskQuad-v0`` with gymnasium.
"""

import multitask_quad  # noqa: F401  (registers MultiTaskQuad-v0)

from sb3_repmt.ctrl_sac import CTRLSAC, CTRLPolicy
from sb3_repmt.repmt_sac import RepMTPolicy, RepMTSAC

__version__ = "0.1.0"

__all__ = ["CTRLSAC", "CTRLPolicy", "RepMTPolicy", "RepMTSAC", "__version__"]
