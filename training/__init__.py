"""Gymnasium environment, SAC training and the paper's evaluation protocols.

Importing this package registers ``ArDroneGoToTarget-v0`` (light: no torch, no JSBSim),
so ``gymnasium.make("training:ArDroneGoToTarget-v0")`` works without a prior import.
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "ArDroneGoToTarget-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="training.env:ArDroneGoToTargetEnv")

TWIN_ENV_ID = "ArDroneGoToTargetTwin-v0"
"""The same tasks on the vectorised twin (training/twin_env.py): ``gymnasium.make_vec``."""

if TWIN_ENV_ID not in registry:
    register(id=TWIN_ENV_ID, vector_entry_point="training.twin_env:TwinGoToTargetVectorEnv")

SIMULATORS = {"jsbsim": ENV_ID, "twin": TWIN_ENV_ID}
"""Where training and evaluation episodes may fly (``SACConfig.simulator``, ``uav eval
--simulator``): JSBSim, the reference model, or its vectorised twin; each name's env id."""
