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


_KX, _KY, _KZ = _JZ - _JY, _JX - _JZ, _JY - _JX  # Euler's equations' inertia differences


def predict(position, velocity, quaternion, rates, pwm, dt: float = C.CONTROL_DT_S, substeps: int = 5):
    """The state ``dt`` later with the four motors at ``pwm`` (motor order of
    :mod:`flightsim.constants`): (position, velocity, quaternion, body rates), each a tuple.

    Written for the companion's state-to-command path (it runs there every step): constants in
    locals and the substep's invariants hoisted, each float operation as before (bit-identical)."""
    lo, hi = C.PWM_MIN, C.PWM_MAX
    p0, p1, p2, p3 = (min(max(float(p), lo), hi) for p in pwm)
    t0, t1, t2, t3 = ((_A * p0 + _B) * p0 + _C, (_A * p1 + _B) * p1 + _C, (_A * p2 + _B) * p2 + _C,
                      (_A * p3 + _B) * p3 + _C)
    total = t0 + t1 + t2 + t3
    ys, xs, ks = _Y, _X, _YAW
    tx = -(ys[0] * t0 + ys[1] * t1 + ys[2] * t2 + ys[3] * t3)  # r x (0, 0, -T), r = (x, y, 0)
    ty = xs[0] * t0 + xs[1] * t1 + xs[2] * t2 + xs[3] * t3
    tz = ks[0] * p0 + ks[1] * p1 + ks[2] * p2 + ks[3] * p3
    n, e, d = (float(v) for v in position)
    vn, ve, vd = (float(v) for v in velocity)
    w, x, y, z = (float(v) for v in quaternion)
    p, q, r = (float(v) for v in rates)
    h = dt / substeps
    hh = 0.5 * h
    acc = total / C.MASS_KG
    nacc = -acc
    nacc2 = nacc * 2
    g = C.GRAVITY_MPS2
    jx, jy, jz, kx, ky, kz = _JX, _JY, _JZ, _KX, _KY, _KZ
    sqrt, sin, cos = math.sqrt, math.sin, math.cos
    for _ in range(substeps):
        # thrust along body -z, in NED: -T * (third column of the body->world matrix)
        an = nacc2 * (x * z + w * y)
        ae = nacc2 * (y * z - w * x)
        ad = nacc * (1 - 2 * (x * x + y * y)) + g
        n, e, d = n + h * (vn + hh * an), e + h * (ve + hh * ae), d + h * (vd + hh * ad)
        vn, ve, vd = vn + h * an, ve + h * ae, vd + h * ad
        pd = (tx - kx * q * r) / jx  # Euler's equations
        qd = (ty - ky * p * r) / jy
        rd = (tz - kz * p * q) / jz
        pm, qm, rm = p + hh * pd, q + hh * qd, r + hh * rd  # midpoint rates
        p, q, r = p + h * pd, q + h * qd, r + h * rd
        # q' = q * exp(omega h / 2), the body-rate rotation over the substep
        angle = sqrt(pm * pm + qm * qm + rm * rm) * h
        if angle > 1e-12:
            s = sin(0.5 * angle) / (angle / h)
            dw, dx, dy, dz = cos(0.5 * angle), pm * s, qm * s, rm * s
            w, x, y, z = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                          w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
            norm = sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return (n, e, d), (vn, ve, vd), (w, x, y, z), (p, q, r)
