"""``uav demo``: the whole stack as processes, one flight, its recording and a summary.

Starts the companion (the learned policy) and the sim vehicle (simulator + firmware), then as a ground station:
arm, take off, goto, fly the paper's square at 0.2 m/s, land.  It checks who flew: the
companion alive and in control after takeoff and after the square, no failsafe; the result
records the controller.  Writes flight.rrd (Rerun),
flight.tlog (pymavlink) and flight.png, prints the mean tracking error.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

from flightsim import constants as C
from gcs.ulog import tlog_to_ulog
from mavlink_links import free_udp_port
from mavlink_links.launch import UAV, ProcessGroup

DEMO_SPEED_FACTOR = 20
"""Lockstep at 20x real time, not 'max': the ground station streams the square in the vehicle's
time, and a Python client reading every telemetry message fell up to a second behind a vehicle
running as fast as the loop answers (tracking error 0.13-0.25 m from run to run); at 20x it
keeps up and the flight takes a few seconds."""


def run_demo(out: Path, policy: str = "default", spawn: bool = False, lockstep: bool = True, echo=print) -> dict:
    """Fly the demo; raises RuntimeError (with the companion's own message) if the companion
    is not the one flying: a demo that the baseline flew is no result of the learned policy."""
    from flightsim.paper import trajectory
    from gcs.client import GcsError, VehicleClient
    from gcs.sources import LiveRecorder, new_recording

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hil, gcs, view, api = (free_udp_port() for _ in range(4))
    group = ProcessGroup(log_dir=out)
    rrd, tlog = out / "flight.rrd", out / "flight.tlog"
    result: dict = {}
    t0 = time.monotonic()
    recorder = rec = None

    def companion_flying(c: VehicleClient, when: str) -> None:
        if not group.alive("companion"):
            raise RuntimeError(f"the companion died {when}: {group.last_error('companion')}")
        if c.mode() not in ("AUTO.LOITER", "OFFBOARD"):
            raise RuntimeError(f"the companion is not flying {when} (mode {c.mode()})")

    try:
        group.start("companion", UAV + ["companion", "--policy", policy, "--port", str(api), "--report-every", "0"])
        group.wait_ready(lambda: "listening" in group.log("companion"), 60, "the companion listened")
        pace = ["--lockstep", "--speed-factor", str(DEMO_SPEED_FACTOR)] if lockstep else ["--realtime"]
        group.start("sim", UAV + ["sim", *pace, "--hil-port", str(hil),
                                  "--gcs-port", str(gcs), "--gcs-port", str(view), "--api-port", str(api)])
        rec = new_recording(spawn=spawn, save=rrd)
        recorder = LiveRecorder(view, rec, tlog).start()
        c = VehicleClient(gcs, timeout_s=30)
        echo("vehicle up; arming")
        c.arm()
        c.takeoff(1.7)
        companion_flying(c, "after takeoff")
        mode_after_takeoff = c.mode()
        echo(f"took off: {_ned(c.position())} NED, mode {mode_after_takeoff} (the companion's policy flies)")
        goal = (1.0, -0.5, -2.0)
        d = c.goto(goal)
        echo(f"goto {goal}: reached {_ned(c.position())} ({d:.3f} m)")
        square = trajectory("square", 0.2)
        track = c.track(square.positions_ned, square.velocities_ned)
        companion_flying(c, "during the square")
        echo(f"square at 0.2 m/s: mean tracking error {track['mean_distance_m']:.3f} m "
             f"(max {track['max_distance_m']:.3f} m, {track['samples']} samples; paper 0.23 m)")
        c.land()
        echo(f"landed at {_ned(c.position())} NED, disarmed")
        failsafe = any("failsafe" in t for t in c.snap.statustexts)
        if failsafe:
            raise RuntimeError("the failsafe fired during the demo: the baseline landed it")
        said = re.search(r"\(trained by: (.*)\), listening", group.log("companion"))
        result = {"controller": "companion", "trained_by": said.group(1) if said else "unknown",
                  "policy": policy, "mode_after_takeoff": mode_after_takeoff,
                  "companion_alive": group.alive("companion"), "failsafe": failsafe,
                  "goto_error_m": d, "square_mean_distance_m": track["mean_distance_m"],
                  "square_max_distance_m": track["max_distance_m"], "landed": not c.armed()}
        c.close()
    except GcsError as exc:
        why = "" if group.alive("companion") else f"; the companion died: {group.last_error('companion')}"
        raise RuntimeError(f"demo flight failed: {exc}{why} (logs in {out})") from exc
    except TimeoutError as exc:
        raise RuntimeError(f"demo flight failed: {exc} (logs in {out})") from exc
    finally:
        time.sleep(0.3)
        group.stop()  # the vehicle first: then the recorder drains what it sent, to the last frame
        if recorder is not None:
            recorder.stop()
            rec.flush()
    result["wall_s"] = round(time.monotonic() - t0, 1)
    png = out / "flight.png"
    summarise_tlog(tlog, png)
    ulg = out / "flight.ulg"
    tlog_to_ulog(tlog, ulg)  # the same flight for PX4's tools (Flight Review, PlotJuggler, pyulog)
    result.update(rrd=str(rrd), tlog=str(tlog), png=str(png), ulg=str(ulg))
    echo(f"wrote {rrd}, {tlog}, {ulg}, {png}")
    return result


def _ned(p) -> str:
    return "(" + ", ".join(f"{float(v):+.2f}" for v in p) + ")"


def read_tlog(tlog: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flight's (t, position), (t, target in force) per LOCAL_POSITION_NED and (t, PWM x4), from its tlog.

    The target is the last POSITION_TARGET_LOCAL_NED (held): a streamed path asks for it at the
    control rate (``VehicleClient.track``), else at 2 Hz (TEL_RATE_TGT) a moving target would
    lag by up to half a second, a saw-tooth of speed / rate in the distance that no vehicle flew."""
    from mavlink_links import mavutil

    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    pos, tgt, pwm = [], [], []
    while True:
        m = log.recv_match(type=["LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED", "ACTUATOR_OUTPUT_STATUS"])
        if m is None:
            break
        if m.get_type() == "LOCAL_POSITION_NED":
            pos.append((m.time_boot_ms / 1000, m.x, m.y, m.z))
        elif m.get_type() == "POSITION_TARGET_LOCAL_NED":
            tgt.append((m.time_boot_ms / 1000, m.x, m.y, m.z))
        else:
            pwm.append((m.time_usec / 1e6, *m.actuator[:4]))
    pos_a, tgt_a = np.array(pos).reshape(-1, 4), np.array(tgt).reshape(-1, 4)
    # by vehicle time, not arrival: a step's target may come after its position in the log
    i = np.searchsorted(tgt_a[:, 0], pos_a[:, 0], side="right") - 1
    has = i >= 0
    at = np.column_stack([pos_a[has, 0], tgt_a[i[has], 1:]])
    return pos_a, at, np.array(pwm)


def summarise_tlog(tlog: Path, png: Path) -> None:
    """A PNG of the flight from the tlog: position vs target, distance, motor PWM."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos_a, tgt_a, pwm_a = read_tlog(tlog)
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    ax = axes[0, 0]
    if len(pos_a):
        ax.plot(pos_a[:, 2], pos_a[:, 1], label="drone")
    if len(tgt_a):
        ax.plot(tgt_a[:, 2], tgt_a[:, 1], "--", label="target")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    _legend(ax)
    ax.set_title("top view (NED)")
    ax = axes[0, 1]
    if len(pos_a):
        ax.plot(pos_a[:, 0], -pos_a[:, 3], label="height (drone)")
    if len(tgt_a):
        ax.plot(tgt_a[:, 0], -tgt_a[:, 3], "--", label="height (target)")
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("height [m]")
    _legend(ax)
    ax = axes[1, 0]
    if len(tgt_a):
        n = min(len(tgt_a), len(pos_a))
        d = np.linalg.norm(pos_a[-n:, 1:] - tgt_a[-n:, 1:], axis=1)
        ax.plot(pos_a[-n:, 0], d)
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("distance to target [m]")
    ax = axes[1, 1]
    if len(pwm_a):
        for i, name in enumerate(C.MOTOR_NAMES):
            ax.plot(pwm_a[:, 0], pwm_a[:, 1 + i], lw=0.7, label=name)
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("PWM")
    _legend(ax, fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=85)
    plt.close(fig)


def _legend(ax, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)
