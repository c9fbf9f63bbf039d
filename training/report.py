"""Printed tables (ours beside the paper's) and matplotlib figures like the paper's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightsim import constants as C
from flightsim.paper import EPISODE_STEPS
from policy.actor import GENERAL_WEIGHTS
from training import protocols as P


def robustness_table(rows: dict[str, dict]) -> str:
    """rows: agent name -> robustness summary."""
    paper = P.PAPER_ROBUSTNESS
    head = f"{'robustness (216 starts)':<26}" + "".join(f"{n:>16}" for n in rows) + f"{'paper':>12}"
    lines = [head, "-" * len(head)]
    for key, label in (("survived", "survived"), ("mean_distance_m", "mean dist [m]"),
                       ("median_final_distance_m", "median final [m]"), ("mean_eval_return", "mean eval return"),
                       ("median_eval_return", "median eval return"), ("std_eval_return", "std eval return"),
                       ("min_eval_return", "min eval return")):
        vals = "".join(f"{_fmt(r.get(key)):>16}" for r in rows.values())
        pv = paper.get(key, None)
        pv_s = f"~{pv:.2f}" if key == "mean_distance_m" else ("n/a" if pv is None else _fmt(pv))  # read off its plot
        lines.append(f"{label:<26}{vals}{pv_s:>12}")
    return "\n".join(lines)


def trajectories_table(rows: dict[str, list[dict]]) -> str:
    names = list(rows)
    head = f"{'trajectory':<16}{'speed':>6}" + "".join(f"{n + ' [m]':>20}" for n in names) + f"{'paper [m]':>12}"
    lines = [head, "-" * len(head)]
    first = rows[names[0]]
    for i, t in enumerate(first):
        vals = ""
        for n in names:
            r = rows[n][i]
            mark = "" if r["survived"] else " x"
            vals += f"{r['mean_distance_m']:>18.3f}{mark:<2}"
        lines.append(f"{t['path']:<16}{t['speed_mps']:>6.1f}{vals}{t['paper_mean_distance_m']:>12.2f}")
    lines.append("(x: aborted beyond 3.2 m)")
    return "\n".join(lines)


def recovery_table(rows: dict[str, dict]) -> str:
    lines = [f"{'recovery from (0,0,6) m z-up':<34}{'survived':>10}{'final dist [m]':>16}"]
    for n, r in rows.items():
        lines.append(f"{n + ', pitch 90 deg':<34}{str(r['survived']):>10}{r['final_distance_m']:>16.3f}")
        if "upside_down" in r:
            u = r["upside_down"]
            lines.append(f"{n + ', upside down':<34}{str(u['survived']):>10}{u['final_distance_m']:>16.3f}")
    lines.append(f"{'paper, pitch 90 deg':<34}{'True':>10}{'n/a':>16}")
    return "\n".join(lines)


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"


def plot_episode(trace: dict, title: str, out: Path) -> Path:
    """Paper-style figure: x, y, z vs time with the target; angular rates; PWM; 3D path (z-up)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trace["time_s"]
    pos = C.ned_to_zup(trace["position_ned"])
    tgt = C.ned_to_zup(trace["target_ned"])
    fig = plt.figure(figsize=(13, 8))
    for k, name in enumerate("xyz"):
        ax = fig.add_subplot(3, 3, 1 + 3 * k)
        ax.plot(t, pos[:, k], label="drone")
        ax.plot(t, tgt[:, k], "--", label="target")
        ax.set_ylabel(f"{name} [m] (z-up)")
        if k == 0:
            ax.legend(loc="best", fontsize=8)
            ax.set_title(title)
    ax.set_xlabel("time [s]")
    ax = fig.add_subplot(3, 3, 2)
    for k, name in enumerate(("p", "q", "r")):
        ax.plot(t, trace["body_rates"][:, k], label=name)
    ax.set_ylabel("body rates [rad/s]")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(3, 3, 5)
    for k, name in enumerate(C.MOTOR_NAMES):
        ax.plot(t, trace["pwm"][:, k], label=name, lw=0.8)
    ax.set_ylabel("PWM [0-100]")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(3, 3, 8)
    d = np.linalg.norm(trace["position_ned"] - trace["target_ned"], axis=1)
    ax.plot(t, d)
    ax.set_ylabel("distance [m]")
    ax.set_xlabel("time [s]")
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], label="drone")
    ax.plot(tgt[:, 0], tgt[:, 1], tgt[:, 2], "--", label="target")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z (up)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def plot_robustness(results, title: str, out: Path) -> Path:
    """All 216 distance curves, with the median."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for r in results:
        ax.plot(np.arange(len(r.distances)) * C.CONTROL_DT_S, r.distances, color="tab:blue", alpha=0.08, lw=0.8)
    full = [r.distances for r in results if len(r.distances) == EPISODE_STEPS]
    if full:
        ax.plot(np.arange(EPISODE_STEPS) * C.CONTROL_DT_S, np.median(np.stack(full), axis=0), color="k", label="median")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to target [m]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def model_error_table(rows: dict[str, dict[str, dict]]) -> str:
    """rows: agent -> perturbation -> summary (216 starts each)."""
    names = list(rows)
    perts = list(next(iter(rows.values())))
    head = f"{'model error (216 starts)':<26}" + "".join(f"{n + ' surv/mean/med':>30}" for n in names)
    lines = [head, "-" * len(head)]
    for p in perts:
        cells = ""
        for n in names:
            r = rows[n][p]
            cells += f"{r['survived']:>12d} / {r['mean_distance_m']:6.3f} / {r['median_final_distance_m']:6.3f}"
        lines.append(f"{p:<26}{cells}")
    lines.append("(survived of 216; mean distance [m]; median final distance [m])")
    return "\n".join(lines)


def envelope_table(rows: dict[str, dict]) -> str:
    """rows: agent -> envelope summary (with by_heading_deg / by_tilt_deg bins)."""
    names = list(rows)
    first = rows[names[0]]
    head = f"{'envelope':<26}" + "".join(f"{n:>16}" for n in names)
    lines = [head, "-" * len(head)]
    lines.append(f"{'survived':<26}" + "".join(f"{r['survived']:>11d}/{r['episodes']:<4d}" for r in rows.values()))
    lines.append(f"{'survival rate':<26}" + "".join(f"{100 * r['survival_rate']:>15.1f}%" for r in rows.values()))
    lines.append(f"{'median final dist [m]':<26}" + "".join(f"{r['median_final_distance_m']:>16.3f}"
                                                           for r in rows.values()))
    for key, label in (("by_heading_deg", "|heading|"), ("by_tilt_deg", "tilt")):
        for i, b in enumerate(first[key]):
            cells = ""
            for r in rows.values():
                bb = r[key][i]
                cells += f"{bb['survived']:>11d}/{bb['episodes']:<4d}"
            lines.append(f"{label + ' ' + str(b['from']) + '-' + str(b['to']) + ' deg':<26}{cells}")
    return "\n".join(lines)


def plot_model_error(rows: dict[str, dict[str, dict]], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    perts = list(next(iter(rows.values())))
    x = np.arange(len(perts))
    w = 0.8 / len(rows)
    fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for k, (name, res) in enumerate(rows.items()):
        axes[0].bar(x + k * w, [res[p]["median_final_distance_m"] for p in perts], w, label=name)
        axes[1].bar(x + k * w, [res[p]["mean_distance_m"] for p in perts], w, label=name)
    axes[0].set_ylabel("median final distance [m]")
    axes[1].set_ylabel("mean distance [m]")
    axes[0].legend()
    axes[1].set_xticks(x + 0.4 - w / 2, perts, rotation=30, ha="right", fontsize=8)
    axes[0].set_title("the 216 robustness starts under each model error alone")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def plot_envelope(rows: dict[str, dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, key, label in ((axes[0], "by_heading_deg", "start |heading| [deg]"),
                           (axes[1], "by_tilt_deg", "start tilt [deg]")):
        for name, r in rows.items():
            bins = r[key]
            centres = [(b["from"] + b["to"]) / 2 for b in bins]
            rate = [100 * b["survived"] / b["episodes"] if b["episodes"] else np.nan for b in bins]
            ax.plot(centres, rate, "o-", label=name)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("survived [%]")
    axes[0].legend()
    fig.suptitle("random starts across the envelope")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


# Issue #11's bars over `uav eval all`'s JSON (one entry per policy: every protocol's summary)

PROTOCOLS = ("robustness", "envelope", "model_error", "trajectories", "yaw_step", "recovery")
"""The protocols one entry of `uav eval all`'s JSON holds, in the order it runs them
(``training.evaluate.every_protocol``); the bars need all six."""
NOT_MODEL_ERRORS = ("nominal", "delay 1 step", "delay 2 steps", "command loss 20%")
"""model_error's cases that are not a model error (the bar on model errors skips them)."""
BARS_HEADER = ("| policy | envelope | 216 mean / median | worst model-error median | mass −20 % | delay 1 | "
               "1.5 m/s line / square / sine | 0.2 m/s worst | yaw step | pitch 90° / upside down | bars met |")


def _fast_paths(r: dict) -> dict[str, float]:
    return {t["path"]: t["mean_distance_m"] for t in r["trajectories"] if t["speed_mps"] == 1.5}


def issue11_bars(r: dict, pid: dict) -> dict[str, bool]:
    """Which of issue #11's nine bars one policy's results meet; ``pid`` is the PID's results, the
    reference the 1.5 m/s trajectories are held to."""
    me, rob, yaw, rec = r["model_error"], r["robustness"], r["yaw_step"], r["recovery"]
    errors = [k for k in me if k not in NOT_MODEL_ERRORS]
    fast, pid_fast = _fast_paths(r), _fast_paths(pid)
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


def bars_row(name: str, r: dict, met: dict[str, bool]) -> str:
    """One Markdown row of the bars table (columns: ``BARS_HEADER``)."""
    me, rob, yaw, rec = r["model_error"], r["robustness"], r["yaw_step"], r["recovery"]
    errors = [k for k in me if k not in NOT_MODEL_ERRORS]
    worst = max(errors, key=lambda k: me[k]["median_final_distance_m"])
    fast = _fast_paths(r)
    slow = max(t["mean_distance_m"] for t in r["trajectories"] if t["speed_mps"] == 0.2)
    reached = "not reached" if yaw["reached_s"] is None else f"{yaw['reached_s']:.2f} s"
    cells = [
        name, f"{r['envelope']['survived']}/{r['envelope']['episodes']}",
        f"{rob['mean_distance_m']:.3f} / {rob['median_final_distance_m']:.3f} m",
        f"{me[worst]['median_final_distance_m']:.3f} m ({worst})",
        f"{me['mass -20%']['median_final_distance_m']:.3f} m",
        f"{me['delay 1 step']['survived']}, {me['delay 1 step']['mean_distance_m']:.3f} m",
        f"{fast['line']:.3f} / {fast['square']:.3f} / {fast['sine']:.3f} m", f"{slow:.3f} m",
        f"{reached}, {yaw['max_distance_m']:.3f} m",
        f"{'yes' if rec['survived'] else 'no'} / {'yes' if rec['upside_down']['survived'] else 'no'}",
        f"{sum(met.values())}/{len(met)}",
    ]
    return "| " + " | ".join(cells) + " |"


def missing_protocols(policies: dict[str, dict]) -> list[str]:
    """'name: protocol' for each protocol the bars need that an entry lacks (a partial `uav eval all`)."""
    return [f"{name}: {p}" for name, r in policies.items() for p in PROTOCOLS if p not in r]


RECORDED_PID = GENERAL_WEIGHTS.parent / "eval.json"
"""The firmware's PID as it flies now (its "pid" entry: the retuned gains, measured 2026-12-23;
"pid (first gains)" is the one measured beside the shipped general policy): the 1.5 m/s bar's
reference when the files given to `uav eval bars` hold no PID of their own."""


def bars_table(policies: dict[str, dict]) -> str:
    """Issue #11's bars, one Markdown row per policy, a count of the policies meeting each bar,
    and the PID reference: the policies' "pid" entry (the PID measured in the same run), else
    ``RECORDED_PID``'s."""
    if "pid" in policies:
        pid, source = policies["pid"], "the 'pid' entry of these files"
    else:
        pid = json.loads(RECORDED_PID.read_text())["pid"]
        source = "policy/weights/general/eval.json (not measured in this run)"
    lines = [BARS_HEADER, "|" + "---|" * 11]
    count: dict[str, int] = {}
    for name, r in policies.items():
        met = issue11_bars(r, pid)
        for k, v in met.items():
            count[k] = count.get(k, 0) + int(v)
        lines.append(bars_row(name, r, met))
    lines += ["", f"policies meeting each bar (of {len(policies)}): " + ", ".join(f"{k} {v}" for k, v in count.items()),
              f"PID reference for the 1.5 m/s bar: {source}"]
    return "\n".join(lines)
