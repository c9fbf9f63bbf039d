"""The onboard companion: reads the vehicle state and target over MAVLink, answers every state
with four motor commands from the SAC policy.

Wire contract (mavlink_links): the vehicle sends POSITION_TARGET_LOCAL_NED (the target in
force) then ODOMETRY (float position, quaternion, NED velocity, body rates) every control
step to the API port; the companion answers each ODOMETRY with SET_ACTUATOR_CONTROL_TARGET,
controls[0:4] = the policy's action in [-1, 1] (PWM = (a + 1) * 50, motor order of
flightsim.constants) and time_usec = the state's.  The observation is built by
policy.observation.build_observation, the function the training environment uses.

controls[4:8] = the plan: the action the policy would give one step later, from the state
that :func:`flightsim.rigid_body.predict` expects after this command (NaN: no plan).  On a
lossy link the vehicle flies it when the next step's command does not arrive in time, instead
of holding this one (packetized predictive control); the paper's policy held for a lost step
can fall into a period-2 oscillation, and 5 % loss on each leg of the loop loses ~19 % of the
steps.

A state seen again (same time_usec: the simulator re-publishing a held or unanswered state)
gets the same answer and does not advance the previous action (with a new target it is
recomputed from the same previous action), so a MAVLink flight steps exactly like the
environment.

Previous action = the action last flown.  When the vehicle's motors were not driven by this
companion in the previous step (the baseline flew: takeoff, POSCTL, a handover to OFFBOARD or
AUTO.LOITER), the vehicle puts that step's HIL_ACTUATOR_CONTROLS in the state datagram, before
the ODOMETRY; the companion takes it as its previous action (PWM -> action by the one inverse
map).  A disarmed step flew nothing: the previous action stays as it was (zeros at start, as an
episode of the environment begins).

Trust: only messages from the vehicle (sysid 1, compid 1) are read, and only from one address
(the first vehicle heard; another may take over after it has been silent for a second, as a
restarted firmware does).
"""

from __future__ import annotations

import json
import math
import select
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from flightsim.constants import CONTROL_DT_S, action_to_pwm_values, pwm_to_action
from flightsim.frames import quaternion_to_euler, rotation_rows_from_quaternion
from flightsim.rigid_body import predict
from mavlink_links import (
    COMPANION_COMPID,
    FIRMWARE_COMPID,
    HIL_ARMED_FLAG,
    NO_PLAN,
    VEHICLE_SYSID,
    UdpLink,
    finite_odometry,
    hil_to_pwm,
    mavlink,
    new_mav,
    pack_fast,
    quiet_gc,
    rehearsal_due,
)
from mavlink_links.stats import Window
from policy.actor import NumpyActor
from policy.observation import HISTORY_STEPS, ObservationBuilder

COMPANION_INPUT_IDS = frozenset({mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
                                 mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS})
VEHICLE_SILENT_S = 1.0
"""A vehicle address silent this long may be replaced by another (the firmware restarted)."""


@dataclass
class CompanionStats:
    """Counters since start, latencies over the latest samples (fixed memory: a companion in
    lockstep answers ~1,000 states a second for hours)."""

    answered: int = 0
    repeated: int = 0
    dropped: int = 0
    inference_us: Window = field(default_factory=Window)
    loop_us: Window = field(default_factory=Window)
    """Wall time from the state's arrival to the command's send."""
    cpu_us: Window = field(default_factory=Window)
    """The same in CPU time (this process's own processing, not the host's scheduling)."""
    warm_us: Window = field(default_factory=Window)
    """CPU time of each rehearsed step (:meth:`Companion.warm`: off the state's path, but ours)."""

    def summary(self) -> dict:
        def p(window: Window, q: float) -> float | None:
            v = window.percentile(q)
            return None if v is None else round(v, 1)

        return {"answered": self.answered, "repeated": self.repeated, "dropped": self.dropped,
                "window": len(self.loop_us),
                "inference_us_p50": p(self.inference_us, 50), "inference_us_p99": p(self.inference_us, 99),
                "loop_us_p50": p(self.loop_us, 50), "loop_us_p99": p(self.loop_us, 99),
                "cpu_us_p50": p(self.cpu_us, 50), "cpu_us_p99": p(self.cpu_us, 99),
                "warm_ups": self.warm_us.count, "warm_us_p50": p(self.warm_us, 50)}


class Companion:
    def __init__(self, actor: NumpyActor, port: int, signing_key: bytes | None = None, host: str = "127.0.0.1",
                 plan: bool = True, warm_up: bool = True):
        self.actor = actor
        self.plan = plan
        """Send the next step's action with each command (controls[4:8]), for lossy links."""
        self.warm_up = warm_up
        """In real time, rehearse a step just before each state is due (:meth:`warm`)."""
        self.link = UdpLink.listen("companion", port, new_mav(VEHICLE_SYSID, COMPANION_COMPID, signing_key), host,
                                   lock_peer=True, unlock_after_s=VEHICLE_SILENT_S,
                                   trusted=(VEHICLE_SYSID, FIRMWARE_COMPID))
        self.target: tuple | None = None  # (position, velocity, yaw) of the target in force
        self.builder = ObservationBuilder(actor.observation)  # the layout the actor was trained on
        self.plan_builder = ObservationBuilder(actor.observation)  # the predicted next step's
        self._before: tuple | None = None  # builder state before this step (ObservationBuilder.state)
        self.last_target: tuple | None = None
        self.last_time_usec: int | None = None
        self.last_answer: list[float] | None = None
        self.flown: tuple[int, np.ndarray] | None = None  # (time_usec, action) the vehicle reported flying
        self.flown_before: deque = deque(maxlen=HISTORY_STEPS + 1)
        """The actions the vehicle reported flying, oldest first: the builder's history at a handover."""
        self.stats = CompanionStats()
        self._warm_builder = ObservationBuilder(actor.observation)  # the rehearsal's (the real one untouched)
        self._warm_mav = new_mav(VEHICLE_SYSID, COMPANION_COMPID, None)  # its encoding: the link's sequence untouched
        self._last_odometry = None
        self._last_state_t: float | None = None  # perf_counter at the latest new step's arrival
        self._period_s: float | None = None  # between the latest two
        self._warmed = True
        self._stop = False
        self._last_hb = 0.0
        self._rx_t = time.perf_counter()
        self._rx_cpu = time.thread_time()

    def stop(self, *_args) -> None:
        self._stop = True

    def on_odometry(self, msg) -> None:
        t0 = self._rx_t
        if self.target is None or not finite_odometry(msg):  # NaN/inf anywhere
            self.stats.dropped += 1
            return
        same_step = self.last_time_usec is not None and msg.time_usec == self.last_time_usec
        if same_step and self.last_answer and self.target == self.last_target:
            self.stats.repeated += 1
            self._send(msg.time_usec, self.last_answer)
            return
        b = self.builder
        if same_step and self._before is not None:  # the same step again, with a new target: redo it
            b.restore(self._before)
        elif self.last_time_usec is not None and msg.time_usec < self.last_time_usec:
            b.reset()  # the vehicle restarted: a new flight
        if self.flown is not None and self.flown[0] < msg.time_usec:
            b.take_over(self.flown_before)  # the baseline flew the previous steps: those are the actions
            self.flown_before.clear()
            self.flown = None  # (and the integral is this controller's, from when it takes over)
        self._before = b.state()
        self.last_target = self.target
        obs = self._observe(b, msg)
        t1 = time.perf_counter()
        action = self.actor.act(obs)
        t2 = time.perf_counter()
        answer = [float(a) for a in action]
        answer += self.next_action(msg, answer) if self.plan else NO_PLAN
        self._send(msg.time_usec, answer)
        sent_cpu, sent_t = time.thread_time(), time.perf_counter()  # the command is out: the rest is bookkeeping
        b.applied(action)
        if not same_step:
            if self._last_state_t is not None:
                self._period_s = t0 - self._last_state_t
            self._last_state_t, self._last_odometry, self._warmed = t0, msg, False
        self.last_time_usec = msg.time_usec
        self.last_answer = answer
        self.stats.answered += 1
        self.stats.inference_us.add((t2 - t1) * 1e6)
        self.stats.loop_us.add((sent_t - t0) * 1e6)
        self.stats.cpu_us.add((sent_cpu - self._rx_cpu) * 1e6)

    def _observe(self, b: ObservationBuilder, msg) -> np.ndarray:
        position, velocity, yaw_target = self.target
        return b.observe((msg.x, msg.y, msg.z), position, rotation_rows_from_quaternion(msg.q),
                         (msg.rollspeed, msg.pitchspeed, msg.yawspeed), (msg.vx, msg.vy, msg.vz),
                         quaternion_to_euler(msg.q)[2], velocity, yaw_target)

    def warm_due(self) -> float | None:
        """When (perf_counter) to rehearse the next step, once a step (None: not now;
        mavlink_links.rehearsal_due: real time only)."""
        if not self.warm_up or self._warmed or self.target is None:
            return None
        return rehearsal_due(self._last_state_t, self._period_s)

    def warm(self) -> None:
        """Rehearse a step on copies: decode the latest datagram again, observe the latest state
        with a copy of the builder, act, plan and encode a command, and send nothing (no state
        of the companion or its link changes).  In real time it sleeps 50 ms between states and a
        step's code and data leave the CPU's caches; this puts them back just before the state
        (mavlink_links.rehearsal_due), for one step's CPU per step, off the state's path."""
        t = time.thread_time()
        self._warmed = True
        msg = self._last_odometry
        self.link.warm_decode()
        b = self._warm_builder
        b.restore(self.builder.state())
        answer = [float(a) for a in self.actor.act(self._observe(b, msg))]
        answer += self.next_action(msg, answer) if self.plan else NO_PLAN
        pack_fast(self._warm_mav, mavlink.MAVLink_set_actuator_control_target_message, msg.time_usec, 0,
                  VEHICLE_SYSID, FIRMWARE_COMPID, answer)
        self.stats.warm_us.add((time.thread_time() - t) * 1e6)

    def next_action(self, msg, action: list[float]) -> list[float]:
        """The plan: the action for the state predicted one step after ``msg`` with ``action``
        flown (the target moved on by its velocity); the builder is left as it is."""
        position, velocity, yaw_target = self.target
        pos, vel, quat, rates = predict((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), msg.q,
                                        (msg.rollspeed, msg.pitchspeed, msg.yawspeed), action_to_pwm_values(action))
        if velocity is not None:
            position = tuple(p + CONTROL_DT_S * v for p, v in zip(position, velocity, strict=True))
        b = self.plan_builder
        b.continue_from(self.builder, action)
        obs = b.observe(pos, position, rotation_rows_from_quaternion(quat), rates, vel, quaternion_to_euler(quat)[2],
                        velocity, yaw_target)
        return [float(a) for a in self.actor.act(obs)]

    def _send(self, time_usec: int, answer: list[float]) -> None:
        """``answer``: this step's four actions, then the plan's four."""
        self.link.send_raw(pack_fast(self.link.mav, mavlink.MAVLink_set_actuator_control_target_message,
                                     time_usec, 0, VEHICLE_SYSID, FIRMWARE_COMPID, answer))

    def on_message(self, msg) -> None:
        t = msg.get_type()
        if t == "HIL_ACTUATOR_CONTROLS":
            controls = msg.controls[:4]
            if msg.mode & HIL_ARMED_FLAG and math.isfinite(sum(controls)):
                self.flown = (msg.time_usec, pwm_to_action(np.array(hil_to_pwm(controls))).astype(np.float32))
                self.flown_before.append(self.flown[1])
        elif t == "POSITION_TARGET_LOCAL_NED":
            tgt = (msg.x, msg.y, msg.z)
            if not math.isfinite(sum(tgt)):
                return
            M = mavlink
            vel_ignored = msg.type_mask & (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                                           | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
            vel = (msg.vx, msg.vy, msg.vz)
            vel = None if vel_ignored or not math.isfinite(sum(vel)) else vel
            yaw_ok = not msg.type_mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE and math.isfinite(msg.yaw)
            self.target = (tgt, vel, msg.yaw if yaw_ok else None)
        elif t == "ODOMETRY":
            self.on_odometry(msg)

    def run(self, until=None) -> None:
        quiet_gc()
        sock = self.link.sock
        while not self._stop and (until is None or not until()):
            due = self.warm_due()
            timeout = 0.2 if due is None else min(0.2, max(0.0, due - time.perf_counter()))
            r, _, _ = select.select([sock], [], [], timeout)
            if not r and due is not None and time.perf_counter() >= due:
                self.warm()
                continue
            if r:
                self._rx_t = time.perf_counter()  # arrival: decoding is part of the processing
                self._rx_cpu = time.thread_time()
                for msg in self.link.receive(1, only=COMPANION_INPUT_IDS):  # a second read: an EAGAIN exception
                    self.on_message(msg)
            now = time.monotonic()
            if now - self._last_hb > 1.0 and self.link.peer is not None:
                self._last_hb = now
                self.link.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                                 mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                                 mavlink.MAV_STATE_ACTIVE, 3))
        self.link.close()


def main(actor: NumpyActor, port: int, signing_key: bytes | None = None, report_every_s: float = 10.0,
         on_ready=None, plan: bool = True, warm_up: bool = True) -> dict:
    comp = Companion(actor, port, signing_key, plan=plan, warm_up=warm_up)
    if on_ready is not None:
        on_ready()  # the port is bound: the vehicle's states will reach us
    signal.signal(signal.SIGTERM, comp.stop)
    signal.signal(signal.SIGINT, comp.stop)
    last = [time.monotonic()]

    def report() -> bool:
        if report_every_s > 0 and time.monotonic() - last[0] > report_every_s and comp.stats.answered:
            last[0] = time.monotonic()
            s = comp.stats.summary()
            print(f"companion: {s['answered']} answered, inference p50 {s['inference_us_p50']} us, "
                  f"loop p50 {s['loop_us_p50']} us", file=sys.stderr, flush=True)
        return False

    comp.run(until=report)
    summary = comp.stats.summary()
    print(f"companion stopped: {json.dumps(summary)}", file=sys.stderr, flush=True)
    return summary
