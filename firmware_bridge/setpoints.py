"""The firmware's setpoints: validation (finite, geofence, floor), frames, and the target in
force, which moves toward the last accepted setpoint at a limited speed."""

from __future__ import annotations

import math

import numpy as np

from mavlink_links import mavlink


class Setpoints:
    """Mixed into :class:`firmware_bridge.vehicle.Firmware`."""

    def hold_at(self, position: np.ndarray) -> None:
        """A fixed setpoint (no velocity), from now."""
        self.setpoint = np.asarray(position, dtype=np.float64).copy()
        self.setpoint_vel = np.zeros(3)
        self.setpoint_time = self.sim_time_s

    def desired_target(self) -> np.ndarray:
        """The setpoint extrapolated to now with its velocity (a moving target streamed by a GCS)."""
        return self.setpoint + self.setpoint_vel * max(0.0, self.sim_time_s - self.setpoint_time)

    def advance_target(self) -> None:
        """Move the target in force toward the desired target at <= TGT_SPEED_MAX (+ its own speed)."""
        dt = self.sim_time_s - self.prev_sim_time
        self.prev_sim_time = self.sim_time_s
        if dt <= 0:
            return
        desired = self.desired_target()
        delta = desired - self.target
        dist = math.sqrt(float(delta @ delta))
        step = (self.params["TGT_SPEED_MAX"] + math.sqrt(float(self.setpoint_vel @ self.setpoint_vel))) * dt
        self.target = desired if dist <= step else self.target + delta * (step / dist)

    def check_setpoint(self, frame: int, type_mask: int, x: float, y: float, z: float, yaw: float,
                       velocity=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray] | None:
        """A setpoint's position and velocity (LOCAL_NED) if it is valid, else None and a
        STATUSTEXT that names the limit it broke."""
        M = mavlink
        ignore_pos = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | \
            M.POSITION_TARGET_TYPEMASK_Z_IGNORE
        if type_mask & ignore_pos == ignore_pos:
            self.statustext("setpoint refused: position fields ignored", M.MAV_SEVERITY_WARNING)
            return None
        vals = (x, y, z)
        if not all(math.isfinite(v) for v in vals):
            self.statustext("setpoint refused: NaN/inf", M.MAV_SEVERITY_WARNING)
            return None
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
            self.statustext(f"setpoint refused: frame {frame} unsupported", M.MAV_SEVERITY_WARNING)
            return None
        height = self.home[2] - tgt[2]
        radius = math.hypot(tgt[0] - self.home[0], tgt[1] - self.home[1])
        limits = self.params
        if height < limits["GF_FLOOR"]:
            self.statustext(f"refused: {height:.2f} m below GF_FLOOR {limits['GF_FLOOR']:g} m", M.MAV_SEVERITY_WARNING)
            return None
        if height > limits["GF_MAX_ALT"]:
            self.statustext(f"refused: {height:.1f} m > GF_MAX_ALT {limits['GF_MAX_ALT']:g} m", M.MAV_SEVERITY_WARNING)
            return None
        if radius > limits["GF_RADIUS"]:
            self.statustext(f"outside geofence: {radius:.1f} m > GF_RADIUS {limits['GF_RADIUS']:g} m",
                            M.MAV_SEVERITY_WARNING)
            return None
        ignore_vel = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
            M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
        vel = np.zeros(3)
        if frame == M.MAV_FRAME_LOCAL_NED and type_mask & ignore_vel != ignore_vel:
            if not all(math.isfinite(v) for v in velocity):
                self.statustext("setpoint refused: NaN/inf velocity", M.MAV_SEVERITY_WARNING)
                return None
            vel = np.array(velocity, dtype=np.float64)
        return tgt, vel

    def accept_setpoint(self, frame: int, type_mask: int, x: float, y: float, z: float, yaw: float,
                        velocity=(0.0, 0.0, 0.0), time_boot_ms: int = 0) -> bool:
        """Validate and fly a position setpoint (with optional velocity: a moving target)."""
        checked = self.check_setpoint(frame, type_mask, x, y, z, yaw, velocity)
        if checked is None:
            return False
        tgt, vel = checked
        self.setpoint = tgt
        self.setpoint_vel = vel
        stamp = time_boot_ms / 1000.0
        self.setpoint_time = stamp if 0 < stamp <= self.sim_time_s + 1.0 else self.sim_time_s
        self.setpoint_since_arm = True
        if not self.armed:
            self.target = tgt.copy()
        if math.isfinite(yaw) and not type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            self.target_yaw = math.atan2(math.sin(yaw), math.cos(yaw))
            self.setpoint_has_yaw = True
        return True

    def lander_target(self) -> np.ndarray:
        return np.array([self.state.position[0], self.state.position[1], self.home[2]])
