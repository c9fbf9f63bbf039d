"""Issue #23's acceptance table: controllers side by side on the rows it judges a learned
controller by, each bar relative to the best classical controller (the teacher) flown in the
same run, and what each controller met.

    python -m training.ablation default clone RUN/best_actor.npz --simulator twin --json out.json

Policies are anything ``policy.actor.load_actor`` takes, or a classical controller by name
(firmware_bridge.pid_agents.CLASSICAL_CONTROLLERS: ``predictor-N`` is the best classical
controller behind a Smith predictor for an action delay of N steps, the one built for the delay
rows); the best classical controller (firmware_bridge.pid_agents.best_classical_agent) is always
flown first.  On the twin the whole table takes about a minute per policy on two cores (a
classical controller, a Python loop per vehicle: 3-12 min); ``--simulator jsbsim`` flies the
reference.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from training import evaluate as E

MODEL_ERROR_ROWS = ("mass +20%", "mass -20%", "front_left -15%", "front_right -15%", "rear_left -15%",
                    "rear_right -15%", "motor lag 50 ms", "wind 0.3 N", "noise 1 cm, 0.05 rad/s")


def acceptance_figures(agent, simulator: str = "twin", envelope_episodes: int = 1000) -> dict:
    """One controller's figures on every row of issue #23's acceptance."""
    out: dict = {}
    rob, _ = E.robustness(agent, simulator=simulator)
    out["nominal"] = {k: rob[k] for k in ("survived", "mean_distance_m", "median_final_distance_m",
                                          "mean_distance_by_time_m")}
    errors = E.model_error(agent, names=["delay 1 step", "delay 2 steps", *MODEL_ERROR_ROWS], simulator=simulator)
    out["model_error"] = errors
    trajs, _ = E.trajectories(agent, simulator=simulator)
    out["trajectories"] = {f"{t['path']} {t['speed_mps']:g} m/s": t["mean_distance_m"] for t in trajs}
    out["trajectories_survived"] = int(sum(t["survived"] for t in trajs))
    env, _ = E.envelope(agent, n=envelope_episodes, simulator=simulator)
    out["envelope_survived"] = env["survived"]
    rec, _ = E.recovery(agent, simulator=simulator)
    out["recovery"] = {"pitch 90": rec["survived"], "upside down": rec["upside_down"]["survived"]}
    return out


def bars(fig: dict, teacher: dict) -> dict[str, bool]:
    """Issue #23's acceptance, bar by bar, against the teacher's figures of the same run."""
    me, te = fig["model_error"], teacher["model_error"]
    out = {
        "one-step delay mean <= 0.8 x teacher": me["delay 1 step"]["mean_distance_m"]
        <= 0.8 * te["delay 1 step"]["mean_distance_m"],
        "two-step delay >= 205/216 survive": me["delay 2 steps"]["survived"] >= 205,
        "two-step delay mean <= 0.35 m": me["delay 2 steps"]["mean_distance_m"] <= 0.35,
        "nominal 216/216": fig["nominal"]["survived"] == 216,
        "nominal mean <= teacher": fig["nominal"]["mean_distance_m"] <= teacher["nominal"]["mean_distance_m"],
        "nominal median final <= 0.005 m": fig["nominal"]["median_final_distance_m"] <= 0.005,
        "model errors 216/216, median final <= 0.01 m": all(
            me[k]["survived"] == 216 and me[k]["median_final_distance_m"] <= 0.01 for k in MODEL_ERROR_ROWS),
        "envelope >= 999/1000": fig["envelope_survived"] >= 999,
        "pitch 90 and upside-down recovery": all(fig["recovery"].values()),
    }
    for name, d in fig["trajectories"].items():
        t = teacher["trajectories"][name]
        if name.endswith(" 1.5 m/s"):
            out[f"{name} <= 0.85 x teacher"] = d <= 0.85 * t
        else:
            out[f"{name} <= teacher + 0.002 m"] = d <= t + 0.002
    return out


def markdown(figures: dict[str, dict]) -> str:
    """The table, one column per controller (the teacher first), and the bars met per learner."""
    names = list(figures)
    first = figures[names[0]]

    def row(label, get):
        return f"| {label} | " + " | ".join(get(figures[n]) for n in names) + " |"

    lines = ["| row | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines.append(row("216 nominal: survived / mean / median final [m]", lambda f: "{} / {:.4f} / {:.4f}".format(
        f["nominal"]["survived"], f["nominal"]["mean_distance_m"], f["nominal"]["median_final_distance_m"])))
    for k in ("delay 1 step", "delay 2 steps", *MODEL_ERROR_ROWS):
        lines.append(row(f"216, {k}: survived / mean / median final [m]", lambda f, k=k: "{} / {:.4f} / {:.4f}".format(
            f["model_error"][k]["survived"], f["model_error"][k]["mean_distance_m"],
            f["model_error"][k]["median_final_distance_m"])))
    for label, get in (("216 nominal", lambda f: f["nominal"]),
                       ("216, delay 1 step", lambda f: f["model_error"]["delay 1 step"])):
        windows = get(first).get("mean_distance_by_time_m")
        if windows:  # where in time the mean comes from (training.evaluate.mean_distance_by_time)
            lines.append(row(f"{label}: the mean's share by time, {' / '.join(windows)} [m]",
                             lambda f, get=get: " / ".join(
                                 f"{v:.4f}" for v in get(f).get("mean_distance_by_time_m", {}).values())))
    for t in first["trajectories"]:
        lines.append(row(f"{t} mean distance [m]", lambda f, t=t: f"{f['trajectories'][t]:.4f}"))
    lines.append(row("envelope survived of 1000", lambda f: str(f["envelope_survived"])))
    lines.append(row("recovery pitch 90 / upside down", lambda f: "{} / {}".format(
        *("yes" if v else "no" for v in f["recovery"].values()))))
    lines.append("")
    for n in names[1:]:
        met = bars(figures[n], first)
        lines.append(f"- **{n}**: {sum(met.values())}/{len(met)} bars met; not met: "
                     + (", ".join(k for k, v in met.items() if not v) or "none"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from firmware_bridge.pid_agents import best_classical_agent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="policies (or predictor-N) to fly beside the best classical controller")
    ap.add_argument("--simulator", default="twin", choices=("twin", "jsbsim"))
    ap.add_argument("--envelope-episodes", type=int, default=1000)
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    agents = {"best classical": best_classical_agent()}
    for spec in args.policies:
        try:
            agents[spec] = E.agent_for(spec)
        except (ValueError, FileNotFoundError) as e:
            ap.error(str(e))
    figures = {name: acceptance_figures(a, args.simulator, args.envelope_episodes) for name, a in agents.items()}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=lambda o: o if math.isfinite(o) else None))
    print(markdown(figures))


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
