"""A real flight's telemetry as a PX4 ULog: `uav view --ulog` records one live, and what PX4's own
reader (pyulog) gets back is the tlog's samples under PX4's topic and field names, in vehicle time."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.sitl import ROOT, UAV, Stack, wait_until

pyulog = pytest.importorskip("pyulog")

TOPIC_FIELDS = {
    "vehicle_local_position": ["x", "y", "z", "vx", "vy", "vz", "heading", "xy_valid", "ref_lat", "ref_lon"],
    "vehicle_global_position": ["lat", "lon", "alt"],
    "vehicle_attitude": [f"q[{i}]" for i in range(4)],
    "vehicle_angular_velocity": [f"xyz[{i}]" for i in range(3)],
    "actuator_motors": [f"control[{i}]" for i in range(12)],
    "actuator_outputs": [f"output[{i}]" for i in range(16)] + ["noutputs"],
    "vehicle_status": ["arming_state", "nav_state", "vehicle_type", "system_id", "armed_time"],
    "trajectory_setpoint": [f"{f}[{i}]" for f in ("position", "velocity", "acceleration") for i in range(3)]
    + ["yaw", "yawspeed"],
}


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> tuple[Path, Path]:
    """Take off, goto, land (the firmware's controller, lockstep at 20x) while `uav view --ulog`
    records it live; the view stops as a user stops it (SIGTERM, after the vehicle)."""
    from gcs.client import VehicleClient
    from mavlink_links import free_udp_port

    tmp = tmp_path_factory.mktemp("ulog_flight")
    view = free_udp_port()
    stack = Stack(tmp=tmp)
    ulg, tlog = tmp / "flight.ulg", tmp / "flight.tlog"
    try:
        viewer = stack.group.start("view", UAV + ["view", "--port", str(view), "--ulog", str(ulg),
                                                  "--tlog-out", str(tlog)])
        stack.start_sim("--lockstep", "--speed-factor", "20", "--gcs-port", str(view))
        c = VehicleClient(stack.gcs, timeout_s=30)
        c.arm()
        c.takeoff(1.2)
        c.goto((0.5, 0.3, -1.5))
        c.land()
        c.close()
        stack.kill("sim", signal.SIGTERM)
        wait_until(lambda: not stack.alive("sim"), 20, "the vehicle stopped")
        stack.kill("view", signal.SIGTERM)
        assert viewer.wait(timeout=120) == 0, stack.log("view")[-3000:]
    finally:
        stack.stop()
    assert "flight.ulg: vehicle_local_position" in stack.log("view"), stack.log("view")[-3000:]
    return tlog, ulg


def _tlog(tlog: Path) -> dict[str, list]:
    from gcs.ulog import read_tlog

    out: dict[str, list] = {}
    for m in read_tlog(tlog):
        out.setdefault(m.get_type(), []).append(m)
    return out


def test_the_ulog_has_px4s_topics_fields_and_header(flight):
    _, ulg = flight
    u = pyulog.ULog(str(ulg))
    topics = {d.name: d for d in u.data_list}
    for topic, fields in TOPIC_FIELDS.items():
        assert topic in topics, f"{topic} missing; has {sorted(topics)}"
        missing = [f for f in ["timestamp", *fields] if f not in topics[topic].data]
        assert not missing, f"{topic} lacks {missing}"
    assert u.msg_info_dict["sys_name"] == "uav_sac" and u.msg_info_dict["ver_hw"] == "UAV_SAC_SITL"
    assert len(u.msg_info_dict["ver_sw"]) == 40 or u.msg_info_dict["ver_sw"] == "unknown"
    assert u.initial_parameters["MAV_TYPE"] == 2 and u.initial_parameters["MAV_SYS_ID"] == 1
    assert not u.has_data_appended and not u.dropouts
    # PX4's own command-line tools read it too
    tools = Path(sys.executable).parent
    info = subprocess.run([str(tools / "ulog_info"), str(ulg)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "sys_name: uav_sac" in info.stdout, info.stderr
    assert "vehicle_local_position" in info.stdout


def test_the_ulog_carries_the_tlogs_samples_in_vehicle_time(flight):
    tlog, ulg = flight
    u = pyulog.ULog(str(ulg))
    msgs = _tlog(tlog)
    pos = u.get_dataset("vehicle_local_position").data
    lpn = msgs["LOCAL_POSITION_NED"]
    assert len(lpn) > 100
    np.testing.assert_array_equal(pos["timestamp"], [m.time_boot_ms * 1000 for m in lpn])
    for f in ("x", "y", "z", "vx", "vy", "vz"):  # float32 on both wires: the same values exactly
        np.testing.assert_array_equal(pos[f], np.float32([getattr(m, f) for m in lpn]), err_msg=f)
    assert pos["z"].min() < -1.0  # it flew
    for d in u.data_list:  # each topic's clock runs forward, over the vehicle's time, not the wall's
        assert np.all(np.diff(d.data["timestamp"].astype(np.int64)) >= 0), d.name
    assert u.start_timestamp == min(d.data["timestamp"][0] for d in u.data_list)
    assert (u.last_timestamp - u.start_timestamp) / 1e6 > 5.0  # a 20x lockstep flight of ~1 s wall

    att = u.get_dataset("vehicle_attitude").data
    aq = msgs["ATTITUDE_QUATERNION"]
    np.testing.assert_array_equal(att["timestamp"], [m.time_boot_ms * 1000 for m in aq])
    for i, f in enumerate(("q1", "q2", "q3", "q4")):  # w, x, y, z in both
        np.testing.assert_array_equal(att[f"q[{i}]"], np.float32([getattr(m, f) for m in aq]))
    rates = u.get_dataset("vehicle_angular_velocity").data
    for i, f in enumerate(("rollspeed", "pitchspeed", "yawspeed")):
        np.testing.assert_array_equal(rates[f"xyz[{i}]"], np.float32([getattr(m, f) for m in msgs["ATTITUDE"]]))

    motors = u.get_dataset("actuator_motors").data
    act = msgs["ACTUATOR_OUTPUT_STATUS"]
    np.testing.assert_array_equal(motors["timestamp"], [m.time_usec for m in act])
    for i in range(4):  # PWM % -> PX4's normalised [0, 1], within float32 rounding
        np.testing.assert_allclose(motors[f"control[{i}]"], [m.actuator[i] / 100.0 for m in act], rtol=1e-6, atol=1e-7)
    assert np.all(np.isnan([motors[f"control[{i}]"] for i in range(4, 12)]))  # no such motors
    assert 0.3 < np.nanmax(motors["control[0]"]) <= 1.0

    sp = u.get_dataset("trajectory_setpoint").data
    targets = msgs["POSITION_TARGET_LOCAL_NED"]
    got = np.column_stack([sp[f"position[{i}]"] for i in range(3)])
    want = np.float32([[m.x, m.y, m.z] for m in targets])
    ok = ~np.isnan(got[:, 0])
    assert ok.sum() > 0 and np.array_equal(got[ok], want[ok])
    assert np.any(np.all(np.abs(got[ok] - (0.5, 0.3, -1.5)) < 1e-6, axis=1))  # the goto's target


def test_the_ulog_has_the_vehicle_status_and_the_statustexts(flight):
    tlog, ulg = flight
    u = pyulog.ULog(str(ulg))
    status = u.get_dataset("vehicle_status").data
    assert set(status["arming_state"]) == {1, 2} and status["arming_state"][-1] == 1  # disarmed, armed, disarmed
    assert {17, 2, 18} <= set(status["nav_state"])  # AUTO.TAKEOFF, POSCTL, AUTO.LAND in PX4's numbering
    assert set(status["vehicle_type"]) == {1} and set(status["system_id"]) == {1}
    texts = [m.text for m in _tlog(tlog)["STATUSTEXT"]]
    logged = u.logged_messages
    assert [m.message for m in logged] == texts and "takeoff complete" in texts
    assert {m.log_level_str() for m in logged} <= {"INFO", "NOTICE", "WARNING", "ERROR", "CRITICAL"}
    stamps = [m.timestamp for m in logged]
    assert stamps == sorted(stamps) and stamps[-1] <= u.last_timestamp
    landed = next(m.timestamp for m in logged if m.message.startswith("disarmed"))
    pos = u.get_dataset("vehicle_local_position").data
    assert landed > pos["timestamp"][np.argmin(pos["z"])]  # stamped in vehicle time, after the highest point


def test_a_tlog_converts_by_the_cli_to_the_same_bytes(flight, tmp_path):
    tlog, ulg = flight
    out = tmp_path / "again.ulg"
    r = subprocess.run(UAV + ["view", "--tlog", str(tlog), "--ulog", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == ulg.read_bytes()  # live and replayed: one conversion, deterministic


def test_a_tlog_without_the_vehicle_is_refused_and_leaves_no_ulog(tmp_path):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(range(256)) * 8)
    out = tmp_path / "junk.ulg"
    r = subprocess.run(UAV + ["view", "--tlog", str(junk), "--ulog", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "no messages from the vehicle" in r.stderr, r.stderr
    assert not out.exists()


def test_the_writer_round_trips_through_pyulog(tmp_path):
    """The format's parts by hand: header, flag bits, formats with arrays, info, a parameter in each
    section, data, a logged message; pyulog reads back what was written."""
    from gcs.ulog import ULogWriter

    path = tmp_path / "w.ulg"
    topics = {"demo_topic": [("uint64_t", "timestamp"), ("float[3]", "xyz"), ("uint8_t", "state")]}
    with open(path, "wb") as fh:
        w = ULogWriter(fh, 1000)
        w.definitions(topics, {"sys_name": "unit", "time_ref_utc": 7}, {"P_INT": 3, "P_FLOAT": 0.5})
        w.subscribe("demo_topic", topics["demo_topic"])
        w.data("demo_topic", [1000, 1.0, 2.0, 3.0, 4])
        w.log(4, 1500, "a warning")
        w.parameter("P_FLOAT", 0.25)
        w.data("demo_topic", [2000, -1.0, -2.0, -3.0, 5])
    u = pyulog.ULog(str(path))
    d = u.get_dataset("demo_topic").data
    assert list(d["timestamp"]) == [1000, 2000] and list(d["state"]) == [4, 5]
    assert list(d["xyz[2]"]) == [3.0, -3.0]
    assert u.msg_info_dict == {"sys_name": "unit", "time_ref_utc": 7}
    assert u.initial_parameters == {"P_INT": 3, "P_FLOAT": 0.5}
    # a 'P' message carries no time: a reader stamps it with the last data message's
    assert [(t, n, v) for t, n, v in u.changed_parameters] == [(1000, "P_FLOAT", 0.25)]
    assert [(m.log_level_str(), m.timestamp, m.message) for m in u.logged_messages] == [("WARNING", 1500, "a warning")]
    assert u.start_timestamp == 1000
