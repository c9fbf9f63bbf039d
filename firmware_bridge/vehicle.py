"""The firmware's loop: the links, and the parts it routes between.

Identity and modes (who flies in each): the package's docstring (:mod:`firmware_bridge`).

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

Parts, each with its own state, meeting over the topics of :mod:`~firmware_bridge.status` (the
vehicle's state and status) and answering in an outbox the loop routes: the commander
(:mod:`~firmware_bridge.commands`: commands, modes, arming, parameters, flight phases), the
setpoints (:mod:`~firmware_bridge.setpoints`: the target in force), telemetry
(:mod:`~firmware_bridge.telemetry`: what clients read), the companion's commands and the loss
rule (:mod:`~firmware_bridge.companion_link`, :mod:`~firmware_bridge.failsafe`) and the baseline
controllers
(:mod:`~firmware_bridge.controller`).  This module is the loop: it owns the links and the
parts, routes each message to the part it is for, answers each simulator state (the companion's
command, or the baseline's), and carries out what the parts put in their outboxes.  No part
calls back into it.
"""

from __future__ import annotations

import json
import select
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge.commands import (
    COMPANION_MODES,
    MODE_BY_CUSTOM,
    MODES,
    Commander,
    baseline_lands,
    baseline_takes_off,
    companion_flies,
)
from firmware_bridge.companion_link import CompanionLink, finite_plan
from firmware_bridge.controller import CascadedController, Gains, LandingController
from firmware_bridge.mission import Mission
from firmware_bridge.params import Params
from firmware_bridge.setpoints import Setpoints
from firmware_bridge.status import Outbox, VehicleState, VehicleStatus
from firmware_bridge.telemetry import TELEMETRY_FLUSH_S, Telemetry
from flightsim import constants as C
from flightsim.constants import GROUND_REST_Z_NED
from flightsim.frames import quaternion_to_euler
from mavlink_links import (
    COMPANION_COMPID,
    DEFAULT_API_PORT,
    DEFAULT_GCS_PORT,
    FIRMWARE_COMPID,
    SIM_COMPID,
    VEHICLE_SYSID,
    UdpLink,
    finite_odometry,
    frame_message,
    mavlink,
    motor_command_fields,
    new_mav,
    pack_fast,
    quiet_gc,
    rehearsal_due,
)
from mavlink_links.stats import Window

__all__ = ["Firmware", "FirmwareConfig", "MODES", "MODE_BY_CUSTOM", "COMPANION_MODES", "main"]

HIL_INPUT_IDS = frozenset({mavlink.MAVLINK_MSG_ID_ODOMETRY})  # HIL_STATE_QUATERNION is not decoded
STALL_S = 0.1
"""Wall seconds without a new sim step before telemetry falls back to wall-clock rates."""
COMMAND_WAIT_S = 0.05
"""A state's command is expected within this: until then only the failsafe check runs between
them; after it, telemetry goes out without waiting for the command."""
PER_PASS = 1
"""Datagrams read from a readable socket per pass of the loop: the next select finds any other
at once, and a second read would mostly find the socket empty, an EAGAIN exception costing as
much as the read itself, on the state's path and the command's."""
STATUSTEXT_BYTES = 50
"""STATUSTEXT.text's size: a longer text goes in chunks."""
STATUSTEXT_CHUNKS_MAX = 4
EVENTS_KEPT = 256
"""STATUSTEXTs kept in memory (``events``, for in-process tests and logs): the latest only."""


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
    warm_up: bool = True
    """In real time, rehearse the state's and the command's path just before each state is due
    (:meth:`Firmware.warm`), so they meet warm CPU caches."""


class Firmware:
    def __init__(self, cfg: FirmwareConfig):
        self.cfg = cfg
        self.params = Params(cfg.params)
        key = cfg.signing_key
        self.hil = UdpLink.listen("hil", cfg.hil_port, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID),
                                  lock_peer=True, trusted=(VEHICLE_SYSID, SIM_COMPID))
        self.gcs_links = [UdpLink.send_to(f"gcs:{p}", p, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID, key))
                          for p in cfg.gcs_ports]
        self.api = [UdpLink.send_to(f"api:{p}", p, new_mav(VEHICLE_SYSID, FIRMWARE_COMPID, key)) for p in cfg.api_ports]
        # the topics and the parts
        self.state = VehicleState()
        self.status = VehicleStatus()
        self.setpoints = Setpoints(self.params, self.state, self.status)
        self.pid = CascadedController(gains=cfg.gains)
        self.lander = LandingController(controller=CascadedController(gains=cfg.gains))
        self.mission = Mission(self.params, self.state, self.status, self.setpoints, self.pid, self.lander)
        self.commander = Commander(self.params, self.state, self.status, self.setpoints, self.pid, self.lander,
                                   self.mission)
        self.telemetry = Telemetry(self.params, self.state, self.status, self.setpoints, self.gcs_links, self.api,
                                   self.mission)
        self.clients = self.telemetry.clients  # ground stations, then API links: one list
        self.companion = CompanionLink(self.params, self.state, cfg.lockstep)
        # the loop's own: the state awaiting the companion's answer, who answered, the reports
        self.pending_time_usec: int | None = None
        self.pending_wall = 0.0
        self._telemetry_due = False  # this step's telemetry, sent after the motor command
        self.last_answer_companion = False  # who flew the last answered step
        self._handover_report: tuple | None = None  # HIL_ACTUATOR_CONTROLS for the companion
        self._last_step_wall = 0.0
        self.last_hb_wall = 0.0
        self._stop = False
        self.events: deque[str] = deque(maxlen=EVENTS_KEPT)
        self._text_id = 0  # the last chunked STATUSTEXT's id
        self._rx_cpu = time.thread_time()  # a datagram's arrival, in CPU time (the processing report)
        self._state_proc_s = 0.0
        self._cmd_sent_cpu = 0.0
        self._step_period_s: float | None = None  # wall time between the latest two new steps
        self._last_state_msg = None
        self._warmed = True
        self._warm_mav = new_mav(VEHICLE_SYSID, FIRMWARE_COMPID)  # the rehearsal's encoding: no link's sequence
        self.warm_cpu_s = Window()
        """CPU time of each rehearsal (off the state's path, but ours)."""

    # ------------------------------------------------------------------ routing the parts' outboxes
    def route(self, out: Outbox, link: UdpLink | None = None) -> None:
        """Carry out what a part asked for, in order (``link``: where the request came from)."""
        entries, out.entries = out.entries, []
        for entry in entries:
            kind = entry[0]
            if kind == "reply":
                if link is not None:
                    link.send(entry[1])
            elif kind == "to":
                entry[1].send(entry[2])
            elif kind == "text":
                self.statustext(entry[1], entry[2])
            elif kind == "broadcast":
                self.telemetry.broadcast(entry[1])
            elif kind == "status":  # clients see it now; a state the companion no longer flies is answered
                self.telemetry.broadcast(self.telemetry.heartbeat())
                self.answer_pending()
            elif kind == "param":
                self.telemetry.params_changed()

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """A STATUSTEXT to every client; one longer than its 50 bytes goes in chunks (MAVLink 2: one
        non-zero id, chunk_seq from 0, the last chunk shorter or NUL-padded), so a refusal keeps
        the limit it names (``mission item 12 outside fence: ... > GF_RADIUS 10 m``)."""
        self.events.append(text)
        data = text.encode()
        if len(data) <= STATUSTEXT_BYTES:
            self.telemetry.broadcast(mavlink.MAVLink_statustext_message(severity, data, 0, 0))
            return
        self._text_id = self._text_id % 0xFFFF + 1
        chunks = [data[i:i + STATUSTEXT_BYTES] for i in range(0, len(data), STATUSTEXT_BYTES)]
        if len(chunks[-1]) == STATUSTEXT_BYTES:
            chunks.append(b"")  # all NUL: the end
        for k, chunk in enumerate(chunks[:STATUSTEXT_CHUNKS_MAX]):
            self.telemetry.broadcast(mavlink.MAVLink_statustext_message(severity, chunk, self._text_id, k))

    def on_client(self, link: UdpLink, msg) -> None:
        """A client's message, to the part it is for."""
        out = Outbox()
        try:
            if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                self.msg_set_actuator_control_target(link, msg)
            elif not (self.telemetry.handle(msg, out) or self.mission.handle(msg, out, link, time.monotonic())):
                self.commander.handle(msg, self.companion_alive(), out)
        except (ValueError, TypeError, OverflowError) as exc:  # malformed fields: drop, keep flying
            self.events.append(f"dropped {msg.get_type()}: {exc}")
        self.route(out, link)

    # the commander's verbs, for in-process use (tests): each routes its outbox at once
    def arm(self, force: bool = False) -> tuple[bool, str]:
        out = Outbox()
        result = self.commander.arm(out, force)
        self.route(out)
        return result

    def disarm(self, why: str) -> None:
        out = Outbox()
        self.commander.disarm(why, out)
        self.route(out)

    def set_mode(self, mode: str, announce: bool) -> bool:
        out = Outbox()
        ok = self.commander.set_mode(mode, announce, self.companion_alive(), out)
        self.route(out)
        return ok

    def companion_alive(self) -> bool:
        return self.companion.alive()

    def companion_in_control(self) -> bool:
        return companion_flies(self.status, self.params)

    # ------------------------------------------------------------------ main loop
    def stop(self, *_args) -> None:
        self._stop = True

    def run(self, until=None) -> None:
        quiet_gc()
        socks = [self.hil.sock] + [c.sock for c in self.clients]
        by_fd = {self.hil.sock.fileno(): self.hil, **{c.sock.fileno(): c for c in self.clients}}
        while not self._stop and (until is None or not until()):
            timeout = 0.01 if self.pending_time_usec is not None else 0.05
            due = self.warm_due()
            if due is not None:
                timeout = min(timeout, max(0.0, due - time.monotonic()))
            readable, _, _ = select.select(socks, [], [], timeout)
            if not readable and due is not None and time.monotonic() >= due:
                self.warm()
            for sock in readable:
                link = by_fd[sock.fileno()]
                self._rx_cpu = time.thread_time()  # arrival: decoding is part of the processing
                for msg in link.receive(PER_PASS, only=HIL_INPUT_IDS if link is self.hil else None):
                    if link is self.hil:
                        self.on_hil(msg)
                    else:
                        self.on_client(link, msg)
            self.housekeeping()
        for link in [self.hil, *self.clients]:
            link.close()

    def warm_due(self) -> float | None:
        """When (monotonic) to rehearse the next step, once a step (None: not now;
        mavlink_links.rehearsal_due: real time only)."""
        if not self.cfg.warm_up or self._warmed or self._last_state_msg is None:
            return None
        return rehearsal_due(self._last_step_wall, self._step_period_s)

    def warm(self) -> None:
        """Rehearse a step's path on copies, changing nothing: decode the latest state and
        command datagrams again, encode the target and state for the companion and a motor
        command (unsent, on a scratch encoder), convert the state as :meth:`_take_state` does.
        policy.companion.Companion.warm does the same on its side; figures in
        mavlink_links.rehearsal_due."""
        t = time.thread_time()
        self._warmed = True
        self.hil.warm_decode()
        for link in self.api:
            link.warm_decode()
        msg, mav = self._last_state_msg, self._warm_mav
        for m in (self.telemetry.position_target_msg(), msg):
            frame_message(mav, m)
        state_arrays(msg)
        pwm = action_pwm([0.0, 0.0, 0.0, 0.0])
        pack_fast(mav, mavlink.MAVLink_hil_actuator_controls_message,
                  *motor_command_fields(msg.time_usec, pwm, pwm, armed=self.status.armed))
        self.warm_cpu_s.add(time.thread_time() - t)

    def housekeeping(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        status, tel = self.status, self.telemetry
        # a state is out and its command on the way: only the failsafe check runs, the rest
        # would sit between the two (the 1 Hz report sorts the latency window)
        waiting = self.pending_time_usec is not None and now - self.pending_wall < COMMAND_WAIT_S
        out = Outbox()
        if self.companion.lost(now, self.companion_in_control()):
            self.commander.failsafe(out)
        if status.mode == "OFFBOARD" and status.armed and \
                now - self.commander.last_setpoint_wall > self.params["COM_OF_LOSS_T"]:
            out.warn("offboard setpoints lost: holding (AUTO.LOITER)")
            self.commander.set_mode("AUTO.LOITER", True, self.companion_alive(), out)
        self.mission.tick(now, out)  # a stalled upload asks again
        self.route(out)
        if waiting:
            return
        if self._telemetry_due:  # no command came in time: the step's telemetry goes without it
            self._telemetry_due = False
            tel.send_due()
        if status.sim_ever and now - self._last_step_wall > STALL_S:
            tel.send_due(wall=now)  # sim time stands still: ground stations stay fed
        if tel.queued and now - tel.last_flush_wall >= TELEMETRY_FLUSH_S:
            tel.flush()
        if now - self.last_hb_wall >= 1.0:
            self.last_hb_wall = now
            if not status.sim_ever:  # no vehicle time yet; then heartbeats come with the telemetry, 1 Hz of it
                tel.broadcast(tel.heartbeat())
            self.report_latency()
            self.report_refusals(now)
        if status.sim_ever and not status.sim_lost and now - self.state.wall > self.cfg.sim_lost_s:
            status.sim_lost = True
            self.hil.unlock()  # a restarted simulator may speak from another port
            self.statustext("simulator lost: no vehicle state", mavlink.MAV_SEVERITY_CRITICAL)

    def report_latency(self) -> None:
        for msg in self.companion.reports(self.state.time_boot_ms()):
            self.telemetry.broadcast(msg)

    def report_refusals(self, now: float) -> None:
        """Refused (non-finite) companion commands: a STATUSTEXT at most once a second, with the count."""
        text = self.companion.refusals(now)
        if text is not None:
            self.statustext(text, mavlink.MAV_SEVERITY_WARNING)

    def summary(self) -> dict:
        """What the run saw, printed when the process stops."""
        st = self.status
        warm = self.warm_cpu_s.percentile(50)
        return {**self.companion.summary(), "failsafe": st.failsafe, "armed": st.armed, "mode": st.mode,
                "warm_ups": self.warm_cpu_s.count, "warm_us_p50": None if warm is None else round(warm * 1e6, 1)}

    # ------------------------------------------------------------------ HIL side
    def on_hil(self, msg) -> None:
        if msg.get_type() != "ODOMETRY":
            return
        if not finite_odometry(msg):
            return
        s, status = self.state, self.status
        new_step = msg.time_usec != s.time_usec
        restarted = status.sim_ever and msg.time_usec < s.time_usec  # its clock begins again: a new vehicle
        if restarted:
            self.disarm("simulator restarted")
            self.setpoints.restart()
            self.telemetry.restart()
        s.time_usec = msg.time_usec
        now = s.wall = time.monotonic()
        # the rest of the state waits until the state is on its way to the companion, unless
        # something reads it first: connecting (rare) or the landing target (the position)
        early = not status.sim_ever or restarted or status.sim_lost or baseline_lands(status)
        if early:
            self._take_state(msg)
        if not status.sim_ever or restarted:
            status.sim_ever = True
            status.sim_lost = False
            status.home = np.array([s.position[0], s.position[1], max(s.position[2], GROUND_REST_Z_NED)])
            on_ground = msg.quality == 100
            self.setpoints.hold_here(np.array([*s.position[:2], status.home[2]]) if on_ground else s.position)
            status.landed = on_ground  # an airborne start: hold where it is
            self.statustext("simulator connected")
        elif status.sim_lost:
            status.sim_lost = False
            self.statustext("simulator connected")
        if new_step:
            if self._last_step_wall:
                self._step_period_s = now - self._last_step_wall
            self._last_step_wall = now
            self._last_state_msg, self._warmed = msg, False
            self.setpoints.advance()
        # every state (a held or re-published one too) goes to the companion first, so it works
        # while we do the rest; target before state in one datagram: it answers the state with
        # the latest target, and repeats its answer for a repeated state
        batch = [self.telemetry.position_target_msg(), msg]  # the simulator's float ODOMETRY, unchanged
        batch += self.telemetry.take_api_batch()  # telemetry rides along in the state datagram
        report = self._handover_report
        for link in self.api:
            if report is not None:  # before the state: the action last flown, for its observation
                link.send_raw(pack_fast(link.mav, mavlink.MAVLink_hil_actuator_controls_message, *report) +
                              b"".join(frame_message(link.mav, m) for m in batch))
            else:
                link.send_batch(batch)
        self._state_proc_s = time.thread_time() - self._rx_cpu
        if not early:
            self._take_state(msg)
        self.companion.state_sent(s.time_usec, now)
        if new_step:
            out = Outbox()
            self.commander.step(self.companion_alive(), out)
            self.route(out)
            self._telemetry_due = True
        if self.companion_in_control():
            self.pending_time_usec = s.time_usec
            self.pending_wall = now
        else:
            self.answer_state()

    def _take_state(self, msg) -> None:
        """The state's position, velocity, attitude and rates, as the parts read them (numpy)."""
        s = self.state
        s.position, s.velocity, s.quaternion, s.euler, s.rates = state_arrays(msg)

    def _after_command(self) -> None:
        """Work off the control path, done once the simulator has its command: this step's
        telemetry (so it never sits between a state and its motor command)."""
        tel = self.telemetry
        if self._telemetry_due:
            self._telemetry_due = False
            tel.send_due()
        if time.monotonic() - tel.last_flush_wall >= TELEMETRY_FLUSH_S:
            tel.flush()

    def answer_pending(self) -> None:
        """A mode change or disarm took the pending state from the companion: answer it now
        (the simulator would otherwise wait for its re-publish)."""
        if self.pending_time_usec is not None and not self.companion_in_control():
            self.answer_state()

    def answer_state(self, companion_controls=None, plan=None) -> None:
        """Send HIL_ACTUATOR_CONTROLS for the current state, then do the deferred work.  ``plan``:
        the companion's action for the next step (controls[4:8]), flown by the simulator if the
        next command is lost or late; the baseline's commands carry none (NaN)."""
        s, status, sp = self.state, self.status, self.setpoints
        self.pending_time_usec = None
        if not status.armed:
            pwm = np.zeros(4)
        elif companion_controls is not None:
            pwm = action_pwm(companion_controls)
        elif baseline_lands(status):
            pwm, cut = self.lander.update(s.position, s.velocity, s.euler, s.rates)
            if cut:
                status.landed = True
                self.disarm("landed")
                pwm = np.zeros(4)
        elif status.landed and not baseline_takes_off(status):
            pwm = np.zeros(4)  # armed on the ground: idle (Tr(0) per rotor, no lift)
        else:
            pwm = self.pid.update(s.position, s.velocity, s.euler, s.rates, sp.target,
                                  sp.setpoint_vel if sp.on_track() else None, target_yaw_rad=sp.yaw)
        planned = plan is not None and status.armed  # a plan comes only with the companion's command
        plan_pwm = action_pwm(plan) if planned else None
        fields = motor_command_fields(s.time_usec, pwm, plan_pwm, armed=status.armed)
        self.hil.send_raw(pack_fast(self.hil.mav, mavlink.MAVLink_hil_actuator_controls_message, *fields))
        self._cmd_sent_cpu = time.thread_time()
        status.pwm = np.asarray(pwm, dtype=np.float64)
        self.last_answer_companion = companion_controls is not None
        # the next state tells the companion what flew this step when it was not its own command;
        # a disarmed step flew nothing (the companion starts afresh, as an episode does)
        self._handover_report = None if (self.last_answer_companion or not status.armed) else fields
        self._after_command()

    # ------------------------------------------------------------------ the companion's commands
    def msg_set_actuator_control_target(self, link: UdpLink, msg) -> None:
        if link not in self.api or (msg.get_srcSystem(), msg.get_srcComponent()) != (VEHICLE_SYSID, COMPANION_COMPID):
            return
        controls = self.companion.command(link.name, msg, time.monotonic())
        if controls is not None and self.pending_time_usec is not None and msg.time_usec == self.pending_time_usec:
            self.answer_state(companion_controls=controls, plan=finite_plan(msg.controls))
            self.companion.processing_s.add(self._state_proc_s + self._cmd_sent_cpu - self._rx_cpu)


def state_arrays(msg) -> tuple[np.ndarray, ...]:
    """An ODOMETRY's position, velocity, quaternion, Euler angles and body rates as the parts
    read them (float64 arrays)."""
    return (np.array((msg.x, msg.y, msg.z), dtype=np.float64), np.array((msg.vx, msg.vy, msg.vz), dtype=np.float64),
            np.array(msg.q, dtype=np.float64), np.array(quaternion_to_euler(msg.q)),
            np.array((msg.rollspeed, msg.pitchspeed, msg.yawspeed), dtype=np.float64))


def action_pwm(action) -> list[float]:
    """:func:`flightsim.constants.action_to_pwm` (clipped to [-1, 1]) on plain floats, the same
    values without numpy's ~7 us for four of them (the command's path)."""
    return C.action_to_pwm_values([min(max(float(a), -1.0), 1.0) for a in action])


def main(cfg: FirmwareConfig) -> None:
    fw = Firmware(cfg)
    signal.signal(signal.SIGTERM, fw.stop)
    signal.signal(signal.SIGINT, fw.stop)
    fw.run()
    print(f"firmware stopped: {json.dumps(fw.summary())}", file=sys.stderr, flush=True)
