"""The paper's 216 robustness starts with lost commands, flown by the real companion and the
real-time simulator in one process (training.lossy_link), with and without the plan.

usage: .venv/bin/python scripts/lossy_robustness.py [LEG_LOSS ...]   (default: 0.054 0.10)
(0.054 per leg loses ~20 % of the steps' commands, as `uav eval model-error`'s "command loss 20%")
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from flightsim.paper import EPISODE_STEPS, TARGET_NED, TERMINATION_DISTANCE_M
from policy.actor import load_actor
from training.lossy_link import lossy_flight
from training.protocols import robustness_start_states


def episode(actor, start, plan: bool, leg_loss: float, seed: int) -> tuple[bool, float, float]:
    """(survived, mean distance, share of steps whose command was lost)."""
    distances, lost, ended = lossy_flight(actor, start, TARGET_NED, plan=plan, leg_loss=leg_loss, seed=seed,
                                          steps=EPISODE_STEPS, termination_m=TERMINATION_DISTANCE_M)
    return not ended, float(np.mean(distances)), lost / len(distances)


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
