"""The ONE observation builder, called by the training environment and the flying companion.

Layout (22 float32 values, the paper's reference code):
  [0:3]   drone position minus target position, NED metres
  [3:12]  body(FRD)->world(NED) rotation matrix, row-major
  [12:15] body rates p, q, r (FRD, rad/s)
  [15:18] velocity, NED m/s
  [18:22] previous action in [-1, 1] (motor order of flightsim.constants)
"""

from __future__ import annotations

import numpy as np

OBSERVATION_SIZE = 22
OBSERVATION_LAYOUT = {
    "relative_position_ned": slice(0, 3),
    "rotation_matrix": slice(3, 12),
    "body_rates": slice(12, 15),
    "velocity_ned": slice(15, 18),
    "previous_action": slice(18, 22),
}


def build_observation(
    position_ned,
    target_ned,
    rotation_matrix,
    body_rates,
    velocity_ned,
    previous_action,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Assemble the 22-value observation; ``rotation_matrix`` is 3x3 or 9 row-major values."""
    obs = np.empty(OBSERVATION_SIZE, dtype=np.float32) if out is None else out
    obs[0] = position_ned[0] - target_ned[0]
    obs[1] = position_ned[1] - target_ned[1]
    obs[2] = position_ned[2] - target_ned[2]
    obs[3:12] = rotation_matrix if len(rotation_matrix) == 9 else np.ravel(rotation_matrix)
    obs[12:15] = body_rates
    obs[15:18] = velocity_ned
    obs[18:22] = previous_action
    return obs
