"""The paper's evaluation sets as data generators (SPEC §3): robustness starts, moving-target
trajectories, the recovery start.  Positions here are generated in the paper's z-up frame
and converted to NED once, through flightsim.constants.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from flightsim import constants as C
from flightsim.model import VehicleState
from training.env import PAPER_TARGET_ZUP, start_state_zup

ROBUSTNESS_XY = (-1.5, 1.5)
ROBUSTNESS_Z_UP = (1.2, 2.2)
ROBUSTNESS_ANGLES = (-0.78, 0.0, 0.78)
TRAJECTORY_ABORT_DISTANCE_M = 3.2
SQUARE_HALF_SIDE_M = 0.721
SINE_CENTER_Z_UP = 1.9
SINE_AMPLITUDE_M = 1.09
"""z between 0.81 and 2.99 m, path length 9.07 m over x 0 -> 2 m, two periods (SPEC)."""

PAPER_ROBUSTNESS = {"episodes": 216, "survived": 216, "mean_eval_return": 886.14,
                    "median_eval_return": 886.82, "std_eval_return": 12.72, "min_eval_return": 857.75,
                    "mean_distance_m": 0.36}
PAPER_TRAJECTORY_MEAN_DISTANCE_M = {
    ("line", 0.2): 0.24, ("line", 1.5): 1.06,
    ("square", 0.2): 0.23, ("square", 1.5): 1.02,
    ("sine", 0.2): 0.20, ("sine", 1.5): 0.55,
}
TRAJECTORY_STEPS = {
    ("line", 0.2): 525, ("line", 1.5): 70,
    ("square", 0.2): 565, ("square", 1.5): 225,
    ("sine", 0.2): 900, ("sine", 1.5): 120,
}
PATHS = ("line", "square", "sine")
SPEEDS = (0.2, 1.5)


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


def _polyline_zup(name: str) -> np.ndarray:
    """Dense z-up polyline for a path (the target moves along it at constant speed)."""
    if name == "line":
        return np.array([[0.0, 0.0, 1.7], [5.25, 0.0, 1.7]])
    if name == "square":
        h = SQUARE_HALF_SIDE_M
        corners = [[h, -h], [h, h], [-h, h], [-h, -h], [h, -h]]  # counter-clockwise seen from above (z-up)
        return np.array([[x, y, 1.7] for x, y in corners])
    if name == "sine":
        x = np.linspace(0.0, 2.0, 4001)
        z = SINE_CENTER_Z_UP + SINE_AMPLITUDE_M * np.sin(2 * np.pi * x)
        return np.stack([x, np.zeros_like(x), z], axis=1)
    raise ValueError(f"unknown path {name!r}; valid: {list(PATHS)}")


def path_length_m(name: str) -> float:
    pts = _polyline_zup(name)
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))


@dataclass(frozen=True)
class Trajectory:
    path: str
    speed_mps: float
    steps: int
    positions_ned: np.ndarray
    """(steps + 1, 3): target at each control step, index 0 = start."""
    velocities_ned: np.ndarray


def trajectory(name: str, speed_mps: float, steps: int | None = None, dt: float = C.CONTROL_DT_S) -> Trajectory:
    """Target positions per step moving at ``speed_mps`` along the path (the square loops)."""
    if not np.isfinite(speed_mps) or speed_mps <= 0:
        raise ValueError(f"speed must be > 0, got {speed_mps}")
    if steps is None:
        if (name, speed_mps) not in TRAJECTORY_STEPS:
            raise ValueError(f"no paper horizon for {name} at {speed_mps} m/s: give steps")
        steps = TRAJECTORY_STEPS[(name, speed_mps)]
    pts = _polyline_zup(name)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    s = speed_mps * dt * np.arange(steps + 1)
    s = np.mod(s, total) if name == "square" else np.minimum(s, total)
    pos = np.stack([np.interp(s, cum, pts[:, k]) for k in range(3)], axis=1)
    ned = C.zup_to_ned(pos)
    vel = np.gradient(ned, dt, axis=0)
    return Trajectory(name, float(speed_mps), int(steps), ned, vel)


def all_trajectories() -> list[Trajectory]:
    return [trajectory(p, v) for p in PATHS for v in SPEEDS]


def trajectory_start_state(traj: Trajectory) -> VehicleState:
    """The drone starts on the target, level, at rest."""
    return start_state_zup(C.ned_to_zup(traj.positions_ned[0]), (0.0, 0.0, 0.0))


PAPER_TARGET_NED = C.zup_to_ned(PAPER_TARGET_ZUP)
