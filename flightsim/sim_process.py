"""The simulator process: serves the JSBSim model over the HIL MAVLink link.

Every control step it publishes the vehicle state as ODOMETRY (float32 position, quaternion,
velocity and rates, NED/FRD; ``quality`` 100 = on the ground) to the firmware, and applies the
motor commands that come back in HIL_ACTUATOR_CONTROLS (controls[0:4] = PWM / 100; the armed
flag in ``mode``; disarmed = motors stopped; controls[4:8] = the plan, the next step's PWM / 100
or NaN).

- Lockstep: the model advances only when the answer to the latest state (same time_usec)
  has arrived (an answer to another state is not applied), so a flight reproduces exactly;
  airborne it is paced to ``speed_factor`` times real time (PX4's PX4_SIM_SPEED_FACTOR), or
  runs as fast as the loop answers (``None``: the demo, tests, benchmarks).  While disarmed,
  the loop is paced at real time at most (an idle vehicle on the ground does not burn the
  CPU); an airborne start is held (not integrated) until the first armed command.
- Real time: it advances with the wall clock.  A step whose command has not arrived (lost or
  late) flies the plan that came with the previous step's command, else holds the last command
  (as an ESC does).
"""

from __future__ import annotations

import json
import select
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np

from flightsim.constants import GROUND_REST_Z_NED
from flightsim.model import ArDroneModel, ModelOptions, VehicleState, euler_to_quaternion, state_at
from mavlink_links import (
    FIRMWARE_COMPID,
    HIL_ARMED_FLAG,
    SIM_COMPID,
    VEHICLE_SYSID,
    UdpLink,
    hil_plan_to_pwm,
    hil_to_pwm,
    mavlink,
    new_mav,
    pack_fast,
    quiet_gc,
)


def ground_start() -> VehicleState:
    return state_at((0.0, 0.0, GROUND_REST_Z_NED), motor_pwm=np.zeros(4))


@dataclass
class SimConfig:
    firmware_port: int
    lockstep: bool = True
    start: VehicleState | None = None
    model_options: ModelOptions | None = None
    resend_s: float = 0.2
    """Lockstep: re-publish the state if no answer came for this long (firmware starting)."""
    speed_factor: float | None = None
    """Lockstep: pace flight to this many times real time (PX4's PX4_SIM_SPEED_FACTOR); None is
    as fast as the loop answers.  On the ground, disarmed, it paces at real time at most."""


def state_fields(raw: tuple, on_ground: bool, time_usec: int) -> tuple:
    """Field values (pymavlink order) of the ODOMETRY that carries one state (float32, NED/FRD);
    ``quality`` 100 says "on the ground" (the firmware's landed detection), 0 airborne."""
    n, e, d, vn, ve, vd, roll, pitch, yaw, p, q, r = raw
    quat = [float(v) for v in euler_to_quaternion(roll, pitch, yaw)]
    return (time_usec, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, n, e, d, quat, vn, ve, vd, p, q, r,
            _NAN21, _NAN21, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100 if on_ground else 0)


_NAN21 = [float("nan")] * 21




class Simulator:
    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        self.model = ArDroneModel()
        start = cfg.start or ground_start()
        self.model.reset(start, cfg.model_options)
        self.raw = self.model.raw_state()
        self.link = UdpLink.send_to("hil", cfg.firmware_port, new_mav(VEHICLE_SYSID, SIM_COMPID),
                                    trusted=(VEHICLE_SYSID, FIRMWARE_COMPID))
        self.hold = not self.model.on_ground()
        self.pwm = [0.0] * 4
        self.armed = False
        self.steps = 0
        self.stale = 0  # commands not applied: they answered another state
        self.held = 0  # real time: armed steps whose command was lost or late: the last one held...
        self.planned = 0  # ... or the plan that came with the previous step's command flown
        self.plan: list[float] | None = None  # the plan of the command in force (PWM), for its next step
        self.step_usec = int(round(self.model.control_dt_s * 1e6))
        self.applied_usec = -1
        self._stop = False
        self.last_cmd_wall = 0.0

    def time_usec(self) -> int:
        return int(round(self.model.time_s * 1e6))

    def publish(self) -> None:
        odo = state_fields(self.raw, self.model.on_ground(self.raw), self.time_usec())
        self.link.send_raw(pack_fast(self.link.mav, mavlink.MAVLink_odometry_message, *odo))

    def _apply(self, msg) -> bool:
        """Take the command if it answers the current state (lockstep), or is not older than the
        one in force (real time: a late datagram must not undo a newer command); True if taken."""
        answers = msg.time_usec == self.time_usec()
        if self.cfg.lockstep and not answers:
            self.stale += 1
            return False
        if not self.cfg.lockstep and msg.time_usec < self.applied_usec:
            self.stale += 1
            return False
        self.applied_usec = msg.time_usec
        self.pwm = hil_to_pwm(msg.controls)
        self.plan = hil_plan_to_pwm(msg.controls)
        self.armed = bool(msg.mode & HIL_ARMED_FLAG)
        self.last_cmd_wall = time.monotonic()
        return answers

    def step(self) -> None:
        if self.hold and self.armed:
            self.hold = False
        if not self.hold:
            now_usec = self.time_usec()
            if self.armed and self.applied_usec != now_usec:  # this step's command is lost or late
                if self.plan is not None and self.applied_usec == now_usec - self.step_usec:
                    self.pwm, self.plan = self.plan, None  # fly the plan (a repeat loss holds it)
                    self.planned += 1
                else:
                    self.held += 1
            self.model.step_unchecked(self.pwm, stopped=not self.armed)
            self.raw = self.model.raw_state()
            self.steps += 1

    def stop(self, *_args) -> None:
        self._stop = True

    def run(self, max_steps: int | None = None) -> None:
        quiet_gc()
        sock = self.link.sock
        dt = self.model.control_dt_s
        self.publish()
        last_pub = time.monotonic()
        next_tick = time.monotonic() + dt
        while not self._stop and (max_steps is None or self.steps < max_steps):
            if self.cfg.lockstep:
                r, _, _ = select.select([sock], [], [], self.cfg.resend_s)
                answered = False
                for m in self.link.receive():
                    if m.get_type() == "HIL_ACTUATOR_CONTROLS" and self._apply(m):
                        answered = True
                if answered:
                    paced = not self.armed or self.hold or self.cfg.speed_factor is not None
                    if paced:  # idle or held: real time (or faster); flying: the speed factor's pace
                        factor = self.cfg.speed_factor or 1.0
                        if not self.armed or self.hold:
                            factor = max(factor, 1.0)
                        delay = next_tick - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        next_tick = max(next_tick + dt / factor, time.monotonic())
                    else:
                        next_tick = time.monotonic() + dt
                    self.step()
                    self.publish()
                    last_pub = time.monotonic()
                elif time.monotonic() - last_pub > self.cfg.resend_s:
                    self.publish()
                    last_pub = time.monotonic()
            else:
                timeout = max(0.0, next_tick - time.monotonic())
                r, _, _ = select.select([sock], [], [], timeout)
                for m in self.link.receive():
                    if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                        self._apply(m)
                now = time.monotonic()
                if now >= next_tick:
                    next_tick += dt
                    if now - next_tick > 1.0:  # fell far behind (suspended): resync
                        next_tick = now + dt
                    self.step()
                    self.publish()
        self.link.close()

    def summary(self) -> dict:
        return {"steps": self.steps, "planned": self.planned, "held": self.held, "stale": self.stale}


def main(firmware_port: int, lockstep: bool = True, start: VehicleState | None = None,
         model_options: ModelOptions | None = None, speed_factor: float | None = None) -> None:
    sim = Simulator(SimConfig(firmware_port, lockstep, start, model_options, speed_factor=speed_factor))
    signal.signal(signal.SIGTERM, sim.stop)
    signal.signal(signal.SIGINT, sim.stop)
    sim.run()
    print(f"simulator stopped: {json.dumps(sim.summary())}", file=sys.stderr, flush=True)
