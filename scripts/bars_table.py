"""Issue #11's bars, one Markdown row per policy, from scripts/evaluate_all.py's JSON files (the
PID's 1.5 m/s figures, the bar those trajectories are held to, from the files' "pid" entry when
they hold one - the PID measured in the same run - else from docs/eval_general_v3.json).

usage: .venv/bin/python scripts/bars_table.py EVAL.json [EVAL.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

RECORDED_PID = Path(__file__).resolve().parents[1] / "docs" / "eval_general_v3.json"
NOT_MODEL_ERRORS = ("nominal", "delay 1 step", "delay 2 steps", "command loss 20%")


def fast_paths(r: dict) -> dict[str, float]:
    return {t["path"]: t["mean_distance_m"] for t in r["trajectories"] if t["speed_mps"] == 1.5}


def bars(r: dict, pid: dict) -> dict[str, bool]:
    me, rob, yaw, rec = r["model_error"], r["robustness"], r["yaw_step"], r["recovery"]
    errors = [k for k in me if k not in NOT_MODEL_ERRORS]
    fast, pid_fast = fast_paths(r), fast_paths(pid)
    return {
        "envelope": r["envelope"]["survived"] >= 995,
        "216 mean": rob["survived"] == 216 and rob["mean_distance_m"] <= 0.15,
        "216 median": rob["median_final_distance_m"] <= 0.01,
        "model errors": all(me[k]["survived"] == 216 and me[k]["median_final_distance_m"] <= 0.03 for k in errors),
        "delay 1": me["delay 1 step"]["survived"] == 216 and me["delay 1 step"]["mean_distance_m"] <= 0.25,
        "1.5 m/s <= PID": all(fast[p] <= pid_fast[p] for p in fast),
        "0.2 m/s": all(t["mean_distance_m"] <= 0.03 for t in r["trajectories"] if t["speed_mps"] == 0.2),
        "yaw": bool(yaw["survived"]) and yaw["reached_s"] is not None and yaw["reached_s"] <= 3
        and yaw["max_distance_m"] <= 0.1,
        "recovery": bool(rec["survived"]) and bool(rec["upside_down"]["survived"]),
    }


def row(name: str, r: dict, met: dict[str, bool]) -> str:
    me, rob, yaw, rec = r["model_error"], r["robustness"], r["yaw_step"], r["recovery"]
    errors = [k for k in me if k not in NOT_MODEL_ERRORS]
    worst = max(errors, key=lambda k: me[k]["median_final_distance_m"])
    fast = fast_paths(r)
    slow = max(t["mean_distance_m"] for t in r["trajectories"] if t["speed_mps"] == 0.2)
    cells = [
        name, f"{r['envelope']['survived']}/1000",
        f"{rob['mean_distance_m']:.3f} / {rob['median_final_distance_m']:.3f} m",
        f"{me[worst]['median_final_distance_m']:.3f} m ({worst})",
        f"{me['mass -20%']['median_final_distance_m']:.3f} m",
        f"{me['delay 1 step']['survived']}, {me['delay 1 step']['mean_distance_m']:.3f} m",
        f"{fast['line']:.3f} / {fast['square']:.3f} / {fast['sine']:.3f} m", f"{slow:.3f} m",
        f"{yaw['reached_s']:.2f} s, {yaw['max_distance_m']:.3f} m",
        f"{'yes' if rec['survived'] else 'no'} / {'yes' if rec['upside_down']['survived'] else 'no'}",
        f"{sum(met.values())}/{len(met)}",
    ]
    return "| " + " | ".join(cells) + " |"


def main(paths: list[str]) -> None:
    policies: dict[str, dict] = {}
    for p in paths:
        policies.update(json.loads(Path(p).read_text()))
    print("| policy | envelope | 216 mean / median | worst model-error median | mass −20 % | delay 1 | "
          "1.5 m/s line / square / sine | 0.2 m/s worst | yaw step | pitch 90° / upside down | bars met |")
    print("|" + "---|" * 11)
    pid = policies.get("pid") or json.loads(RECORDED_PID.read_text())["pid"]
    count: dict[str, int] = {}
    for name, r in policies.items():
        met = bars(r, pid)
        for k, v in met.items():
            count[k] = count.get(k, 0) + int(v)
        print(row(name, r, met))
    print(f"\npolicies meeting each bar (of {len(policies)}): " + ", ".join(f"{k} {v}" for k, v in count.items()))
    print("PID reference for the 1.5 m/s bar: " + ("the 'pid' entry of these files" if "pid" in policies
                                                     else f"{RECORDED_PID.name} (not measured in this run)"))


if __name__ == "__main__":
    main(sys.argv[1:])
