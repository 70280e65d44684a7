from sb3_repmt.repmt_sac.policies import MultiInputPolicy, RepMTCritic, RepMTPolicy
from sb3_repmt.repmt_sac.repmt_sac import RepMTSAC

__all__ = ["MultiInputPolicy", "RepMTCritic", "RepMTPolicy", "RepMTSAC"]
