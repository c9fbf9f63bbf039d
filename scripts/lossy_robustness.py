"""The paper's 216 robustness starts with lost commands, flown by the real companion and the
real-time simulator in one process (their own classes, the datagrams between them dropped per
leg; the firmware's action -> PWM pass-through done here), with and without the plan.

usage: .venv/bin/python scripts/lossy_robustness.py [LEG_LOSS ...]   (default: 0.054 0.10)
(0.054 per leg loses ~20 % of the steps' commands, as `uav eval model-error`'s "command loss 20%")
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from flightsim import constants as C
from flightsim.paper import EPISODE_STEPS, TARGET_NED, TERMINATION_DISTANCE_M
from flightsim.sim_process import SimConfig, Simulator, state_fields
from mavlink_links import HIL_ARMED_FLAG, NO_PLAN_HIL, free_udp_port, mavlink, new_mav, pack_fast, pwm_to_hil
from policy.actor import load_actor
from policy.companion import Companion
from training.protocols import robustness_start_states

M = mavlink
VEHICLE = new_mav(1, 1)


def _decode(cls, *fields):
    return VEHICLE.decode(bytearray(pack_fast(VEHICLE, cls, *fields)))


def episode(actor, start, plan: bool, leg_loss: float, seed: int) -> tuple[bool, float, float]:
    """(survived, mean distance, share of steps whose command was lost)."""
    sim = Simulator(SimConfig(free_udp_port(), lockstep=False, start=start))
    comp = Companion(actor, free_udp_port(), plan=plan)
    sent = []
    comp._send = lambda t, answer: sent.append(answer)
    rng = np.random.default_rng(seed)
    ignored = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
               | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
               | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
               | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    try:
        comp.on_message(_decode(M.MAVLink_position_target_local_ned_message, 0, M.MAV_FRAME_LOCAL_NED, ignored,
                                *TARGET_NED, 0, 0, 0, 0, 0, 0, 0.0, 0))
        hover = pwm_to_hil([C.HOVER_PWM] * 4)
        sim._apply(_decode(M.MAVLink_hil_actuator_controls_message, sim.time_usec(), hover + NO_PLAN_HIL + [0.0] * 8,
                           HIL_ARMED_FLAG, 0))
        dists, lost = [], 0
        for _ in range(EPISODE_STEPS):
            if rng.random() >= leg_loss and rng.random() >= leg_loss:  # the state reaches the companion
                comp.on_message(_decode(M.MAVLink_odometry_message, *state_fields(sim.raw, False, sim.time_usec())))
                answer = sent[-1]
                if rng.random() >= leg_loss and rng.random() >= leg_loss:  # and its command the simulator
                    pwm = pwm_to_hil(C.action_to_pwm(np.asarray(answer[:4], dtype=np.float64)))
                    nxt = pwm_to_hil(C.action_to_pwm(np.asarray(answer[4:], dtype=np.float64))) if plan \
                        else NO_PLAN_HIL
                    sim._apply(_decode(M.MAVLink_hil_actuator_controls_message, sim.time_usec(),
                                       pwm + nxt + [0.0] * 8, HIL_ARMED_FLAG, 0))
            lost += sim.applied_usec != sim.time_usec()
            sim.step()
            d = math.dist(sim.raw[0:3], TARGET_NED)
            dists.append(d)
            if d > TERMINATION_DISTANCE_M or sim.model.on_ground(sim.raw):
                return False, float(np.mean(dists)), lost / len(dists)
        return True, float(np.mean(dists)), lost / len(dists)
    finally:
        sim.link.close()
        comp.link.close()


def main(leg_losses: list[float]) -> None:
    actor = load_actor("default")
    starts = robustness_start_states()
    out = {}
    for leg in leg_losses:
        for plan in (False, True):
            t0 = time.time()
            res = [episode(actor, s, plan, leg, seed=i) for i, s in enumerate(starts)]
            row = {"leg_loss": leg, "plan": plan, "episodes": len(res), "survived": sum(r[0] for r in res),
                   "mean_distance_m": round(float(np.mean([r[1] for r in res])), 3),
                   "commands_lost": round(float(np.mean([r[2] for r in res])), 3),
                   "wall_s": round(time.time() - t0, 1)}
            out[f"{leg}/{'plan' if plan else 'hold'}"] = row
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main([float(v) for v in sys.argv[1:]] or [0.054, 0.10])
