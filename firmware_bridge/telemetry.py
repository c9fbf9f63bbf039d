"""The firmware's telemetry: what ground stations and the API link read, at rates set by
parameters or MAV_CMD_SET_MESSAGE_INTERVAL, batched into few datagrams."""

from __future__ import annotations

import math
import time

from firmware_bridge.commands import MODES
from mavlink_links import HOME_ALT_M, Encoded, mavlink, ned_to_latlon

TELEMETRY_FLUSH_S = 0.01
MSG = mavlink  # short alias for message ids below
DEFAULT_INTERVAL_PARAM = {
    MSG.MAVLINK_MSG_ID_ATTITUDE: "TEL_RATE_ATT",
    MSG.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "TEL_RATE_ATT",
    MSG.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "TEL_RATE_POS",
    MSG.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "TEL_RATE_POS",
    MSG.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "TEL_RATE_ACT",
    MSG.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: "TEL_RATE_ACT",
    MSG.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: "TEL_RATE_TGT",
    MSG.MAVLINK_MSG_ID_HEARTBEAT: None,  # 1 Hz of vehicle time, as PX4
    MSG.MAVLINK_MSG_ID_GPS_RAW_INT: "TEL_RATE_HUD",
    MSG.MAVLINK_MSG_ID_VFR_HUD: "TEL_RATE_HUD",
    MSG.MAVLINK_MSG_ID_BATTERY_STATUS: "TEL_RATE_SYS",
    MSG.MAVLINK_MSG_ID_SYS_STATUS: "TEL_RATE_SYS",
    MSG.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "TEL_RATE_SYS",
    MSG.MAVLINK_MSG_ID_HOME_POSITION: "TEL_RATE_SYS",
}
"""Message id -> the parameter holding its rate (None: a fixed rate, :data:`FIXED_INTERVAL_S`)."""
FIXED_INTERVAL_S = {MSG.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
HEALTH_BITS = (MSG.MAV_SYS_STATUS_SENSOR_3D_GYRO | MSG.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
               MSG.MAV_SYS_STATUS_SENSOR_3D_MAG | MSG.MAV_SYS_STATUS_SENSOR_GPS |
               MSG.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | MSG.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION |
               MSG.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | MSG.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL |
               MSG.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | MSG.MAV_SYS_STATUS_SENSOR_BATTERY)
"""The simulated sensors and controllers: present, enabled, healthy while the simulator is heard
(the magnetometer is the model's heading; ground stations' health checks expect it)."""
BATTERY_VOLTAGE_V = 12.6
"""An honest constant: the simulation models no battery, so a full 3S pack (the AR.Drone 2.0's
11.1 V, 1000 mAh) at a fixed voltage, current and charge unknown (-1), as MAVLink allows."""
GPS_FIX_3D, GPS_SATELLITES, GPS_HDOP = 3, 12, 0.8
"""The fixed-home GPS's fix: 3D, from the simulator's position (no GPS error is modelled)."""


class RateSchedule:
    """When each telemetry message is next due, on one time base (sim or wall seconds)."""

    def __init__(self) -> None:
        self.next_send: dict[int, float] = {}
        self.next_any = 0.0

    def reset(self, mid: int | None = None, t: float = 0.0) -> None:
        """A rate changed: recompute (``mid`` due at ``t``)."""
        if mid is not None:
            self.next_send[mid] = t
        self.next_any = 0.0

    def due(self, t: float, interval_s, mids) -> list[int]:
        if t + 1e-9 < self.next_any:
            return []
        out = []
        next_any = math.inf
        for mid in mids:
            iv = interval_s(mid)
            if iv is None or iv < 0:
                continue
            nxt = self.next_send.get(mid, 0.0)
            if t + 1e-9 >= nxt:
                nxt = max(nxt + iv, t) if t - nxt < iv else t + iv
                self.next_send[mid] = nxt
                out.append(mid)
            next_any = min(next_any, nxt)
        self.next_any = next_any
        return out


class Telemetry:
    """Mixed into :class:`firmware_bridge.vehicle.Firmware`."""

    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | \
            mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        if self.sim_lost or not self.sim_ever:
            status = mavlink.MAV_STATE_CRITICAL if self.sim_lost else mavlink.MAV_STATE_BOOT
        elif self.failsafe_active:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                 MODES[self.mode], status, 3)

    def interval_s(self, mid: int) -> float | None:
        if mid in self.intervals:
            return self.intervals[mid]
        if mid in FIXED_INTERVAL_S:
            return FIXED_INTERVAL_S[mid]
        pname = DEFAULT_INTERVAL_PARAM.get(mid)
        if pname is None:
            return None
        hz = self.params[pname]
        return -1.0 if hz <= 0 else 1.0 / hz

    def send_telemetry(self, wall: float | None = None) -> None:
        """Due telemetry, one datagram per client link: in sim time (each step), or in wall time
        (``wall``: now) while sim time stalls, so ground stations keep seeing the vehicle."""
        schedule, t = (self.schedule, self.sim_time_s) if wall is None else (self.wall_schedule, wall)
        due = schedule.due(t, self.interval_s, DEFAULT_INTERVAL_PARAM)
        if due:
            self._send_all([self.build_message(mid) for mid in due])

    def _send_all(self, msgs) -> None:
        """Queue telemetry for every client; :meth:`flush_telemetry` sends it.

        Each datagram wakes a client process, which costs far more than the bytes (~0.1 ms per
        wake-up on this VM), so telemetry leaves in batches: to ground stations at most every
        TELEMETRY_FLUSH_S of wall clock (a lockstep flight at 50x real time would otherwise
        send a datagram per step), to API links inside the next state datagram.
        """
        if msgs:
            self._tel_queue.extend(msgs)
            if len(self._tel_queue) > 64:
                self.flush_telemetry()

    def flush_telemetry(self) -> None:
        if not self._tel_queue:
            return
        msgs, self._tel_queue = self._tel_queue, []
        self._last_flush_wall = time.monotonic()
        for link in self.gcs_links:  # framed per link: each counts its own sequence
            link.send_batch(msgs)
        self._api_tel_queue.extend(msgs)

    def telemetry_builders(self) -> dict:
        M = mavlink
        return {
            M.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            M.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.attitude_quaternion,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position,
            M.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self.position_target_msg,
            M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self.servo_output,
            M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self.actuator_output,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_raw,
            M.MAVLINK_MSG_ID_VFR_HUD: self.vfr_hud,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self.battery_status,
        }

    def build_message(self, mid: int):
        b = self._builders.get(mid)
        return None if b is None else b()

    def sys_status(self):
        """Sensor health, the geofence (healthy: inside it) and the pre-arm check (healthy: armable),
        each present, enabled and healthy as PX4 reports them (MAVSDK's health and is_armable,
        MAVProxy's fence status read these bits)."""
        M = mavlink
        present = HEALTH_BITS | M.MAV_SYS_STATUS_GEOFENCE | M.MAV_SYS_STATUS_PREARM_CHECK
        healthy = 0 if self.sim_lost or not self.sim_ever else HEALTH_BITS
        if self.inside_geofence():
            healthy |= M.MAV_SYS_STATUS_GEOFENCE
        if self.armed or not self.prearm_failure():
            healthy |= M.MAV_SYS_STATUS_PREARM_CHECK
        return Encoded(M.MAVLink_sys_status_message, present, present, healthy, 0, int(BATTERY_VOLTAGE_V * 1000),
                       -1, -1, 0, 0, 0, 0, 0, 0)

    def inside_geofence(self) -> bool:
        p = self.state.position
        return (math.hypot(p[0] - self.home[0], p[1] - self.home[1]) <= self.params["GF_RADIUS"]
                and self.height() <= self.params["GF_MAX_ALT"])

    def gps_raw(self):
        s = self.state
        lat, lon = ned_to_latlon(s.position[0], s.position[1])
        speed = math.hypot(s.velocity[0], s.velocity[1])
        cog = int((math.degrees(math.atan2(s.velocity[1], s.velocity[0])) % 360) * 100) if speed > 0.05 else 65535
        alt = HOME_ALT_M + self.height()
        return Encoded(mavlink.MAVLink_gps_raw_int_message, max(s.time_usec, 0), GPS_FIX_3D, int(round(lat * 1e7)),
                       int(round(lon * 1e7)), int(round(alt * 1000)), int(GPS_HDOP * 100), int(GPS_HDOP * 100),
                       int(round(speed * 100)), cog, GPS_SATELLITES)

    def vfr_hud(self):
        s = self.state
        speed = math.hypot(s.velocity[0], s.velocity[1])
        heading = int(math.degrees(s.euler[2]) % 360)
        throttle = int(round(float(sum(self.pwm)) / 4)) if self.armed else 0  # PWM % is throttle %
        return Encoded(mavlink.MAVLink_vfr_hud_message, speed, speed, heading, throttle,
                       HOME_ALT_M + self.height(), -float(s.velocity[2]))

    def battery_status(self):
        cells = [int(BATTERY_VOLTAGE_V * 1000 / 3)] * 3 + [65535] * 7
        return Encoded(mavlink.MAVLink_battery_status_message, 0, mavlink.MAV_BATTERY_FUNCTION_ALL,
                       mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, -1, -1, -1, -1)

    def attitude(self):
        s = self.state
        return Encoded(mavlink.MAVLink_attitude_message, self.time_boot_ms(), *(float(v) for v in s.euler),
                                                *(float(v) for v in s.rates))

    def attitude_quaternion(self):
        s = self.state
        return Encoded(mavlink.MAVLink_attitude_quaternion_message, self.time_boot_ms(),
                       *(float(v) for v in s.quaternion), *(float(v) for v in s.rates), [0.0] * 4)

    def local_position(self):
        s = self.state
        return Encoded(mavlink.MAVLink_local_position_ned_message, self.time_boot_ms(), *(float(v) for v in s.position),
                                                          *(float(v) for v in s.velocity))

    def global_position(self):
        s = self.state
        lat, lon = ned_to_latlon(s.position[0], s.position[1])
        rel = self.home[2] - s.position[2]
        hdg = int((math.degrees(s.euler[2]) % 360) * 100)
        return Encoded(mavlink.MAVLink_global_position_int_message,
            self.time_boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((HOME_ALT_M + rel) * 1000)), int(round(rel * 1000)),
            *(int(round(v * 100)) for v in s.velocity), hdg)

    def home_position(self):
        lat, lon = ned_to_latlon(self.home[0], self.home[1])
        return Encoded(mavlink.MAVLink_home_position_message, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                     int(HOME_ALT_M * 1000), float(self.home[0]), float(self.home[1]),
                                                     float(self.home[2]), [1.0, 0, 0, 0], 0, 0, 0, 0)

    def position_target_msg(self):
        """The target in force: position, velocity (a moving target's feed-forward) and yaw."""
        M = mavlink
        mask = (M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE |
                M.POSITION_TARGET_TYPEMASK_AZ_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
        if self.mode == "AUTO.LAND":
            t, v = self.lander_target(), (0.0, 0.0, self.lander.descent_speed_mps)
        else:
            t, v = self.target, self.target_velocity()
        return Encoded(M.MAVLink_position_target_local_ned_message, self.time_boot_ms(), M.MAV_FRAME_LOCAL_NED, mask,
                       float(t[0]), float(t[1]), float(t[2]), float(v[0]), float(v[1]), float(v[2]), 0, 0, 0,
                       float(self.target_yaw), 0)

    def servo_output(self):
        us = [int(1000 + 10 * p) if self.armed else 0 for p in self.pwm] + [0] * 12
        return Encoded(mavlink.MAVLink_servo_output_raw_message, int(self.sim_time_s * 1e6) & 0xFFFFFFFF, 0, *us)

    def actuator_output(self):
        vals = [float(p) if self.armed else 0.0 for p in self.pwm] + [0.0] * 28
        return Encoded(mavlink.MAVLink_actuator_output_status_message, max(self.state.time_usec, 0), 4, vals)

    def extended_sys_state(self):
        M = mavlink
        if self.landed or not self.armed:
            ls = M.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == "AUTO.TAKEOFF":
            ls = M.MAV_LANDED_STATE_TAKEOFF
        elif self.mode == "AUTO.LAND":
            ls = M.MAV_LANDED_STATE_LANDING
        else:
            ls = M.MAV_LANDED_STATE_IN_AIR
        return Encoded(M.MAVLink_extended_sys_state_message, M.MAV_VTOL_STATE_MC, ls)

    def autopilot_version(self):
        M = mavlink
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED |
                M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
        return M.MAVLink_autopilot_version_message(caps, 0x01000000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1,
                                                   [0] * 18)
