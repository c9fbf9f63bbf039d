"""The best classical controller with its speed and tilt caps raised (docs/results.md, "Where the
mean distance goes"): the 216 starts nominal and with a one-step delay, and the 1.5 m/s paths, on
the twin.  ``python docs/history/pid_caps.py`` (about 2 minutes on the 2-core host)."""

import dataclasses
import math

from firmware_bridge.controller import DEFAULT_GAINS
from firmware_bridge.pid_agents import BEST_CLASSICAL_COLLECTIVE_I, BEST_CLASSICAL_POSITION_I, ObservationPidAgent
from training import evaluate as E


def figures(agent) -> str:
    rows = E.model_error(agent, names=["nominal", "delay 1 step"], simulator="twin")
    out = [f"{name} {r['survived']} {r['mean_distance_m']:.4f}" for name, r in rows.items()]
    paths, _ = E.trajectories(agent, simulator="twin", speeds=(1.5,))
    out.append("1.5 m/s " + " / ".join(f"{t['mean_distance_m']:.4f}" for t in paths))
    return " | ".join(out)


for speed_xy, tilt_deg in ((3.0, 50), (4.0, 50), (5.0, 50), (3.0, 60), (5.0, 60), (6.0, 65)):
    gains = dataclasses.replace(DEFAULT_GAINS, max_speed_xy=speed_xy, max_tilt_rad=math.radians(tilt_deg))
    agent = ObservationPidAgent(gains, BEST_CLASSICAL_POSITION_I, BEST_CLASSICAL_COLLECTIVE_I)
    print(f"max_speed_xy {speed_xy} m/s, max_tilt {tilt_deg} deg: {figures(agent)}", flush=True)
