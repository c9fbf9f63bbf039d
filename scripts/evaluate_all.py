"""Every protocol of issue #11 for the named policies and the PID, in one run, as one JSON file.

usage: .venv/bin/python scripts/evaluate_all.py OUT.json [POLICY ...]   (default: general pid)
(a POLICY is a shipped name, a weights file, or 'pid' for the firmware's cascaded PID;
two processes, e.g. one for the policy and one for the PID, use both cores)
(each protocol alone: `uav eval robustness|trajectories|recovery|envelope|model-error`)
"""

from __future__ import annotations

import json
import sys
import time

from policy.actor import load_actor
from training import evaluate as E


def main(out: str, policies: list[str]) -> None:
    agents = {name: E.PidAgent() if name == "pid" else E.PolicyAgent(load_actor(name)) for name in policies}
    results = {}
    t0 = time.time()
    for name, agent in agents.items():
        results[name] = {
            "robustness": E.robustness(agent)[0],
            "envelope": E.envelope(agent, n=1000)[0],
            "model_error": E.model_error(agent),
            "trajectories": E.trajectories(agent)[0],
            "yaw_step": E.yaw_step(agent),
            "recovery": E.recovery(agent)[0],
        }
        print(f"{name}: done at {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    with open(out, "w") as fh:
        json.dump(results, fh, indent=1, default=float)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:] or ["general", "pid"])
