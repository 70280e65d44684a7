from sb3_repmt.ctrl_sac.ctrl_sac import CTRLSAC
from sb3_repmt.ctrl_sac.policies import CTRLCritic, CTRLPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CTRLSAC", "CTRLCritic", "CTRLPolicy", "MlpPolicy", "MultiInputPolicy"]
