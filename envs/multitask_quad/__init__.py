"""MultiTaskQuad: a PyBullet quadrotor that follows Legendre-polynomial reference trajectories.

Importing this package only registers ``MultiTaskQuad-v0`` with gymnasium; PyBullet is imported
when an environment is created, so the import is cheap.
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "MultiTaskQuad-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="multitask_quad.env:MultiTaskQuadEnv")

__all__ = ["ENV_ID"]
