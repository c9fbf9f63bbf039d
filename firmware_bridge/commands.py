"""The firmware's command side: MAVLink commands, modes, arming, parameters (what a ground
station asks of the vehicle, each answered with COMMAND_ACK or the PARAM protocol)."""

from __future__ import annotations

import math
import time

import numpy as np

from mavlink_links import HOME_ALT_M, PX4_MAIN_AUTO, VEHICLE_SYSID, UdpLink, latlon_to_ned, mavlink, px4_custom_mode
from mavlink_links.ids import PX4_MODES

MODES = {name: px4_custom_mode(main, sub) for name, (main, sub) in PX4_MODES.items()}
MODE_BY_CUSTOM = {v: k for k, v in MODES.items()}
COMPANION_MODES = ("OFFBOARD", "AUTO.LOITER")


class Commands:
    """Mixed into :class:`firmware_bridge.vehicle.Firmware`."""

    def on_client(self, link: UdpLink, msg) -> None:
        t = msg.get_type()
        handler = getattr(self, f"msg_{t.lower()}", None)
        if handler is not None:
            try:
                handler(link, msg)
            except (ValueError, TypeError, OverflowError) as exc:  # malformed fields: drop, keep flying
                self.events.append(f"dropped {t}: {exc}")

    def msg_heartbeat(self, link, msg) -> None:
        pass

    def msg_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            link.send(mavlink.MAVLink_timesync_message(int(time.monotonic() * 1e9), msg.ts1))

    def msg_mission_request_list(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", 0)
        link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, mtype))

    def msg_param_request_list(self, link, msg) -> None:
        for name in self.params.order:
            link.send(self.param_value(name))

    def msg_param_request_read(self, link, msg) -> None:
        name = _param_name(msg.param_id)
        if msg.param_index >= 0 and msg.param_index < len(self.params.order) and not name:
            name = self.params.order[msg.param_index]
        if name in self.params.specs:
            link.send(self.param_value(name))
        elif msg.param_index >= 0 and msg.param_index < len(self.params.order):
            link.send(self.param_value(self.params.order[msg.param_index]))
        else:
            self.statustext(f"param {name or msg.param_index}: unknown", mavlink.MAV_SEVERITY_WARNING)

    def msg_param_set(self, link, msg) -> None:
        name = _param_name(msg.param_id)
        try:
            self.params.set(name, msg.param_value)
        except KeyError:
            self.statustext(f"param {name}: unknown, refused", mavlink.MAV_SEVERITY_WARNING)
            return
        except ValueError as exc:
            self.statustext(f"refused {exc}"[:50], mavlink.MAV_SEVERITY_WARNING)
            link.send(self.param_value(name))
            return
        if name == "MIS_TAKEOFF_ALT":
            self.takeoff_alt = self.params[name]
        if name == "LND_SPEED":
            self.lander.descent_speed_mps = self.params[name]
        self.schedule.reset()  # a rate parameter may have changed
        self.wall_schedule.reset()
        self.broadcast(self.param_value(name))

    def param_value(self, name: str):
        return mavlink.MAVLink_param_value_message(name.encode(), self.params[name], mavlink.MAV_PARAM_TYPE_REAL32,
                                                   len(self.params.order), self.params.index(name))

    def msg_set_mode(self, link, msg) -> None:
        mode = MODE_BY_CUSTOM.get(msg.custom_mode)
        if mode is None:
            self.statustext(f"mode {msg.custom_mode:#x} unsupported", mavlink.MAV_SEVERITY_WARNING)
            return
        self.set_mode(mode, announce=True)

    def msg_set_position_target_local_ned(self, link, msg) -> None:
        """An offboard setpoint (PX4's rule): flown in OFFBOARD (and by the baseline in POSCTL, our
        setpoint-driven position mode); in other modes it is only the latest of the stream that
        OFFBOARD needs to start, and flown once OFFBOARD begins."""
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        args = (msg.coordinate_frame, msg.type_mask, msg.x, msg.y, msg.z, msg.yaw, (msg.vx, msg.vy, msg.vz),
                msg.time_boot_ms)
        if not self.armed or self.mode in ("OFFBOARD", "POSCTL"):
            if self.accept_setpoint(*args):
                self.last_setpoint_wall = time.monotonic()
            return
        if self.check_setpoint(*args[:6], velocity=args[6]) is not None:
            self.last_setpoint_wall = time.monotonic()
            self.offboard_pending = args
            if not self._pending_told:
                self._pending_told = True
                self.statustext(f"setpoint kept for OFFBOARD (not flown in {self.mode})")

    def msg_command_long(self, link, msg) -> None:
        self.handle_command(link, msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                        msg.param7])

    def msg_command_int(self, link, msg) -> None:
        self.handle_command(link, msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z])

    def ack(self, link, msg, result: int) -> None:
        link.send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))

    def handle_command(self, link, msg, p: list[float]) -> None:
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        cmd = msg.command
        M = mavlink
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if _is(p[0], 1.0):
                ok, why = self.arm(force=_is(p[1], 21196.0))
                self.ack(link, msg, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)
                if not ok:
                    self.statustext(f"arming refused: {why}", M.MAV_SEVERITY_WARNING)
            elif _is(p[0], 0.0):
                if self.armed and not self.landed and not _is(p[1], 21196.0):
                    self.ack(link, msg, M.MAV_RESULT_DENIED)
                    self.statustext("disarm refused: in air (land first)", M.MAV_SEVERITY_WARNING)
                else:
                    self.disarm("by command")
                    self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
            else:
                self.ack(link, msg, M.MAV_RESULT_DENIED)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            custom = px4_custom_mode(int(_or(p[1], 0)), int(_or(p[2], 0)))
            mode = MODE_BY_CUSTOM.get(custom)
            if mode is None and int(_or(p[1], 0)) == PX4_MAIN_AUTO and int(_or(p[2], 0)) == 0:
                mode = "AUTO.LOITER"
            if mode is None:
                self.ack(link, msg, M.MAV_RESULT_UNSUPPORTED)
                self.statustext(f"mode {int(_or(p[1], 0))}/{int(_or(p[2], 0))} unsupported", M.MAV_SEVERITY_WARNING)
            else:
                ok = self.set_mode(mode, announce=True)
                self.ack(link, msg, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt = self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(p[6]) else float(p[6])
            if alt > HOME_ALT_M - 50:  # an AMSL altitude (PX4's convention)
                alt -= HOME_ALT_M
            if not (0.3 <= alt <= self.params["GF_MAX_ALT"]):
                self.ack(link, msg, M.MAV_RESULT_DENIED)
                self.statustext(f"takeoff refused: altitude {alt:.1f} m", M.MAV_SEVERITY_WARNING)
                return
            if not self.armed:
                self.ack(link, msg, M.MAV_RESULT_DENIED)
                self.statustext("takeoff refused: disarmed", M.MAV_SEVERITY_WARNING)
                return
            self.takeoff_alt = alt
            self.hold_at(np.array([self.state.position[0], self.state.position[1], self.home[2] - alt]))
            self.pid.reset()
            self.set_mode("AUTO.TAKEOFF", announce=True)
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
        elif cmd in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_DO_LAND_START):  # MAVProxy's `land` sends DO_LAND_START
            ok = self.set_mode("AUTO.LAND", announce=True)
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)
        elif cmd == M.MAV_CMD_DO_REPOSITION:
            self.do_reposition(link, msg, p)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ok = self.set_mode("AUTO.RTL", announce=True)
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval = int(_or(p[0], -1)), _or(p[1], 0.0)
            if mid < 0 or mid not in self._builders:
                self.ack(link, msg, M.MAV_RESULT_DENIED)
                return
            if interval < 0:
                self.intervals[mid] = -1.0
            elif interval == 0:
                self.intervals.pop(mid, None)
            else:
                self.intervals[mid] = interval / 1e6
            self.schedule.reset(mid, self.sim_time_s)
            self.wall_schedule.reset(mid, time.monotonic())
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(_or(p[0], -1))
            iv = self.interval_s(mid)
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
            link.send(M.MAVLink_message_interval_message(mid, -1 if iv is None or iv < 0 else int(iv * 1e6)))
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(_or(p[0], -1))
            built = self.build_message(mid)
            if built is None:
                self.ack(link, msg, M.MAV_RESULT_DENIED)
            else:
                self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
                for b in built if isinstance(built, list) else [built]:
                    link.send(b)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
            link.send(self.home_position())
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.ack(link, msg, M.MAV_RESULT_ACCEPTED)
            link.send(self.autopilot_version())
        else:
            self.ack(link, msg, M.MAV_RESULT_UNSUPPORTED)

    def do_reposition(self, link, msg, p: list[float]) -> None:
        """MAV_CMD_DO_REPOSITION (MAVSDK's goto_location): hold at a global position in AUTO.LOITER,
        as PX4 does; lat/lon as COMMAND_INT's degE7 or COMMAND_LONG's degrees, altitude AMSL
        (MAV_FRAME_GLOBAL) or above home (..._RELATIVE_ALT); a NaN yaw keeps the heading."""
        M = mavlink
        if not self.armed or self.landed:
            self.ack(link, msg, M.MAV_RESULT_DENIED)
            self.statustext("reposition refused: not flying", M.MAV_SEVERITY_WARNING)
            return
        lat, lon, alt = p[4], p[5], p[6]
        if msg.get_type() == "COMMAND_INT":
            lat, lon = lat / 1e7, lon / 1e7
        frame = getattr(msg, "frame", M.MAV_FRAME_GLOBAL)
        relative = frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if not all(math.isfinite(v) for v in (lat, lon, alt)):
            self.ack(link, msg, M.MAV_RESULT_DENIED)
            self.statustext("reposition refused: NaN/inf position", M.MAV_SEVERITY_WARNING)
            return
        north, east = latlon_to_ned(lat, lon)
        height = alt if relative else alt - HOME_ALT_M
        yaw = math.radians(p[3]) if math.isfinite(p[3]) else float("nan")
        mask = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
            M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | (0 if math.isfinite(yaw) else M.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        if not self.set_mode("AUTO.LOITER", announce=True):
            self.ack(link, msg, M.MAV_RESULT_DENIED)
            return
        ok = self.accept_setpoint(M.MAV_FRAME_LOCAL_NED, mask, north, east, self.home[2] - height, yaw)
        self.ack(link, msg, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)

    def arm(self, force: bool = False) -> tuple[bool, str]:
        if self.armed:
            return True, ""
        why = self.prearm_failure()
        if why and not force:
            return False, why
        on_ground = self.height() < 0.15
        self.armed = True
        self.failsafe_active = False
        self.landed = on_ground
        self.pid.reset()
        if on_ground or not self.setpoint_since_arm:
            self.setpoint = self.state.position.copy()
            self.setpoint_vel = np.zeros(3)
        # an airborne (held) start keeps a setpoint given before arming, exactly (no ramp)
        self.setpoint_time = self.sim_time_s
        self.target = self.setpoint.copy()
        self.target_yaw = float(self.state.euler[2])
        self.setpoint_has_yaw = False
        self.statustext("armed")
        self.broadcast(self.heartbeat())
        return True, ""

    def prearm_failure(self) -> str:
        """Why arming would be refused now ("" = armable): SYS_STATUS's PREARM_CHECK bit says the same."""
        if not (self.sim_ever and time.monotonic() - self.state.wall < 0.5):
            return "no fresh vehicle state"
        cos_tilt = math.cos(self.state.euler[0]) * math.cos(self.state.euler[1])
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
        if self.height() < 0.15 and tilt > self.params["COM_ARM_TILT"]:
            return f"tilted {tilt:.0f} deg > COM_ARM_TILT {self.params['COM_ARM_TILT']:g}"
        return ""

    def disarm(self, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self.setpoint_since_arm = False
        self.offboard_pending = None
        if self.landed:  # the target in force is where it landed, not the last airborne setpoint
            self.hold_at(np.array([self.state.position[0], self.state.position[1], self.home[2]]))
            self.target = self.setpoint.copy()
        if self.mode in ("AUTO.LAND", "AUTO.TAKEOFF"):
            self.mode = "POSCTL"
        self.statustext(f"disarmed ({why})")
        self.broadcast(self.heartbeat())
        self.answer_pending()  # motors off now, not at the simulator's re-publish

    def set_mode(self, mode: str, announce: bool) -> bool:
        if mode not in MODES:
            return False
        if mode == self.mode:
            return True
        if mode in COMPANION_MODES and self.armed and self.params["CTRL_SRC"] == 0 and not self.companion_alive():
            if not self.landed:
                self.statustext(f"{mode} refused: no companion", mavlink.MAV_SEVERITY_WARNING)
                return False
        if mode == "OFFBOARD" and self.armed:
            if time.monotonic() - self.last_setpoint_wall > self.params["COM_OF_LOSS_T"]:
                self.statustext(f"OFFBOARD refused: no setpoint stream (none in COM_OF_LOSS_T "
                                f"{self.params['COM_OF_LOSS_T']:g} s)", mavlink.MAV_SEVERITY_WARNING)
                return False
        if mode == "AUTO.RTL":
            if not self.armed or self.landed:
                self.statustext("AUTO.RTL refused: not flying", mavlink.MAV_SEVERITY_WARNING)
                return False
            self.rtl_phase = "climb"
            height = max(self.height(), self.params["RTL_RETURN_ALT"])
            self.hold_at(np.array([self.state.position[0], self.state.position[1], self.home[2] - height]))
        if mode == "AUTO.LAND":
            self.lander.reset()
            self.lander.ground_z_ned = self.home[2]
            self.lander.descent_speed_mps = self.params["LND_SPEED"]
        if mode == "AUTO.TAKEOFF" and self.mode != "AUTO.TAKEOFF":
            self.pid.reset()
        if mode in COMPANION_MODES or mode == "POSCTL":
            self.failsafe_active = False  # a ground station took control back
            if self.mode in ("AUTO.LAND", "AUTO.TAKEOFF", "AUTO.RTL"):
                self.hold_at(self.target.copy() if self.mode == "AUTO.TAKEOFF" else self.state.position.copy())
                self.target = self.setpoint.copy()
        if (mode in COMPANION_MODES) != (self.mode in COMPANION_MODES) and not self.setpoint_has_yaw:
            self.target_yaw = float(self.state.euler[2])  # PX4: hold the heading the new controller found
        self.mode = mode
        self._pending_told = False
        if mode == "OFFBOARD" and self.offboard_pending is not None:  # the stream's latest: flown from now
            pending, self.offboard_pending = self.offboard_pending, None
            self.accept_setpoint(*pending)
        if announce:
            self.statustext(f"mode {mode}")
        self.broadcast(self.heartbeat())  # clients see the change now, not at the next 1 Hz beat
        self.answer_pending()
        return True


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return str(raw).rstrip("\x00").strip()


def _is(v: float, x: float) -> bool:
    return math.isfinite(v) and abs(v - x) < 1e-3


def _or(v: float, default: float) -> float:
    return v if math.isfinite(v) else default
