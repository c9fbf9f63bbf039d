"""The vehicle's dynamics as equations, for a one-step prediction on board.

A controller on a lossy link sends, with each command, the command it would give one control
step later (packetized predictive control: Quevedo & Nesic, "Packetized predictive control
over erasure channels", 2011); to compute it, it predicts the next state from this one and the
command it is sending.  This is that prediction: the rigid body of :mod:`flightsim.constants`
(mass, inertia, rotor positions, the paper's thrust law, the reaction torques, gravity), no
ground, no wind, motors that follow their command at once -- the nominal model the JSBSim
aircraft is built from (``tests/test_model.py`` pins one against the other).

Pure floats (it runs once per control step in the companion's loop), NED world / FRD body,
Hamilton quaternions, scalar first.
"""

from __future__ import annotations

import math

from flightsim import constants as C

_A, _B, _C = C.THRUST_COEFFS
_X = tuple(float(v) for v in C.MOTOR_POSITIONS_FRD_M[:, 0])
_Y = tuple(float(v) for v in C.MOTOR_POSITIONS_FRD_M[:, 1])
_YAW = tuple(float(v) * C.REACTION_TORQUE_NM_PER_PWM for v in C.MOTOR_YAW_SIGN)
_JX, _JY, _JZ = C.INERTIA_KGM2


def predict(position, velocity, quaternion, rates, pwm, dt: float = C.CONTROL_DT_S, substeps: int = 5):
    """The state ``dt`` later with the four motors at ``pwm`` (motor order of
    :mod:`flightsim.constants`): (position, velocity, quaternion, body rates), each a tuple."""
    pwm = [min(max(float(p), C.PWM_MIN), C.PWM_MAX) for p in pwm]
    thrust = [(_A * p + _B) * p + _C for p in pwm]
    total = sum(thrust)
    tx = -sum(y * t for y, t in zip(_Y, thrust, strict=True))  # r x (0, 0, -T), r = (x, y, 0)
    ty = sum(x * t for x, t in zip(_X, thrust, strict=True))
    tz = sum(k * p for k, p in zip(_YAW, pwm, strict=True))
    n, e, d = (float(v) for v in position)
    vn, ve, vd = (float(v) for v in velocity)
    w, x, y, z = (float(v) for v in quaternion)
    p, q, r = (float(v) for v in rates)
    h = dt / substeps
    acc = total / C.MASS_KG
    for _ in range(substeps):
        # thrust along body -z, in NED: -T * (third column of the body->world matrix)
        an = -acc * 2 * (x * z + w * y)
        ae = -acc * 2 * (y * z - w * x)
        ad = -acc * (1 - 2 * (x * x + y * y)) + C.GRAVITY_MPS2
        n, e, d = n + h * (vn + 0.5 * h * an), e + h * (ve + 0.5 * h * ae), d + h * (vd + 0.5 * h * ad)
        vn, ve, vd = vn + h * an, ve + h * ae, vd + h * ad
        pd = (tx - (_JZ - _JY) * q * r) / _JX  # Euler's equations
        qd = (ty - (_JX - _JZ) * p * r) / _JY
        rd = (tz - (_JY - _JX) * p * q) / _JZ
        pm, qm, rm = p + 0.5 * h * pd, q + 0.5 * h * qd, r + 0.5 * h * rd  # midpoint rates
        p, q, r = p + h * pd, q + h * qd, r + h * rd
        # q' = q * exp(omega h / 2), the body-rate rotation over the substep
        angle = math.sqrt(pm * pm + qm * qm + rm * rm) * h
        if angle > 1e-12:
            s = math.sin(0.5 * angle) / (angle / h)
            dw, dx, dy, dz = math.cos(0.5 * angle), pm * s, qm * s, rm * s
            w, x, y, z = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                          w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
            norm = math.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return (n, e, d), (vn, ve, vd), (w, x, y, z), (p, q, r)
