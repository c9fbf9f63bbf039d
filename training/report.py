"""Printed tables (ours beside the paper's) and matplotlib figures like the paper's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightsim import constants as C
from training import protocols as P


def robustness_table(rows: dict[str, dict]) -> str:
    """rows: agent name -> robustness summary."""
    paper = P.PAPER_ROBUSTNESS
    head = f"{'robustness (216 starts)':<26}" + "".join(f"{n:>12}" for n in rows) + f"{'paper':>12}"
    lines = [head, "-" * len(head)]
    for key, label in (("survived", "survived"), ("mean_distance_m", "mean dist [m]"),
                       ("median_final_distance_m", "median final [m]"), ("mean_eval_return", "mean eval return"),
                       ("median_eval_return", "median eval return"), ("std_eval_return", "std eval return"),
                       ("min_eval_return", "min eval return")):
        vals = "".join(f"{_fmt(r.get(key)):>12}" for r in rows.values())
        pv = paper.get(key, None)
        pv_s = "~0.36" if key == "mean_distance_m" else ("n/a" if pv is None else _fmt(pv))
        lines.append(f"{label:<26}{vals}{pv_s:>12}")
    return "\n".join(lines)


def trajectories_table(rows: dict[str, list[dict]]) -> str:
    names = list(rows)
    head = f"{'trajectory':<16}{'speed':>6}" + "".join(f"{n + ' [m]':>14}" for n in names) + f"{'paper [m]':>12}"
    lines = [head, "-" * len(head)]
    first = rows[names[0]]
    for i, t in enumerate(first):
        vals = ""
        for n in names:
            r = rows[n][i]
            mark = "" if r["survived"] else " x"
            vals += f"{r['mean_distance_m']:>12.3f}{mark:<2}"
        lines.append(f"{t['path']:<16}{t['speed_mps']:>6.1f}{vals}{t['paper_mean_distance_m']:>12.2f}")
    lines.append("(x: aborted beyond 3.2 m)")
    return "\n".join(lines)


def recovery_table(rows: dict[str, dict]) -> str:
    lines = [f"{'recovery (0,0,6) m, pitch 90 deg':<34}{'survived':>10}{'final dist [m]':>16}"]
    for n, r in rows.items():
        lines.append(f"{n:<34}{str(r['survived']):>10}{r['final_distance_m']:>16.3f}")
    lines.append(f"{'paper':<34}{'True':>10}{'n/a':>16}")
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
    full = [r.distances for r in results if len(r.distances) == 250]
    if full:
        ax.plot(np.arange(250) * C.CONTROL_DT_S, np.median(np.stack(full), axis=0), color="k", label="median")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to target [m]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
