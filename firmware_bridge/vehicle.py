"""The vehicle's firmware: what every MAVLink client sees.

Identity: sysid 1, compid 1, MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 (MAVProxy and MAVSDK decode
flight modes only for PX4 and ArduPilot; PX4's custom-mode encoding is the one MAVSDK's
offboard/takeoff/land need).  Modes (PX4 main/sub mode, see ``MODES``):

============ ================================ ==========================================
mode         who flies                        what
============ ================================ ==========================================
POSCTL       firmware baseline (cascaded PID) hold / fly to the setpoint in force (our
                                              setpoint-driven position mode: no sticks)
OFFBOARD     companion (SAC) [CTRL_SRC=0]     fly the setpoint stream; needs a setpoint
                                              within COM_OF_LOSS_T to start, holds
                                              (AUTO.LOITER) when the stream stops
AUTO.LOITER  companion (SAC) [CTRL_SRC=0]     hold; MAV_CMD_DO_REPOSITION moves the hold
                                              point (setpoints are not flown here, as PX4)
AUTO.TAKEOFF firmware baseline                climb to MIS_TAKEOFF_ALT (or the command's),
                                              then AUTO.LOITER
AUTO.RTL     firmware baseline                climb to RTL_RETURN_ALT, fly home, land
AUTO.LAND    firmware baseline                descend at LND_SPEED, touchdown, disarm
============ ================================ ==========================================

Links: the HIL link to the simulator (bound on the HIL port, only the simulator's identity
heard), and client links that send to ground stations (14550) and to the companion / API
(14540).  API links also get the state at the control rate (ODOMETRY) and the target in force
(POSITION_TARGET_LOCAL_NED), and are where SET_ACTUATOR_CONTROL_TARGET is accepted from: only
from the companion's identity (sysid 1, compid 191), from one address at a time, and only
finite; the plan in its controls[4:8] (the companion's action for the next step) is passed
to the simulator in HIL_ACTUATOR_CONTROLS.controls[4:8] (NaN: none), which flies it when the
next command is lost or late.  When the motors of the previous step were not the companion's
(a handover), the state datagram also carries that step's HIL_ACTUATOR_CONTROLS, so the
companion's previous-action input is the action last flown, as in training.

The job of each part: :mod:`~firmware_bridge.commands` (commands, modes, arming, parameters),
:mod:`~firmware_bridge.setpoints`, :mod:`~firmware_bridge.telemetry`,
:mod:`~firmware_bridge.failsafe` (the companion-loss rule); this module is the loop that
ties them to the simulator's states.
"""

from __future__ import annotations

import math
import select
import signal
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge.commands import COMPANION_MODES, MODE_BY_CUSTOM, MODES, Commands
from firmware_bridge.controller import CascadedController, Gains, LandingController
from firmware_bridge.failsafe import Clock, CompanionWatchdog, LossRule
from firmware_bridge.params import Params
from firmware_bridge.setpoints import Setpoints
from firmware_bridge.telemetry import TELEMETRY_FLUSH_S, RateSchedule, Telemetry
from flightsim import constants as C
from flightsim.constants import GROUND_REST_Z_NED
from flightsim.frames import quaternion_to_euler
from mavlink_links import (
    COMPANION_COMPID,
    DEFAULT_API_PORT,
    DEFAULT_GCS_PORT,
    FIRMWARE_COMPID,
    HIL_ARMED_FLAG,
    NO_PLAN,
    SIM_COMPID,
    VEHICLE_SYSID,
    UdpLink,
    frame_message,
    mavlink,
    new_mav,
    pack_fast,
    pwm_to_hil,
    quiet_gc,
)
from mavlink_links.stats import Window

__all__ = ["Firmware", "FirmwareConfig", "MODES", "MODE_BY_CUSTOM", "COMPANION_MODES", "main"]

HIL_INPUT_IDS = frozenset({mavlink.MAVLINK_MSG_ID_ODOMETRY})  # HIL_STATE_QUATERNION is not decoded
STALL_S = 0.1
"""Wall seconds without a new sim step before telemetry falls back to wall-clock rates."""
COMMAND_WAIT_S = 0.05
"""A state's command is expected within this: until then only the failsafe check runs between
them; after it, telemetry goes out without waiting for the command."""
EVENTS_KEPT = 256
"""STATUSTEXTs kept in memory (``events``, for in-process tests and logs): the latest only."""
PEER_SILENT_S = 1.0
"""A companion address silent this long may be replaced (the companion restarted)."""


@dataclass
class FirmwareConfig:
    hil_port: int
    gcs_ports: list[int] = field(default_factory=lambda: [DEFAULT_GCS_PORT])
    api_ports: list[int] = field(default_factory=lambda: [DEFAULT_API_PORT])
    signing_key: bytes | None = None
    params: dict[str, float] = field(default_factory=dict)
    sim_lost_s: float = 1.0
    """Wall seconds without state before the simulator is reported lost."""
    lockstep: bool = True
    """The simulator steps only on our answers (``uav sim --lockstep``, its default): the
    companion-loss rule reads vehicle time and FS_LOCKSTEP_T (:mod:`firmware_bridge.failsafe`)."""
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


class Firmware(Commands, Setpoints, Telemetry):
    def __init__(self, cfg: FirmwareConfig):
        self.cfg = cfg
        self.params = Params(cfg.params)
        key = cfg.signing_key
        self.hil = UdpLink.listen("hil", cfg.hil_port, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID),
                                  lock_peer=True, trusted=(VEHICLE_SYSID, SIM_COMPID))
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
        self.setpoint_has_yaw = False  # else: hold the heading the controller in charge took over with
        self.last_setpoint_wall = -1e9  # the offboard setpoint stream's last arrival (wall clock)
        self.offboard_pending: tuple | None = None  # its latest, outside OFFBOARD: flown when OFFBOARD starts
        self._pending_told = False
        self.rtl_phase = "climb"
        self.home = np.array([0.0, 0.0, GROUND_REST_Z_NED])
        self.pid = CascadedController(gains=cfg.gains)
        self.lander = LandingController(controller=CascadedController(gains=cfg.gains))
        self.landed = True
        self.takeoff_alt = self.params["MIS_TAKEOFF_ALT"]
        self.pwm = np.zeros(4)
        self.pending_time_usec: int | None = None  # state awaiting the companion's answer
        self.pending_wall = 0.0
        self._telemetry_due = False  # this step's telemetry, sent after the motor command
        self.watchdog = CompanionWatchdog()
        self.companion_addr: dict[str, tuple] = {}  # API link name -> the companion's address
        self._refused_reported = 0
        self._last_refusal_report = -1e9
        self.last_answer_companion = False  # who flew the last answered step
        self._handover_report: tuple | None = None  # HIL_ACTUATOR_CONTROLS for the companion
        self.failsafe_active = False
        self.sim_lost = False
        self.sim_ever = False
        self.intervals: dict[int, float] = {}  # msg id -> interval (s), overrides
        self.schedule = RateSchedule()  # telemetry due in sim time
        self.wall_schedule = RateSchedule()  # ... and in wall time, while sim time stalls
        self._last_step_wall = 0.0
        self._tel_queue: list = []
        self._api_tel_queue: list = []
        self._last_flush_wall = 0.0
        self._builders = self.telemetry_builders()  # message id -> builder, built once
        self.last_hb_wall = 0.0
        self.boot_wall = time.monotonic()
        self._stop = False
        self.events: deque[str] = deque(maxlen=EVENTS_KEPT)
        self.prev_sim_time = 0.0
        # state-out -> motor-command-in latency (wall clock), reported as NAMED_VALUE_FLOAT
        self._state_sent_wall: dict[int, float] = {}
        self.latency_s = Window()
        # our own processing per step (arrival -> send: the state to the companion, its command to
        # the simulator) in CPU time, apart from the host's scheduling; reported as PRC_P50_MS /
        # PRC_P99_MS
        self._rx_cpu = time.thread_time()
        self._state_proc_s = 0.0
        self._cmd_sent_cpu = 0.0
        self.processing_s = Window()

    # ------------------------------------------------------------------ helpers
    @property
    def sim_time_s(self) -> float:
        return max(self.state.time_usec, 0) / 1e6

    def time_boot_ms(self) -> int:
        return int(self.sim_time_s * 1000)

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.events.append(text)
        self.broadcast(mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def broadcast(self, msg) -> None:
        """Send now to every client, after the telemetry queued before it (a queued heartbeat
        must not arrive after the one that announces a change)."""
        self.flush_telemetry()
        for link in self.clients:
            link.send(msg)

    def height(self) -> float:
        return self.home[2] - self.state.position[2]

    def companion_in_control(self) -> bool:
        return self.armed and self.mode in COMPANION_MODES and self.params["CTRL_SRC"] == 0

    def clock(self, wall: float | None = None) -> Clock:
        return Clock(time.monotonic() if wall is None else wall, self.sim_time_s)

    def loss_rule(self) -> LossRule:
        return LossRule(self.params["FS_TIMEOUT"], self.params["FS_LOCKSTEP_T"] if self.cfg.lockstep else None)

    def companion_alive(self) -> bool:
        return self.watchdog.alive(self.clock(), self.loss_rule())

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
                self._rx_cpu = time.thread_time()  # arrival: decoding is part of the processing
                for msg in link.receive(only=HIL_INPUT_IDS if link is self.hil else None):
                    if link is self.hil:
                        self.on_hil(msg)
                    else:
                        self.on_client(link, msg)
            self.housekeeping()
        for link in [self.hil, *self.clients]:
            link.close()

    def housekeeping(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        # a state is out and its command on the way: only the failsafe check runs, the rest
        # would sit between the two (the 1 Hz report sorts the latency window)
        waiting = self.pending_time_usec is not None and now - self.pending_wall < COMMAND_WAIT_S
        clock = self.clock(now)
        self.watchdog.control(clock, self.companion_in_control())
        if self.watchdog.expired(clock, self.loss_rule()):
            self.enter_failsafe()
        if self.mode == "OFFBOARD" and self.armed and now - self.last_setpoint_wall > self.params["COM_OF_LOSS_T"]:
            self.statustext("offboard setpoints lost: holding (AUTO.LOITER)", mavlink.MAV_SEVERITY_WARNING)
            self.set_mode("AUTO.LOITER", announce=True)
        if waiting:
            return
        if self._telemetry_due:  # no command came in time: the step's telemetry goes without it
            self._telemetry_due = False
            self.send_telemetry()
        if self.sim_ever and now - self._last_step_wall > STALL_S:
            self.send_telemetry(wall=now)  # sim time stands still: ground stations stay fed
        if self._tel_queue and now - self._last_flush_wall >= TELEMETRY_FLUSH_S:
            self.flush_telemetry()
        if now - self.last_hb_wall >= 1.0:
            self.last_hb_wall = now
            if not self.sim_ever:  # no vehicle time yet; then heartbeats come with the telemetry, 1 Hz of it
                self.broadcast(self.heartbeat())
            self.report_latency()
            self.report_refusals(now)
        if self.sim_ever and not self.sim_lost and now - self.state.wall > self.cfg.sim_lost_s:
            self.sim_lost = True
            self.hil.unlock()  # a restarted simulator may speak from another port
            self.statustext("simulator lost: no vehicle state", mavlink.MAV_SEVERITY_CRITICAL)

    def report_latency(self) -> None:
        for prefix, window in (("LAT", self.latency_s), ("PRC", self.processing_s)):  # names fit char[10]
            if len(window):
                for q in (50, 99):
                    name = f"{prefix}_P{q}_MS".encode()
                    v = window.percentile(q) * 1e3
                    self.broadcast(mavlink.MAVLink_named_value_float_message(self.time_boot_ms(), name, v))
        if self.watchdog.longest_gap_s > 0:
            self.broadcast(mavlink.MAVLink_named_value_float_message(self.time_boot_ms(), b"GAP_MAX_MS",
                                                                     self.watchdog.longest_gap_s * 1e3))

    def report_refusals(self, now: float) -> None:
        """Refused (non-finite) companion commands: a STATUSTEXT at most once a second, with the count."""
        new = self.watchdog.refused - self._refused_reported
        if new > 0 and now - self._last_refusal_report >= 1.0:
            self._refused_reported = self.watchdog.refused
            self._last_refusal_report = now
            self.statustext(f"refused {new} NaN/inf motor cmds ({self.watchdog.refused} total)",
                            mavlink.MAV_SEVERITY_WARNING)

    def enter_failsafe(self) -> None:
        if self.failsafe_active or not self.armed:
            return
        self.failsafe_active = True
        rtl = self.params["FS_ACTION"] == 1 and not self.landed
        self.statustext(f"failsafe: companion lost, {'returning' if rtl else 'landing'}", mavlink.MAV_SEVERITY_CRITICAL)
        self.set_mode("AUTO.RTL" if rtl else "AUTO.LAND", announce=False)

    # ------------------------------------------------------------------ HIL side
    def on_hil(self, msg) -> None:
        if msg.get_type() != "ODOMETRY":
            return
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed, *msg.q)
        if not math.isfinite(sum(values)):  # any NaN or inf (float32 values cannot overflow the sum)
            return
        s = self.state
        new_step = msg.time_usec != s.time_usec
        restarted = self.sim_ever and msg.time_usec < s.time_usec  # its clock begins again: a new vehicle
        if restarted:
            self.disarm("simulator restarted")
            self.prev_sim_time = 0.0
            self.schedule = RateSchedule()
        s.time_usec = msg.time_usec
        s.position = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        s.velocity = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        s.quaternion = np.array(msg.q, dtype=np.float64)
        s.euler = np.array(quaternion_to_euler(s.quaternion))
        s.rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
        now = s.wall = time.monotonic()
        if not self.sim_ever or restarted:
            self.sim_ever = True
            self.sim_lost = False
            self.home = np.array([s.position[0], s.position[1], max(s.position[2], GROUND_REST_Z_NED)])
            self.target = s.position.copy() if msg.quality != 100 else np.array([*s.position[:2], self.home[2]])
            self.hold_at(self.target)
            self.landed = msg.quality == 100  # an airborne start: hold where it is
            self.statustext("simulator connected")
        elif self.sim_lost:
            self.sim_lost = False
            self.statustext("simulator connected")
        if new_step:
            self._last_step_wall = now
            self.advance_target()
        # every state (a held or re-published one too) goes to the companion first, so it works
        # while we do the rest; target before state in one datagram: it answers the state with
        # the latest target, and repeats its answer for a repeated state
        batch = [self.position_target_msg(), msg]  # the simulator's float ODOMETRY, unchanged
        if self._api_tel_queue:  # telemetry rides along in the state datagram
            batch += self._api_tel_queue[-32:]
            self._api_tel_queue = []
        report = self._handover_report
        for link in self.api:
            if report is not None:  # before the state: the action last flown, for its observation
                link.send_raw(pack_fast(link.mav, mavlink.MAVLink_hil_actuator_controls_message, *report) +
                              b"".join(frame_message(link.mav, m) for m in batch))
            else:
                link.send_batch(batch)
        self._state_proc_s = time.thread_time() - self._rx_cpu
        self._state_sent_wall[s.time_usec] = now
        if len(self._state_sent_wall) > 64:
            self._state_sent_wall.pop(next(iter(self._state_sent_wall)))
        if new_step:
            self.update_mode_logic()
            self._telemetry_due = True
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
        if self.mode == "AUTO.RTL" and self.armed:
            self.return_to_launch_step()

    def return_to_launch_step(self) -> None:
        """AUTO.RTL, flown by the baseline as PX4's navigator does: climb to RTL_RETURN_ALT (or
        stay higher), fly home at that height, then land."""
        s = self.state
        if self.rtl_phase == "climb" and abs(s.position[2] - self.setpoint[2]) < 0.1:
            self.rtl_phase = "return"
            self.hold_at(np.array([self.home[0], self.home[1], self.setpoint[2]]))
        elif self.rtl_phase == "return" and np.linalg.norm(s.position[:2] - self.home[:2]) < 0.15 \
                and np.linalg.norm(s.velocity) < 0.3:
            self.statustext("home reached: landing")
            self.set_mode("AUTO.LAND", announce=True)

    def target_velocity(self) -> np.ndarray:
        """The velocity of the target in force: the setpoint's while the target is on it, else 0
        (the target is still moving toward a new setpoint at the rate limit)."""
        return self.setpoint_vel if bool(np.allclose(self.target, self.desired_target())) else np.zeros(3)

    def answer_pending(self) -> None:
        """A mode change or disarm took the pending state from the companion: answer it now
        (the simulator would otherwise wait for its re-publish)."""
        if self.pending_time_usec is not None and not self.companion_in_control():
            self.answer_state()

    def answer_state(self, companion_controls=None, plan=None) -> None:
        """Send HIL_ACTUATOR_CONTROLS for the current state, then do the deferred work.  ``plan``:
        the companion's action for the next step (controls[4:8]), flown by the simulator if the
        next command is lost or late; the baseline's commands carry none (NaN)."""
        s = self.state
        self.pending_time_usec = None
        if not self.armed:
            pwm = np.zeros(4)
        elif companion_controls is not None:
            pwm = C.action_to_pwm(np.asarray(companion_controls, dtype=np.float64))
        elif self.mode == "AUTO.LAND":
            pwm, cut = self.lander.update(s.position, s.velocity, s.euler, s.rates)
            if cut:
                self.landed = True
                self.disarm("landed")
                pwm = np.zeros(4)
        elif self.landed and self.mode != "AUTO.TAKEOFF":
            pwm = np.zeros(4)  # armed on the ground: idle (Tr(0) per rotor, no lift)
        else:
            on_track = bool(np.allclose(self.target, self.desired_target()))
            pwm = self.pid.update(s.position, s.velocity, s.euler, s.rates, self.target,
                                  self.setpoint_vel if on_track else None, target_yaw_rad=self.target_yaw)
        self.pwm = pwm
        planned = plan is not None and self.armed  # a plan comes only with the companion's command
        controls = pwm_to_hil(pwm) + (pwm_to_hil(C.action_to_pwm(np.asarray(plan, dtype=np.float64))) if planned
                                      else NO_PLAN) + [0.0] * 8
        mode_flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (HIL_ARMED_FLAG if self.armed else 0)
        fields = (max(s.time_usec, 0), controls, mode_flags, 0)
        self.hil.send_raw(pack_fast(self.hil.mav, mavlink.MAVLink_hil_actuator_controls_message, *fields))
        self._cmd_sent_cpu = time.thread_time()
        self.last_answer_companion = companion_controls is not None
        # the next state tells the companion what flew this step when it was not its own command;
        # a disarmed step flew nothing (the companion starts afresh, as an episode does)
        self._handover_report = None if (self.last_answer_companion or not self.armed) else fields
        self._after_command()

    # ------------------------------------------------------------------ the companion's commands
    def msg_set_actuator_control_target(self, link: UdpLink, msg) -> None:
        if link not in self.api or (msg.get_srcSystem(), msg.get_srcComponent()) != (VEHICLE_SYSID, COMPANION_COMPID):
            return
        now = time.monotonic()
        addr = getattr(msg, "src_addr", None)
        known = self.companion_addr.get(link.name)
        if known is not None and addr != known and now - self.watchdog.last_valid.wall_s < PEER_SILENT_S:
            return  # a second sender claiming the companion's identity: the first one flies
        controls = list(msg.controls[:4])
        if not self.watchdog.command(self.clock(now), controls):
            return  # NaN/inf: refused, counted, reported; no sign of life for the failsafe
        self.companion_addr[link.name] = addr
        sent = self._state_sent_wall.pop(msg.time_usec, None)
        if sent is not None:
            self.latency_s.add(now - sent)
        if self.pending_time_usec is not None and msg.time_usec == self.pending_time_usec:
            plan = list(msg.controls[4:8])
            self.answer_state(companion_controls=controls, plan=plan if all(map(math.isfinite, plan)) else None)
            self.processing_s.add(self._state_proc_s + self._cmd_sent_cpu - self._rx_cpu)


def main(cfg: FirmwareConfig) -> None:
    fw = Firmware(cfg)
    signal.signal(signal.SIGTERM, fw.stop)
    signal.signal(signal.SIGINT, fw.stop)
    fw.run()
