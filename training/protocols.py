"""The paper's evaluation sets as data generators (SPEC §3): robustness starts, the recovery
start, the trajectories' start state, and the paper's published figures.  The target paths
themselves live in flightsim.paper (the ground station flies them too)."""

from __future__ import annotations

import itertools

import numpy as np

from flightsim import constants as C
from flightsim.model import VehicleState
from flightsim.paper import Trajectory
from training.env import start_state_zup

ROBUSTNESS_XY = (-1.5, 1.5)
ROBUSTNESS_Z_UP = (1.2, 2.2)
ROBUSTNESS_ANGLES = (-0.78, 0.0, 0.78)
TRAJECTORY_ABORT_DISTANCE_M = 3.2

PAPER_ROBUSTNESS = {"episodes": 216, "survived": 216, "mean_eval_return": 886.14,
                    "median_eval_return": 886.82, "std_eval_return": 12.72, "min_eval_return": 857.75,
                    "mean_distance_m": 0.36}
PAPER_TRAJECTORY_MEAN_DISTANCE_M = {
    ("line", 0.2): 0.24, ("line", 1.5): 1.06,
    ("square", 0.2): 0.23, ("square", 1.5): 1.02,
    ("sine", 0.2): 0.20, ("sine", 1.5): 0.55,
}


def robustness_start_states() -> list[VehicleState]:
    """All 216 combinations of x, y in {-1.5, 1.5}, z in {1.2, 2.2}, roll/pitch/yaw in {-0.78, 0, 0.78}."""
    return [
        start_state_zup((x, y, z), (r, p, yw))
        for x, y, z, r, p, yw in itertools.product(
            ROBUSTNESS_XY, ROBUSTNESS_XY, ROBUSTNESS_Z_UP, ROBUSTNESS_ANGLES, ROBUSTNESS_ANGLES, ROBUSTNESS_ANGLES
        )
    ]


def recovery_start_state(upside_down: bool = False) -> VehicleState:
    """(0, 0, 6) m z-up with 90 deg pitch (the paper's), or upside down (roll 180 deg)."""
    return start_state_zup((0.0, 0.0, 6.0), (np.pi, 0.0, 0.0) if upside_down else (0.0, np.pi / 2, 0.0))


def trajectory_start_state(traj: Trajectory) -> VehicleState:
    """The drone starts on the target, level, at rest."""
    return start_state_zup(C.ned_to_zup(traj.positions_ned[0]), (0.0, 0.0, 0.0))

