"""A vectorised training twin of the JSBSim AR.Drone (:mod:`flightsim.model`): N vehicles as
numpy arrays, no Python loop over vehicles (RLtools/L2F's shape: the dynamics a function of
state, command and per-vehicle parameters, the parameters set per episode).

The vehicle is the one of :mod:`flightsim.constants` (the rigid body :mod:`flightsim.rigid_body`
predicts from): mass, inertia, rotor positions, the thrust law per motor (fits and scales of
:class:`flightsim.model.ModelOptions`), the reaction torques, the first-order motor lag, the
linear drag, the external (wind) force, gravity from :mod:`flightsim.aircraft`'s planet, and a
floor: the aircraft's eight contact points as the same spring-dampers (normal force only).

It integrates as JSBSim does, so one control step agrees to rounding (tests/test_twin.py):
each physics substep (``PHYSICS_DT_S``) first integrates with the derivatives computed at the
end of the previous substep (JSBSim's FGPropagate runs before the forces: a command set now acts
from the second substep), the attitude quaternion and the body rates by forward Euler (the
quaternion renormalised), the position by Adams-Bashforth 3 on the velocity, the velocity by
Adams-Bashforth 2 on the acceleration; then it computes the new derivatives.  A reset starts
the histories from the start state's derivatives (``run_ic``).

Not matched (said where it matters): the contacts' friction (JSBSim's friction solver) -- a
vehicle sliding or resting on the floor differs; the planet's curvature (below 1e-7 m over a
step at these distances); ``stopped`` motors.

Each quantity is a ``(3, N)`` or ``(4, N)`` view (component first) of one ``(N, 64)`` block, a
row per vehicle; the accessors hand out ``(N, k)`` views.  The physics runs in compiled kernels
(numba), one vehicle at a time: numpy over the batch pays ~1 us per operation whatever N is, and
a substep is ~100 of them.  NED world, FRD body, Hamilton quaternions scalar first.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from flightsim import constants as C
from flightsim.aircraft import CONTACT_DAMPING_LBF_PER_FPS, CONTACT_SPRING_LBF_PER_FT, PLANET_RADIUS_M
from flightsim.model import ModelOptions

_RX = C.MOTOR_POSITIONS_FRD_M[:, 0].copy()
_RY = C.MOTOR_POSITIONS_FRD_M[:, 1].copy()
_LBF_TO_N = 1.0 / C.N_TO_LBF
SPRING_N_PER_M = CONTACT_SPRING_LBF_PER_FT * _LBF_TO_N * C.M_TO_FT
DAMPING_N_PER_MPS = CONTACT_DAMPING_LBF_PER_FPS * _LBF_TO_N * C.M_TO_FT
_GUARD = (C.ARM_LENGTH_M + C.ROTOR_GUARD_MARGIN_M) / C.ARM_LENGTH_M
_S = C.LEG_OFFSET_M
CONTACTS_FRD_M = np.array(
    [[x, y, C.LANDING_LEG_DROP_M] for x, y in ((_S, _S), (_S, -_S), (-_S, -_S), (-_S, _S))]
    + [[x * _GUARD, y * _GUARD, 0.0] for x, y, _ in C.MOTOR_POSITIONS_FRD_M]).T.copy()
"""(3, 8) FRD positions of the aircraft's contact points (legs, then rotor guards), as aircraft.py places them."""
_NEAR_GROUND_M = float(np.abs(CONTACTS_FRD_M).max() * np.sqrt(3.0))
"""A vehicle whose CG is higher than this cannot touch the floor."""


_ROW_WIDTH = 64
"""Values per vehicle in :attr:`Twin._block` (60 used: state, histories, parameters)."""


class Twin:
    """N AR.Drones.  :meth:`reset` puts chosen vehicles in a state with their model options;
    :meth:`step` holds one PWM command per vehicle for one control period."""

    def __init__(self, n: int, physics_dt_s: float = C.PHYSICS_DT_S, control_dt_s: float = C.CONTROL_DT_S):
        substeps = control_dt_s / physics_dt_s
        if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
            raise ValueError("control_dt_s must be a whole multiple of physics_dt_s")
        self.n = int(n)
        self.dt = float(physics_dt_s)
        self.substeps = int(round(substeps))
        self.control_dt_s = control_dt_s
        self._block = np.zeros((self.n, _ROW_WIDTH))
        """Every vehicle's state, histories and parameters in one row of its own (512 bytes): the
        kernels read one vehicle at a time, and separate (k, N) arrays at a page-multiple stride
        put all of a vehicle's values in the same L1 cache set (measured 3x slower at N = 4096)."""
        used = [0]

        def f(k: int) -> np.ndarray:  # a (k, N) view of the block's next k columns
            first = used[0]
            used[0] += k
            return self._block[:, first:first + k].T

        self.pos, self.vel, self.quat, self.rates = f(3), f(3), f(4), f(3)
        self.quat[0] = 1.0
        self.pos[2] = -1.0
        self._v1, self._v2, self._acc, self._acc1, self._wdot = f(3), f(3), f(3), f(3), f(3)
        self.pwm = f(4)
        """Effective PWM of each motor (the command, or its lagged value)."""
        self._ta, self._tb, self._tc, self._yaw = f(4), f(4), f(4), f(4)
        self._mass, self._inertia, self._alpha, self._drag = f(1)[0], f(3), f(1)[0], f(1)[0]
        self._gyro = f(3)
        self.external_force = f(3)
        """NED newtons per vehicle (wind, gusts); :meth:`set_external_force` changes it."""
        self.set_options(np.arange(self.n), None)

    # -- parameters ----------------------------------------------------------------
    def set_options(self, index, options: Sequence[ModelOptions | dict | None] | ModelOptions | None) -> None:
        """Model options of the vehicles ``index`` (one each, or one for all; None = nominal)."""
        index = np.atleast_1d(np.asarray(index, dtype=np.intp))
        if options is None or isinstance(options, ModelOptions | dict):
            options = [options] * len(index)
        if len(options) != len(index):
            raise ValueError(f"{len(options)} model options for {len(index)} vehicles")
        opts = [o if isinstance(o, ModelOptions) else ModelOptions.from_dict(o) for o in options]
        fits = np.array([o.thrust_fits or (C.THRUST_COEFFS,) * 4 for o in opts]).reshape(len(opts), 4, 3)
        scale = np.array([o.thrust_scale for o in opts])
        self._ta[:, index] = (fits[:, :, 0] * scale).T
        self._tb[:, index] = (fits[:, :, 1] * scale).T
        self._tc[:, index] = (fits[:, :, 2] * scale).T
        self._yaw[:, index] = (C.MOTOR_YAW_SIGN * C.REACTION_TORQUE_NM_PER_PWM * scale).T
        self._mass[index] = [C.MASS_KG * o.mass_scale for o in opts]
        self._inertia[:, index] = (np.array(C.INERTIA_KGM2) * np.array([o.inertia_scale for o in opts])).T
        tau = np.array([o.motor_time_constant_s for o in opts])
        self._alpha[index] = np.where(tau > 0, np.exp(-self.dt / np.where(tau > 0, tau, 1.0)), 0.0)
        self._drag[index] = [o.linear_drag_n_per_mps for o in opts]
        self.external_force[:, index] = np.array([o.external_force_ned_n for o in opts]).T
        jx, jy, jz = self._inertia
        self._gyro[:] = np.stack(((jz - jy) / jx, (jx - jz) / jy, (jy - jx) / jz))
        """Euler's equations' coupling: (omega x J omega) / J = gyro * (qr, pr, pq)."""

    def set_external_force(self, force_ned_n, index=None) -> None:
        """The external force (N, 3) of all vehicles, or (len(index), 3) of those ``index``."""
        f = np.asarray(force_ned_n, dtype=np.float64)
        if index is None:
            self.external_force[:] = f.T
        else:
            self.external_force[:, index] = f.T

    # -- reset / step --------------------------------------------------------------
    def reset(self, index, position, velocity, quaternion, rates, motor_pwm, options=None) -> None:
        """Put the vehicles ``index`` in the given states ((k, 3), (k, 3), (k, 4) wxyz, (k, 3),
        (k, 4)) with their model options (see :meth:`set_options`)."""
        index = np.atleast_1d(np.asarray(index, dtype=np.intp))
        q = np.asarray(quaternion, dtype=np.float64).reshape(len(index), 4)
        self.set_options(index, options)
        self.pos[:, index] = np.asarray(position, dtype=np.float64).reshape(len(index), 3).T
        self.vel[:, index] = np.asarray(velocity, dtype=np.float64).reshape(len(index), 3).T
        self.quat[:, index] = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
        self.rates[:, index] = np.asarray(rates, dtype=np.float64).reshape(len(index), 3).T
        self.pwm[:, index] = np.clip(np.asarray(motor_pwm, dtype=np.float64).reshape(len(index), 4).T,
                                     C.PWM_MIN, C.PWM_MAX)
        _start_histories(index, self.dt, *self._arrays())

    def reset_states(self, index, states, options=None) -> None:
        """:meth:`reset` from :class:`flightsim.model.VehicleState` objects."""
        self.reset(index, [s.position_ned_m for s in states], [s.velocity_ned_mps for s in states],
                   [s.quaternion_wxyz for s in states], [s.body_rates_radps for s in states],
                   [s.motor_pwm for s in states], options)

    def step(self, pwm) -> None:
        """Advance every vehicle one control period holding its PWM command ((N, 4), clipped to
        [0, 100]; motor order of :mod:`flightsim.constants`)."""
        cmd = np.clip(np.asarray(pwm, dtype=np.float64).T, C.PWM_MIN, C.PWM_MAX)
        _step(np.ascontiguousarray(cmd), self.substeps, self.dt, *self._arrays())

    def _arrays(self) -> tuple:
        """The state, history and parameter arrays, in the kernels' argument order."""
        return (self.pos, self.vel, self.quat, self.rates, self._v1, self._v2, self._acc, self._acc1, self._wdot,
                self.pwm, self._ta, self._tb, self._tc, self._yaw, self._mass, self._inertia, self._gyro,
                self._alpha, self._drag, self.external_force)

    # -- state ---------------------------------------------------------------------
    def attitude(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 9) row-major body->world matrices, (N, 3) roll, pitch, yaw (ZYX, as JSBSim reports
        them) and (N,) ground clearance (:meth:`ground_clearance_m`), in one pass."""
        rot, euler, clearance = np.empty((self.n, 9)), np.empty((self.n, 3)), np.empty(self.n)
        _attitudes(self.quat, self.pos, rot, euler, clearance)
        return rot, euler, clearance

    def rotation(self) -> np.ndarray:
        """(N, 9) row-major body->world matrices."""
        return self.attitude()[0]

    def euler(self) -> np.ndarray:
        """(N, 3) roll, pitch, yaw (ZYX), as JSBSim reports them."""
        return self.attitude()[1]

    def ground_clearance_m(self) -> np.ndarray:
        """(N,) height of the lowest contact point above the floor; <= 0 touches (the
        geometry of :meth:`flightsim.model.ArDroneModel.ground_clearance_m`)."""
        return self.attitude()[2]

    def on_ground(self) -> np.ndarray:
        return self.ground_clearance_m() <= 0.0


# -- the kernels: scalar code over one vehicle, compiled; the batch is a loop in machine code -----

_CONTACTS = np.ascontiguousarray(CONTACTS_FRD_M)


@njit(cache=True, inline="always", error_model="numpy")
def _derivatives(i, dt, pos, vel, quat, rates, acc, wdot, pwm, ta, tb, tc, yaw, mass, inertia, gyro, drag, force):
    """Vehicle i's world acceleration and body angular acceleration in its current state, written
    into ``acc[:, i]`` and ``wdot[:, i]``: the rotors at its PWM (thrust law, reaction torques),
    the external force, linear drag, gravity with the planet's radius, the floor's contacts."""
    w, x, y, z = quat[0, i], quat[1, i], quat[2, i], quat[3, i]
    thrust = 0.0
    mx = my = mz = 0.0
    for k in range(4):
        u = pwm[k, i]
        t = (ta[k, i] * u + tb[k, i]) * u + tc[k, i]
        thrust += t
        mx -= _RY[k] * t
        my += _RX[k] * t
        mz += yaw[k, i] * u
    m = mass[i]
    f = thrust / m
    kd = drag[i] / m
    ax = force[0, i] / m - kd * vel[0, i] - f * 2.0 * (x * z + w * y)
    ay = force[1, i] / m - kd * vel[1, i] - f * 2.0 * (y * z - w * x)
    az = force[2, i] / m - kd * vel[2, i] - f * (1.0 - 2.0 * (x * x + y * y))
    radius = PLANET_RADIUS_M / (PLANET_RADIUS_M - pos[2, i])
    az += C.GRAVITY_MPS2 * radius * radius
    p, q, r = rates[0, i], rates[1, i], rates[2, i]
    jx, jy, jz = inertia[0, i], inertia[1, i], inertia[2, i]
    wx = mx / jx - gyro[0, i] * q * r
    wy = my / jy - gyro[1, i] * p * r
    wz = mz / jz - gyro[2, i] * p * q
    if pos[2, i] > -_NEAR_GROUND_M:  # the floor: each contact point below z = 0 a vertical spring-damper
        dx, dy, dz = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)  # world down, body axes
        push_sum = cx_sum = cy_sum = cz_sum = 0.0
        for c in range(_CONTACTS.shape[1]):
            bx, by, bz = _CONTACTS[0, c], _CONTACTS[1, c], _CONTACTS[2, c]
            depth = pos[2, i] + dx * bx + dy * by + dz * bz
            if depth <= 0.0:
                continue
            sx, sy, sz = q * bz - r * by, r * bx - p * bz, p * by - q * bx  # rates x point (body)
            speed = vel[2, i] + dx * sx + dy * sy + dz * sz
            limit = depth / dt  # JSBSim's STRUCTURE contact limits the compression speed
            speed = min(max(speed, -limit), limit)
            push = max(SPRING_N_PER_M * depth + DAMPING_N_PER_MPS * speed, 0.0)
            push_sum += push
            # moment of (0, 0, -push) world at the point, body axes: -push * (b x down)
            cx_sum -= push * (by * dz - bz * dy)
            cy_sum -= push * (bz * dx - bx * dz)
            cz_sum -= push * (bx * dy - by * dx)
        az -= push_sum / m
        wx += cx_sum / jx
        wy += cy_sum / jy
        wz += cz_sum / jz
    acc[0, i], acc[1, i], acc[2, i] = ax, ay, az
    wdot[0, i], wdot[1, i], wdot[2, i] = wx, wy, wz


@njit(cache=True, error_model="numpy")
def _step(cmd, substeps, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass, inertia,
          gyro, alpha, drag, force):
    """One control period of every vehicle: ``substeps`` JSBSim substeps each (see the module
    docstring), the motors lagging toward ``cmd`` ((4, N)) where ``alpha`` > 0."""
    h = dt
    for i in range(pos.shape[1]):
        for _ in range(substeps):
            a = alpha[i]
            for k in range(4):
                pwm[k, i] = cmd[k, i] + (pwm[k, i] - cmd[k, i]) * a
            # integrate with the derivatives of the previous substep (JSBSim's FGPropagate first)
            w, x, y, z = quat[0, i], quat[1, i], quat[2, i], quat[3, i]
            p, q, r = 0.5 * h * rates[0, i], 0.5 * h * rates[1, i], 0.5 * h * rates[2, i]
            qw = w - (x * p + y * q + z * r)
            qx = x + (w * p + y * r - z * q)
            qy = y + (w * q + z * p - x * r)
            qz = z + (w * r + x * q - y * p)
            norm = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            quat[0, i], quat[1, i], quat[2, i], quat[3, i] = qw / norm, qx / norm, qy / norm, qz / norm
            for k in range(3):
                rates[k, i] += h * wdot[k, i]
                v = vel[k, i]
                pos[k, i] += (23.0 * h / 12.0) * v - (16.0 * h / 12.0) * v1[k, i] + (5.0 * h / 12.0) * v2[k, i]
                v2[k, i] = v1[k, i]
                v1[k, i] = v
                vel[k, i] = v + (1.5 * h) * acc[k, i] - (0.5 * h) * acc1[k, i]
                acc1[k, i] = acc[k, i]
            _derivatives(i, dt, pos, vel, quat, rates, acc, wdot, pwm, ta, tb, tc, yaw, mass, inertia, gyro, drag,
                         force)


@njit(cache=True, error_model="numpy")
def _start_histories(index, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass, inertia,
                     gyro, alpha, drag, force):
    """JSBSim's ``run_ic``: the integrators' histories of the vehicles ``index`` start from the
    derivatives of their new state."""
    for i in index:
        _derivatives(i, dt, pos, vel, quat, rates, acc, wdot, pwm, ta, tb, tc, yaw, mass, inertia, gyro, drag, force)
        for k in range(3):
            acc1[k, i] = acc[k, i]
            v1[k, i] = v2[k, i] = vel[k, i]


@njit(cache=True, error_model="numpy")
def _attitudes(quat, pos, rot, euler, clearance):
    """Each vehicle's rotation rows, Euler angles and ground clearance (Twin.attitude)."""
    for i in range(quat.shape[1]):
        w, x, y, z = quat[0, i], quat[1, i], quat[2, i], quat[3, i]
        rot[i, 0], rot[i, 1], rot[i, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        rot[i, 3], rot[i, 4], rot[i, 5] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        rot[i, 6], rot[i, 7], rot[i, 8] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        euler[i, 0] = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        euler[i, 1] = np.arcsin(min(max(2 * (w * y - z * x), -1.0), 1.0))
        euler[i, 2] = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        lowest = -np.inf
        for c in range(_CONTACTS.shape[1]):
            down = rot[i, 6] * _CONTACTS[0, c] + rot[i, 7] * _CONTACTS[1, c] + rot[i, 8] * _CONTACTS[2, c]
            lowest = max(lowest, down)
        clearance[i] = -(pos[2, i] + lowest)
