"""The whole loop as processes: simulator + firmware + companion, over real UDP MAVLink.

- ``lockstep_steps_per_s``: lockstep control steps per wall second with a minimal companion
  process that answers every state with a constant command (the MAVLink plumbing alone);
- ``lockstep_steps_per_s_sac``: the same with the SAC companion (``uav companion``);
- ``latency_p50_ms`` / ``latency_p99_ms``: real time, state out of the firmware to the motor
  command back in, as the firmware measures it (NAMED_VALUE_FLOAT LAT_P50_MS / LAT_P99_MS);
- ``floor_pingpong_p50_ms`` / ``floor_pingpong_p99_ms``: the machine's own floor for that
  latency, measured in the same run: two bare Python processes bouncing one small UDP
  datagram at the same 20 Hz (no MAVLink, no work), round trip from send to receive;
- ``processing_p99_ms``: our own code's CPU time per step, apart from the host's scheduling:
  the firmware's (state arrival -> sent to the companion, command arrival -> sent to the
  simulator; its PRC_P99_MS report) plus the SAC companion's (state arrival -> command sent;
  its cpu_us_p99), real time; the sum of the two p99s, an upper bound of the step's p99;
- ``bars``: processing_p99_ms <= 0.5, latency_p50_ms <= floor p50 + 0.3 ms, latency_p99_ms <=
  floor p99 + 0.5 ms, each checked on this run's own floor;
- ``*_no_plan``: the real-time figures with ``uav companion --no-plan`` (no next-step plan
  with each command: one inference and no prediction per step), the plan's cost;
- ``*_no_warm_up``: the real-time figures with the firmware's and the companion's rehearsal
  off (``--no-warm-up``: mavlink_links.rehearsal_due), what it gains;
- ``inference_us_p50``: one observation through the shipped actor, in process.
- ``companion_step_cpu_us``: the companion's whole step (``Companion.on_odometry``: observe, act,
  plan, encode and send one command) in process, CPU time p50 / p99, three ways: back to back
  (``hot``), each after a 50 ms sleep as in real time (``after_sleep``), and each after a sleep
  with the rehearsal 1.5 ms before it (``rehearsed``): the same code, so the gap between the first
  two is what sleeping between states costs on this host (caches and the kernel's paths gone cold).
Medians over ``repeats`` timed windows (the latencies: percentiles over the firmware's window
of recent samples).  ``policy``: the shipped policy (or weights path) the SAC companion flies and
the inference times (any observation layout: the sample has the actor's size).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import shutil
import socket
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from flightsim.constants import CONTROL_DT_S
from mavlink_links import COMPANION_COMPID, VEHICLE_SYSID, UdpLink, free_udp_port, mavlink, new_mav
from mavlink_links.launch import UAV, ProcessGroup


def echo_companion(port: int) -> None:
    """Minimal companion: answers every ODOMETRY with a hover command."""
    link = UdpLink.listen("echo", port, new_mav(VEHICLE_SYSID, COMPANION_COMPID))
    from flightsim.constants import HOVER_PWM, pwm_to_action

    hover = float(pwm_to_action(HOVER_PWM))
    print(f"echo companion: {READY} {port}", file=sys.stderr, flush=True)
    while True:
        r, _, _ = select.select([link.sock], [], [], 1.0)
        if r:
            for m in link.receive():
                if m.get_type() == "ODOMETRY":  # hover with a one-line altitude hold at 1.7 m
                    a = hover + 0.05 * (m.z + 1.7) + 0.05 * m.vz
                    link.send(mavlink.MAVLink_set_actuator_control_target_message(m.time_usec, 0, 1, 1,
                                                                                  [a] * 4 + [0.0] * 4))


READY = "listening on UDP"
"""What both companions print (``uav companion``'s ready line) once their port is bound."""


def udp_echo(port: int) -> None:
    """The floor's other end: send every datagram straight back."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    while True:
        data, addr = sock.recvfrom(64)
        if data == b"stop":
            return
        sock.sendto(data, addr)


def pingpong_floor(duration_s: float, period_s: float = CONTROL_DT_S) -> tuple[float, float]:
    """p50/p99 (ms) of a bare two-process UDP round trip at the control rate (at least one;
    None, None if every datagram was lost)."""
    port = free_udp_port()
    group = ProcessGroup()
    echo = group.start("udp-echo", [sys.executable, "-m", "benchmarks.bench_loop", "--udp-echo", str(port)])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    try:
        time.sleep(1.0)
        rtts = []
        deadline = time.monotonic() + period_s
        for _ in range(max(1, int(duration_s / period_s))):
            time.sleep(max(0.0, deadline - time.monotonic()))
            deadline += period_s
            t = time.monotonic()
            sock.sendto(b"state", ("127.0.0.1", port))
            r, _, _ = select.select([sock], [], [], 1.0)
            if r:
                sock.recvfrom(64)
                rtts.append((time.monotonic() - t) * 1e3)
        sock.sendto(b"stop", ("127.0.0.1", port))
        echo.wait(timeout=5)
    finally:
        group.stop()
        sock.close()
    if not rtts:
        return None, None
    return float(np.percentile(rtts, 50)), float(np.percentile(rtts, 99))


def _fly(companion_cmd: list[str], lockstep: bool, window_s: float, repeats: int, cpu: int | None = None,
         sim_args: tuple[str, ...] = ()) -> dict:
    import tempfile

    from gcs.client import VehicleClient

    hil, gcs, api = free_udp_port(), free_udp_port(), free_udp_port()
    pin = [] if cpu is None else ["--cpu", str(cpu)]
    logs = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    group = ProcessGroup(log_dir=logs)
    pace = ["--lockstep", "--speed-factor", "max"] if lockstep else ["--realtime"]
    group.start("sim", UAV + ["sim", *pace, "--hil-port", str(hil),
                              "--gcs-port", str(gcs), "--api-port", str(api), "--start", "0,0,-1.7", *pin, *sim_args])
    group.start("companion", companion_cmd + [str(api)], cpu=cpu)
    try:
        c = VehicleClient(gcs, timeout_s=30)
        group.wait_ready(lambda: READY in group.log("companion"), 30, "the companion listening")
        c.param_set("GF_MAX_ALT", 200)
        c.send_setpoint((0.0, 0.0, -1.7))
        c.pump(1.0)
        c.set_mode("OFFBOARD")
        c.arm()
        rates, lat50, lat99, proc99 = [], [], [], []
        for _ in range(repeats):
            c.pump(0.2)
            t0w, t0s = time.monotonic(), c.sim_time_ms()
            c.pump(window_s)
            rates.append((c.sim_time_ms() - t0s) / (CONTROL_DT_S * 1000) / (time.monotonic() - t0w))
            for name, store in (("LAT_P50_MS", lat50), ("LAT_P99_MS", lat99), ("PRC_P99_MS", proc99)):
                m = c.pump(1.5, until=lambda m, n=name: m.get_type() == "NAMED_VALUE_FLOAT" and m.name == n)
                if m is not None:
                    store.append(m.value)
        ok = c.armed() and abs(c.position()[2] + 1.7) < 1.0
        c.close()
    finally:
        group.stop()
    companion_loop_p99_us = None
    for line in group.log("companion").splitlines():
        if line.startswith("companion stopped: "):
            companion_loop_p99_us = json.loads(line.split(": ", 1)[1]).get("cpu_us_p99")
    shutil.rmtree(logs, ignore_errors=True)
    return {"steps_per_s": statistics.median(rates), "lat50": statistics.median(lat50) if lat50 else None,
            "lat99": statistics.median(lat99) if lat99 else None, "flying": ok,
            "fw_proc99": statistics.median(proc99) if proc99 else None,
            "companion_proc99": None if companion_loop_p99_us is None else companion_loop_p99_us / 1e3}


def inference_us(actor, repeats: int = 20000) -> float:
    obs = np.random.default_rng(0).normal(size=actor.obs_size).astype(np.float32) * 0.3  # the actor's layout
    for _ in range(200):
        actor.act(obs)
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        actor.act(obs)
        samples.append((time.perf_counter() - t) * 1e6)
    return statistics.median(samples)


@contextlib.contextmanager
def companion_in_process(actor):
    """A companion (``policy.companion.Companion``, no rehearsal of its own) holding a hover
    target, its commands to a local socket, and ``step()``: one state through its whole step
    (``Companion.on_odometry``), returning the step's CPU time in µs; yields (companion, step)."""
    from mavlink_links import quiet_gc
    from policy.companion import Companion

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the commands' receiver, as the firmware is
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    companion = Companion(actor, free_udp_port(), warm_up=False)
    try:
        companion.target = ((0.0, 0.0, -1.7), None, None)
        companion.link.peer = sink.getsockname()
        quiet_gc()
        time_usec = [0]

        def step() -> float:
            time_usec[0] += int(CONTROL_DT_S * 1e6)
            msg = mavlink.MAVLink_odometry_message(
                time_usec[0], 1, 12, 0.1, 0.2, -1.6, [1.0, 0.01, 0.02, 0.0], 0.1, 0.0, 0.05, 0.01, 0.02, 0.0,
                [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
            t = time.thread_time()
            companion.on_odometry(msg)
            cpu = (time.thread_time() - t) * 1e6
            try:
                while True:
                    sink.recv(512)
            except BlockingIOError:
                pass
            return cpu

        yield companion, step
    finally:
        companion.link.close()
        sink.close()


def companion_step_cpu_us(actor, steps: int = 100) -> dict[str, list[float]]:
    """:data:`run`'s ``companion_step_cpu_us``: [p50, p99] of one companion step's CPU time,
    hot, after a sleep of one control period, and rehearsed (module docstring)."""
    from mavlink_links.udp import REHEARSAL_LEAD_S

    with companion_in_process(actor) as (companion, step):
        out = {}
        for way in ("hot", "after_sleep", "rehearsed"):
            samples = []
            for _ in range(steps):
                if way == "after_sleep":
                    time.sleep(CONTROL_DT_S)
                elif way == "rehearsed":
                    time.sleep(CONTROL_DT_S - REHEARSAL_LEAD_S)
                    companion.warm()  # the real-time loop's rehearsal of the latest state (changes nothing)
                    time.sleep(REHEARSAL_LEAD_S)
                samples.append(step())
            out[way] = [round(float(np.percentile(samples, q)), 1) for q in (50, 99)]
        return out


def run(window_s: float = 3.0, repeats: int = 3, policy: str = "default") -> dict:
    if window_s <= 0 or repeats < 1:
        raise ValueError(f"window_s must be > 0 and repeats >= 1 (got {window_s}, {repeats})")
    from policy.actor import load_actor

    actor = load_actor(policy)  # once, for the in-process timings (and a bad policy fails before any flight)
    echo = [sys.executable, "-m", "benchmarks.bench_loop", "--echo-companion"]
    sac = UAV + ["companion", "--policy", str(policy), "--report-every", "0", "--port"]
    # the loop is a strictly sequential ping-pong: on this VM a cross-core wake-up costs ~0.1 ms,
    # so the headline layout pins simulator, firmware and companion to one core (--cpu 0);
    # the unpinned figures are reported beside it
    lock_echo = _fly(echo, True, window_s, repeats, cpu=0)
    lock_sac = _fly(sac, True, window_s, repeats, cpu=0)
    lock_sac_free = _fly(sac, True, window_s, repeats)
    rt_sac = _fly(sac, False, window_s * 3, repeats)
    rt_sac_no_plan = _fly(sac[:-1] + ["--no-plan", "--port"], False, window_s * 3, repeats)
    rt_sac_cold = _fly(sac[:-1] + ["--no-warm-up", "--port"], False, window_s * 3, repeats, sim_args=("--no-warm-up",))
    floor50, floor99 = pingpong_floor(window_s * 3 * repeats)
    proc99 = None
    if rt_sac["fw_proc99"] is not None and rt_sac["companion_proc99"] is not None:
        proc99 = rt_sac["fw_proc99"] + rt_sac["companion_proc99"]
    bars = {
        "processing_p99_ms<=0.5": proc99 is not None and proc99 <= 0.5,
        "latency_p50_ms<=floor_p50+0.3": None not in (rt_sac["lat50"], floor50) and rt_sac["lat50"] <= floor50 + 0.3,
        "latency_p99_ms<=floor_p99+0.5": None not in (rt_sac["lat99"], floor99) and rt_sac["lat99"] <= floor99 + 0.5,
    }
    return {
        "benchmark": "loop",
        "policy": str(policy),
        "layout": "simulator, firmware, companion pinned to CPU 0",
        "lockstep_steps_per_s": round(lock_echo["steps_per_s"], 1),
        "lockstep_steps_per_s_sac": round(lock_sac["steps_per_s"], 1),
        "lockstep_steps_per_s_sac_unpinned": round(lock_sac_free["steps_per_s"], 1),
        "lockstep_realtime_factor_sac": round(lock_sac["steps_per_s"] * CONTROL_DT_S, 1),
        "latency_p50_ms": _r(rt_sac["lat50"]),
        "latency_p99_ms": _r(rt_sac["lat99"]),
        "floor_pingpong_p50_ms": _r(floor50),
        "floor_pingpong_p99_ms": _r(floor99),
        "processing_p99_ms": _r(proc99),
        "processing_p99_ms_firmware": _r(rt_sac["fw_proc99"]),
        "processing_p99_ms_companion": _r(rt_sac["companion_proc99"]),
        "bars": bars,
        "latency_p50_ms_no_plan": _r(rt_sac_no_plan["lat50"]),
        "latency_p99_ms_no_plan": _r(rt_sac_no_plan["lat99"]),
        "processing_p99_ms_companion_no_plan": _r(rt_sac_no_plan["companion_proc99"]),
        "latency_p50_ms_no_warm_up": _r(rt_sac_cold["lat50"]),
        "latency_p99_ms_no_warm_up": _r(rt_sac_cold["lat99"]),
        "processing_p99_ms_no_warm_up": _r(None if None in (rt_sac_cold["fw_proc99"], rt_sac_cold["companion_proc99"])
                                           else rt_sac_cold["fw_proc99"] + rt_sac_cold["companion_proc99"]),
        "lockstep_latency_p50_ms": _r(lock_sac["lat50"]),
        "lockstep_latency_p99_ms": _r(lock_sac["lat99"]),
        "realtime_steps_per_s": round(rt_sac["steps_per_s"], 1),
        "inference_us_p50": round(inference_us(actor), 1),
        "companion_step_cpu_us": companion_step_cpu_us(actor, steps=max(20, int(40 * window_s))),
        "still_flying": bool(lock_echo["flying"] and lock_sac["flying"] and lock_sac_free["flying"]
                             and rt_sac["flying"] and rt_sac_no_plan["flying"] and rt_sac_cold["flying"]),
        "window_s": window_s, "repeats": repeats,
    }


def _r(v):
    return None if v is None else round(v, 3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--echo-companion", type=int, default=None)
    ap.add_argument("--udp-echo", type=int, default=None)
    args = ap.parse_args()
    if args.udp_echo is not None:
        udp_echo(args.udp_echo)
        return
    if args.echo_companion is not None:
        echo_companion(args.echo_companion)
        return
    print(json.dumps(run()))


if __name__ == "__main__":
    main()
