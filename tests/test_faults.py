"""Faults with real processes: the companion, the simulator or the firmware killed, lossy links,
hostile datagrams while the companion flies.  Truth is read on a second API port (the
simulator's own float state, forwarded unchanged), never from what the ground station shows.

The failsafe tests run three times each (they were flaky before the one-rule watchdog).
"""

from __future__ import annotations

import random
import signal
import socket
import time

import numpy as np
import pytest

from flightsim.constants import CONTROL_DT_S
from gcs.client import VehicleClient
from mavlink_links import free_udp_port, mavlink
from tests.sitl import UAV, LossyRelay, Truth, fuzz_datagram, holds, wait_until

M = mavlink
GROUND_Z = -0.043


def _positions_after(c: VehicleClient, t0: float, until, timeout_s: float) -> list[float]:
    """Wall times of LOCAL_POSITION_NED arrivals from t0 until ``until()`` (or the timeout)."""
    arrivals = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until():
        m = c.pump(0.05, until=lambda m: m.get_type() == "LOCAL_POSITION_NED")
        if m is not None:
            arrivals.append(time.monotonic())
    return arrivals


def _touchdown_speed(samples) -> float:
    """Fastest descent (m/s, down positive) in the last 10 cm above the ground."""
    near = [s[5] for s in samples if GROUND_Z - s[4] < 0.10]
    return max(near) if near else float("nan")


@pytest.mark.parametrize("run", range(3))
@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_companion_sigkill_lands_on_the_baseline_and_telemetry_keeps_flowing(stack, timing, run):
    truth_port = free_udp_port()
    stack.start_sim(f"--{timing}", extra_api=[truth_port])
    truth = Truth(truth_port)
    try:
        stack.start_companion()
        c = VehicleClient(stack.gcs, timeout_s=20)
        c.arm()
        c.takeoff(1.5)
        assert c.mode() == "AUTO.LOITER"  # the companion flies
        c.pump(1.0)
        assert stack.alive("companion")
        height = GROUND_Z - truth.samples[-1][4]
        assert height > 1.2, height
        t_kill = time.monotonic()
        stack.kill("companion")
        arrivals = _positions_after(c, t_kill, lambda: not c.armed(), 30.0)
        assert not c.armed(), "the failsafe did not land and disarm within 30 s"
        c.pump(1.0)
        assert any("failsafe" in t for t in c.snap.statustexts), c.snap.statustexts
        gaps = np.diff([t_kill, *arrivals])
        assert len(arrivals) >= 3 and gaps.max() < 0.5, f"ground-station positions stalled: gaps {gaps.max():.2f} s"
        landed = truth.since(t_kill)
        assert GROUND_Z - landed[-1][4] < 0.05, "not on the ground (truth)"
        v_touch = _touchdown_speed(landed)
        print(f"{timing} run {run}: disarmed {arrivals[-1] - t_kill:.2f} s after the kill, touchdown "
              f"{v_touch:.2f} m/s, {len(arrivals)} GCS positions, largest gap {gaps.max():.3f} s")
        assert v_touch < 1.0, f"touchdown at {v_touch:.2f} m/s"
        assert np.linalg.norm(c.position()[:2] - np.array(landed[-1][2:4])) < 0.05  # the GCS sees the truth
    finally:
        truth.close()


def test_simulator_killed_mid_flight_is_reported_and_a_restarted_one_reconnects(stack):
    stack.start_firmware("--param", "CTRL_SRC=1")
    stack.start_simulator()
    c = VehicleClient(stack.gcs, timeout_s=20)
    c.arm()
    c.takeoff(1.2)
    stack.kill("simulator")
    c.wait(lambda: any("simulator lost" in t for t in c.snap.statustexts), 10, "no simulator-lost report")
    c.wait(lambda: c.latest("HEARTBEAT").system_status == M.MAV_STATE_CRITICAL, 5, "heartbeat not CRITICAL")
    stack.start_simulator()  # a new simulator process, from another port, its clock at zero
    c.wait(lambda: sum("simulator connected" in t for t in c.snap.statustexts) >= 2, 15, "no reconnect")
    c.wait(lambda: c.latest("HEARTBEAT").system_status == M.MAV_STATE_STANDBY, 5, "heartbeat not STANDBY")
    assert not c.armed()  # a restarted simulator is a new vehicle on the ground: disarmed, not flying
    c.pump(0.5)
    assert c.sim_time_ms() < 60_000 and c.position()[2] > -0.1
    c.arm()
    c.takeoff(1.0)  # and it flies again
    assert c.position()[2] == pytest.approx(-1.043, abs=0.12)


def test_firmware_killed_companion_and_simulator_survive_and_reconnect(stack):
    stack.start_firmware()
    stack.start_simulator()
    stack.start_companion()
    c = VehicleClient(stack.gcs, timeout_s=20)
    c.pump(1.0)
    c.close()
    stack.kill("firmware")
    # the simulator re-publishes every 0.2 s into the dead port (refused), the companion hears nothing
    holds(lambda: stack.alive("simulator") and stack.alive("companion"), 1.0,
          "the simulator and the companion alive without a firmware")
    stack.start_firmware()
    c = VehicleClient(stack.gcs, timeout_s=20)
    c.arm()
    c.takeoff(1.5)
    assert c.mode() == "AUTO.LOITER"  # the companion answers the new firmware: it flies
    d = c.goto((0.3, 0.0, -1.6))
    assert d < 0.1
    assert stack.alive("companion") and stack.alive("simulator")


def _hover_error(truth: Truth, target, seconds: float) -> float:
    """The largest distance from ``target`` over the next ``seconds`` of vehicle time (the truth)."""
    t0 = time.monotonic()

    def flown():
        s = truth.since(t0)
        return s if s and s[-1][1] - s[0][1] >= seconds else None

    samples = wait_until(flown, 3 * seconds, f"{seconds:g} s of vehicle time in the truth")
    pts = np.array([s[2:5] for s in samples])
    assert len(pts) > 0.5 * seconds / CONTROL_DT_S, "too few states"
    return float(np.linalg.norm(pts - np.asarray(target), axis=1).max())


def _simulator_summary(stack) -> dict:
    """Stop the simulator and read what it flew: {"steps", "planned", "held", "stale"}."""
    import json

    stack.kill("simulator", signal.SIGTERM)
    line = [s for s in stack.group.log("simulator").splitlines() if s.startswith("simulator stopped:")][-1]
    return json.loads(line.split(":", 1)[1])


@pytest.mark.parametrize("loss, seeds", [(0.05, (1, 2)), (0.05, (3, 4)), (0.05, (5, 6)), (0.20, (1, 2))])
def test_lossy_links_in_real_time(stack, loss, seeds):
    """5 % / 20 % of datagrams dropped on the HIL and API links, both ways: three drop patterns
    at 5 % (~19 % of the steps lose their command; the companion's plan flies most of them).
    The relays are processes of their own (tests.lossy_relay): with them as threads of this
    process, a pause of it (a full garbage collection of the suite's heap) stalled both links
    past FS_TIMEOUT and tripped the failsafe, which is not the link loss under test."""
    truth_port = free_udp_port()
    hil_relay = LossyRelay(stack.hil, loss, seed=seeds[0])
    api_relay = LossyRelay(stack.api, loss, seed=seeds[1])
    truth = None
    try:
        # the companion link goes through a relay; the truth has its own, loss-free link
        stack.group.start("firmware", UAV + ["firmware", "--hil-port", str(stack.hil), "--gcs-port", str(stack.gcs),
                                             "--api-port", str(api_relay.port), "--api-port", str(truth_port),
                                             "--realtime"])
        stack.start_simulator("--realtime", "--firmware-port", str(hil_relay.port))
        stack.start_companion()
        truth = Truth(truth_port)
        c = VehicleClient(stack.gcs, timeout_s=20)
        c.arm()
        c.takeoff(1.5)
        target = c.target_in_force()
        c.pump(2.0)
        err = _hover_error(truth, target, 10.0)
        c.pump(0.2)
        failsafe = any("failsafe" in t for t in c.snap.statustexts)
        hil, api = hil_relay.stats(), api_relay.stats()
        print(f"loss {loss:.0%} (seeds {seeds}): hover max error {err:.3f} m, failsafe {failsafe}, "
              f"HIL relay dropped {hil['dropped']}/{hil['dropped'] + hil['passed']}, "
              f"API relay {api['dropped']}/{api['dropped'] + api['passed']}")
        if loss <= 0.05:
            assert not failsafe and c.mode() == "AUTO.LOITER"
            steps = _simulator_summary(stack)
            print(f"  simulator: {steps}")
            assert steps["planned"] > 0.05 * steps["steps"]  # commands were lost, and the plan flew them
            assert err < 0.1, f"hover error {err:.3f} m at {loss:.0%} loss"
        else:  # no bar here (the issue asks for a report): the state the vehicle reports is the truth
            if failsafe:
                c.wait(lambda: not c.armed(), 30, "failsafe did not land")
                print(f"loss {loss:.0%}: failsafe landing, touchdown {_touchdown_speed(truth.samples):.2f} m/s")
                assert truth.height() < 0.05 and c.mode() == "POSCTL"
            else:
                assert c.armed() and c.mode() == "AUTO.LOITER" and err < 0.5, err
    finally:
        if truth is not None:
            truth.close()
        hil_relay.close()
        api_relay.close()


def test_fuzz_the_companion_and_the_firmware_api_link_while_the_companion_flies(stack):
    relay = LossyRelay(stack.api, 0.0)  # loss-free: it shows us where the firmware's API link speaks from
    stack.group.start("sim", UAV + ["sim", "--hil-port", str(stack.hil), "--gcs-port", str(stack.gcs),
                                    "--api-port", str(relay.port), "--speed-factor", "max"])
    stack.start_companion()
    try:
        c = VehicleClient(stack.gcs, timeout_s=20)
        c.arm()
        c.takeoff(1.5)
        # the companion takes over in AUTO.LOITER: let it answer before OFFBOARD is asked (once in
        # CI, asked at that instant, OFFBOARD was refused "no companion": its last answer was from
        # before the takeoff, more than FS_TIMEOUT of wall clock earlier)
        c.pump(0.5)
        c.send_setpoint((0.0, 0.0, -1.6))
        c.set_mode("OFFBOARD")
        hold = np.array([0.0, 0.0, -1.6])
        c.goto(hold, tolerance_m=0.05)
        firmware_api = relay.client
        assert firmware_api is not None
        rng = random.Random(0)
        gen_companion = M.MAVLink(None, 1, 191)  # claims to be the companion
        gen_vehicle = M.MAVLink(None, 1, 1)  # claims to be the vehicle
        valid = [
            M.MAVLink_set_actuator_control_target_message(1, 0, 1, 1, [1, 1, 1, 1, 0, 0, 0, 0]).pack(gen_companion),
            M.MAVLink_set_actuator_control_target_message(1, 0, 1, 1, [float("nan")] * 8).pack(gen_companion),
            M.MAVLink_odometry_message(10**12, 1, 1, 9, 9, 9, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21,
                                       0, 0, 0).pack(gen_vehicle),
            M.MAVLink_position_target_local_ned_message(1, 1, 0, 5, 5, -5, 0, 0, 0, 0, 0, 0, 0, 0).pack(gen_vehicle),
            M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(gen_vehicle),
        ]
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.bind(("127.0.0.1", 0))
        # a stranger posing as the vehicle gets no motor commands from the companion
        forged_state = M.MAVLink_odometry_message(50_000, 1, 1, 1, 1, -1, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                                  [0] * 21, [0] * 21, 0, 0, 0)
        for i in range(20):
            forged_state.time_usec = 10**9 + i * 50_000
            raw.sendto(forged_state.pack(gen_vehicle), ("127.0.0.1", stack.api))
            c.send_setpoint(hold)  # OFFBOARD's setpoint stream goes on (PX4: it holds when the stream stops)
            time.sleep(0.01)  # paced: 20 forged states over 0.2 s (pacing, not a wait)
        c.send_setpoint(hold)
        raw.settimeout(0.5)
        try:
            answered = raw.recvfrom(65535)[0]
        except TimeoutError:
            answered = b""
        assert answered == b"", "the companion answered a stranger posing as the vehicle"
        c.send_setpoint(hold)
        raw.setblocking(True)
        targets = [("127.0.0.1", stack.api), firmware_api]
        worst, sent = 0.0, 0
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline:
            for addr in targets:
                data = fuzz_datagram(rng, valid, intact_share=0.3)
                raw.sendto(data, addr)
                sent += 1
            time.sleep(0.002)  # paced: an unpaced sender only fills socket buffers
            if sent % 50 == 0:
                c.send_setpoint(hold)
            c.pump(0.0)
            worst = max(worst, float(np.linalg.norm(c.position() - hold)))
        raw.close()
        c.pump(0.5)
        assert sent > 1000
        assert c.armed() and stack.alive("companion") and stack.alive("sim")
        assert c.mode() == "OFFBOARD", c.snap.statustexts
        assert not any("failsafe" in t for t in c.snap.statustexts)
        assert worst < 0.1, worst
    finally:
        relay.close()
