"""Code shared by RepMT-SAC and CTRL-SAC."""

from sb3_repmt.common.contrastive import contrastive_loss
from sb3_repmt.common.representation_sac import RepresentationSAC

__all__ = ["RepresentationSAC", "contrastive_loss"]
