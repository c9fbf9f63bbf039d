"""The MAVLink vehicle with real processes on free loopback ports, driven by a pymavlink client."""

from __future__ import annotations

import math
import random
import socket
import time

import numpy as np
import pytest

from gcs.client import GcsError, VehicleClient
from mavlink_links import connect, free_udp_port, mavlink, signing_key
from tests.sitl import fuzz_datagram

M = mavlink


def client(stack, key=None, timeout=15.0) -> VehicleClient:
    return VehicleClient(stack.gcs, key, timeout)


def collect(c: VehicleClient, seconds: float) -> dict[str, list]:
    """Every message of the next ``seconds``, by type (read through the client: its state follows)."""
    out: dict[str, list] = {}

    def keep(m) -> bool:
        out.setdefault(m.get_type(), []).append(m)
        return False

    c.pump(seconds, until=keep)
    return out


def test_identity_telemetry_and_requests(stack):
    stack.start_sim("--controller", "pid")
    c = client(stack)
    hb = c.latest("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    seen = collect(c, 2.5)
    for kind in ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                 "GLOBAL_POSITION_INT", "HOME_POSITION", "POSITION_TARGET_LOCAL_NED", "SERVO_OUTPUT_RAW",
                 "ACTUATOR_OUTPUT_STATUS", "EXTENDED_SYS_STATE"):
        assert kind in seen, kind
    hbs = [m for m in seen["HEARTBEAT"] if m.get_srcComponent() == 1]
    assert 1 <= len(hbs) <= 4  # 1 Hz
    # REQUEST_MESSAGE and the capabilities request answer AUTOPILOT_VERSION
    c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert c.pump(2.0, until=lambda m: m.get_type() == "AUTOPILOT_VERSION") is not None
    c.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    av = c.pump(2.0, until=lambda m: m.get_type() == "AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    c.conn.mav.mission_request_list_send(1, 1, 0)
    mc = c.pump(2.0, until=lambda m: m.get_type() == "MISSION_COUNT")
    assert mc.count == 0
    with pytest.raises(GcsError, match="UNSUPPORTED"):
        c.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1)
    gp = c.latest("GLOBAL_POSITION_INT")
    assert abs(gp.lat / 1e7 - 47.397742) < 1e-5 and abs(gp.relative_alt) < 100


def test_arm_takeoff_modes_land_with_nan_defaults(stack):
    stack.start_sim("--controller", "pid")
    c = client(stack)
    with pytest.raises(GcsError, match="disarmed"):
        c.command(M.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 7))
    c.arm()
    assert c.armed()
    c.param_set("MIS_TAKEOFF_ALT", 1.2)
    c.takeoff(None)  # NaN altitude -> MIS_TAKEOFF_ALT
    assert c.position()[2] == pytest.approx(-1.2 - 0.043, abs=0.12)
    assert c.mode() == "AUTO.LOITER"
    c.set_mode("POSCTL")
    d = c.goto((0.5, -0.5, -1.5))
    assert d < 0.1
    with pytest.raises(GcsError, match="in air"):
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    with pytest.raises(GcsError, match="unknown mode"):
        c.set_mode("ACRO")
    with pytest.raises(GcsError, match="UNSUPPORTED"):
        c.command(M.MAV_CMD_DO_SET_MODE, 1, 5, 0)  # PX4 ACRO: not a mode of this vehicle
    c.land()
    assert not c.armed()
    assert c.position()[2] > -0.1
    assert any("landed" in t for t in c.snap.statustexts)


def test_arming_refused_without_fresh_state(stack):
    # firmware alone: no simulator, so no state
    from tests.sitl import UAV

    stack._start("firmware", UAV + ["firmware", "--hil-port", str(stack.hil), "--gcs-port", str(stack.gcs),
                                    "--api-port", str(stack.api)])
    conn = connect(f"udpin:127.0.0.1:{stack.gcs}")
    hb = conn.wait_heartbeat(timeout=15)
    assert hb.system_status == M.MAV_STATE_BOOT
    conn.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
    assert ack.result == M.MAV_RESULT_DENIED
    txt = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=3)
    assert "no fresh vehicle state" in txt.text


def test_arming_refused_when_tilted_on_ground():
    """Unit test of the firmware's arming check (a tilted resting state is fed directly)."""
    from firmware_bridge.vehicle import Firmware, FirmwareConfig
    from flightsim.model import euler_to_quaternion

    fw = Firmware(FirmwareConfig(hil_port=free_udp_port(), gcs_ports=[free_udp_port()], api_ports=[free_udp_port()]))
    try:
        q = euler_to_quaternion(0.7, 0.0, 0.0)
        odo = M.MAVLink_odometry_message(1000, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED, 0, 0, -0.043,
                                         list(q), 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21, 0, 0, 100)
        sim_mav = M.MAVLink(None, 1, 25)  # as the simulator sends it (the firmware checks the source)
        fw.on_hil(sim_mav.decode(bytearray(odo.pack(sim_mav))))
        ok, why = fw.arm()
        assert not ok and "tilted" in why
        fw.params.set("COM_ARM_TILT", 60)
        ok, _ = fw.arm()
        assert ok
    finally:
        for link in [fw.hil, *fw.clients]:
            link.close()


def test_parameter_protocol_changes_behaviour(stack):
    stack.start_sim("--controller", "pid")
    c = client(stack)
    params = c.params_list()
    from firmware_bridge.params import PARAM_SPECS

    assert set(params) == {p.name for p in PARAM_SPECS}
    assert c.param_get("FS_TIMEOUT") == pytest.approx(0.25)
    assert c.param_set("GF_RADIUS", 3.0) == pytest.approx(3.0)
    with pytest.raises(GcsError, match="refused"):
        c.param_set("GF_RADIUS", 1e6)
    assert c.param_get("GF_RADIUS") == pytest.approx(3.0)  # unchanged
    with pytest.raises(GcsError, match="unknown"):
        c.param_set("NO_SUCH_PARAM", 1.0)
    # the geofence parameter is live: a 4 m target is now outside it
    c.arm()
    c.takeoff(1.0)
    c.set_mode("POSCTL")
    with pytest.raises(GcsError, match="geofence"):
        c.goto((4.0, 0.0, -1.5))
    # a telemetry-rate parameter is live: ATTITUDE off
    c.param_set("TEL_RATE_ATT", 0.0)
    c.pump(0.3)
    seen = collect(c, 1.0)
    assert "ATTITUDE" not in seen and "LOCAL_POSITION_NED" in seen


def _rate_per_sim_s(msgs) -> float:
    t = [m.time_boot_ms for m in msgs]
    return (len(t) - 1) / ((t[-1] - t[0]) / 1000.0) if len(t) > 2 and t[-1] > t[0] else 0.0


def test_message_interval_protocol(stack):
    stack.start_sim("--realtime", "--controller", "pid")
    c = client(stack)
    base = _rate_per_sim_s(collect(c, 2.0)["ATTITUDE"])
    assert base == pytest.approx(10.0, rel=0.25)
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 50_000)  # 20 Hz
    c.pump(0.3)
    fast = _rate_per_sim_s(collect(c, 2.0)["ATTITUDE"])
    assert fast == pytest.approx(20.0, rel=0.25)
    c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)
    mi = c.pump(2.0, until=lambda m: m.get_type() == "MESSAGE_INTERVAL")
    assert mi.interval_us == 50_000
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)
    c.pump(0.3)
    assert "ATTITUDE" not in collect(c, 1.0)
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)  # back to default
    c.pump(0.3)
    assert _rate_per_sim_s(collect(c, 2.0)["ATTITUDE"]) == pytest.approx(10.0, rel=0.25)
    with pytest.raises(GcsError, match="DENIED"):
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1000)


def test_bad_setpoints_are_refused_and_the_target_kept(stack):
    stack.start_sim("--controller", "pid")
    c = client(stack)
    c.arm()
    c.takeoff(1.5)
    c.set_mode("POSCTL")
    c.goto((0.3, 0.3, -1.5))
    before = c.target_in_force()
    for bad, why in (((math.nan, 0, -1.5), "setpoint refused: NaN/inf"), ((0, math.inf, -1.5), "refused: NaN/inf"),
                     ((0, 0, 0.5), "below GF_FLOOR 0.3 m"),
                     ((50, 0, -1.5), "outside geofence: 50.0 m > GF_RADIUS 10 m"), ((0, 0, -500), "> GF_MAX_ALT 10 m")):
        n = len(c.snap.statustexts)
        c.send_setpoint(bad)
        c.pump(0.5)
        texts = " ".join(c.snap.statustexts[n:])
        assert why in texts, (bad, texts)  # the reason names the limit
        assert np.allclose(c.target_in_force(), before, atol=1e-6)
    assert np.linalg.norm(c.position() - before) < 0.1


def test_failsafe_lands_when_the_companion_dies_and_it_does_not_take_back(stack):
    stack.start_sim()
    stack.start_companion()
    c = client(stack)
    c.arm()
    c.takeoff(1.5)
    assert c.mode() == "AUTO.LOITER"  # the companion flies
    c.goto((0.5, 0.0, -1.7))
    stack.kill("companion")
    c.wait(lambda: not c.armed(), 60, "failsafe did not land and disarm")
    c.pump(1.0)  # telemetry is batched: the heartbeat can beat the last positions
    assert any("failsafe" in t for t in c.snap.statustexts)
    assert c.position()[2] > -0.1  # on the ground
    assert c.mode() == "POSCTL"
    stack.start_companion()
    c.pump(2.0)
    assert not c.armed() and c.mode() == "POSCTL"


def test_signing_rejects_unsigned_wrong_replayed_and_forged_future(stack):
    key = signing_key("correct horse")
    stack.start_sim("--controller", "pid", "--signing-key", "correct horse")
    good = client(stack, key)
    # a ground station without the key hears nothing valid and its commands are ignored
    stranger = connect(f"udpin:127.0.0.1:{free_udp_port()}")  # unused socket, just an encoder
    vehicle_addr = good.vehicle_address()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(mav_packer, msg) -> bytes:
        buf = msg.pack(mav_packer)
        raw.sendto(buf, vehicle_addr)
        return buf

    arm = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    send(stranger.mav, arm)  # unsigned
    wrong = connect(f"udpin:127.0.0.1:{free_udp_port()}", key=signing_key("wrong"))
    send(wrong.mav, arm)  # wrongly signed
    good.pump(1.0)
    assert not good.armed()
    # forged packet with a far-future timestamp and a bad signature: must not lock out the real key
    forged = bytearray(arm.pack(good.conn.mav))
    future = (1 << 47) - 1
    forged[-12:-6] = future.to_bytes(6, "little")
    forged[-6:] = b"\x00" * 6
    raw.sendto(bytes(forged), vehicle_addr)
    good.pump(0.3)
    good.arm()  # the genuine sender still gets through
    assert good.armed()
    good.disarm()
    # replay: the exact signed packet that armed it is re-sent; it must be refused
    signed = arm.pack(good.conn.mav)
    raw.sendto(signed, vehicle_addr)
    good.pump(0.5)
    assert good.armed()
    good.disarm()
    raw.sendto(signed, vehicle_addr)  # replayed
    good.pump(1.0)
    assert not good.armed()
    raw.close()


def test_fuzz_every_port_while_hovering_on_the_baseline(stack):
    stack.start_sim("--controller", "pid")
    stack.start_companion()
    c = client(stack)
    c.arm()
    c.takeoff(1.5)
    c.set_mode("POSCTL")
    hold = np.array([0.0, 0.0, -1.543])
    c.goto(hold, tolerance_m=0.05)
    rng = random.Random(0)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gen = M.MAVLink(None, 1, 1)
    # well-formed frames to mutate; the ODOMETRY claims to be the simulator (a hijack attempt on
    # the HIL link: the firmware only hears the simulator that spoke first)
    sim_gen = M.MAVLink(None, 1, 25)
    valid = [M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(gen),
             M.MAVLink_odometry_message(10**9, 1, 1, 9, 9, 9, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21, 0, 0,
                                        0).pack(sim_gen),
             M.MAVLink_set_actuator_control_target_message(1, 0, 1, 1, [1, 1, 1, 1, 0, 0, 0, 0]).pack(gen),
             M.MAVLink_param_request_read_message(1, 1, b"GF_RADIUS", -1).pack(gen)]
    frames = valid
    vehicle_gcs = c.vehicle_address()
    targets = [("127.0.0.1", stack.hil), vehicle_gcs, ("127.0.0.1", stack.api)]
    worst = 0.0
    sent = 0
    deadline = time.monotonic() + 6.0
    while time.monotonic() < deadline:
        for addr in targets:
            data = fuzz_datagram(rng, frames, intact_share=0.1)
            raw.sendto(data, addr)
            sent += 1
        time.sleep(0.002)  # paced: an unpaced sender only fills socket buffers
        c.pump(0.0)
        worst = max(worst, float(np.linalg.norm(c.position() - hold)))
    raw.close()
    c.pump(0.5)
    assert sent > 1000
    assert c.armed() and c.mode() == "POSCTL"
    assert worst < 0.1, worst
    assert time.monotonic() - c.snap.heartbeat_wall < 2.0
    assert c.param_get("GF_RADIUS") == pytest.approx(10.0)  # nothing was changed by the noise
