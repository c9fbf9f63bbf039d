"""The firmware's setpoints: validation (finite, geofence, floor), frames, and the target in
force, which moves toward the last accepted setpoint at a limited speed.

A streamed path is a moving target: each setpoint is a position and velocity stamped with the
vehicle time (``time_boot_ms``) the position is for, and the target is ``p + v * (now - stamp)``
at every control step.  A ground station streams ahead of the vehicle's clock (it cannot keep
up with a lockstep vehicle otherwise): a setpoint stamped in the future waits in a queue and
takes over at its stamp, so the target moves on without a jump when the next one arrives, and
keeps extrapolating the last one if the stream lags.

A part with its own state: it reads the vehicle's state, home and the parameters it is given,
and answers a refused setpoint with the reason (the loop tells the ground station).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_bridge.params import Params
from firmware_bridge.status import VehicleState, VehicleStatus
from mavlink_links import mavlink

M = mavlink
IGNORE_POSITION = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | \
    M.POSITION_TARGET_TYPEMASK_Z_IGNORE
IGNORE_VELOCITY = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
    M.POSITION_TARGET_TYPEMASK_VZ_IGNORE


SETPOINT_AHEAD_MAX_S = 2.0
"""How far ahead of the vehicle's clock a setpoint may be stamped and still wait for its time
(a ground station streams ~1 s ahead); beyond that it is flown at once, as an unstamped one."""
SETPOINT_QUEUE_MAX = 256
"""Future setpoints kept at most (a stream at 200 Hz, 1 s ahead, fits); the latest stamped are kept."""
LEG_RAMP_STEPS = 5
"""Constant-speed pieces in each speed ramp of a mission leg (:meth:`Setpoints.fly_leg`)."""


def _close(x: float, y: float) -> bool:
    """``np.isclose(x, y)`` (rtol 1e-5, atol 1e-8; NaN never close; infinities only to themselves)."""
    if x == y:
        return True
    d = abs(x - y)
    return d <= 1e-8 + 1e-5 * abs(y) and d != math.inf


def geofence_breach(params: Params, home: np.ndarray, position: np.ndarray, floor: bool = True) -> str | None:
    """The geofence limit a NED position breaks, named (``12.0 m > GF_MAX_ALT 10 m``), or None:
    the one check for setpoints and mission items (``floor=False``: a landing point, on the ground)."""
    height = float(home[2] - position[2])
    radius = math.hypot(position[0] - home[0], position[1] - home[1])
    if floor and height < params["GF_FLOOR"]:
        return f"{height:.2f} m below GF_FLOOR {params['GF_FLOOR']:g} m"
    if height > params["GF_MAX_ALT"]:
        return f"{height:.1f} m > GF_MAX_ALT {params['GF_MAX_ALT']:g} m"
    if radius > params["GF_RADIUS"]:
        return f"{radius:.1f} m > GF_RADIUS {params['GF_RADIUS']:g} m"
    return None


class Refused(str):
    """Why a setpoint was refused (the limit it broke), for a STATUSTEXT."""


class Setpoints:
    """The last accepted setpoint (with its velocity: a moving target) and the target in force."""

    def __init__(self, params: Params, state: VehicleState, status: VehicleStatus):
        self.params = params
        self.state = state
        self.status = status
        self.target = status.home.copy()
        """The target in force (rate-limited toward the desired target)."""
        self.setpoint = self.target.copy()
        """The last accepted setpoint: its position at ``setpoint_time``."""
        self.setpoint_vel = np.zeros(3)
        """Its velocity: the desired target is extrapolated between setpoints."""
        self.setpoint_time = 0.0
        self.since_arm = False
        """A setpoint has been given since the last disarm (an airborne arm keeps it)."""
        self.yaw = 0.0
        """The target heading (rad)."""
        self.has_yaw = False
        """The heading came with a setpoint; else hold the one the controller in charge took over."""
        self._prev_sim_time = 0.0
        self.queued: list[tuple[float, np.ndarray, np.ndarray, float | None]] = []
        """Setpoints stamped ahead of the vehicle's clock, by stamp: (stamp s, position, velocity,
        yaw or None); each takes over at its stamp."""

    def restart(self) -> None:
        """A new vehicle (the simulator restarted): its clock begins again."""
        self._prev_sim_time = 0.0
        self.queued.clear()

    def hold_at(self, position) -> None:
        """A fixed setpoint (no velocity), from now (a stream's queued setpoints are dropped)."""
        self.queued.clear()
        self.setpoint = np.asarray(position, dtype=np.float64).copy()
        self.setpoint_vel = np.zeros(3)
        self.setpoint_time = self.state.sim_time_s

    def hold_here(self, position) -> None:
        """Hold at ``position`` with the target in force there at once (no ramp)."""
        self.hold_at(position)
        self.target = self.setpoint.copy()

    def fly_leg(self, end, speed_mps: float, accel_mps2: float) -> float:
        """A mission leg: the target in force moves from where it is to ``end`` in a straight line
        and stops there, as a streamed path does (stamped setpoints, each taking over at its
        time): it speeds up at ``accel_mps2`` to ``speed_mps``, cruises, and slows down the same
        way (a trapezoid, in ``LEG_RAMP_STEPS`` constant-speed pieces per ramp), so the companion
        sees the leg's velocity, never a jump nor a sudden stop.  Returns the leg's duration (s
        of vehicle time)."""
        end = np.asarray(end, dtype=np.float64).copy()
        start = self.target.copy()
        length = float(np.linalg.norm(end - start))
        self.since_arm = True
        if length < 1e-6 or speed_mps <= 0 or accel_mps2 <= 0:
            self.hold_at(end)
            return 0.0
        unit = (end - start) / length
        v = min(speed_mps, math.sqrt(accel_mps2 * length))  # a short leg never reaches the cruise
        ramp_s = v / accel_mps2 / LEG_RAMP_STEPS
        ramp = [(ramp_s, v * (k + 0.5) / LEG_RAMP_STEPS) for k in range(LEG_RAMP_STEPS)]
        cruise_m = length - v * v / accel_mps2
        pieces = ramp + ([(cruise_m / v, v)] if cruise_m > 1e-9 else []) + ramp[::-1]
        now = t = self.state.sim_time_s
        self.queued.clear()
        p = start
        for i, (duration, speed) in enumerate(pieces):
            if i == 0:
                self._fly(p.copy(), unit * speed, t, None)
            else:
                self.queued.append((t, p.copy(), unit * speed, None))
            p = p + unit * speed * duration
            t += duration
        self.queued.append((t, end, np.zeros(3), None))
        return t - now

    def desired_target(self) -> np.ndarray:
        """The setpoint extrapolated to now with its velocity (a moving target streamed by a GCS)."""
        return self.setpoint + self.setpoint_vel * max(0.0, self.state.sim_time_s - self.setpoint_time)

    def on_track(self) -> bool:
        """The target in force is on the desired target (not still ramping toward a new one):
        ``np.allclose(target, desired_target())`` on plain floats, as numpy computes it, without
        its ~40 us per call (it runs with every state)."""
        dt = max(0.0, self.state.sim_time_s - self.setpoint_time)
        return all(_close(t, s + v * dt) for t, s, v in
                   zip(self.target.tolist(), self.setpoint.tolist(), self.setpoint_vel.tolist(), strict=True))

    def target_velocity(self) -> np.ndarray:
        """The velocity of the target in force: the setpoint's while on track, else 0."""
        return self.setpoint_vel if self.on_track() else np.zeros(3)

    def advance(self) -> None:
        """A new step: move the target in force toward the desired target at <= TGT_SPEED_MAX
        (+ its own speed)."""
        now = self.state.sim_time_s
        dt = now - self._prev_sim_time
        self._prev_sim_time = now
        if self.queued and self.queued[0][0] <= now:
            self._take_queued(now)
        if dt <= 0 or self._at_rest():
            return
        desired = self.desired_target()
        delta = desired - self.target
        dist = math.sqrt(float(delta @ delta))
        step = (self.params["TGT_SPEED_MAX"] + math.sqrt(float(self.setpoint_vel @ self.setpoint_vel))) * dt
        self.target = desired if dist <= step else self.target + delta * (step / dist)

    def _take_queued(self, now: float) -> None:
        """The latest queued setpoint whose stamp has come is the one in force (the earlier are past)."""
        i = 0
        while i < len(self.queued) and self.queued[i][0] <= now:
            i += 1
        stamp, tgt, vel, yaw = self.queued[i - 1]
        del self.queued[:i]
        self._fly(tgt, vel, stamp, yaw)

    def _fly(self, tgt: np.ndarray, vel: np.ndarray, stamp: float, yaw: float | None) -> None:
        """The setpoint in force from now: ``tgt`` at vehicle time ``stamp``, moving at ``vel``."""
        self.setpoint = tgt
        self.setpoint_vel = vel
        self.setpoint_time = stamp
        if not self.status.armed:
            self.target = tgt.copy()
        if yaw is not None:
            self.yaw = yaw
            self.has_yaw = True

    def _at_rest(self) -> bool:
        """On a fixed setpoint, and there: the step would leave the target as it is (a hover's
        every step; no numpy on the state's path)."""
        return not any(self.setpoint_vel.tolist()) and self.target.tolist() == self.setpoint.tolist()

    def check(self, frame: int, type_mask: int, x: float, y: float, z: float, yaw: float,
              velocity=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray] | Refused:
        """A setpoint's position and velocity (LOCAL_NED) if it is valid, else why not."""
        if type_mask & IGNORE_POSITION == IGNORE_POSITION:
            return Refused("setpoint refused: position fields ignored")
        vals = (x, y, z)
        if not all(math.isfinite(v) for v in vals):
            return Refused("setpoint refused: NaN/inf")
        p = self.state.position
        if frame == M.MAV_FRAME_LOCAL_NED:
            tgt = np.array(vals, dtype=np.float64)
        elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
            tgt = p + np.array(vals)
        elif frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            yw = float(self.state.euler[2])
            c, s = math.cos(yw), math.sin(yw)
            tgt = p + np.array([c * x - s * y, s * x + c * y, z])
        else:
            return Refused(f"setpoint refused: frame {frame} unsupported")
        breach = geofence_breach(self.params, self.status.home, tgt)
        if breach is not None:
            return Refused(("outside geofence: " if "GF_RADIUS" in breach else "refused: ") + breach)
        vel = np.zeros(3)
        if frame == M.MAV_FRAME_LOCAL_NED and type_mask & IGNORE_VELOCITY != IGNORE_VELOCITY:
            if not all(math.isfinite(v) for v in velocity):
                return Refused("setpoint refused: NaN/inf velocity")
            vel = np.array(velocity, dtype=np.float64)
        return tgt, vel

    def accept(self, frame: int, type_mask: int, x: float, y: float, z: float, yaw: float,
               velocity=(0.0, 0.0, 0.0), time_boot_ms: int = 0) -> Refused | None:
        """Validate and fly a position setpoint (with optional velocity: a moving target); None
        when accepted, else why not."""
        checked = self.check(frame, type_mask, x, y, z, yaw, velocity)
        if isinstance(checked, Refused):
            return checked
        tgt, vel = checked
        heading = None
        if math.isfinite(yaw) and not type_mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            heading = math.atan2(math.sin(yaw), math.cos(yaw))
        self.since_arm = True
        now = self.state.sim_time_s
        stamp = time_boot_ms / 1000.0
        if now < stamp <= now + SETPOINT_AHEAD_MAX_S:  # a stream ahead of the clock: wait for its time
            q = self.queued
            i = len(q)
            while i and q[i - 1][0] >= stamp:  # in stamp order (a stream's come in order: no search)
                i -= 1
            if i < len(q) and q[i][0] == stamp:
                q[i] = (stamp, tgt, vel, heading)  # the same instant again: the newer one
            else:
                q.insert(i, (stamp, tgt, vel, heading))
            del q[:max(0, len(q) - SETPOINT_QUEUE_MAX)]
            return None
        if 0 < stamp <= now:  # for a time that has come: extrapolated from then, later ones still wait
            while self.queued and self.queued[0][0] <= stamp:
                del self.queued[0]
        else:  # unstamped (or too far ahead): from now, and a stream's queue is over
            stamp = now
            self.queued.clear()
        self._fly(tgt, vel, stamp, heading)
        return None

    def lander_target(self) -> np.ndarray:
        return np.array([self.state.position[0], self.state.position[1], self.status.home[2]])
