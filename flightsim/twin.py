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

Arrays are stored component-major, ``(3, N)`` and ``(4, N)`` (each component contiguous); the
accessors hand out ``(N, k)`` views.  NED world, FRD body, Hamilton quaternions scalar first.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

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
        f = lambda k: np.zeros((k, self.n))  # noqa: E731
        self.pos, self.vel, self.quat, self.rates = f(3), f(3), f(4), f(3)
        self.quat[0] = 1.0
        self.pos[2] = -1.0
        self._v1, self._v2, self._acc, self._acc1, self._wdot = f(3), f(3), f(3), f(3), f(3)
        self.pwm = f(4)
        """Effective PWM of each motor (the command, or its lagged value)."""
        self._ta, self._tb, self._tc, self._yaw = f(4), f(4), f(4), f(4)
        self._mass, self._inertia, self._alpha, self._drag = f(1)[0], f(3), f(1)[0], f(1)[0]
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
        self._gyro = np.stack(((jz - jy) / jx, (jx - jz) / jy, (jy - jx) / jz))
        """Euler's equations' coupling: (omega x J omega) / J = gyro * (qr, pr, pq)."""
        self._lagged = bool(np.any(self._alpha > 0))
        self._dragged = bool(np.any(self._drag > 0))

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
        ext = self.external_force[:, index] / self._mass[index]
        acc, wdot = self._derivatives(index, self._rotors(index), ext)
        self._acc[:, index] = self._acc1[:, index] = acc
        self._wdot[:, index] = wdot
        self._v1[:, index] = self._v2[:, index] = self.vel[:, index]

    def reset_states(self, index, states, options=None) -> None:
        """:meth:`reset` from :class:`flightsim.model.VehicleState` objects."""
        self.reset(index, [s.position_ned_m for s in states], [s.velocity_ned_mps for s in states],
                   [s.quaternion_wxyz for s in states], [s.body_rates_radps for s in states],
                   [s.motor_pwm for s in states], options)

    def step(self, pwm) -> None:
        """Advance every vehicle one control period holding its PWM command ((N, 4), clipped to
        [0, 100]; motor order of :mod:`flightsim.constants`)."""
        cmd = np.clip(np.asarray(pwm, dtype=np.float64).T, C.PWM_MIN, C.PWM_MAX)
        everyone = slice(None)
        if not self._lagged:
            self.pwm[:] = cmd
            rotors = self._rotors(everyone)
        ext = self.external_force / self._mass
        for _ in range(self.substeps):
            if self._lagged:
                self.pwm[:] = cmd + (self.pwm - cmd) * self._alpha
                rotors = self._rotors(everyone)
            self._integrate()
            acc, self._wdot = self._derivatives(everyone, rotors, ext)
            self._acc1, self._acc = self._acc, acc

    def _integrate(self) -> None:
        """One JSBSim substep of integration with the derivatives of the previous one."""
        h = self.dt
        w, x, y, z = self.quat
        p, q, r = 0.5 * h * self.rates
        qn = np.empty_like(self.quat)
        qn[0] = w - (x * p + y * q + z * r)
        qn[1] = x + (w * p + y * r - z * q)
        qn[2] = y + (w * q + z * p - x * r)
        qn[3] = z + (w * r + x * q - y * p)
        qn /= np.sqrt(np.einsum("ij,ij->j", qn, qn))
        self.quat = qn
        self.rates += h * self._wdot
        v = self.vel
        self.pos += (23.0 * h / 12.0) * v - (16.0 * h / 12.0) * self._v1 + (5.0 * h / 12.0) * self._v2
        self._v2, self._v1 = self._v1, v
        self.vel = v + (1.5 * h) * self._acc - (0.5 * h) * self._acc1

    def _rotors(self, sel):
        """Specific thrust (k,) and rotor moment over inertia (3, k) of the vehicles ``sel`` at their PWM."""
        pwm = self.pwm[:, sel]
        thrust = (self._ta[:, sel] * pwm + self._tb[:, sel]) * pwm + self._tc[:, sel]
        moment = np.empty((3, thrust.shape[1]))
        moment[0] = -_RY @ thrust
        moment[1] = _RX @ thrust
        moment[2] = np.einsum("ij,ij->j", self._yaw[:, sel], pwm)
        return thrust.sum(axis=0) / self._mass[sel], moment / self._inertia[:, sel]

    def _derivatives(self, sel, rotors, ext):
        """World acceleration (3, k) and body angular acceleration (3, k) of the vehicles ``sel``
        in their current state, from their rotors (:meth:`_rotors`) and external force over mass."""
        pos, vel, rates = self.pos[:, sel], self.vel[:, sel], self.rates[:, sel]
        w, x, y, z = self.quat[:, sel]
        f, mj = rotors
        acc = ext - (self._drag[sel] / self._mass[sel]) * vel if self._dragged else ext.copy()
        acc[0] -= f * 2.0 * (x * z + w * y)
        acc[1] -= f * 2.0 * (y * z - w * x)
        acc[2] -= f * (1.0 - 2.0 * (x * x + y * y))
        radius = PLANET_RADIUS_M / (PLANET_RADIUS_M - pos[2])
        acc[2] += C.GRAVITY_MPS2 * radius * radius
        p, q, r = rates
        kx, ky, kz = self._gyro[:, sel]
        wdot = np.empty_like(mj)
        wdot[0] = mj[0] - kx * q * r
        wdot[1] = mj[1] - ky * p * r
        wdot[2] = mj[2] - kz * p * q
        near = pos[2] > -_NEAR_GROUND_M
        if near.any():
            k = np.nonzero(near)[0]
            f_c, m_c = _contact(pos[:, k], vel[:, k], self.quat[:, sel][:, k], rates[:, k], self.dt)
            acc[:, k] += f_c / self._mass[sel][k]
            wdot[:, k] += m_c / self._inertia[:, sel][:, k]
        return acc, wdot

    # -- state ---------------------------------------------------------------------
    def rotation(self) -> np.ndarray:
        """(N, 9) row-major body->world matrices."""
        return rotation_rows(self.quat).T

    def euler(self) -> np.ndarray:
        """(N, 3) roll, pitch, yaw (ZYX), as JSBSim reports them."""
        w, x, y, z = self.quat
        return np.stack((np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                         np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0)),
                         np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))), axis=1)

    def ground_clearance_m(self) -> np.ndarray:
        """(N,) height of the lowest contact point above the floor; <= 0 touches (the
        geometry of :meth:`flightsim.model.ArDroneModel.ground_clearance_m`)."""
        w, x, y, z = self.quat
        return -(self.pos[2] + np.max(rotation_row_z(w, x, y, z).T @ CONTACTS_FRD_M, axis=1))

    def on_ground(self) -> np.ndarray:
        return self.ground_clearance_m() <= 0.0


def rotation_rows(quat: np.ndarray) -> np.ndarray:
    """(9, k) row-major body->world matrices of (4, k) quaternions."""
    w, x, y, z = quat
    return np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def rotation_row_z(w, x, y, z) -> np.ndarray:
    """(3, k): the world-down row of the body->world matrix."""
    return np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _contact(pos, vel, quat, rates, dt):
    """The floor's force (NED, (3, k)) and moment (FRD, (3, k)) on k vehicles: each contact point
    below z = 0 a spring-damper along the vertical (JSBSim's STRUCTURE contact, its compression
    speed limited to compression / dt), no friction."""
    rot = rotation_rows(quat).T.reshape(-1, 3, 3)
    arm = rot @ CONTACTS_FRD_M  # (k, 3, 8) world offsets of the contact points
    depth = pos[2][:, None] + arm[:, 2, :]  # below the floor when > 0
    spin = np.cross(rates.T[:, None, :], CONTACTS_FRD_M.T[None, :, :])  # (k, 8, 3) body
    speed = vel[2][:, None] + np.einsum("kj,kpj->kp", rot[:, 2, :], spin)  # down speed of each point
    touching = depth > 0.0
    limit = np.where(touching, depth / dt, 0.0)
    speed = np.clip(speed, -limit, limit)
    push = np.where(touching, np.maximum(SPRING_N_PER_M * depth + DAMPING_N_PER_MPS * speed, 0.0), 0.0)
    force = np.zeros_like(pos)
    force[2] = -push.sum(axis=1)
    down_body = rot[:, 2, :]  # the world's down in body axes (row 3 of body->world)
    # moment of (0, 0, -push) at each contact, in body axes: r x (R^T (0, 0, -push))
    moment = -np.einsum("kp,kpj->jk", push, np.cross(CONTACTS_FRD_M.T[None, :, :], down_body[:, None, :]))
    return force, moment
