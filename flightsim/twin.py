"""A vectorised training twin of the JSBSim AR.Drone (:mod:`flightsim.model`): N vehicles as
numpy arrays, no Python loop over vehicles (RLtools/L2F's shape: the dynamics a function of
state, command and per-vehicle parameters, the parameters set per episode).

The vehicle is the one of :mod:`flightsim.constants` (the rigid body :mod:`flightsim.rigid_body`
predicts from): mass, inertia, rotor positions, the thrust law per motor (fits and scales of
:class:`flightsim.model.ModelOptions`), the reaction torques, the first-order motor lag, the
linear drag, the external (wind) force, gravity from :mod:`flightsim.aircraft`'s planet, and a
floor: the aircraft's eight contact points as the same spring-dampers, with JSBSim's friction
(its solver for the multipliers that stop the contact points sliding, static or dynamic, warm-
started from their last values: ``_floor``).

It integrates as JSBSim does, so one control step agrees to rounding (tests/test_twin.py):
each physics substep (``PHYSICS_DT_S``) first integrates with the derivatives computed at the
end of the previous substep (JSBSim's FGPropagate runs before the forces: a command set now acts
from the second substep), the attitude quaternion and the body rates by forward Euler (the
quaternion renormalised), the position by Adams-Bashforth 3 on the velocity, the velocity by
Adams-Bashforth 2 on the acceleration; then it computes the new derivatives.  A reset starts
the histories from the start state's derivatives (``run_ic``: two runs at dt = 0).  On the
floor a step agrees to ~1e-6 (tests/test_twin_floor.py): resting, sliding and take-off stay at the
air's parity, crashes that bounce and tumble for a second reach 1e-4 m/s and 1e-3 rad/s.

Not matched (said where it matters): where the twin's rounding (1e-7) puts a contact across one of
JSBSim's thresholds in the friction solver (its stop at a sweep's change below 1e-5 lbf; static
below 1e-3 ft/s of sliding) or moves the stopping point of four legs' redundant static friction,
the friction differs by about the solver's tolerance (measured: up to 8e-6 rad/s and 3e-6 m/s in
a step, p99 1.4e-6 rad/s); the planet's curvature (below 1e-7 m over a step at these distances,
the floor flat); ``stopped`` motors.

Each quantity is a ``(3, N)`` or ``(4, N)`` view (component first) of one ``(N, 64)`` block, a
row per vehicle; the accessors hand out ``(N, k)`` views.  The physics runs in compiled kernels
(numba), one vehicle at a time: numpy over the batch pays ~1 us per operation whatever N is, and
a substep is ~100 of them.  From ``THREADS_MIN_N`` vehicles up the batch is cut into one slice
per core (``Twin(n, threads=...)``); each vehicle's figures are the same bit for bit.
NED world, FRD body, Hamilton quaternions scalar first.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numba
import numpy as np
from numba import njit, prange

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
    [[-x, y, C.LANDING_LEG_DROP_M] for x, y in ((_S, _S), (_S, -_S), (-_S, -_S), (-_S, _S))]
    + [[x * _GUARD, y * _GUARD, 0.0] for x, y, _ in C.MOTOR_POSITIONS_FRD_M]).T.copy()
"""(3, 8) FRD positions of the aircraft's contact points (legs, then rotor guards), as aircraft.py
places them and in its order (its structural x is aft): the friction solver's order is theirs."""
MU_STATIC, MU_DYNAMIC = 0.8, 0.5
"""aircraft.py's contacts' static and dynamic friction coefficients."""
_SLIP_MPS = 1e-3 * C.FT_TO_M
"""JSBSim's STRUCTURE contact slides (dynamic friction) above 1e-3 ft/s."""
_PGS_ITERATIONS, _PGS_TOLERANCE_N = 50, 1e-5 * _LBF_TO_N
"""JSBSim's friction solver stops after 50 sweeps or when a sweep changes the multipliers by < 1e-5 lbf."""
_CONTACTS = np.ascontiguousarray(CONTACTS_FRD_M)
_NEAR_GROUND_M = float(np.abs(CONTACTS_FRD_M).max() * np.sqrt(3.0))
"""A vehicle whose CG is higher than this cannot touch the floor."""


_ROW_WIDTH = 64
"""Values per vehicle in :attr:`Twin._block` (60 used: state, histories, parameters)."""

# numba's own thread pool unless told otherwise: its OpenMP layer shares torch's runtime, and
# setting the twin's threads set torch's too (a one-thread training ran on two, off its figures).
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

THREADS_MIN_N = 512
"""Batches at least this large step on every core (:func:`_step_threads`); smaller ones in one
thread, where waking the others costs more than it gives.  Measured on the 2-core host (vehicle
steps/s, two threads against one): N = 16 0.42x, 128 1.02x, 256 1.26x, 512 1.53x, 1024 2.3x,
4096 7.2x (the one-thread kernel's arrays may alias; see _step_threads)."""


class Twin:
    """N AR.Drones.  :meth:`reset` puts chosen vehicles in a state with their model options;
    :meth:`step` holds one PWM command per vehicle for one control period."""

    def __init__(self, n: int, physics_dt_s: float = C.PHYSICS_DT_S, control_dt_s: float = C.CONTROL_DT_S,
                 threads: int | None = None):
        """``threads``: how many cores :meth:`step` uses (None: all numba has from
        ``THREADS_MIN_N`` vehicles up, else one); the figures are the same whatever it is.  More
        than one: step from one Python thread at a time (numba's workqueue pool allows no two
        parallel launches at once)."""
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
        self._friction = np.zeros((self.n, 3 * _CONTACTS.shape[1]))
        """Each contact's last friction multipliers (static along the floor frame's two axes,
        dynamic), N: JSBSim warm-starts its solver from them.  Apart from the block: only
        vehicles on the floor touch them."""
        if threads is None:
            threads = numba.config.NUMBA_NUM_THREADS if self.n >= THREADS_MIN_N else 1
        if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
            raise ValueError(f"threads must be in [1, {numba.config.NUMBA_NUM_THREADS}], got {threads}")
        self.threads = int(threads)
        self._works = np.zeros((self.threads, 2 * _CONTACTS.shape[1], 16 + 2 * _CONTACTS.shape[1]))
        """The friction solver's scratch, one per thread (a thread steps one vehicle at a time)."""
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

    def copy_from(self, other: Twin, repeats: int = 1) -> None:
        """Make this twin's vehicles copies of ``other``'s, each ``repeats`` times in a row
        (vehicle i of ``other`` becomes ``i * repeats`` to ``(i + 1) * repeats - 1``): state,
        integrator histories, model parameters, external force and the floor's friction
        memory, so each copy steps on exactly as the original would (a planner's rollouts).
        Needs ``self.n == other.n * repeats`` and the same integration steps."""
        if self.n != other.n * repeats:
            raise ValueError(f"{self.n} vehicles cannot hold {repeats} copies of {other.n}")
        if (self.dt, self.substeps) != (other.dt, other.substeps):
            raise ValueError("the two twins integrate with different steps")
        np.copyto(self._block, np.repeat(other._block, repeats, axis=0))
        np.copyto(self._friction, np.repeat(other._friction, repeats, axis=0))

    def step(self, pwm) -> None:
        """Advance every vehicle one control period holding its PWM command ((N, 4), clipped to
        [0, 100]; motor order of :mod:`flightsim.constants`)."""
        cmd = np.ascontiguousarray(np.clip(np.asarray(pwm, dtype=np.float64).T, C.PWM_MIN, C.PWM_MAX))
        if self.threads == 1:
            _step(cmd, self.substeps, self.dt, *self._arrays())
            return
        caller = numba.get_num_threads()
        numba.set_num_threads(self.threads)
        try:
            _step_threads(cmd, self.substeps, self.dt, *self._arrays()[:-1], self._works)
        finally:
            numba.set_num_threads(caller)

    def _arrays(self) -> tuple:
        """The state, history and parameter arrays, in the kernels' argument order."""
        return (self.pos, self.vel, self.quat, self.rates, self._v1, self._v2, self._acc, self._acc1, self._wdot,
                self.pwm, self._ta, self._tb, self._tc, self._yaw, self._mass, self._inertia, self._gyro,
                self._alpha, self._drag, self.external_force, self._friction, self._works[0])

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

@njit(cache=True, inline="always", error_model="numpy")
def _derivatives(i, dt, pos, vel, quat, rates, acc, wdot, pwm, ta, tb, tc, yaw, mass, inertia, gyro, drag, force,
                 lam, work):
    """Vehicle i's world acceleration and body angular acceleration in its current state, written
    into ``acc[:, i]`` and ``wdot[:, i]``: the rotors at its PWM (thrust law, reaction torques),
    the external force, linear drag, gravity with the planet's radius, the floor (:func:`_floor`;
    ``dt`` is JSBSim's step, 0 at ``run_ic``)."""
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
    if pos[2, i] > -_NEAR_GROUND_M:
        ax, ay, az, wx, wy, wz = _floor(dt, ax, ay, az, wx, wy, wz, pos[2, i], vel[0, i], vel[1, i], vel[2, i],
                                        w, x, y, z, p, q, r, m, jx, jy, jz, lam[i], work)
    acc[0, i], acc[1, i], acc[2, i] = ax, ay, az
    wdot[0, i], wdot[1, i], wdot[2, i] = wx, wy, wz


@njit(cache=True, error_model="numpy")
def _floor(dt, ax, ay, az, wx, wy, wz, height, vx, vy, vz, w, x, y, z, p, q, r, m, jx, jy, jz, lam, work):
    """The accelerations ``(ax, ay, az)`` (world) and ``(wx, wy, wz)`` (body) of one vehicle (CG
    height, world velocity, attitude, body rates, mass, inertia) plus the floor's, as JSBSim's
    STRUCTURE contacts give them.  Normal: each contact point below z = 0 a spring-damper along the
    floor's normal (FGLGear::ComputeVerticalStrutForce), its compression speed limited to what one
    step can give, 0 at ``run_ic`` (``dt`` = 0).  Friction (FGLGear::ComputeJacobian,
    FGAccelerations::CalculateFrictionForces), at the point on the floor under each contact: one
    sliding faster than 1e-3 ft/s gets a multiplier along its sliding direction in
    [-mu_dynamic N, 0], one at rest two along the floor frame's axes (the body x axis projected on
    the floor, normal x body x) in [-mu_static N, mu_static N]; projected Gauss-Seidel, warm-started
    from ``lam`` (the vehicle's last values: JSBSim keeps them), solves for the forces that stop the
    points' floor velocities within the step (their accelerations only, at ``run_ic``).  In
    aircraft.py's contact order, so the sweeps' order and stopping point are JSBSim's."""
    r00, r01, r02 = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)
    r10, r11, r12 = 2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)
    dx, dy, dz = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)  # world down, body axes
    ub = r00 * vx + r10 * vy + dx * vz  # body velocity
    vb = r01 * vx + r11 * vy + dy * vz
    wb = r02 * vx + r12 * vy + dz * vz
    # the floor frame (FGLGear::ComputeGroundFrame, no steering): roll, side, normal (up = -down)
    ex, ey, ez = 1.0 - dx * dx, -dx * dy, -dx * dz
    norm = np.sqrt(ex * ex + ey * ey + ez * ez)
    if norm != 0.0:
        ex, ey, ez = ex * (1.0 / norm), ey * (1.0 / norm), ez * (1.0 / norm)
    sx, sy, sz = 0.0, -dz, dy
    norm = np.sqrt(sy * sy + sz * sz)
    if norm != 0.0:
        sy, sz = sy * (1.0 / norm), sz * (1.0 / norm)
    n = 0
    push_sum = cx_sum = cy_sum = cz_sum = 0.0
    for c in range(_CONTACTS.shape[1]):
        bx, by, bz = _CONTACTS[0, c], _CONTACTS[1, c], _CONTACTS[2, c]
        depth = height + dx * bx + dy * by + dz * bz
        if depth <= 0.0:
            lam[3 * c] = lam[3 * c + 1] = lam[3 * c + 2] = 0.0
            continue
        # the point on the floor under it: its velocity and the friction's lever arm
        cx, cy, cz = bx - depth * dx, by - depth * dy, bz - depth * dz
        pu, pv, pw = ub + q * cz - r * cy, vb + r * cx - p * cz, wb + p * cy - q * cx
        speed = 0.0
        if dt > 0.0:
            speed = min(max(dx * pu + dy * pv + dz * pw, -depth / dt), depth / dt)
        push = max(SPRING_N_PER_M * depth + DAMPING_N_PER_MPS * speed, 0.0)
        push_sum += push
        # moment of (0, 0, -push) world at the point, body axes: -push * (b x down)
        cx_sum -= push * (by * dz - bz * dy)
        cy_sum -= push * (bz * dx - bx * dz)
        cz_sum -= push * (bx * dy - by * dx)
        vr = ex * pu + ey * pv + ez * pw
        vs = sy * pv + sz * pw
        slip = np.sqrt(vr * vr + vs * vs)
        if slip > _SLIP_MPS:  # dynamic friction along the sliding direction
            vr, vs = vr * (1.0 / slip), vs * (1.0 / slip)
            n = _entry(work, n, 3 * c + 2, ex * vr, ey * vr + sy * vs, ez * vr + sz * vs, cx, cy, cz,
                       -MU_DYNAMIC * push, 0.0, lam[3 * c + 2])
        else:
            n = _entry(work, n, 3 * c, ex, ey, ez, cx, cy, cz, -MU_STATIC * push, MU_STATIC * push, lam[3 * c])
            n = _entry(work, n, 3 * c + 1, sx, sy, sz, cx, cy, cz, -MU_STATIC * push, MU_STATIC * push,
                       lam[3 * c + 1])
    az -= push_sum / m
    wx += cx_sum / jx
    wy += cy_sum / jy
    wz += cz_sum / jz
    if n == 0:
        return ax, ay, az, wx, wy, wz
    # the accelerations without friction in body axes (FGAccelerations' vUVWdot, vPQRdot), plus
    # the velocities they are to cancel within the step
    au = r00 * ax + r10 * ay + dx * az - (q * wb - r * vb)
    av = r01 * ax + r11 * ay + dy * az - (r * ub - p * wb)
    aw = r02 * ax + r12 * ay + dz * az - (p * vb - q * ub)
    gx, gy, gz = wx, wy, wz
    if dt > 0.0:
        au, av, aw = au + ub / dt, av + vb / dt, aw + wb / dt
        gx, gy, gz = gx + p / dt, gy + q / dt, gz + r / dt
    # Jac M^-1 Jac^T, each row divided by its diagonal; work[k]: U 0-2, lever 3-5, J^-1 (lever x U)
    # 10-12, bounds 6-7, value 8, slot 9, rhs 13, the row from 16
    for k in range(n):
        ux, uy, uz, lx, ly, lz = work[k, 0], work[k, 1], work[k, 2], work[k, 3], work[k, 4], work[k, 5]
        v1x, v1y, v1z = ux / m, uy / m, uz / m
        v2x, v2y, v2z = (ly * uz - lz * uy) / jx, (lz * ux - lx * uz) / jy, (lx * uy - ly * ux) / jz
        for j in range(k):
            work[k, 16 + j] = work[j, 16 + k]
        for j in range(k, n):
            lx, ly, lz = work[j, 3], work[j, 4], work[j, 5]
            work[k, 16 + j] = (work[j, 0] * (v1x + (v2y * lz - v2z * ly)) + work[j, 1] * (v1y + (v2z * lx - v2x * lz))
                               + work[j, 2] * (v1z + (v2x * ly - v2y * lx)))
    for k in range(n):
        d = work[k, 16 + k]
        ux, uy, uz, lx, ly, lz = work[k, 0], work[k, 1], work[k, 2], work[k, 3], work[k, 4], work[k, 5]
        work[k, 13] = -(ux * (au + (gy * lz - gz * ly)) + uy * (av + (gz * lx - gx * lz))
                        + uz * (aw + (gx * ly - gy * lx))) / d
        for j in range(n):
            work[k, 16 + j] /= d
    for _ in range(_PGS_ITERATIONS):
        change = 0.0
        for k in range(n):
            before = work[k, 8]
            step = work[k, 13]
            for j in range(n):
                step -= work[k, 16 + j] * work[j, 8]
            value = min(max(before + step, work[k, 6]), work[k, 7])
            work[k, 8] = value
            change += abs(value - before)
        if change < _PGS_TOLERANCE_N:
            break
    fu = fv = fw = mu_ = mv = mw = 0.0
    for k in range(n):
        value = work[k, 8]
        lam[int(work[k, 9])] = value
        fx, fy, fz = value * work[k, 0], value * work[k, 1], value * work[k, 2]
        lx, ly, lz = work[k, 3], work[k, 4], work[k, 5]
        fu, fv, fw = fu + fx, fv + fy, fw + fz
        mu_, mv, mw = mu_ + (ly * fz - lz * fy), mv + (lz * fx - lx * fz), mw + (lx * fy - ly * fx)
    fu, fv, fw = fu / m, fv / m, fw / m
    ax += r00 * fu + r01 * fv + r02 * fw
    ay += r10 * fu + r11 * fv + r12 * fw
    az += dx * fu + dy * fv + dz * fw
    return ax, ay, az, wx + mu_ / jx, wy + mv / jy, wz + mw / jz


@njit(cache=True, inline="always")
def _entry(work, n, slot, ux, uy, uz, lx, ly, lz, lo, hi, value):
    """Register friction multiplier n (FGGroundReactions::RegisterLagrangeMultiplier): its force
    direction and lever arm (body), bounds, and last value clamped to them; returns n + 1."""
    work[n, 0], work[n, 1], work[n, 2], work[n, 3], work[n, 4], work[n, 5] = ux, uy, uz, lx, ly, lz
    work[n, 6], work[n, 7], work[n, 8], work[n, 9] = lo, hi, min(max(value, lo), hi), slot
    return n + 1


@njit(cache=True, inline="always", error_model="numpy")
def _step_one(i, cmd, substeps, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass,
              inertia, gyro, alpha, drag, force, lam, work):
    """Vehicle i's control period: ``substeps`` JSBSim substeps (see the module docstring), its
    motors lagging toward ``cmd[:, i]`` where ``alpha`` > 0; ``work``: the friction solver's scratch."""
    h = dt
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
                     force, lam, work)


@njit(cache=True, error_model="numpy")
def _step(cmd, substeps, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass, inertia,
          gyro, alpha, drag, force, lam, work):
    """One control period of every vehicle, one after the other (:func:`_step_one`)."""
    for i in range(pos.shape[1]):
        _step_one(i, cmd, substeps, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass,
                  inertia, gyro, alpha, drag, force, lam, work)


@njit(cache=True, parallel=True, error_model="numpy")
def _step_threads(cmd, substeps, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass,
                  inertia, gyro, alpha, drag, force, lam, works):
    """:func:`_step` with the batch cut into ``len(works)`` contiguous slices, one per thread, each
    with its own scratch; each vehicle's arithmetic is the same whatever the slices.  numba compiles
    a parallel loop's body with its arrays marked as not aliasing, which the plain kernel's are not:
    measured on the 2-core host, this kernel on one thread ran 3.9M vehicle steps/s at N = 4096
    against the plain one's 0.87M, bit for bit the same.  Waking the pool costs 50-150 us a call,
    so small batches step on the plain kernel (Twin.threads 1)."""
    n, chunks = pos.shape[1], works.shape[0]
    for c in prange(chunks):
        work = works[c]
        for i in range(n * c // chunks, n * (c + 1) // chunks):
            _step_one(i, cmd, substeps, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw,
                      mass, inertia, gyro, alpha, drag, force, lam, work)


@njit(cache=True, error_model="numpy")
def _start_histories(index, dt, pos, vel, quat, rates, v1, v2, acc, acc1, wdot, pwm, ta, tb, tc, yaw, mass, inertia,
                     gyro, alpha, drag, force, lam, work):
    """JSBSim's ``run_ic`` for the vehicles ``index``: its two runs at dt = 0 from the new state
    (the friction multipliers from 0, then from the first run's); the integrators' histories
    start from the first run's derivatives, the first step integrates the second's."""
    for i in index:
        lam[i, :] = 0.0
        _derivatives(i, 0.0, pos, vel, quat, rates, acc, wdot, pwm, ta, tb, tc, yaw, mass, inertia, gyro, drag, force,
                     lam, work)
        for k in range(3):
            acc1[k, i] = acc[k, i]
            v1[k, i] = v2[k, i] = vel[k, i]
        _derivatives(i, 0.0, pos, vel, quat, rates, acc, wdot, pwm, ta, tb, tc, yaw, mass, inertia, gyro, drag, force,
                     lam, work)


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
