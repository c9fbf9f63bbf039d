"""The vehicle's firmware: what every MAVLink client sees.

Identity: sysid 1, compid 1, MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 (MAVProxy and MAVSDK decode
flight modes only for PX4 and ArduPilot; PX4's custom-mode encoding is the one MAVSDK's
offboard/takeoff/land need).  Modes (PX4 main/sub mode, see ``MODES``):

=========== ================================ ==========================================
mode        who flies                        what
=========== ================================ ==========================================
POSCTL      firmware baseline (cascaded PID)  hold / fly to the target in force
OFFBOARD    companion (SAC) [CTRL_SRC=0]      fly to the target in force
AUTO.LOITER companion (SAC) [CTRL_SRC=0]      hold the target in force
AUTO.TAKEOFF firmware baseline                climb to MIS_TAKEOFF_ALT (or the command's),
                                              then AUTO.LOITER
AUTO.LAND   firmware baseline                 descend at LND_SPEED, touchdown, disarm
=========== ================================ ==========================================

Links: the HIL link to the simulator (bound on the HIL port), and client links that send to
ground stations (14550) and to the companion / API (14540).  API links also get the state at
the control rate (ODOMETRY) and the target in force (POSITION_TARGET_LOCAL_NED), and are
where SET_ACTUATOR_CONTROL_TARGET is accepted from.

Failsafe: armed, the companion in control, and no motor command for FS_TIMEOUT seconds (wall
clock, so it works in lockstep where sim time stops while we wait) -> AUTO.LAND flown by the
baseline, STATUSTEXT, disarm on the ground.  The companion coming back does not take over
until a ground station changes the mode.
"""

from __future__ import annotations

import math
import select
import signal
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge.controller import CascadedController, Gains, LandingController
from firmware_bridge.params import Params
from flightsim import constants as C
from flightsim.constants import GROUND_REST_Z_NED
from flightsim.frames import quaternion_to_euler
from mavlink_links import (
    FIRMWARE_COMPID,
    HIL_ARMED_FLAG,
    HOME_ALT_M,
    PX4_MAIN_AUTO,
    PX4_MODES,
    SIM_COMPID,
    VEHICLE_SYSID,
    Encoded,
    UdpLink,
    mavlink,
    ned_to_latlon,
    new_mav,
    pack_fast,
    pwm_to_hil,
    px4_custom_mode,
    quiet_gc,
)

MODES = {name: px4_custom_mode(main, sub) for name, (main, sub) in PX4_MODES.items()}
MODE_BY_CUSTOM = {v: k for k, v in MODES.items()}
COMPANION_MODES = ("OFFBOARD", "AUTO.LOITER")
TELEMETRY_FLUSH_S = 0.01
HIL_INPUT_IDS = frozenset({mavlink.MAVLINK_MSG_ID_ODOMETRY})  # HIL_STATE_QUATERNION is not decoded

MSG = mavlink  # short alias for message ids below
DEFAULT_INTERVAL_PARAM = {
    MSG.MAVLINK_MSG_ID_ATTITUDE: "TEL_RATE_ATT",
    MSG.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "TEL_RATE_ATT",
    MSG.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "TEL_RATE_POS",
    MSG.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "TEL_RATE_POS",
    MSG.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "TEL_RATE_ACT",
    MSG.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: "TEL_RATE_ACT",
    MSG.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: "TEL_RATE_TGT",
    MSG.MAVLINK_MSG_ID_SYS_STATUS: "TEL_RATE_SYS",
    MSG.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "TEL_RATE_SYS",
    MSG.MAVLINK_MSG_ID_HOME_POSITION: "TEL_RATE_SYS",
}


@dataclass
class FirmwareConfig:
    hil_port: int
    gcs_ports: list[int] = field(default_factory=lambda: [14550])
    api_ports: list[int] = field(default_factory=lambda: [14540])
    signing_key: bytes | None = None
    params: dict[str, float] = field(default_factory=dict)
    sim_lost_s: float = 1.0
    """Wall seconds without state before the simulator is reported lost."""
    gains: Gains = field(default_factory=Gains)


@dataclass
class State:
    time_usec: int = -1
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    euler: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rates: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wall: float = -1e9


class Firmware:
    def __init__(self, cfg: FirmwareConfig):
        self.cfg = cfg
        self.params = Params(cfg.params)
        key = cfg.signing_key
        self.hil = UdpLink.listen("hil", cfg.hil_port, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID))
        self.hil.lock_peer = True  # the first simulator to speak owns the HIL link
        self.clients: list[UdpLink] = []
        self.api: list[UdpLink] = []
        for p in cfg.gcs_ports:
            self.clients.append(UdpLink.send_to(f"gcs:{p}", p, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID, key)))
        for p in cfg.api_ports:
            link = UdpLink.send_to(f"api:{p}", p, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID, key))
            self.clients.append(link)
            self.api.append(link)
        self.gcs_links = [c for c in self.clients if c not in self.api]
        self.state = State()
        self.armed = False
        self.mode = "POSCTL"
        self.target = np.array([0.0, 0.0, GROUND_REST_Z_NED])  # target in force (rate-limited)
        self.setpoint = self.target.copy()  # last accepted setpoint (position at setpoint_time)
        self.setpoint_vel = np.zeros(3)  # its velocity: the target is extrapolated between setpoints
        self.setpoint_time = 0.0
        self.setpoint_since_arm = False
        self.target_yaw = 0.0
        self.home = np.array([0.0, 0.0, GROUND_REST_Z_NED])
        self.pid = CascadedController(gains=cfg.gains)
        self.lander = LandingController(controller=CascadedController(gains=cfg.gains))
        self.landed = True
        self.takeoff_alt = self.params["MIS_TAKEOFF_ALT"]
        self.pwm = np.zeros(4)
        self.motors_stopped = True
        self.pending_time_usec: int | None = None  # state awaiting the companion's answer
        self._telemetry_due = False  # this step's telemetry, sent after the motor command
        self.pending_wall = 0.0
        self.last_companion_cmd_wall = -1e9
        self.companion_cmds = 0
        self.failsafe_active = False
        self.sim_lost = False
        self.sim_ever = False
        self.intervals: dict[int, float] = {}  # msg id -> interval (s), overrides
        self.next_send: dict[int, float] = {}
        self._next_any = 0.0  # sim time of the next due telemetry message
        self._last_tel_wall = 0.0
        self._tel_queue: list = []
        self._api_tel_queue: list = []
        self._last_flush_wall = 0.0
        self._builders = self.telemetry_builders()  # message id -> builder, built once
        self.last_hb_wall = 0.0
        self.boot_wall = time.monotonic()
        self._stop = False
        self.events: list[str] = []
        self.prev_sim_time = 0.0
        # state-out -> motor-command-in latency (wall clock), reported as NAMED_VALUE_FLOAT
        self._state_sent_wall: dict[int, float] = {}
        self.latency_s: deque[float] = deque(maxlen=5000)
        self._last_latency_report = 0.0

    # ------------------------------------------------------------------ helpers
    @property
    def sim_time_s(self) -> float:
        return max(self.state.time_usec, 0) / 1e6

    def time_boot_ms(self) -> int:
        return int(self.sim_time_s * 1000)

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.events.append(text)
        msg = mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0)
        for link in self.clients:
            link.send(msg)

    def broadcast(self, msg) -> None:
        for link in self.clients:
            link.send(msg)

    def height(self) -> float:
        return self.home[2] - self.state.position[2]

    def companion_in_control(self) -> bool:
        return self.armed and self.mode in COMPANION_MODES and self.params["CTRL_SRC"] == 0

    def companion_alive(self) -> bool:
        return time.monotonic() - self.last_companion_cmd_wall < self.params["FS_TIMEOUT"]

    # ------------------------------------------------------------------ main loop
    def stop(self, *_args) -> None:
        self._stop = True

    def run(self, until=None) -> None:
        quiet_gc()
        socks = [self.hil.sock] + [c.sock for c in self.clients]
        by_fd = {self.hil.sock.fileno(): self.hil, **{c.sock.fileno(): c for c in self.clients}}
        while not self._stop and (until is None or not until()):
            timeout = 0.01 if self.pending_time_usec is not None else 0.05
            readable, _, _ = select.select(socks, [], [], timeout)
            for sock in readable:
                link = by_fd[sock.fileno()]
                for msg in link.receive(only=HIL_INPUT_IDS if link is self.hil else None):
                    if link is self.hil:
                        self.on_hil(msg)
                    else:
                        self.on_client(link, msg)
            self.housekeeping()
        for link in [self.hil, *self.clients]:
            link.close()

    def housekeeping(self) -> None:
        now = time.monotonic()
        # a state is out and its command on the way: only the failsafe checks below, the rest
        # would sit between the two (the 1 Hz report sorts the latency window)
        waiting = self.pending_time_usec is not None and now - self.pending_wall < 0.05
        if not waiting and self._tel_queue and now - self._last_flush_wall >= TELEMETRY_FLUSH_S:
            self.flush_telemetry()
        if not waiting and now - self.last_hb_wall >= 1.0:
            self.last_hb_wall = now
            self.broadcast(self.heartbeat())
            if self.latency_s:
                lat = sorted(self.latency_s)
                for name, q in ((b"LAT_P50_MS", 0.5), (b"LAT_P99_MS", 0.99)):
                    v = lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3
                    self.broadcast(mavlink.MAVLink_named_value_float_message(self.time_boot_ms(), name, v))
        if self.sim_ever and not self.sim_lost and now - self.state.wall > self.cfg.sim_lost_s:
            self.sim_lost = True
            self.hil.unlock()  # a restarted simulator may speak from another port
            self.statustext("simulator lost: no vehicle state", mavlink.MAV_SEVERITY_CRITICAL)
        if self.pending_time_usec is not None and now - self.pending_wall > self.params["FS_TIMEOUT"]:
            self.enter_failsafe()
            self.answer_state()
        elif (self.companion_in_control() and self.pending_time_usec is None
              and now - self.last_companion_cmd_wall > self.params["FS_TIMEOUT"]
              and now - self.state.wall < self.cfg.sim_lost_s and not self.landed):
            self.enter_failsafe()  # real-time mode: commands stopped arriving

    def enter_failsafe(self) -> None:
        if self.failsafe_active or not self.armed:
            return
        self.failsafe_active = True
        self.statustext("failsafe: companion lost, landing", mavlink.MAV_SEVERITY_CRITICAL)
        self.set_mode("AUTO.LAND", announce=False)

    # ------------------------------------------------------------------ HIL side
    def on_hil(self, msg) -> None:
        t = msg.get_type()
        if t != "ODOMETRY" or msg.get_srcSystem() != VEHICLE_SYSID or msg.get_srcComponent() != SIM_COMPID:
            return
        values = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed, *msg.q]
        if not math.isfinite(sum(values)):  # any NaN or inf (float32 values cannot overflow the sum)
            return
        s = self.state
        new_step = msg.time_usec != s.time_usec
        s.time_usec = msg.time_usec
        s.position = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        s.velocity = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        s.quaternion = np.array(msg.q, dtype=np.float64)
        s.euler = np.array(quaternion_to_euler(s.quaternion))
        s.rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
        now = s.wall = time.monotonic()
        if not self.sim_ever:
            self.sim_ever = True
            self.home = np.array([s.position[0], s.position[1], max(s.position[2], GROUND_REST_Z_NED)])
            if msg.quality != 100:  # airborne start: hold where it is
                self.target = s.position.copy()
                self.setpoint = s.position.copy()
                self.landed = False
            self.statustext("simulator connected")
        elif self.sim_lost:
            self.sim_lost = False
            self.statustext("simulator connected")
        if new_step:
            self.advance_target()
        # every state (a held or re-published one too) goes to the companion first, so it works
        # while we do the rest; target before state in one datagram: it answers the state with
        # the latest target, and repeats its answer for a repeated state
        batch = [self.position_target_msg(), msg]  # the simulator's float ODOMETRY, unchanged
        if self._api_tel_queue:  # telemetry rides along in the state datagram
            batch += self._api_tel_queue[-32:]
            self._api_tel_queue = []
        for link in self.api:
            link.send_batch(batch)
        self._state_sent_wall[s.time_usec] = now
        if len(self._state_sent_wall) > 64:
            self._state_sent_wall.pop(next(iter(self._state_sent_wall)))
        if new_step:
            self.update_mode_logic()
            self._telemetry_due = True
        elif now - self._last_tel_wall > 0.2:
            self.send_telemetry(held=True)  # sim time stands still (a held start): keep clients fed
        if self.companion_in_control():
            self.pending_time_usec = s.time_usec
            self.pending_wall = now
        else:
            self.answer_state()

    def _after_command(self) -> None:
        """Work off the control path, done once the simulator has its command: this step's
        telemetry (so it never sits between a state and its motor command)."""
        if self._telemetry_due:
            self._telemetry_due = False
            self.send_telemetry()
        if time.monotonic() - self._last_flush_wall >= TELEMETRY_FLUSH_S:
            self.flush_telemetry()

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

    def update_mode_logic(self) -> None:
        s = self.state
        if self.height() > 0.15 and self.armed:
            self.landed = False
        if self.mode == "AUTO.TAKEOFF" and self.armed:
            goal = self.home[2] - self.takeoff_alt
            if abs(s.position[2] - goal) < 0.1 and np.linalg.norm(s.velocity) < 0.3:
                self.statustext("takeoff complete")
                nxt = "AUTO.LOITER" if (self.params["CTRL_SRC"] == 1 or self.companion_alive()) else "POSCTL"
                self.hold_at(self.target.copy())
                self.set_mode(nxt, announce=True)

    def answer_state(self, companion_controls=None) -> None:
        """Send HIL_ACTUATOR_CONTROLS for the current state, then do the deferred work."""
        s = self.state
        self.pending_time_usec = None
        stopped = not self.armed
        if not self.armed:
            pwm = np.zeros(4)
        elif companion_controls is not None:
            pwm = C.action_to_pwm(np.asarray(companion_controls, dtype=np.float64))
        elif self.mode == "AUTO.LAND":
            pwm, cut = self.lander.update(s.position, s.velocity, s.euler, s.rates)
            if cut:
                self.landed = True
                self.disarm("landed")
                pwm, stopped = np.zeros(4), True
        elif self.landed and self.mode != "AUTO.TAKEOFF":
            pwm = np.zeros(4)  # armed on the ground: idle (Tr(0) per rotor, no lift)
        else:
            on_track = bool(np.allclose(self.target, self.desired_target()))
            pwm = self.pid.update(s.position, s.velocity, s.euler, s.rates, self.target,
                                  self.setpoint_vel if on_track else None)
        self.pwm = pwm
        self.motors_stopped = stopped
        controls = pwm_to_hil(pwm) + [0.0] * 12
        mode_flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (HIL_ARMED_FLAG if self.armed else 0)
        self.hil.send_raw(pack_fast(self.hil.mav, mavlink.MAVLink_hil_actuator_controls_message,
                                    max(s.time_usec, 0), controls, mode_flags, 0))
        self._after_command()

    # ------------------------------------------------------------------ client side
    def on_client(self, link: UdpLink, msg) -> None:
        t = msg.get_type()
        handler = getattr(self, f"msg_{t.lower()}", None)
        if handler is not None:
            try:
                handler(link, msg)
            except (ValueError, TypeError, OverflowError) as exc:  # malformed fields: drop, keep flying
                self.events.append(f"dropped {t}: {exc}")

    def msg_set_actuator_control_target(self, link: UdpLink, msg) -> None:
        if link not in self.api:
            return
        controls = list(msg.controls[:4])
        if not math.isfinite(sum(controls)):  # any NaN or inf
            return
        self.last_companion_cmd_wall = time.monotonic()
        self.companion_cmds += 1
        sent = self._state_sent_wall.pop(msg.time_usec, None)
        if sent is not None:
            self.latency_s.append(self.last_companion_cmd_wall - sent)
        if self.pending_time_usec is not None and msg.time_usec == self.pending_time_usec:
            self.answer_state(companion_controls=controls)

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
        self._next_any = 0.0  # a rate parameter may have changed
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
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        self.accept_setpoint(msg.coordinate_frame, msg.type_mask, msg.x, msg.y, msg.z, msg.yaw,
                             (msg.vx, msg.vy, msg.vz), msg.time_boot_ms)

    def msg_command_long(self, link, msg) -> None:
        self.handle_command(link, msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                        msg.param7])

    def msg_command_int(self, link, msg) -> None:
        self.handle_command(link, msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z])

    # ------------------------------------------------------------------ commands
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
            self.next_send[mid] = self.sim_time_s
            self._next_any = 0.0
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

    def arm(self, force: bool = False) -> tuple[bool, str]:
        if self.armed:
            return True, ""
        fresh = time.monotonic() - self.state.wall < 0.5 and self.sim_ever
        if not fresh and not force:
            return False, "no fresh vehicle state"
        cos_tilt = math.cos(self.state.euler[0]) * math.cos(self.state.euler[1])
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
        on_ground = self.height() < 0.15
        if on_ground and tilt > self.params["COM_ARM_TILT"] and not force:
            return False, f"tilted {tilt:.0f} deg"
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
        self.last_companion_cmd_wall = time.monotonic() if self.companion_alive() else -1e9
        self.statustext("armed")
        self.broadcast(self.heartbeat())
        return True, ""

    def disarm(self, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self.setpoint_since_arm = False
        self.pending_time_usec = None
        if self.mode in ("AUTO.LAND", "AUTO.TAKEOFF"):
            self.mode = "POSCTL"
        self.statustext(f"disarmed ({why})")
        self.broadcast(self.heartbeat())

    def set_mode(self, mode: str, announce: bool) -> bool:
        if mode not in MODES:
            return False
        if mode == self.mode:
            return True
        if mode in COMPANION_MODES and self.armed and self.params["CTRL_SRC"] == 0 and not self.companion_alive():
            if not self.landed:
                self.statustext(f"{mode} refused: no companion", mavlink.MAV_SEVERITY_WARNING)
                return False
        if mode == "AUTO.LAND":
            self.lander.reset()
            self.lander.ground_z_ned = self.home[2]
            self.lander.descent_speed_mps = self.params["LND_SPEED"]
        if mode == "AUTO.TAKEOFF" and self.mode != "AUTO.TAKEOFF":
            self.pid.reset()
        if mode in COMPANION_MODES or mode == "POSCTL":
            self.failsafe_active = False  # a ground station took control back
            if self.mode in ("AUTO.LAND", "AUTO.TAKEOFF"):
                self.hold_at(self.target.copy() if self.mode == "AUTO.TAKEOFF" else self.state.position.copy())
                self.target = self.setpoint.copy()
        if mode in COMPANION_MODES and self.companion_alive():
            # an alive companion gets at least half a timeout of grace to take the first state
            grace = time.monotonic() - 0.5 * self.params["FS_TIMEOUT"]
            self.last_companion_cmd_wall = max(self.last_companion_cmd_wall, grace)
        self.mode = mode
        if announce:
            self.statustext(f"mode {mode}")
        self.broadcast(self.heartbeat())  # clients see the change now, not at the next 1 Hz beat
        return True

    def accept_setpoint(self, frame: int, type_mask: int, x: float, y: float, z: float, yaw: float,
                        velocity=(0.0, 0.0, 0.0), time_boot_ms: int = 0) -> bool:
        """Validate and take a position setpoint (with optional velocity: a moving target)."""
        M = mavlink
        ignore_pos = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | \
            M.POSITION_TARGET_TYPEMASK_Z_IGNORE
        if type_mask & ignore_pos == ignore_pos:
            self.statustext("setpoint refused: position fields ignored", M.MAV_SEVERITY_WARNING)
            return False
        vals = (x, y, z)
        if not all(math.isfinite(v) for v in vals):
            self.statustext("setpoint refused: NaN/inf", M.MAV_SEVERITY_WARNING)
            return False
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
            return False
        height = self.home[2] - tgt[2]
        radius = math.hypot(tgt[0] - self.home[0], tgt[1] - self.home[1])
        if height < self.params["GF_FLOOR"]:
            self.statustext(f"setpoint refused: below floor ({height:.2f} m)", M.MAV_SEVERITY_WARNING)
            return False
        if height > self.params["GF_MAX_ALT"] or radius > self.params["GF_RADIUS"]:
            self.statustext("setpoint refused: outside geofence", M.MAV_SEVERITY_WARNING)
            return False
        ignore_vel = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
            M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
        vel = np.zeros(3)
        if frame == M.MAV_FRAME_LOCAL_NED and type_mask & ignore_vel != ignore_vel:
            if not all(math.isfinite(v) for v in velocity):
                self.statustext("setpoint refused: NaN/inf velocity", M.MAV_SEVERITY_WARNING)
                return False
            vel = np.array(velocity, dtype=np.float64)
        self.setpoint = tgt
        self.setpoint_vel = vel
        stamp = time_boot_ms / 1000.0
        self.setpoint_time = stamp if 0 < stamp <= self.sim_time_s + 1.0 else self.sim_time_s
        self.setpoint_since_arm = True
        if not self.armed:
            self.target = tgt.copy()
        if math.isfinite(yaw) and not type_mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            self.target_yaw = float(yaw)
        return True

    # ------------------------------------------------------------------ telemetry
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
        pname = DEFAULT_INTERVAL_PARAM.get(mid)
        if pname is None:
            return None
        hz = self.params[pname]
        return -1.0 if hz <= 0 else 1.0 / hz

    def send_telemetry(self, held: bool = False) -> None:
        """Due telemetry (intervals in sim time), one datagram per client link.

        ``held``: sim time is not advancing; send every enabled message now (5 Hz wall clock).
        """
        t = self.sim_time_s
        if held:
            self._last_tel_wall = time.monotonic()
            due = [self.build_message(mid) for mid in DEFAULT_INTERVAL_PARAM
                   if (iv := self.interval_s(mid)) is not None and iv >= 0]
            self._send_all(due)
            return
        if t + 1e-9 < self._next_any:
            return
        self._last_tel_wall = time.monotonic()
        due = []
        next_any = math.inf
        for mid in DEFAULT_INTERVAL_PARAM:
            iv = self.interval_s(mid)
            if iv is None or iv < 0:
                continue
            nxt = self.next_send.get(mid, 0.0)
            if t + 1e-9 >= nxt:
                nxt = max(nxt + iv, t) if t - nxt < iv else t + iv
                self.next_send[mid] = nxt
                due.append(self.build_message(mid))
            next_any = min(next_any, nxt)
        self._next_any = next_any
        self._send_all(due)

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
        gcs = self.gcs_links
        if self.cfg.signing_key is None and gcs:
            buf = b"".join(m.pack(gcs[0].mav) for m in msgs)
            for link in gcs:
                link.send_raw(buf)
        else:
            for link in gcs:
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
        }

    def build_message(self, mid: int):
        b = self._builders.get(mid)
        return None if b is None else b()

    def sys_status(self):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
                   mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
        healthy = 0 if self.sim_lost else sensors
        return Encoded(mavlink.MAVLink_sys_status_message, sensors, sensors, healthy, 0, 12600, -1, -1,
                       0, 0, 0, 0, 0, 0)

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
        M = mavlink
        mask = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE |
                M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE |
                M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE |
                M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
        t = self.lander_target() if self.mode == "AUTO.LAND" else self.target
        return Encoded(M.MAVLink_position_target_local_ned_message, self.time_boot_ms(), M.MAV_FRAME_LOCAL_NED, mask,
                                                           float(t[0]), float(t[1]), float(t[2]), 0, 0, 0, 0, 0, 0,
                                                           self.target_yaw, 0)

    def lander_target(self) -> np.ndarray:
        return np.array([self.state.position[0], self.state.position[1], self.home[2]])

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


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return str(raw).rstrip("\x00").strip()


def _is(v: float, x: float) -> bool:
    return math.isfinite(v) and abs(v - x) < 1e-3


def _or(v: float, default: float) -> float:
    return v if math.isfinite(v) else default


def main(cfg: FirmwareConfig) -> None:
    fw = Firmware(cfg)
    signal.signal(signal.SIGTERM, fw.stop)
    signal.signal(signal.SIGINT, fw.stop)
    fw.run()

