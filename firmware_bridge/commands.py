"""The commander: MAVLink commands, modes, arming, parameters, the offboard setpoint rule, and the
flight phases of the baseline's modes (takeoff done, RTL's climb-return-land) — what a ground
station asks of the vehicle, each answered with COMMAND_ACK or the PARAM protocol.

A part (:mod:`firmware_bridge.status`): it owns the vehicle's status (armed, mode, landed,
failsafe), reads the vehicle's state, moves the setpoints and configures the baseline
controllers; what it has to say goes into the :class:`~firmware_bridge.status.Outbox` it is
handed.  Whether the companion is alive is an input of each call (the loop's watchdog knows).
"""

from __future__ import annotations

import math
import time

import numpy as np

from firmware_bridge.controller import CascadedController, LandingController
from firmware_bridge.mission import Mission, takeoff_done
from firmware_bridge.params import Params
from firmware_bridge.setpoints import Setpoints
from firmware_bridge.status import Outbox, VehicleState, VehicleStatus
from mavlink_links import HOME_ALT_M, PX4_MAIN_AUTO, VEHICLE_SYSID, latlon_to_ned, mavlink, px4_custom_mode
from mavlink_links.ids import PX4_MODES

M = mavlink
MODES = {name: px4_custom_mode(main, sub) for name, (main, sub) in PX4_MODES.items()}
MODE_BY_CUSTOM = {v: k for k, v in MODES.items()}
COMPANION_MODES = ("OFFBOARD", "AUTO.LOITER")
BASELINE_MODES = ("AUTO.LAND", "AUTO.TAKEOFF", "AUTO.RTL")
"""Modes the baseline flies by itself (a ground station taking over holds where they were)."""
FORCE_MAGIC = 21196.0
"""MAV_CMD_COMPONENT_ARM_DISARM param2: arm past the pre-arm checks / disarm in the air."""
FRESH_STATE_S = 0.5
"""Arming needs a vehicle state this recent (wall clock)."""


def prearm_failure(state: VehicleState, status: VehicleStatus, params: Params, now_wall: float) -> str:
    """Why arming would be refused now ("" = armable): SYS_STATUS's PREARM_CHECK bit says the same."""
    if not (status.sim_ever and now_wall - state.wall < FRESH_STATE_S):
        return "no fresh vehicle state"
    cos_tilt = math.cos(state.euler[0]) * math.cos(state.euler[1])
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
    if status.height(state) < 0.15 and tilt > params["COM_ARM_TILT"]:
        return f"tilted {tilt:.0f} deg > COM_ARM_TILT {params['COM_ARM_TILT']:g}"
    return ""


def companion_flies(status: VehicleStatus, params: Params) -> bool:
    """The companion's motor commands fly the vehicle (its modes and a mission between takeoff and
    landing, CTRL_SRC 0, armed)."""
    return status.armed and params["CTRL_SRC"] == 0 and (
        status.mode in COMPANION_MODES or (status.mode == "AUTO.MISSION" and status.mission_phase == "fly"))


def baseline_lands(status: VehicleStatus) -> bool:
    """The baseline's lander flies: AUTO.LAND, or a mission's land item."""
    return status.mode == "AUTO.LAND" or (status.mode == "AUTO.MISSION" and status.mission_phase == "land")


def baseline_takes_off(status: VehicleStatus) -> bool:
    """The baseline climbs from the ground: AUTO.TAKEOFF, or a mission's takeoff item."""
    return status.mode == "AUTO.TAKEOFF" or (status.mode == "AUTO.MISSION" and status.mission_phase == "takeoff")


def command_ack(msg, result: int):
    return M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())


class Commander:
    def __init__(self, params: Params, state: VehicleState, status: VehicleStatus, setpoints: Setpoints,
                 pid: CascadedController, lander: LandingController, mission: Mission | None = None):
        self.params = params
        self.mission = mission if mission is not None else Mission(params, state, status, setpoints, pid, lander)
        self.state = state
        self.status = status
        self.setpoints = setpoints
        self.pid = pid
        self.lander = lander
        self.takeoff_alt = params["MIS_TAKEOFF_ALT"]
        self.rtl_phase = "climb"
        self.last_setpoint_wall = -1e9
        """The offboard setpoint stream's last arrival (wall clock)."""
        self.offboard_pending: tuple | None = None
        """The stream's latest outside OFFBOARD: flown when OFFBOARD starts."""
        self._pending_told = False

    # ------------------------------------------------------------------ messages
    def handle(self, msg, companion_alive: bool, out: Outbox) -> bool:
        """One ground-station message; False if it is not the commander's."""
        t = msg.get_type()
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            self.command(msg, command_params(msg), companion_alive, out)
        elif t == "SET_MODE":
            mode = MODE_BY_CUSTOM.get(msg.custom_mode)
            if mode is None:
                out.warn(f"mode {msg.custom_mode:#x} unsupported")
            else:
                self.set_mode(mode, True, companion_alive, out)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self.offboard_setpoint(msg, out)
        elif t == "PARAM_REQUEST_LIST":
            for name in self.params.order:
                out.reply(self.param_value(name))
        elif t == "PARAM_REQUEST_READ":
            self.param_read(msg, out)
        elif t == "PARAM_SET":
            self.param_set(msg, out)
        else:
            return False
        return True

    def param_value(self, name: str):
        return M.MAVLink_param_value_message(name.encode(), self.params[name], M.MAV_PARAM_TYPE_REAL32,
                                             len(self.params.order), self.params.index(name))

    def param_read(self, msg, out: Outbox) -> None:
        order = self.params.order
        name = _param_name(msg.param_id)
        by_index = 0 <= msg.param_index < len(order)
        if name in self.params.specs:
            out.reply(self.param_value(name))
        elif by_index:
            out.reply(self.param_value(order[msg.param_index]))
        else:
            out.warn(f"param {name or msg.param_index}: unknown")

    def param_set(self, msg, out: Outbox) -> None:
        name = _param_name(msg.param_id)
        try:
            self.params.set(name, msg.param_value)
        except KeyError:
            out.warn(f"param {name}: unknown, refused")
            return
        except ValueError as exc:
            out.warn(f"refused {exc}"[:50])
            out.reply(self.param_value(name))
            return
        if name == "MIS_TAKEOFF_ALT":
            self.takeoff_alt = self.params[name]
        if name == "LND_SPEED":
            self.lander.descent_speed_mps = self.params[name]
        out.param_changed(name)
        out.broadcast(self.param_value(name))

    def offboard_setpoint(self, msg, out: Outbox) -> None:
        """An offboard setpoint (PX4's rule): flown in OFFBOARD (and by the baseline in POSCTL, our
        setpoint-driven position mode); in other modes it is only the latest of the stream that
        OFFBOARD needs to start, and flown once OFFBOARD begins."""
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        args = (msg.coordinate_frame, msg.type_mask, msg.x, msg.y, msg.z, msg.yaw, (msg.vx, msg.vy, msg.vz),
                msg.time_boot_ms)
        status = self.status
        if not status.armed or status.mode in ("OFFBOARD", "POSCTL"):
            if self.accept(args, out):
                self.last_setpoint_wall = time.monotonic()
            return
        checked = self.setpoints.check(*args[:6], velocity=args[6])
        if isinstance(checked, str):
            out.warn(checked)
            return
        self.last_setpoint_wall = time.monotonic()
        self.offboard_pending = args
        if not self._pending_told:
            self._pending_told = True
            out.text(f"setpoint kept for OFFBOARD (not flown in {status.mode})")

    def accept(self, args: tuple, out: Outbox) -> bool:
        refused = self.setpoints.accept(*args)
        if refused is not None:
            out.warn(refused)
        return refused is None

    # ------------------------------------------------------------------ commands
    def command(self, msg, p: list[float], companion_alive: bool, out: Outbox) -> None:
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        cmd = msg.command

        def ack(ok: bool) -> None:
            out.reply(command_ack(msg, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED))

        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if _is(p[0], 1.0):
                ok, why = self.arm(out, force=_is(p[1], FORCE_MAGIC))
                ack(ok)
                if not ok:
                    out.warn(f"arming refused: {why}")
            elif _is(p[0], 0.0):
                if self.status.armed and not self.status.landed and not _is(p[1], FORCE_MAGIC):
                    ack(False)
                    out.warn("disarm refused: in air (land first)")
                else:
                    self.disarm("by command", out)
                    ack(True)
            else:
                ack(False)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            main, sub = int(finite_or(p[1], 0)), int(finite_or(p[2], 0))
            mode = MODE_BY_CUSTOM.get(px4_custom_mode(main, sub))
            if mode is None and main == PX4_MAIN_AUTO and sub == 0:
                mode = "AUTO.LOITER"
            if mode is None:
                out.reply(command_ack(msg, M.MAV_RESULT_UNSUPPORTED))
                out.warn(f"mode {main}/{sub} unsupported")
            else:
                ack(self.set_mode(mode, True, companion_alive, out))
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            self.takeoff(p[6], ack, out)
        elif cmd in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_DO_LAND_START):  # MAVProxy's `land` sends DO_LAND_START
            ack(self.set_mode("AUTO.LAND", True, companion_alive, out))
        elif cmd == M.MAV_CMD_DO_REPOSITION:
            self.reposition(msg, p, ack, companion_alive, out)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ack(self.set_mode("AUTO.RTL", True, companion_alive, out))
        elif cmd == M.MAV_CMD_MISSION_START:  # param1: the first item (PX4's), else the one in force
            first = p[0]
            if math.isfinite(first) and 0 < first < len(self.mission.items) and self.status.mode != "AUTO.MISSION":
                self.mission.current = int(first)
            ack(self.set_mode("AUTO.MISSION", True, companion_alive, out))
        elif cmd == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            ack(self.mission.set_current(int(finite_or(p[0], -1)), out))
        else:
            out.reply(command_ack(msg, M.MAV_RESULT_UNSUPPORTED))

    def takeoff(self, altitude: float, ack, out: Outbox) -> None:
        alt = self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(altitude) else float(altitude)
        if alt > HOME_ALT_M - 50:  # an AMSL altitude (PX4's convention)
            alt -= HOME_ALT_M
        if not (0.3 <= alt <= self.params["GF_MAX_ALT"]):
            ack(False)
            out.warn(f"takeoff refused: altitude {alt:.1f} m")
            return
        if not self.status.armed:
            ack(False)
            out.warn("takeoff refused: disarmed")
            return
        self.takeoff_alt = alt
        self.setpoints.hold_at(np.array([self.state.position[0], self.state.position[1], self.status.home[2] - alt]))
        self.pid.reset()
        self.set_mode("AUTO.TAKEOFF", True, False, out)
        ack(True)

    def reposition(self, msg, p: list[float], ack, companion_alive: bool, out: Outbox) -> None:
        """MAV_CMD_DO_REPOSITION (MAVSDK's goto_location): hold at a global position in AUTO.LOITER,
        as PX4 does; lat/lon as COMMAND_INT's degE7 or COMMAND_LONG's degrees, altitude AMSL
        (MAV_FRAME_GLOBAL) or above home (..._RELATIVE_ALT); a NaN yaw keeps the heading."""
        if not self.status.armed or self.status.landed:
            ack(False)
            out.warn("reposition refused: not flying")
            return
        lat, lon, alt = p[4], p[5], p[6]
        if msg.get_type() == "COMMAND_INT":
            lat, lon = lat / 1e7, lon / 1e7
        frame = getattr(msg, "frame", M.MAV_FRAME_GLOBAL)
        relative = frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if not all(math.isfinite(v) for v in (lat, lon, alt)):
            ack(False)
            out.warn("reposition refused: NaN/inf position")
            return
        north, east = latlon_to_ned(lat, lon)
        height = alt if relative else alt - HOME_ALT_M
        yaw = math.radians(p[3]) if math.isfinite(p[3]) else float("nan")
        mask = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
            M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | (0 if math.isfinite(yaw) else M.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        if not self.set_mode("AUTO.LOITER", True, companion_alive, out):
            ack(False)
            return
        ack(self.accept((M.MAV_FRAME_LOCAL_NED, mask, north, east, self.status.home[2] - height, yaw), out))

    # ------------------------------------------------------------------ arming and modes
    def arm(self, out: Outbox, force: bool = False) -> tuple[bool, str]:
        status, sp = self.status, self.setpoints
        if status.armed:
            return True, ""
        why = prearm_failure(self.state, status, self.params, time.monotonic())
        if why and not force:
            return False, why
        on_ground = status.height(self.state) < 0.15
        status.armed = True
        status.failsafe = False
        status.landed = on_ground
        self.pid.reset()
        if on_ground or not sp.since_arm:
            sp.hold_at(self.state.position)
        # an airborne (held) start keeps a setpoint given before arming, exactly (no ramp)
        sp.setpoint_time = self.state.sim_time_s
        sp.target = sp.setpoint.copy()
        sp.yaw = float(self.state.euler[2])
        sp.has_yaw = False
        out.text("armed")
        out.status_changed()
        return True, ""

    def disarm(self, why: str, out: Outbox) -> None:
        status = self.status
        if not status.armed:
            return
        status.armed = False
        self.setpoints.since_arm = False
        self.offboard_pending = None
        if status.landed:  # the target in force is where it landed, not the last airborne setpoint
            self.setpoints.hold_here(np.array([self.state.position[0], self.state.position[1], status.home[2]]))
        if status.mode == "AUTO.MISSION":
            self.mission.disarmed(out)
        if status.mode in ("AUTO.LAND", "AUTO.TAKEOFF", "AUTO.MISSION"):
            status.mode = "POSCTL"
        out.text(f"disarmed ({why})")
        out.status_changed()  # motors off now, not at the simulator's re-publish

    def set_mode(self, mode: str, announce: bool, companion_alive: bool, out: Outbox) -> bool:
        status, sp = self.status, self.setpoints
        if mode not in MODES:
            return False
        if mode == status.mode:
            return True
        if mode == "AUTO.MISSION":
            refused = self.mission.refusal(companion_alive)
            if refused is not None:
                out.warn(refused)
                return False
        if mode in COMPANION_MODES and status.armed and self.params["CTRL_SRC"] == 0 and not companion_alive:
            if not status.landed:
                out.warn(f"{mode} refused: no companion")
                return False
        if mode == "OFFBOARD" and status.armed:
            if time.monotonic() - self.last_setpoint_wall > self.params["COM_OF_LOSS_T"]:
                out.warn(f"OFFBOARD refused: no setpoint stream (none in COM_OF_LOSS_T "
                         f"{self.params['COM_OF_LOSS_T']:g} s)")
                return False
        if mode == "AUTO.RTL":
            if not status.armed or status.landed:
                out.warn("AUTO.RTL refused: not flying")
                return False
            self.rtl_phase = "climb"
            height = max(status.height(self.state), self.params["RTL_RETURN_ALT"])
            sp.hold_at(np.array([self.state.position[0], self.state.position[1], status.home[2] - height]))
        if mode == "AUTO.LAND":
            self.lander.begin(status.home[2], self.params["LND_SPEED"])
        if mode == "AUTO.TAKEOFF" and status.mode != "AUTO.TAKEOFF":
            self.pid.reset()
        if mode in COMPANION_MODES or mode in ("POSCTL", "AUTO.MISSION"):
            status.failsafe = False  # a ground station took control back
            if status.mode in BASELINE_MODES or baseline_lands(status) or baseline_takes_off(status):
                climbing = baseline_takes_off(status)
                sp.hold_here(sp.target.copy() if climbing else self.state.position.copy())
        was_companion = status.mode in COMPANION_MODES or status.mode == "AUTO.MISSION"
        if (mode in COMPANION_MODES or mode == "AUTO.MISSION") != was_companion and not sp.has_yaw:
            sp.yaw = float(self.state.euler[2])  # PX4: hold the heading the new controller found
        if status.mode == "AUTO.MISSION":
            self.mission.leave(out)
        status.mode = mode
        self._pending_told = False
        if mode == "OFFBOARD" and self.offboard_pending is not None:  # the stream's latest: flown from now
            pending, self.offboard_pending = self.offboard_pending, None
            self.accept(pending, out)
        if announce:
            out.text(f"mode {mode}")
        out.status_changed()  # clients see the change now, not at the next 1 Hz beat
        if mode == "AUTO.MISSION":
            then = self.mission.begin(out)
            if then is not None:
                self.set_mode(then, True, companion_alive, out)
        return True

    def failsafe(self, out: Outbox) -> None:
        """The companion is lost: land (FS_ACTION 0) or return (1) with the baseline."""
        status = self.status
        if status.failsafe or not status.armed:
            return
        status.failsafe = True
        rtl = self.params["FS_ACTION"] == 1 and not status.landed
        out.text(f"failsafe: companion lost, {'returning' if rtl else 'landing'}", M.MAV_SEVERITY_CRITICAL)
        self.set_mode("AUTO.RTL" if rtl else "AUTO.LAND", False, False, out)

    # ------------------------------------------------------------------ flight phases, each new step
    def step(self, companion_alive: bool, out: Outbox) -> None:
        status, s = self.status, self.state
        if status.height(s) > 0.15 and status.armed:
            status.landed = False
        if status.mode == "AUTO.TAKEOFF" and status.armed:
            if takeoff_done(s, status.home[2] - self.takeoff_alt):
                out.text("takeoff complete")
                nxt = "AUTO.LOITER" if (self.params["CTRL_SRC"] == 1 or companion_alive) else "POSCTL"
                self.setpoints.hold_at(self.setpoints.target.copy())
                self.set_mode(nxt, True, companion_alive, out)
        if status.mode == "AUTO.RTL" and status.armed:
            self.return_to_launch_step(out)
        if status.mode == "AUTO.MISSION" and status.armed:
            then = self.mission.step(companion_alive, out)
            if then is not None:
                self.set_mode(then, True, companion_alive, out)

    def return_to_launch_step(self, out: Outbox) -> None:
        """AUTO.RTL, flown by the baseline as PX4's navigator does: climb to RTL_RETURN_ALT (or
        stay higher), fly home at that height, then land."""
        s, home, sp = self.state, self.status.home, self.setpoints
        if self.rtl_phase == "climb" and abs(s.position[2] - sp.setpoint[2]) < 0.1:
            self.rtl_phase = "return"
            sp.hold_at(np.array([home[0], home[1], sp.setpoint[2]]))
        elif self.rtl_phase == "return" and np.linalg.norm(s.position[:2] - home[:2]) < 0.15 \
                and np.linalg.norm(s.velocity) < 0.3:
            out.text("home reached: landing")
            self.set_mode("AUTO.LAND", True, False, out)


def command_params(msg) -> list[float]:
    """COMMAND_LONG's param1..7, or COMMAND_INT's param1..4 and x, y, z."""
    if msg.get_type() == "COMMAND_INT":
        return [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
    return [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return str(raw).rstrip("\x00").strip()


def _is(v: float, x: float) -> bool:
    return math.isfinite(v) and abs(v - x) < 1e-3


def finite_or(v: float, default: float) -> float:
    """A command parameter, or ``default`` where it is NaN (MAVLink's "unset")."""
    return v if math.isfinite(v) else default
