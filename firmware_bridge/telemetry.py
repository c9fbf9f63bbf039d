"""The firmware's telemetry: what ground stations and the API link read, at rates set by
parameters or MAV_CMD_SET_MESSAGE_INTERVAL, batched into few datagrams; and the requests that
only read (message intervals, REQUEST_MESSAGE, home, capabilities, TIMESYNC); the mission protocol is the
mission's (:mod:`firmware_bridge.mission`), MISSION_CURRENT goes out with the telemetry.

A part (:mod:`firmware_bridge.status`): it reads the vehicle's state and status, the setpoints
and the parameters it is given, owns its schedules and queues, and sends on the client links it
is given; its answers to requests go into the :class:`~firmware_bridge.status.Outbox`.
"""

from __future__ import annotations

import math
import time
from collections import deque

from firmware_bridge.commands import (
    MODES,
    baseline_lands,
    baseline_takes_off,
    command_ack,
    command_params,
    finite_or,
    prearm_failure,
)
from firmware_bridge.mission import Mission
from firmware_bridge.params import Params
from firmware_bridge.setpoints import Setpoints
from firmware_bridge.status import Outbox, VehicleState, VehicleStatus
from mavlink_links import HOME_ALT_M, VEHICLE_SYSID, Encoded, UdpLink, mavlink, ned_to_latlon

TELEMETRY_FLUSH_S = 0.01
API_BATCH_MOST = 32
"""Telemetry messages that ride along in a state datagram to the API links: the latest only (while
the simulator is silent, wall-clock telemetry would otherwise pile up for the next state)."""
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
    MSG.MAVLINK_MSG_ID_MISSION_CURRENT: "TEL_RATE_SYS",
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
TARGET_TYPE_MASK = (MSG.POSITION_TARGET_TYPEMASK_AX_IGNORE | MSG.POSITION_TARGET_TYPEMASK_AY_IGNORE |
                    MSG.POSITION_TARGET_TYPEMASK_AZ_IGNORE | MSG.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
"""POSITION_TARGET_LOCAL_NED's type mask: position, velocity and yaw in force."""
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
    def __init__(self, params: Params, state: VehicleState, status: VehicleStatus, setpoints: Setpoints,
                 gcs_links: list[UdpLink], api_links: list[UdpLink], mission: Mission | None = None):
        self.params = params
        self.mission = mission
        self.state = state
        self.status = status
        self.setpoints = setpoints
        self.gcs_links = gcs_links
        self.clients = [*gcs_links, *api_links]
        self.intervals: dict[int, float] = {}
        """Message id -> interval (s) set by MAV_CMD_SET_MESSAGE_INTERVAL (overrides the parameter)."""
        self.schedule = RateSchedule()  # telemetry due in sim time
        self.wall_schedule = RateSchedule()  # ... and in wall time, while sim time stalls
        self._queue: list = []
        self._api_queue: deque = deque(maxlen=API_BATCH_MOST)  # bounded: no state may come for a while
        self.last_flush_wall = 0.0
        self._builders = self.telemetry_builders()  # message id -> builder, built once

    # ------------------------------------------------------------------ requests
    def handle(self, msg, out: Outbox) -> bool:
        """A request that only reads; False if it is not telemetry's."""
        t = msg.get_type()
        if t == "TIMESYNC":
            if msg.tc1 == 0:
                out.reply(mavlink.MAVLink_timesync_message(int(time.monotonic() * 1e9), msg.ts1))
        elif t in ("COMMAND_LONG", "COMMAND_INT") and msg.command in TELEMETRY_COMMANDS:
            if msg.target_system in (0, VEHICLE_SYSID):
                self.command(msg, command_params(msg), out)
        else:
            return False
        return True

    def command(self, msg, p: list[float], out: Outbox) -> None:
        M = mavlink
        cmd = msg.command
        mid = int(finite_or(p[0], -1))
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            interval = finite_or(p[1], 0.0)
            if mid < 0 or mid not in self._builders:
                out.reply(command_ack(msg, M.MAV_RESULT_DENIED))
                return
            if interval < 0:
                self.intervals[mid] = -1.0
            elif interval == 0:
                self.intervals.pop(mid, None)
            else:
                self.intervals[mid] = interval / 1e6
            self.schedule.reset(mid, self.state.sim_time_s)
            self.wall_schedule.reset(mid, time.monotonic())
            out.reply(command_ack(msg, M.MAV_RESULT_ACCEPTED))
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            iv = self.interval_s(mid)
            out.reply(command_ack(msg, M.MAV_RESULT_ACCEPTED))
            out.reply(M.MAVLink_message_interval_message(mid, -1 if iv is None or iv < 0 else int(iv * 1e6)))
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            built = self.build_message(mid)
            if built is None:
                out.reply(command_ack(msg, M.MAV_RESULT_DENIED))
            else:
                out.reply(command_ack(msg, M.MAV_RESULT_ACCEPTED))
                for b in built if isinstance(built, list) else [built]:
                    out.reply(b)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            out.reply(command_ack(msg, M.MAV_RESULT_ACCEPTED))
            out.reply(self.home_position())
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            out.reply(command_ack(msg, M.MAV_RESULT_ACCEPTED))
            out.reply(self.autopilot_version())

    def params_changed(self) -> None:
        """A rate parameter may have changed: recompute when each message is due."""
        self.schedule.reset()
        self.wall_schedule.reset()

    def restart(self) -> None:
        """A new vehicle (the simulator restarted): its clock begins again."""
        self.schedule = RateSchedule()

    # ------------------------------------------------------------------ sending
    def heartbeat(self):
        st = self.status
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | \
            mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if st.armed else 0)
        if st.sim_lost or not st.sim_ever:
            system_status = mavlink.MAV_STATE_CRITICAL if st.sim_lost else mavlink.MAV_STATE_BOOT
        elif st.failsafe:
            system_status = mavlink.MAV_STATE_CRITICAL
        else:
            system_status = mavlink.MAV_STATE_ACTIVE if st.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                 MODES[st.mode], system_status, 3)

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

    def send_due(self, wall: float | None = None) -> None:
        """Due telemetry, one datagram per client link: in sim time (each step), or in wall time
        (``wall``: now) while sim time stalls, so ground stations keep seeing the vehicle."""
        schedule, t = (self.schedule, self.state.sim_time_s) if wall is None else (self.wall_schedule, wall)
        due = schedule.due(t, self.interval_s, DEFAULT_INTERVAL_PARAM)
        if due:
            self._send_all([self.build_message(mid) for mid in due])

    def _send_all(self, msgs) -> None:
        """Queue telemetry for every client; :meth:`flush` sends it.

        Each datagram wakes a client process, which costs far more than the bytes (~0.1 ms per
        wake-up on this VM), so telemetry leaves in batches: to ground stations at most every
        TELEMETRY_FLUSH_S of wall clock (a lockstep flight at 50x real time would otherwise
        send a datagram per step), to API links inside the next state datagram.
        """
        if msgs:
            self._queue.extend(msgs)
            if len(self._queue) > 64:
                self.flush()

    @property
    def queued(self) -> bool:
        return bool(self._queue)

    def flush(self) -> None:
        if not self._queue:
            return
        msgs, self._queue = self._queue, []
        self.last_flush_wall = time.monotonic()
        for link in self.gcs_links:  # framed per link: each counts its own sequence
            link.send_batch(msgs)
        self._api_queue.extend(msgs)

    def take_api_batch(self) -> list:
        """Telemetry for the API links, to ride along in the next state datagram."""
        if not self._api_queue:
            return []
        batch = list(self._api_queue)
        self._api_queue.clear()
        return batch

    def broadcast(self, msg) -> None:
        """Send now to every client, after the telemetry queued before it (a queued heartbeat
        must not arrive after the one that announces a change)."""
        self.flush()
        for link in self.clients:
            link.send(msg)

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
            M.MAVLINK_MSG_ID_MISSION_CURRENT: self.mission_current,
        }

    def build_message(self, mid: int):
        b = self._builders.get(mid)
        return None if b is None else b()

    def mission_current(self):
        if self.mission is None:
            return mavlink.MAVLink_mission_current_message(0, 65535, mavlink.MISSION_STATE_NO_MISSION, 2)
        return self.mission.mission_current_msg()

    def sys_status(self):
        """Sensor health, the geofence (healthy: inside it) and the pre-arm check (healthy: armable),
        each present, enabled and healthy as PX4 reports them (MAVSDK's health and is_armable,
        MAVProxy's fence status read these bits)."""
        M = mavlink
        present = HEALTH_BITS | M.MAV_SYS_STATUS_GEOFENCE | M.MAV_SYS_STATUS_PREARM_CHECK
        healthy = 0 if self.status.sim_lost or not self.status.sim_ever else HEALTH_BITS
        if self.inside_geofence():
            healthy |= M.MAV_SYS_STATUS_GEOFENCE
        if self.status.armed or not prearm_failure(self.state, self.status, self.params, time.monotonic()):
            healthy |= M.MAV_SYS_STATUS_PREARM_CHECK
        return Encoded(M.MAVLink_sys_status_message, present, present, healthy, 0, int(BATTERY_VOLTAGE_V * 1000),
                       -1, -1, 0, 0, 0, 0, 0, 0)

    def inside_geofence(self) -> bool:
        p, home = self.state.position, self.status.home
        return (math.hypot(p[0] - home[0], p[1] - home[1]) <= self.params["GF_RADIUS"]
                and self.status.height(self.state) <= self.params["GF_MAX_ALT"])

    def gps_raw(self):
        s = self.state
        lat, lon = ned_to_latlon(s.position[0], s.position[1])
        speed = math.hypot(s.velocity[0], s.velocity[1])
        cog = int((math.degrees(math.atan2(s.velocity[1], s.velocity[0])) % 360) * 100) if speed > 0.05 else 65535
        alt = HOME_ALT_M + self.status.height(self.state)
        return Encoded(mavlink.MAVLink_gps_raw_int_message, max(s.time_usec, 0), GPS_FIX_3D, int(round(lat * 1e7)),
                       int(round(lon * 1e7)), int(round(alt * 1000)), int(GPS_HDOP * 100), int(GPS_HDOP * 100),
                       int(round(speed * 100)), cog, GPS_SATELLITES)

    def vfr_hud(self):
        s = self.state
        speed = math.hypot(s.velocity[0], s.velocity[1])
        heading = int(math.degrees(s.euler[2]) % 360)
        throttle = int(round(float(sum(self.status.pwm)) / 4)) if self.status.armed else 0  # PWM % is throttle %
        return Encoded(mavlink.MAVLink_vfr_hud_message, speed, speed, heading, throttle,
                       HOME_ALT_M + self.status.height(s), -float(s.velocity[2]))

    def battery_status(self):
        cells = [int(BATTERY_VOLTAGE_V * 1000 / 3)] * 3 + [65535] * 7
        return Encoded(mavlink.MAVLink_battery_status_message, 0, mavlink.MAV_BATTERY_FUNCTION_ALL,
                       mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, -1, -1, -1, -1)

    def attitude(self):
        s = self.state
        return Encoded(mavlink.MAVLink_attitude_message, s.time_boot_ms(), *(float(v) for v in s.euler),
                                                *(float(v) for v in s.rates))

    def attitude_quaternion(self):
        s = self.state
        return Encoded(mavlink.MAVLink_attitude_quaternion_message, s.time_boot_ms(),
                       *(float(v) for v in s.quaternion), *(float(v) for v in s.rates), [0.0] * 4)

    def local_position(self):
        s = self.state
        return Encoded(mavlink.MAVLink_local_position_ned_message, s.time_boot_ms(), *(float(v) for v in s.position),
                                                          *(float(v) for v in s.velocity))

    def global_position(self):
        s = self.state
        lat, lon = ned_to_latlon(s.position[0], s.position[1])
        rel = self.status.home[2] - s.position[2]
        hdg = int((math.degrees(s.euler[2]) % 360) * 100)
        return Encoded(mavlink.MAVLink_global_position_int_message,
            s.time_boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((HOME_ALT_M + rel) * 1000)), int(round(rel * 1000)),
            *(int(round(v * 100)) for v in s.velocity), hdg)

    def home_position(self):
        home = self.status.home
        lat, lon = ned_to_latlon(home[0], home[1])
        return Encoded(mavlink.MAVLink_home_position_message, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                     int(HOME_ALT_M * 1000), float(home[0]), float(home[1]),
                                                     float(home[2]), [1.0, 0, 0, 0], 0, 0, 0, 0)

    def position_target_msg(self):
        """The target in force: position, velocity (a moving target's feed-forward) and yaw (it
        goes with every state, so plain floats: no numpy scalar per field)."""
        sp = self.setpoints
        if baseline_lands(self.status):
            t, v = sp.lander_target().tolist(), (0.0, 0.0, self.params["LND_SPEED"])
        else:
            t, v = sp.target.tolist(), sp.target_velocity().tolist()
        return Encoded(mavlink.MAVLink_position_target_local_ned_message, self.state.time_boot_ms(),
                       mavlink.MAV_FRAME_LOCAL_NED, TARGET_TYPE_MASK, float(t[0]), float(t[1]), float(t[2]),
                       float(v[0]), float(v[1]), float(v[2]), 0, 0, 0, float(sp.yaw), 0)

    def servo_output(self):
        us = [int(1000 + 10 * p) if self.status.armed else 0 for p in self.status.pwm] + [0] * 12
        return Encoded(mavlink.MAVLink_servo_output_raw_message, int(self.state.sim_time_s * 1e6) & 0xFFFFFFFF, 0, *us)

    def actuator_output(self):
        vals = [float(p) if self.status.armed else 0.0 for p in self.status.pwm] + [0.0] * 28
        return Encoded(mavlink.MAVLink_actuator_output_status_message, max(self.state.time_usec, 0), 4, vals)

    def extended_sys_state(self):
        M = mavlink
        st = self.status
        if st.landed or not st.armed:
            ls = M.MAV_LANDED_STATE_ON_GROUND
        elif baseline_takes_off(st):
            ls = M.MAV_LANDED_STATE_TAKEOFF
        elif baseline_lands(st):
            ls = M.MAV_LANDED_STATE_LANDING
        else:
            ls = M.MAV_LANDED_STATE_IN_AIR
        return Encoded(M.MAVLink_extended_sys_state_message, M.MAV_VTOL_STATE_MC, ls)

    def autopilot_version(self):
        M = mavlink
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED |
                M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT)
        return M.MAVLink_autopilot_version_message(caps, 0x01000000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1,
                                                   [0] * 18)


TELEMETRY_COMMANDS = frozenset({
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_GET_HOME_POSITION, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})
"""Commands that only read: telemetry answers them, the commander never sees them."""

