"""Cascaded classical controller: position -> velocity -> attitude -> body rate -> mixer -> PWM.

It is the firmware's fallback (failsafe landing) and the classical baseline of every SAC
evaluation.  It runs at the control period (0.05 s, the rate the firmware receives state),
so the gains are modest: the inner rate loop closes at K*dt < 1.

Tuning (how the gains were found, see docs/baseline.md): loop separation from the inside
out.  The rate loop closes once per 0.05 s control period, so its gain was set to a ~0.45
step fraction (K_rate*dt = 9 * 0.05); the attitude loop sits a factor ~1.3-3 below it, the
velocity loop ~2 below that, the position loop ~2 below that again.  The set was then
checked, not searched, on the 216 robustness starts of the default model: the first version
survived 200/216; the failures were all-axes 0.78 rad starts where the mixer had clipped
the collective to zero and lost attitude authority, and the airmode-style mixer below
brought it to 216/216.  tests/test_baseline.py pins that these gains fly the default model.

Retuned (issue #23): the outer loops of the best classical controller -- position P 2.3/2.5,
velocity P 3.75 and a fast vertical 9.0, tilt up to 50 deg, found for the ``general`` recipe's
demonstrator -- fly the firmware's cascade better than the first set on the 216, every moving
target and a one-step delay (docs/results.md, "The firmware's PID, retuned"); the first set is
:data:`GAINS_BEFORE_ISSUE_23`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightsim import constants as C
from flightsim.frames import rotation_rows_from_euler


@dataclass(frozen=True)
class Gains:
    """Cascade gains and limits (SI units)."""

    pos_p: tuple[float, float, float] = (2.3, 2.3, 2.5)
    """Position error (m) -> velocity command (m/s), north, east, down."""
    vel_p: tuple[float, float, float] = (3.75, 3.75, 9.0)
    """Velocity error -> acceleration command (m/s^2 per m/s)."""
    vel_i: tuple[float, float, float] = (0.6, 0.6, 1.5)
    """Integral of velocity error (removes thrust-model bias)."""
    vel_i_limit: float = 2.0
    """Clamp of each velocity integrator contribution (m/s^2)."""
    max_speed_xy: float = 3.0
    max_speed_z: float = 2.0
    max_tilt_rad: float = math.radians(50.0)
    att_p: tuple[float, float, float] = (7.0, 7.0, 3.0)
    """Attitude error (rad) -> body-rate command (rad/s)."""
    max_rate: tuple[float, float, float] = (6.0, 6.0, 2.0)
    rate_p: tuple[float, float, float] = (9.0, 9.0, 6.0)
    """Body-rate error -> angular acceleration (1/s); with dt=0.05 this is a ~0.45 step fraction."""
    rate_i: tuple[float, float, float] = (2.0, 2.0, 1.0)
    rate_i_limit: float = 5.0
    """Clamp of each rate integrator contribution (rad/s^2)."""


DEFAULT_GAINS = Gains()
GAINS_BEFORE_ISSUE_23 = Gains(pos_p=(1.6, 1.6, 1.8), vel_p=(3.0, 3.0, 4.0), max_tilt_rad=math.radians(40.0))
"""The firmware's first gains (issues 2-22): kept for the before/after figures and the tests
that pin the retune's gain."""

# Mixer: rows are (collective thrust, roll torque, pitch torque, yaw torque) per motor thrust.
# Thrust along body -z at (x, y): torque = (-y T, x T, 0); yaw via the reaction torque,
# linear in PWM, linearised in thrust at hover: d(tau_z)/dT = k_torque * dp/dT.
_DPWM_DT_HOVER = 1.0 / (2 * C.THRUST_COEFFS[0] * C.HOVER_PWM + C.THRUST_COEFFS[1])
YAW_TORQUE_PER_THRUST_M = C.REACTION_TORQUE_NM_PER_PWM * _DPWM_DT_HOVER
MIXER = np.array(
    [
        np.ones(4),
        -C.MOTOR_POSITIONS_FRD_M[:, 1],
        C.MOTOR_POSITIONS_FRD_M[:, 0],
        C.MOTOR_YAW_SIGN * YAW_TORQUE_PER_THRUST_M,
    ]
)
MIXER_INV = np.linalg.inv(MIXER)


def mix(collective_n: float, torque_nm: np.ndarray) -> np.ndarray:
    """Per-motor thrust for a wrench, with saturation priority: roll/pitch, then yaw, then collective.

    Like PX4's airmode: when the torques do not fit around the requested collective, the
    collective is shifted (attitude authority matters more than a momentary thrust error);
    if even the spread of the roll/pitch torques does not fit, they are scaled down.  Yaw
    torque is scaled down before roll/pitch.
    """
    t_min = C.thrust_newtons(C.PWM_MIN)
    t_max = C.thrust_newtons(C.PWM_MAX)
    span = t_max - t_min
    base = MIXER_INV[:, 0] * collective_n
    rp = MIXER_INV[:, 1] * torque_nm[0] + MIXER_INV[:, 2] * torque_nm[1]
    yaw = MIXER_INV[:, 3] * torque_nm[2]
    rp_spread = float(rp.max() - rp.min())
    if rp_spread > span:
        rp = rp * (span / rp_spread)
        yaw_scale = 0.0
    else:
        yaw_scale = 1.0
        for s in (1.0, 0.5, 0.25, 0.0):
            d = rp + s * yaw
            if float(d.max() - d.min()) <= span:
                yaw_scale = s
                break
    d = rp + yaw_scale * yaw
    t = base + d
    lo, hi = float(t.min()), float(t.max())
    if lo < t_min:
        t = t + (t_min - lo)
    elif hi > t_max:
        t = t - (hi - t_max)
    return np.clip(t, t_min, t_max)


def attitude_error(r_des: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The geometric attitude error vee((R_d^T R - R^T R_d) / 2) = sin(angle) * axis (Lee et al.
    2010), held at magnitude 1 beyond 90 degrees: sin(angle) falls back to 0 at 180 degrees, so
    upside down the plain error asks for no rotation at all and the vehicle falls inverted.
    There the axis comes from the symmetric part of R_d^T R (= axis axis^T at 180 degrees)."""
    r_err = r_des.T @ r
    e_mat = 0.5 * (r_err - r_err.T)
    e_r = np.array([e_mat[2, 1], e_mat[0, 2], e_mat[1, 0]])
    if np.trace(r_err) >= 1.0:  # angle <= 90 degrees: the usual error
        return e_r
    sin_angle = float(np.linalg.norm(e_r))
    if sin_angle > 0.2:
        return e_r / sin_angle
    sym = 0.5 * (r_err + np.eye(3))  # ~ axis axis^T near 180 degrees
    k = int(np.argmax(np.diag(sym)))
    axis = sym[:, k] / math.sqrt(max(sym[k, k], 1e-12))
    if axis @ e_r < 0:  # keep turning the short way where the plain error still has a direction
        axis = -axis
    return axis


@dataclass
class CascadedController:
    """Flies to a position target with yaw hold.  ``update`` returns four PWM values."""

    gains: Gains = field(default_factory=Gains)
    dt: float = C.CONTROL_DT_S
    mass_kg: float = C.MASS_KG
    inertia_kgm2: tuple[float, float, float] = C.INERTIA_KGM2
    saturated: bool = False

    def __post_init__(self) -> None:
        self.reset()

    def reset(self, yaw_hold_rad: float | None = None) -> None:
        self._vel_int = np.zeros(3)
        self._rate_int = np.zeros(3)
        self.yaw_hold_rad = yaw_hold_rad
        self.saturated = False

    def update(self, position_ned, velocity_ned, euler_rad, body_rates, target_ned,
               target_velocity_ned=None, velocity_command_ned=None, target_yaw_rad: float | None = None) -> np.ndarray:
        """One control step.  ``velocity_command_ned`` bypasses the position loop (land mode);
        ``target_yaw_rad`` is the heading to fly (None: hold the heading of the first update)."""
        g = self.gains
        p = np.asarray(position_ned, dtype=np.float64)
        v = np.asarray(velocity_ned, dtype=np.float64)
        roll, pitch, yaw = (float(a) for a in euler_rad)
        w = np.asarray(body_rates, dtype=np.float64)
        if target_yaw_rad is not None:
            self.yaw_hold_rad = float(target_yaw_rad)
        elif self.yaw_hold_rad is None:
            self.yaw_hold_rad = yaw
        # position -> velocity
        if velocity_command_ned is None:
            v_cmd = np.asarray(g.pos_p) * (np.asarray(target_ned, dtype=np.float64) - p)
            if target_velocity_ned is not None:
                v_cmd = v_cmd + np.asarray(target_velocity_ned, dtype=np.float64)
        else:
            v_cmd = np.asarray(velocity_command_ned, dtype=np.float64).copy()
        sp_xy = math.hypot(v_cmd[0], v_cmd[1])
        if sp_xy > g.max_speed_xy:
            v_cmd[:2] *= g.max_speed_xy / sp_xy
        v_cmd[2] = min(max(v_cmd[2], -g.max_speed_z), g.max_speed_z)
        # velocity -> acceleration (with anti-windup integrator)
        v_err = v_cmd - v
        a_cmd = np.asarray(g.vel_p) * v_err + self._vel_int
        # thrust vector
        f = self.mass_kg * (a_cmd - np.array([0.0, 0.0, C.GRAVITY_MPS2]))
        # keep some upward thrust and limit tilt
        f[2] = min(f[2], -0.2 * self.mass_kg * C.GRAVITY_MPS2)
        f_xy = math.hypot(f[0], f[1])
        max_xy = -f[2] * math.tan(g.max_tilt_rad)
        tilt_limited = f_xy > max_xy
        if tilt_limited:
            f[0] *= max_xy / f_xy
            f[1] *= max_xy / f_xy
        if not self.saturated and not tilt_limited:
            self._vel_int = np.clip(self._vel_int + np.asarray(g.vel_i) * v_err * self.dt,
                                    -g.vel_i_limit, g.vel_i_limit)
        # desired attitude: body z along -f, heading yaw_hold
        z_b = -f / np.linalg.norm(f)
        x_c = np.array([math.cos(self.yaw_hold_rad), math.sin(self.yaw_hold_rad), 0.0])
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b)
        x_b = np.cross(y_b, z_b)
        r_des = np.stack([x_b, y_b, z_b], axis=1)
        r = np.array(rotation_rows_from_euler(roll, pitch, yaw)).reshape(3, 3)
        collective = float(-f @ r[:, 2])
        collective = max(collective, 0.0)
        # attitude error (geometric, SO(3)) -> rate command
        e_r = attitude_error(r_des, r)
        w_cmd = -np.asarray(g.att_p) * e_r
        w_cmd = np.clip(w_cmd, -np.asarray(g.max_rate), np.asarray(g.max_rate))
        # rate loop
        w_err = w_cmd - w
        alpha = np.asarray(g.rate_p) * w_err + self._rate_int
        inertia = np.asarray(self.inertia_kgm2)
        torque = inertia * alpha + np.cross(w, inertia * w)
        thrusts = mix(collective, torque)
        pwm = C.pwm_for_thrust(thrusts)
        want = MIXER_INV @ np.concatenate([[collective], torque])
        self.saturated = bool(np.any(np.abs(thrusts - want) > 1e-6))
        if not self.saturated:
            self._rate_int = np.clip(self._rate_int + np.asarray(g.rate_i) * w_err * self.dt,
                                     -g.rate_i_limit, g.rate_i_limit)
        return np.clip(pwm, C.PWM_MIN, C.PWM_MAX)


@dataclass
class LandingController:
    """Land mode: descend at a set speed from wherever it is, detect touchdown, cut the motors.

    Touchdown: altitude within ``touchdown_height_m`` of the ground reference and vertical
    speed below 0.15 m/s for ``touchdown_time_s`` (the firmware has no contact sensor).
    """

    descent_speed_mps: float = 0.5
    slow_descent_speed_mps: float = 0.3
    slow_below_m: float = 0.6
    ground_z_ned: float = 0.0
    touchdown_height_m: float = 0.12
    touchdown_time_s: float = 0.4
    controller: CascadedController = field(default_factory=CascadedController)
    landed: bool = False

    def __post_init__(self) -> None:
        self._hold_xy: np.ndarray | None = None
        self._still_s = 0.0

    def reset(self) -> None:
        self.controller.reset()
        self._hold_xy = None
        self._still_s = 0.0
        self.landed = False

    def begin(self, ground_z_ned: float, descent_speed_mps: float, hold_xy=None) -> None:
        """A landing begins (AUTO.LAND, a mission's land item): onto ``ground_z_ned`` at this speed,
        over ``hold_xy`` (north, east; default: where the vehicle is at the first update)."""
        self.reset()
        self.ground_z_ned = ground_z_ned
        self.descent_speed_mps = descent_speed_mps
        if hold_xy is not None:
            self._hold_xy = np.asarray(hold_xy, dtype=np.float64).copy()

    def update(self, position_ned, velocity_ned, euler_rad, body_rates) -> tuple[np.ndarray, bool]:
        """Returns (pwm, cut): cut once touchdown is detected (the firmware then disarms)."""
        if self.landed:
            return np.zeros(4), True
        p = np.asarray(position_ned, dtype=np.float64)
        v = np.asarray(velocity_ned, dtype=np.float64)
        if self._hold_xy is None:
            self._hold_xy = p[:2].copy()
        height = self.ground_z_ned - p[2]
        speed = self.slow_descent_speed_mps if height < self.slow_below_m else self.descent_speed_mps
        g = self.controller.gains
        v_cmd = np.array([g.pos_p[0] * (self._hold_xy[0] - p[0]), g.pos_p[1] * (self._hold_xy[1] - p[1]), speed])
        if height < self.touchdown_height_m and abs(v[2]) < 0.15:
            self._still_s += self.controller.dt
        else:
            self._still_s = 0.0
        if self._still_s >= self.touchdown_time_s:
            self.landed = True
            return np.zeros(4), True
        return self.controller.update(p, v, euler_rad, body_rates, p, velocity_command_ned=v_cmd), False
