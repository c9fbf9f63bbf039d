"""The paper's scenario, one home for the facts the environment, the evaluations, the ground
station's ``track`` and the demo all use: the target, the episode, and the three target paths
(generated in the paper's z-up frame, handed out in NED through flightsim.constants)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightsim import constants as C

TARGET_ZUP = (0.0, 0.0, 1.7)
"""The paper's target, z-up (x north, y west, z up)."""
TARGET_NED = tuple(float(v) for v in C.zup_to_ned(TARGET_ZUP))
EPISODE_STEPS = 250
"""An episode: 250 control steps of 50 ms (12.5 s)."""
TERMINATION_DISTANCE_M = 6.5
"""An episode ends when the drone is farther than this from the target."""

SQUARE_HALF_SIDE_M = 0.721
SINE_CENTER_Z_UP = 1.9
SINE_AMPLITUDE_M = 1.09
"""z between 0.81 and 2.99 m, path length 9.07 m over x 0 -> 2 m, two periods (SPEC)."""
TRAJECTORY_STEPS = {
    ("line", 0.2): 525, ("line", 1.5): 70,
    ("square", 0.2): 565, ("square", 1.5): 225,
    ("sine", 0.2): 900, ("sine", 1.5): 120,
}
"""The paper's horizon per path and speed (control steps)."""
PATHS = ("line", "square", "sine")
SPEEDS = (0.2, 1.5)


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
