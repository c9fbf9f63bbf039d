"""Gymnasium environment, SAC training and the paper's evaluation protocols.

Importing this package registers ``ArDroneGoToTarget-v0`` (light: no torch, no JSBSim),
so ``gymnasium.make("training:ArDroneGoToTarget-v0")`` works without a prior import.
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "ArDroneGoToTarget-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="training.env:ArDroneGoToTargetEnv")
