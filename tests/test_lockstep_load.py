"""A live companion on a busy host (issue 27), with real processes: in lockstep a stalled companion
is no loss (the vehicle waits for it, frozen), in real time the same stall is; a companion stopped
for good still lands in lockstep within FS_LOCKSTEP_T; a long lockstep hover with both cores busy
ends armed, on target, with no failsafe, and no process grows.  Truth is read on a second API
port (the simulator's own state, forwarded unchanged).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time

import pytest

from gcs.client import VehicleClient
from mavlink_links import free_udp_port, mavlink, new_mav
from tests.sitl import Truth, wait_until

M = mavlink
GROUND_Z = -0.043
HOG = [sys.executable, "-c", "while True: pass"]
"""A CPU-bound process: beside the simulator, firmware and companion, both cores are busy."""
LOAD_TEST_STEPS = int(os.environ.get("UAV_LOAD_TEST_STEPS", 100_000))
"""The load test's hover, in control steps (100,000: 5,000 s of vehicle time; issue 27's acceptance
run sets 1,000,000)."""


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def failsafes(c: VehicleClient) -> list[str]:
    return [t for t in c.snap.statustexts if "failsafe" in t]


@pytest.fixture
def hovering(stack):
    """A factory: the sim vehicle in the given timing with the companion flying it in AUTO.LOITER
    at 1.5 m, and the truth on a second API port; (client, truth).  Afterwards a stopped
    companion is continued (a stopped process cannot stop) and the truth closed."""
    truths: list[Truth] = []

    def start(timing: str) -> tuple[VehicleClient, Truth]:
        truth_port = free_udp_port()
        stack.start_sim(f"--{timing}", extra_api=[truth_port])
        truths.append(Truth(truth_port))
        stack.start_companion()
        c = VehicleClient(stack.gcs, timeout_s=30)
        c.arm()
        c.takeoff(1.5)
        assert c.mode() == "AUTO.LOITER"  # the companion flies
        return c, truths[-1]

    yield start
    if stack.alive("companion"):
        os.kill(stack.procs["companion"].pid, signal.SIGCONT)
    for truth in truths:
        truth.close()


def pump_vehicle_time(c: VehicleClient, seconds: float, timeout_s: float) -> None:
    """Read telemetry until ``seconds`` of vehicle time have passed (or fail after ``timeout_s``)."""
    c.pump(0.1)
    goal = c.sim_time_ms() + seconds * 1000
    c.wait(lambda: c.sim_time_ms() >= goal or failsafes(c), timeout_s, f"{seconds:g} s of vehicle time")


def stall_companion(stack, seconds: float) -> tuple[float, float]:
    """SIGSTOP the companion for ``seconds`` (the sleep is the stall itself, not a wait), then
    SIGCONT; the wall times of both."""
    pid = stack.procs["companion"].pid
    t_stop = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    t_cont = time.monotonic()
    os.kill(pid, signal.SIGCONT)
    return t_stop, t_cont


@pytest.mark.parametrize("run", range(3))
def test_lockstep_a_stalled_companion_is_no_loss_and_the_flight_goes_on(stack, hovering, run):
    """SIGSTOP for 0.5 s (two FS_TIMEOUTs of wall clock): the rule before issue 27 landed here."""
    c, truth = hovering("lockstep")
    pump_vehicle_time(c, 2.0, 30)
    t_stop, t_cont = stall_companion(stack, 0.5)
    pump_vehicle_time(c, 5.0, 30)

    def vehicle_time_at(wall: float) -> float:  # the truth thread has caught up 0.2 s after a state
        return max(s[1] for s in truth.samples if s[0] < wall)

    frozen_s = vehicle_time_at(t_cont) - vehicle_time_at(t_stop + 0.2)
    last = truth.samples[-1]
    error = math.dist(last[2:5], c.target_in_force())
    print(f"lockstep stall run {run}: vehicle time moved {frozen_s * 1000:.0f} ms in the last 300 ms of the "
          f"500 ms stall; hover error after {error:.4f} m; {failsafes(c)}")
    assert not failsafes(c), c.snap.statustexts
    assert c.armed() and c.mode() == "AUTO.LOITER"
    assert frozen_s == 0.0  # the vehicle waited for its companion
    assert error < 0.05


@pytest.mark.parametrize("run", range(3))
def test_realtime_the_same_stall_triggers_the_failsafe(stack, hovering, run):
    c, truth = hovering("realtime")
    c.pump(1.0)
    stall_companion(stack, 0.5)
    c.wait(lambda: failsafes(c), 5, "the failsafe after a 0.5 s companion stall in real time")
    c.wait(lambda: not c.armed(), 30, "the landing after the failsafe")
    assert GROUND_Z - truth.samples[-1][4] < 0.05, "not on the ground (truth)"


@pytest.mark.parametrize("run", range(3))
def test_lockstep_a_companion_stopped_for_good_lands_within_the_wall_limit(stack, hovering, run):
    c, truth = hovering("lockstep")
    limit_s = c.param_get("FS_LOCKSTEP_T")
    pump_vehicle_time(c, 1.0, 30)
    os.kill(stack.procs["companion"].pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    c.wait(lambda: failsafes(c), limit_s + 3.0, "the failsafe of a companion stopped for good")
    t_failsafe = time.monotonic() - t_stop
    c.wait(lambda: not c.armed(), 30, "the landing after the failsafe")
    print(f"lockstep run {run}: failsafe {t_failsafe:.2f} s after SIGSTOP (FS_LOCKSTEP_T {limit_s:g} s), "
          f"on the ground {time.monotonic() - t_stop:.2f} s after the stop")
    assert limit_s - 0.1 <= t_failsafe <= limit_s + 1.0
    assert GROUND_Z - truth.samples[-1][4] < 0.05, "not on the ground (truth)"


LOAD_TEST_MIN_RATE = 60
"""Steps per second below which the load test gives up (CI's 2 cores run several hundred)."""


@pytest.mark.timeout(120 + LOAD_TEST_STEPS // LOAD_TEST_MIN_RATE)
def test_lockstep_hover_beside_a_busy_host_ends_on_target_with_no_failsafe(stack, hovering):
    """LOAD_TEST_STEPS lockstep steps at full speed with a CPU hog beside the three processes (both
    cores busy).  No ground station reads during the hover (its parsing would only slow the loop
    down); one connects at the end and reads the vehicle's status, the truth reads where it is."""
    c, truth = hovering("lockstep")
    target = c.target_in_force()
    c.close()
    stack.group.start("hog", HOG)
    start_s = truth.samples[-1][1]
    t0 = time.monotonic()
    pids = {"companion": stack.procs["companion"].pid, **sim_children(stack)}
    early: dict[str, float] = {}

    def hovered() -> bool:
        steps = round((truth.samples[-1][1] - start_s) / 0.05)
        if not early and steps >= min(10_000, LOAD_TEST_STEPS // 10):  # past the warm-up
            early.update({name: rss_mb(pid) for name, pid in pids.items()})
        assert GROUND_Z - truth.samples[-1][4] > 1.2, f"came down after {steps} steps"
        assert stack.alive("sim") and stack.alive("companion")
        return steps >= LOAD_TEST_STEPS

    wait_until(hovered, LOAD_TEST_STEPS / LOAD_TEST_MIN_RATE, f"{LOAD_TEST_STEPS} steps of hover", poll_s=0.5)
    late = {name: rss_mb(pid) for name, pid in pids.items()}
    wall = time.monotonic() - t0
    stack.kill("hog")
    c = VehicleClient(stack.gcs, timeout_s=30)
    c.pump(0.5)
    hb = c.latest("HEARTBEAT")
    gap = c.pump(3.0, until=lambda m: m.get_type() == "NAMED_VALUE_FLOAT" and m.name.startswith("GAP_MAX"))
    last = truth.samples[-1]
    error = math.dist(last[2:5], target)
    growth = {name: round(100 * (late[name] / early[name] - 1), 1) for name in pids}
    print(f"load test: {LOAD_TEST_STEPS} steps in {wall:.0f} s ({LOAD_TEST_STEPS / wall:.0f}/s) beside a hog; "
          f"error {error:.4f} m; longest wait for a command {gap.value if gap else float('nan'):.0f} ms; "
          f"RSS MB after the warm-up {early}, at the end {late} (growth % {growth})")
    assert c.armed() and c.mode() == "AUTO.LOITER" and hb.system_status == M.MAV_STATE_ACTIVE
    assert not failsafes(c)
    assert GROUND_Z - last[4] > 1.2 and error < 0.05
    for name in pids:
        assert late[name] <= early[name] * 1.05, (name, early[name], late[name])
    c.close()


def sim_children(stack) -> dict[str, int]:
    """The firmware's and simulator's PIDs under ``uav sim`` (its children), by command line."""
    out = {}
    for pid in stack.group.child_pids():
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                args = fh.read().split(b"\0")
        except OSError:
            continue
        for name in ("firmware", "simulator"):
            if name.encode() in args:
                out[name] = pid
    return out


def test_companion_memory_is_bounded_over_200k_steps():
    """The companion in process, 200,000 lockstep states through it: its statistics live in fixed
    windows, so its memory after the last step is where it was after the first 10,000 (the lists
    it kept before issue 27 grew by ~24 MB over the same run)."""
    from policy.actor import load_actor
    from policy.companion import Companion

    companion = Companion(load_actor("default"), free_udp_port(), plan=False)  # the plan adds no statistics
    try:
        vehicle = new_mav(1, 1)
        target = vehicle.decode(bytearray(M.MAVLink_position_target_local_ned_message(
            0, 1, 0b100111111000, 0, 0, -1.7, 0, 0, 0, 0, 0, 0, 0, 0).pack(vehicle)))
        state = vehicle.decode(bytearray(M.MAVLink_odometry_message(
            0, 1, 1, 0.0, 0, -1.7, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
            .pack(vehicle)))
        companion.on_message(target)
        after_10k = None
        for k in range(1, 200_001):
            state.time_usec = k * 50_000
            state.x = 0.05 * math.sin(k * 0.01)  # a state that moves: every step is computed anew
            companion.on_message(state)
            if k == 10_000:
                after_10k = rss_mb(os.getpid())
        end = rss_mb(os.getpid())
        summary = companion.stats.summary()
        print(f"companion RSS {after_10k:.1f} MB after 10k steps, {end:.1f} MB after 200k; {json.dumps(summary)}")
        assert summary["answered"] == 200_000 and summary["window"] < 200_000
        assert end - after_10k < 3.0
    finally:
        companion.link.close()


def test_the_firmwares_queues_stay_bounded_while_the_simulator_is_silent():
    """Telemetry keeps flowing at wall-clock rates while no state comes; what rides along to the
    API links in the next state datagram is the latest only, not everything since."""
    from firmware_bridge.telemetry import API_BATCH_MOST
    from firmware_bridge.vehicle import EVENTS_KEPT, Firmware, FirmwareConfig

    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()]))
    try:
        sim = new_mav(1, 25)
        fw.on_hil(sim.decode(bytearray(M.MAVLink_odometry_message(
            50_000, 1, 1, 0, 0, -0.043, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21, 0, 0, 100)
            .pack(sim))))
        now = time.monotonic()
        for k in range(1, 2001):  # 100 s of wall clock without a state
            fw.housekeeping(now + k * 0.05)
            fw.statustext(f"event {k}")
        assert fw.status.sim_lost
        assert 0 < len(fw.telemetry.take_api_batch()) <= API_BATCH_MOST
        assert len(fw.events) == EVENTS_KEPT and fw.events[-1] == "event 2000"
    finally:
        for link in [fw.hil, *fw.clients]:
            link.close()
