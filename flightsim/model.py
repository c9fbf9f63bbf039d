"""The AR.Drone 2.0 flight model: JSBSim physics, the paper's PWM->thrust law, NED/FRD state.

:class:`ArDroneModel` resets to any state and advances one control period with four PWM
values.  It is the single physics used by the Gymnasium environment, the evaluation
protocols and the simulator process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import jsbsim
import numpy as np

from flightsim import constants as C
from flightsim import frames
from flightsim.aircraft import AIRCRAFT_NAME, PLANET_RADIUS_M, model_root, pointmass_layout

_M_PER_RAD = PLANET_RADIUS_M  # at the equator, 1 rad of latitude/longitude is R metres
_FT = C.M_TO_FT
_CANONICAL_IC = ("ic/lat-geod-rad", "ic/long-gc-rad", "ic/phi-rad", "ic/theta-rad", "ic/psi-true-rad",
                 "ic/vn-fps", "ic/ve-fps", "ic/vd-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec")
_START_IC = ("ic/lat-geod-rad", "ic/long-gc-rad", "ic/h-sl-ft", "ic/phi-rad", "ic/theta-rad", "ic/psi-true-rad",
             "ic/vn-fps", "ic/ve-fps", "ic/vd-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec")
"""The initial conditions a reset sets, in the order it sets them."""


@dataclass(frozen=True)
class ModelOptions:
    """Model options; all off by default and settable per reset (randomisation hooks)."""

    motor_time_constant_s: float = 0.0
    """First-order motor lag on the PWM command; 0 = none (the reference has none)."""
    linear_drag_n_per_mps: float = 0.0
    """Linear drag force per m/s of NED velocity, 0 = none (the reference has none)."""
    thrust_fits: tuple[tuple[float, float, float], ...] | None = None
    """Per-motor (a, b, c) thrust-law coefficients; None = the paper's law on all four."""
    mass_scale: float = 1.0
    """Factor on the reference mass (0.430 kg)."""
    inertia_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Factors on the reference principal inertia."""
    thrust_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Per-motor factor on thrust (and reaction torque)."""
    external_force_ned_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant external force (wind/gust) in NED newtons; change it mid-flight with
    :meth:`ArDroneModel.set_external_force`."""

    @classmethod
    def from_dict(cls, values: dict | None) -> ModelOptions:
        """Build from a plain dict, refusing unknown names with the list of valid ones."""
        if values is None:
            return _DEFAULT_OPTIONS
        if isinstance(values, ModelOptions):
            return values
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown model option(s) {sorted(unknown)}; valid: {sorted(known)}")
        conv = {}
        for k, v in values.items():
            conv[k] = tuple(tuple(x) for x in v) if k == "thrust_fits" else (tuple(v) if isinstance(v, list) else v)
        return replace(cls(), **conv).validated()

    def validated(self) -> ModelOptions:
        """Check every field (in plain Python where it can: a reset validates its options)."""
        def finite(name, vals, positive=False):
            flat = _floats(vals)
            if not all(map(math.isfinite, flat)):
                raise ValueError(f"model option {name} must be finite, got {vals}")
            if positive and any(v <= 0 for v in flat):
                raise ValueError(f"model option {name} must be > 0, got {vals}")

        finite("motor_time_constant_s", self.motor_time_constant_s)
        if self.motor_time_constant_s < 0:
            raise ValueError("motor_time_constant_s must be >= 0")
        finite("linear_drag_n_per_mps", self.linear_drag_n_per_mps)
        if self.linear_drag_n_per_mps < 0:
            raise ValueError("linear_drag_n_per_mps must be >= 0")
        finite("mass_scale", self.mass_scale, positive=True)
        if len(self.inertia_scale) != 3:
            raise ValueError("inertia_scale needs 3 values")
        finite("inertia_scale", self.inertia_scale, positive=True)
        if len(self.thrust_scale) != 4:
            raise ValueError("thrust_scale needs 4 values")
        finite("thrust_scale", self.thrust_scale, positive=True)
        if len(self.external_force_ned_n) != 3:
            raise ValueError("external_force_ned_n needs 3 values")
        finite("external_force_ned_n", self.external_force_ned_n)
        if self.thrust_fits is not None:
            if len(self.thrust_fits) != 4 or any(len(f) != 3 for f in self.thrust_fits):
                raise ValueError("thrust_fits needs 4 (a, b, c) triples")
            finite("thrust_fits", self.thrust_fits)
        return self


_DEFAULT_OPTIONS = ModelOptions()
"""What ``from_dict(None)`` gives: one object, so a model can tell it applied them already."""


def _floats(vals) -> list[float]:
    """``vals`` (a number or numbers, possibly nested) as a flat list of floats: plain Python
    for a number or a flat sequence of numbers, numpy's conversion (and its errors) otherwise."""
    if isinstance(vals, int | float):
        return [float(vals)]
    if isinstance(vals, tuple | list) and all(isinstance(v, int | float) for v in vals):
        return [float(v) for v in vals]
    return np.asarray(vals, dtype=np.float64).ravel().tolist()


_IDENTITY = np.eye(3)
_IDENTITY.flags.writeable = False


@dataclass
class VehicleState:
    """Full vehicle state in NED (world) / FRD (body), SI units."""

    position_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    """Body (FRD) -> world (NED) rotation, Hamilton, scalar first (MAVLink's order)."""
    rotation_matrix: np.ndarray = field(default_factory=lambda: _IDENTITY.copy())  # np.eye(3), a quarter of its cost
    """Body -> world: v_ned = R @ v_frd."""
    body_rates_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """p, q, r about FRD x, y, z."""
    euler_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Roll, pitch, yaw (ZYX)."""
    motor_pwm: np.ndarray = field(default_factory=lambda: np.zeros(4))
    """Effective PWM of each motor (differs from the command only with motor lag)."""
    on_ground: bool = False
    time_s: float = 0.0


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return np.array(frames.euler_to_quaternion(roll, pitch, yaw))


def quaternion_to_euler(q) -> tuple[float, float, float]:
    return frames.quaternion_to_euler(q)


def quaternion_to_rotation_matrix(q) -> np.ndarray:
    return np.array(frames.rotation_rows_from_quaternion(q)).reshape(3, 3)


class ArDroneModel:
    """JSBSim AR.Drone 2.0.  One instance owns one FDM (not picklable: create per worker).

    ``step(pwm)`` holds the four PWM commands for one control period (0.05 s, 10 JSBSim
    steps of 5 ms).  Because JSBSim integrates before it computes forces, the command set
    here acts from the first sub-step on: the forces are computed once by ``run_ic`` /
    the previous step, so we run one force refresh at reset.
    """

    def __init__(self, physics_dt_s: float = C.PHYSICS_DT_S, control_dt_s: float = C.CONTROL_DT_S):
        substeps = control_dt_s / physics_dt_s
        if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
            raise ValueError("control_dt_s must be a whole multiple of physics_dt_s")
        self.physics_dt_s = physics_dt_s
        self.control_dt_s = control_dt_s
        self.substeps = int(round(substeps))
        root = model_root()
        jsbsim.FGJSBBase().debug_lvl = 0  # no banner on stdout (JSON lines and MAVLink tools share it)
        fdm = jsbsim.FGFDMExec(str(root))
        fdm.set_debug_level(0)
        fdm.disable_output()
        if not fdm.load_model(AIRCRAFT_NAME):
            raise RuntimeError("JSBSim could not load the AR.Drone model")
        if not fdm.load_planet(str(root / "planet.xml"), False):
            raise RuntimeError("JSBSim could not load the planet")
        fdm["simulation/gravity-model"] = 0
        fdm.set_dt(physics_dt_s)
        self._fdm = fdm
        pm = fdm.get_property_manager()
        node = pm.get_node

        def n(name: str):
            nd = node(name, False)
            if nd is None:
                raise RuntimeError(f"JSBSim property {name} missing")
            return nd

        self._rotor = [n(f"external_reactions/rotor{i}/magnitude") for i in range(4)]
        self._yaw = n("external_reactions/rotor_yaw/magnitude-lbsft")
        self._ext = [n(f"model/ext-force-{a}-lbf") for a in ("north", "east", "down")]
        self._drag = n("model/drag-lbf-per-fps")
        self._lat = n("position/lat-geod-rad")
        self._lon = n("position/long-gc-rad")
        self._h = n("position/h-sl-ft")
        self._v = [n(f"velocities/v-{a}-fps") for a in ("north", "east", "down")]
        self._pqr = [n(f"velocities/{a}-rad_sec") for a in ("p", "q", "r")]
        self._euler = [n(f"attitude/{a}-rad") for a in ("phi", "theta", "psi")]
        # the initial conditions as nodes: fdm[name] = v looks the path up on every write
        self._ic_canonical = [n(name) for name in _CANONICAL_IC]
        self._ic_start = [n(name) for name in _START_IC]
        guard = (C.ARM_LENGTH_M + C.ROTOR_GUARD_MARGIN_M) / C.ARM_LENGTH_M * C.ROTOR_OFFSET_M
        self._leg_xy, self._leg_drop, self._guard_xy = C.LEG_OFFSET_M, C.LANDING_LEG_DROP_M, guard
        self._pm_w = [n("inertia/pointmass-weight-lbs" + (f"[{i}]" if i else "")) for i in range(6)]
        self._pm_loc = [
            [n(f"inertia/pointmass-location-{a}-inches" + (f"[{i}]" if i else "")) for a in "XYZ"]
            for i in range(6)
        ]
        self._time_s = 0.0
        self._stopped = False
        self._pwm_eff = [0.0] * 4
        self._applied: ModelOptions | None = None
        self.options = _DEFAULT_OPTIONS
        self._apply_options(self.options)
        self.reset(VehicleState(position_ned_m=np.array([0.0, 0.0, -1.0])))

    # -- options -------------------------------------------------------------------
    def _apply_options(self, opts: ModelOptions) -> None:
        """Write ``opts`` into the FDM.  Where ``opts`` is the object applied last (frozen), only
        the drag and the external force again: a reset to the initial conditions zeroes those
        two interface properties; the point masses and the thrust law (ours) it leaves."""
        if opts is self._applied:
            self._drag.set_double_value(self._drag_lbf_per_fps)
            self._set_external_force(opts.external_force_ned_n)
            return
        self._applied = None  # until written in full
        self.options = opts
        fits = opts.thrust_fits or (C.THRUST_COEFFS,) * 4
        scale = np.asarray(opts.thrust_scale, dtype=np.float64)
        # Per-motor thrust polynomial in lbf, torque coefficient in lbf*ft per PWM.
        self._coef_a = np.array([f[0] for f in fits]) * scale * C.N_TO_LBF
        self._coef_b = np.array([f[1] for f in fits]) * scale * C.N_TO_LBF
        self._coef_c = np.array([f[2] for f in fits]) * scale * C.N_TO_LBF
        self._yaw_coef = C.MOTOR_YAW_SIGN * scale * C.REACTION_TORQUE_NM_PER_PWM * C.NM_TO_LBFFT
        self._coef_a_f, self._coef_b_f = self._coef_a.tolist(), self._coef_b.tolist()
        self._coef_c_f, self._yaw_coef_f = self._coef_c.tolist(), self._yaw_coef.tolist()
        self._tau = float(opts.motor_time_constant_s)
        self._lag_alpha = math.exp(-self.physics_dt_s / self._tau) if self._tau > 0 else 0.0
        self._drag_lbf_per_fps = opts.linear_drag_n_per_mps * C.N_TO_LBF * C.FT_TO_M
        self._drag.set_double_value(self._drag_lbf_per_fps)
        self.set_external_force(opts.external_force_ned_n)
        inertia = tuple(i * s for i, s in zip(C.INERTIA_KGM2, opts.inertia_scale, strict=True))
        mass = C.MASS_KG * opts.mass_scale
        for i, (w, loc) in enumerate(pointmass_layout(mass, inertia)):
            self._pm_w[i].set_double_value(w * C.KG_TO_LB)
            for k in range(3):
                self._pm_loc[i][k].set_double_value(loc[k] * 39.37007874015748)
        self.mass_kg = mass
        self._applied = opts

    def set_external_force(self, force_ned_n) -> None:
        f = np.asarray(force_ned_n, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"external force must be 3 finite values, got {force_ned_n}")
        self._set_external_force(f.tolist())

    def _set_external_force(self, force) -> None:
        """:meth:`set_external_force` of 3 finite numbers, unchecked."""
        e = self._ext
        e[0].set_double_value(float(force[0]) * C.N_TO_LBF)
        e[1].set_double_value(float(force[1]) * C.N_TO_LBF)
        e[2].set_double_value(float(force[2]) * C.N_TO_LBF)

    # -- reset / step --------------------------------------------------------------
    def reset(self, state: VehicleState, options: ModelOptions | dict | None = None) -> VehicleState:
        """Put the vehicle in ``state`` (position, attitude, velocity, rates, motor PWM)."""
        self.reset_fast(state, options)
        return self.state()

    def reset_fast(self, state: VehicleState, options: ModelOptions | dict | None = None) -> None:
        """:meth:`reset` without building a :class:`VehicleState` (the environment's path)."""
        if options is not None and options is self._applied:  # validated when they were applied
            opts = options
        else:
            opts = ModelOptions.from_dict(options) if not isinstance(options, ModelOptions) else options.validated()
        pos = np.asarray(state.position_ned_m, dtype=np.float64)
        vel = np.asarray(state.velocity_ned_mps, dtype=np.float64)
        rates = np.asarray(state.body_rates_radps, dtype=np.float64)
        q = np.asarray(state.quaternion_wxyz, dtype=np.float64)
        motor = np.asarray(state.motor_pwm, dtype=np.float64)
        for name, arr, n in (("position", pos, 3), ("velocity", vel, 3), ("body rates", rates, 3),
                             ("quaternion", q, 4), ("motor_pwm", motor, 4)):
            if arr.shape != (n,) or not all(map(math.isfinite, arr.tolist())):
                raise ValueError(f"invalid start state: {name} must be {n} finite values, got {arr}")
        qn = math.sqrt(float(q.dot(q)))  # np.linalg.norm's arithmetic, without its overhead
        if abs(qn - 1.0) > 1e-3:
            raise ValueError(f"invalid start state: quaternion norm {qn:.4f} is not 1")
        x, y, z = pos.tolist()
        if z > 0.0:
            raise ValueError(f"invalid start state: z = {z:.3f} m NED is below the ground (z > 0)")
        if abs(x) > 1e4 or abs(y) > 1e4 or z < -1e4:
            raise ValueError("invalid start state: position beyond 10 km")
        pwm = motor.tolist()
        if min(pwm) < C.PWM_MIN or max(pwm) > C.PWM_MAX:
            raise ValueError("invalid start state: motor_pwm outside [0, 100]")
        roll, pitch, yaw = quaternion_to_euler([v / qn for v in q.tolist()])  # q / qn's floats, without numpy
        fdm = self._fdm
        fdm.reset_to_initial_conditions(2)
        self._apply_options(opts)
        # JSBSim's IC keeps orientation relative to the previous IC position, so rounding
        # depends on history; start every reset from the same canonical IC to stay
        # bit-reproducible.
        for nd in self._ic_canonical:
            nd.set_double_value(0.0)
        vn, ve, vd = vel.tolist()
        p, q_, r = rates.tolist()
        for nd, v in zip(self._ic_start, (x / _M_PER_RAD, y / _M_PER_RAD, -z * _FT, roll, pitch, yaw,
                                          vn * _FT, ve * _FT, vd * _FT, p, q_, r), strict=True):
            nd.set_double_value(v)
        self._stopped = False
        self._pwm_eff = pwm
        self._set_forces(pwm)
        fdm.run_ic()
        self._time_s = 0.0

    def _set_forces(self, pwm) -> None:
        """Rotor thrusts (lbf) and the summed reaction torque (lbf*ft) for 4 PWM floats."""
        if self._stopped:
            for nd in self._rotor:
                nd.set_double_value(0.0)
            self._yaw.set_double_value(0.0)
            return
        a, b, c, y = self._coef_a_f, self._coef_b_f, self._coef_c_f, self._yaw_coef_f
        r = self._rotor
        p0, p1, p2, p3 = pwm
        r[0].set_double_value((a[0] * p0 + b[0]) * p0 + c[0])
        r[1].set_double_value((a[1] * p1 + b[1]) * p1 + c[1])
        r[2].set_double_value((a[2] * p2 + b[2]) * p2 + c[2])
        r[3].set_double_value((a[3] * p3 + b[3]) * p3 + c[3])
        self._yaw.set_double_value(y[0] * p0 + y[1] * p1 + y[2] * p2 + y[3] * p3)

    def step(self, pwm, stopped: bool = False) -> VehicleState:
        """Advance one control period holding the four PWM commands (motor order: constants).

        ``stopped`` cuts the motors (zero thrust, unlike PWM 0 which still gives Tr(0)).
        Values outside [0, 100] are clipped (documented); NaN or infinity is refused.
        """
        self.step_fast(pwm, stopped)
        return self.state()

    def step_fast(self, pwm, stopped: bool = False) -> None:
        """:meth:`step` without building a :class:`VehicleState` (the environment's path)."""
        cmd = [float(v) for v in pwm]
        if len(cmd) != 4:
            raise ValueError(f"expected 4 PWM values, got {len(cmd)}")
        for v in cmd:
            if not math.isfinite(v):
                raise ValueError(f"PWM command contains NaN or infinity: {cmd}")
        self.step_unchecked([min(max(v, C.PWM_MIN), C.PWM_MAX) for v in cmd], stopped)

    def step_unchecked(self, cmd: list[float], stopped: bool = False) -> None:
        """Hot path: ``cmd`` is 4 finite floats already clipped to [0, 100]."""
        self._stopped = stopped
        run = self._fdm.run
        if self._tau > 0.0:
            a = self._lag_alpha
            eff = self._pwm_eff
            for _ in range(self.substeps):
                eff = [u + (e - u) * a for u, e in zip(cmd, eff, strict=True)]
                self._set_forces(eff)
                run()
            self._pwm_eff = eff
        else:
            self._pwm_eff = cmd
            self._set_forces(cmd)
            for _ in range(self.substeps):
                run()
        self._time_s += self.control_dt_s

    # -- state ---------------------------------------------------------------------
    def raw_state(self) -> tuple:
        """Position, velocity (NED, m, m/s), Euler (rad), body rates (rad/s) as floats; fast."""
        v = self._v
        p = self._pqr
        e = self._euler
        return (
            self._lat.get_double_value() * _M_PER_RAD,
            self._lon.get_double_value() * _M_PER_RAD,
            -self._h.get_double_value() * C.FT_TO_M,
            v[0].get_double_value() * C.FT_TO_M,
            v[1].get_double_value() * C.FT_TO_M,
            v[2].get_double_value() * C.FT_TO_M,
            e[0].get_double_value(),
            e[1].get_double_value(),
            e[2].get_double_value(),
            p[0].get_double_value(),
            p[1].get_double_value(),
            p[2].get_double_value(),
        )

    def ground_clearance_m(self, raw: tuple | None = None) -> float:
        """Height of the lowest contact point (legs, rotor guards) above the ground; <= 0 touches.

        Computed from the geometry (JSBSim's gear/wow ignores STRUCTURE contacts).
        """
        s = self.raw_state() if raw is None else raw
        sp, cp = math.sin(s[7]), math.cos(s[7])
        r20 = abs(sp)
        r21 = abs(math.sin(s[6]) * cp)
        r22 = math.cos(s[6]) * cp
        lowest = max(self._leg_xy * (r20 + r21) + r22 * self._leg_drop, self._guard_xy * (r20 + r21))
        return -(s[2] + lowest)

    def on_ground(self, raw: tuple | None = None) -> bool:
        return self.ground_clearance_m(raw) <= 0.0

    def state(self) -> VehicleState:
        s = self.raw_state()
        q = euler_to_quaternion(s[6], s[7], s[8])
        return VehicleState(
            position_ned_m=np.array(s[0:3]),
            velocity_ned_mps=np.array(s[3:6]),
            quaternion_wxyz=q,
            rotation_matrix=quaternion_to_rotation_matrix(q),
            body_rates_radps=np.array(s[9:12]),
            euler_rad=np.array(s[6:9]),
            motor_pwm=np.array(self._pwm_eff),
            on_ground=self.on_ground(),
            time_s=self._time_s,
        )

    @property
    def motor_pwm(self) -> list[float]:
        return list(self._pwm_eff)

    @property
    def time_s(self) -> float:
        return self._time_s

    def property(self, name: str) -> float:
        """Read any JSBSim property (diagnostics, tests)."""
        return float(self._fdm[name])


def state_at(position_ned=(0.0, 0.0, -1.7), euler=(0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
             body_rates=(0.0, 0.0, 0.0), motor_pwm=None) -> VehicleState:
    """Convenience constructor of a start state from Euler angles."""
    return VehicleState(
        position_ned_m=np.asarray(position_ned, dtype=np.float64),
        velocity_ned_mps=np.asarray(velocity_ned, dtype=np.float64),
        quaternion_wxyz=euler_to_quaternion(*euler),
        body_rates_radps=np.asarray(body_rates, dtype=np.float64),
        motor_pwm=np.full(4, C.HOVER_PWM) if motor_pwm is None else np.asarray(motor_pwm, dtype=np.float64),
    )
