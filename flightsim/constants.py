"""The one definition of the AR.Drone 2.0 constants, motor layout, thrust law and frames.

Sources (see ../shared/SPEC.md §2): the paper's simulated drone, decoded from its
CoppeliaSim scene and its reference code. Everything downstream (the JSBSim
aircraft, the environment, the baseline controller, the firmware) imports these.

Frames: NED world (x north, y east, z down) and FRD body (x forward, y right,
z down), everywhere. The paper's world is z-up; convert only with
:func:`zup_to_ned` / :func:`ned_to_zup`.
"""

from __future__ import annotations

import numpy as np

GRAVITY_MPS2 = 9.80665
"""Standard gravity, the value the JSBSim planet is built to give at the ground."""

# Unit conversions JSBSim needs (it works in ft, slug, lbf, lbf*ft).
M_TO_FT = 1.0 / 0.3048
FT_TO_M = 0.3048
N_TO_LBF = 0.2248089431
NM_TO_LBFFT = 0.7375621493
KG_TO_LB = 2.2046226218

MASS_KG = 0.430
"""Paper's simulated drone (decoded from its scene)."""
INERTIA_KGM2 = (5.84e-3, 6.02e-3, 1.176e-2)
"""Principal moments about the CG, body x, y, z (paper's scene)."""
ROTOR_OFFSET_M = 0.12465
"""Rotor centres sit at (+-0.12465, +-0.12465) m in the body x-y plane (arm 0.1763 m)."""
ARM_LENGTH_M = float(np.hypot(ROTOR_OFFSET_M, ROTOR_OFFSET_M))

THRUST_COEFFS = (1.5618e-4, 1.0395e-2, 0.13894)
"""Tr(p) = a p^2 + b p + c newtons per rotor, p = PWM in [0, 100] (paper's law)."""
PER_MOTOR_THRUST_FITS = (
    (1.5618e-4, 1.0395e-2, 0.13894),
    (1.8150e-4, 8.7242e-3, 0.14425),
    (1.3478e-4, 7.3295e-3, 0.11698),
    (1.4306e-4, 5.7609e-3, 0.13362),
)
"""The four per-motor fits of the same identification (useful for randomisation)."""
REACTION_TORQUE_NM_PER_PWM = 0.001
"""Rotor reaction torque 0.001 * p N*m (reference code), sign by spin direction."""

PWM_MIN = 0.0
PWM_MAX = 100.0
CONTROL_DT_S = 0.05
"""The policy's control period (paper)."""
PHYSICS_DT_S = 1.0 / 200.0
"""JSBSim integration step; the paper's simulator used 5 ms."""

# ---------------------------------------------------------------------------
# Motor order: X layout, counter-clockwise numbering seen from above, starting
# front-right.  Index 0 front-right, 1 front-left, 2 rear-left, 3 rear-right.
# Spin seen from above alternates: CCW, CW, CCW, CW.  A rotor spinning CCW seen
# from above pushes the body clockwise (positive yaw about FRD z).
# ---------------------------------------------------------------------------
MOTOR_NAMES = ("front_right", "front_left", "rear_left", "rear_right")
MOTOR_POSITIONS_FRD_M = np.array(
    [
        [+ROTOR_OFFSET_M, +ROTOR_OFFSET_M, 0.0],
        [+ROTOR_OFFSET_M, -ROTOR_OFFSET_M, 0.0],
        [-ROTOR_OFFSET_M, -ROTOR_OFFSET_M, 0.0],
        [-ROTOR_OFFSET_M, +ROTOR_OFFSET_M, 0.0],
    ]
)
MOTOR_SPIN_CCW_FROM_ABOVE = (True, False, True, False)
MOTOR_YAW_SIGN = np.array([1.0 if ccw else -1.0 for ccw in MOTOR_SPIN_CCW_FROM_ABOVE])
"""Sign of each rotor's reaction torque about body +z (FRD, down)."""

LANDING_LEG_DROP_M = 0.05
"""Contact points sit this far below the CG (ground contact model)."""
LEG_OFFSET_M = 0.10
"""Legs at (+-0.10, +-0.10) m in body x-y."""
GROUND_REST_Z_NED = -0.0428
"""CG height (NED z) of the drone resting on its legs: legs 5 cm below the CG, minus the
contact springs' compression (measured, tests/test_model.py pins the range)."""
ROTOR_GUARD_MARGIN_M = 0.05
"""Rotor-guard contact points sit this far beyond the rotor centres, in the rotor plane."""


def thrust_newtons(pwm: np.ndarray | float, coeffs: tuple[float, float, float] = THRUST_COEFFS):
    """The paper's PWM->thrust law Tr(p)."""
    a, b, c = coeffs
    return (a * pwm + b) * pwm + c


def pwm_for_thrust(thrust_n: np.ndarray | float, coeffs: tuple[float, float, float] = THRUST_COEFFS):
    """Inverse of :func:`thrust_newtons`, clipped to the PWM range (thrust outside is unreachable)."""
    a, b, c = coeffs
    t = np.clip(thrust_n, thrust_newtons(PWM_MIN, coeffs), thrust_newtons(PWM_MAX, coeffs))
    return (-b + np.sqrt(b * b - 4.0 * a * (c - t))) / (2.0 * a)


HOVER_PWM = float(pwm_for_thrust(MASS_KG * GRAVITY_MPS2 / 4.0))
"""PWM at which the four rotors carry the weight (~50.2)."""


PWM_PER_ACTION = 0.5 * (PWM_MAX - PWM_MIN)
ACTION_SIZE = 4
"""One action per motor, in MOTOR_NAMES order."""


def _affine_pwm(a):
    """The one action->PWM formula: [-1, 1] -> [0, 100] (the reference clipped 100*a instead)."""
    return (a + 1.0) * PWM_PER_ACTION + PWM_MIN


def action_to_pwm(action: np.ndarray) -> np.ndarray:
    """The one action->PWM map (out-of-range actions clipped)."""
    return _affine_pwm(np.clip(action, -1.0, 1.0))


def action_to_pwm_values(action: list[float]) -> list[float]:
    """:func:`action_to_pwm` on plain floats already in [-1, 1] (the environment's hot path)."""
    return [_affine_pwm(a) for a in action]


def pwm_to_action(pwm: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_pwm`."""
    return (np.asarray(pwm, dtype=np.float64) - PWM_MIN) / PWM_PER_ACTION - 1.0


def zup_to_ned(xyz_up: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """The paper's z-up world (x, y, z-up) -> NED.

    The paper's axes are read as x north, y west, z up, a right-handed frame, so NED is
    (x, -y, -z).  This is the only place the conversion lives.
    """
    p = np.asarray(xyz_up, dtype=np.float64)
    return p * np.array([1.0, -1.0, -1.0])


def ned_to_zup(xyz_ned: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Inverse of :func:`zup_to_ned` (the map is its own inverse)."""
    return zup_to_ned(xyz_ned)


def zup_euler_to_ned(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """Attitude in the paper's z-up frame (x fwd, y left, z up) -> FRD/NED Euler angles.

    Rotating the frames by 180 deg about x flips the sign of pitch and yaw and keeps roll.
    """
    return roll, -pitch, -yaw
