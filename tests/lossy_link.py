"""A flight over a lossy link in one process: the real companion (``policy.companion``) and the
real-time simulator (``flightsim.sim_process``), their own classes and MAVLink messages, the
datagrams between them dropped per leg -- simulator -> firmware -> companion for the state,
back the same way for the command -- with the firmware's action -> PWM pass-through done here.
Fast and seeded: it measures the plan (``Companion(plan=True)``) against holding the last
command over many drop patterns (``tests/test_plan.py``); the flight over real UDP between
real processes is ``tests/test_faults.py``'s.  A test harness beside ``tests/sitl.py``: it
imports the simulator and the companion together, which no process of ours may.
"""

from __future__ import annotations

import math

import numpy as np

from flightsim import constants as C
from flightsim.model import VehicleState
from flightsim.sim_process import SimConfig, Simulator, state_fields
from mavlink_links import free_udp_port, mavlink, motor_command_fields, new_mav, pack_fast
from policy.actor import NumpyActor
from policy.companion import Companion

M = mavlink
_VEHICLE = new_mav(1, 1)
_POSITION_ONLY = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                  | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
                  | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                  | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


def _message(cls, *fields):
    return _VEHICLE.decode(bytearray(pack_fast(_VEHICLE, cls, *fields)))


def _motor_command(time_usec: int, pwm: list[float], plan_pwm: list[float] | None):
    """HIL_ACTUATOR_CONTROLS as the firmware sends it: PWM / 100, the plan (NaN: none), armed."""
    return _message(M.MAVLink_hil_actuator_controls_message, *motor_command_fields(time_usec, pwm, plan_pwm))


class _Companion(Companion):
    """The companion, its answers kept instead of sent."""

    answer: list[float] | None = None

    def _send(self, time_usec: int, answer: list[float]) -> None:
        self.answer = answer


def lossy_flight(actor: NumpyActor, start: VehicleState, target_ned, *, plan: bool, leg_loss: float, seed: int,
                 steps: int, first_pwm: float = C.HOVER_PWM, handover: bool = False,
                 termination_m: float | None = None) -> tuple[list[float], int, bool]:
    """Fly ``steps`` control steps from ``start`` to ``target_ned`` (NED), each of the four legs
    dropping a datagram with probability ``leg_loss``; the motors start at ``first_pwm`` (with
    ``handover``, the companion is told so, as the firmware's handover report does).  Stops early
    beyond ``termination_m`` or on the ground.  Returns the distance after each step, the
    number of steps flown without their own command, and whether it stopped early."""
    sim = Simulator(SimConfig(free_udp_port(), lockstep=False, start=start))
    comp = _Companion(actor, free_udp_port(), plan=plan)
    rng = np.random.default_rng(seed)
    try:
        comp.on_message(_message(M.MAVLink_position_target_local_ned_message, 0, M.MAV_FRAME_LOCAL_NED,
                                 _POSITION_ONLY, *target_ned, 0, 0, 0, 0, 0, 0, 0.0, 0))
        first = _motor_command(sim.time_usec(), [first_pwm] * 4, None)
        if handover:
            comp.on_message(first)  # the action last flown, before the companion's first state
        sim._apply(first)
        distances, lost = [], 0
        for _ in range(steps):
            if rng.random() >= leg_loss and rng.random() >= leg_loss:  # the state reaches the companion
                comp.on_message(_message(M.MAVLink_odometry_message, *state_fields(sim.raw, False, sim.time_usec())))
                if rng.random() >= leg_loss and rng.random() >= leg_loss:  # and its command the simulator
                    action = np.asarray(comp.answer, dtype=np.float64)
                    sim._apply(_motor_command(sim.time_usec(), C.action_to_pwm(action[:4]),
                                              C.action_to_pwm(action[4:]) if plan else None))
            lost += sim.applied_usec != sim.time_usec()
            sim.step()
            distances.append(math.dist(sim.raw[0:3], target_ned))
            if termination_m is not None and (distances[-1] > termination_m or sim.model.on_ground(sim.raw)):
                return distances, lost, True
        return distances, lost, False
    finally:
        sim.link.close()
        comp.link.close()
