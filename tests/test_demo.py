"""The README's demo flight, run once: what it writes (recording, tlog, plot) is what its users'
tools read, and what a person sees in the Rerun web viewer is the blueprint's layout."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from policy.actor import load_actor
from tests.sitl import ROOT, UAV


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo_out")
    r = subprocess.run(UAV + ["demo", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:] + r.stdout[-3000:]
    return out, json.loads(r.stdout.strip().splitlines()[-1])


def test_demo_flies_with_the_companion_and_writes_a_recording_that_reads_back(demo, tmp_path):
    from mavlink_links import mavutil
    from tests.rerun_browser import rrd_row_counts

    out, result = demo
    assert result["landed"] and result["goto_error_m"] < 0.1
    assert result["controller"] == "companion" and result["mode_after_takeoff"] == "AUTO.LOITER"
    assert result["companion_alive"] and not result["failsafe"]
    assert result["trained_by"] == load_actor("default").trained_by and "residual SAC" in result["trained_by"]
    for name in ("flight.rrd", "flight.tlog", "flight.png", "flight.ulg"):
        assert (out / name).stat().st_size > 1000
    from pyulog import ULog  # the demo's flight as PX4's tools read it

    topics = {d.name for d in ULog(str(out / "flight.ulg")).data_list}
    assert {"vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "actuator_motors",
            "vehicle_status", "trajectory_setpoint"} <= topics
    counts = rrd_row_counts(out / "flight.rrd")
    log = mavutil.mavlink_connection(str(out / "flight.tlog"), dialect="common")
    n_pos = n_act = 0
    while (m := log.recv_match(type=["LOCAL_POSITION_NED", "ACTUATOR_OUTPUT_STATUS"])) is not None:
        n_pos += m.get_type() == "LOCAL_POSITION_NED"
        n_act += m.get_type() == "ACTUATOR_OUTPUT_STATUS"
    assert n_pos > 500
    # the tlog (pymavlink reads it) and the recording agree on what was flown
    assert counts["/world/drone"] == n_pos  # pose and velocity arrow, one row per position
    assert counts["/distance"] >= n_pos - 20
    assert counts["/motors"] == n_act  # the four motors, one row per report
    # rotors coloured by PWM in 5 % steps: a new row only when a colour changes (+ the initial one)
    assert 10 < counts["/world/drone/rotors"] < n_act / 2
    for ent in ("/rates", "/world/target", "/position/north", "/position/down", "/events"):
        assert counts[ent] > 0, ent
    trail = sorted(k for k in counts if k.startswith("/world/trail/"))
    assert len(trail) == -(-n_pos // 100)  # one segment entity per 100 positions: linear in the flight
    from gcs.recording import VIEW_NAMES
    from tests.rerun_browser import rrd_printed

    printed = rrd_printed(out / "flight.rrd")
    assert printed.count("ViewBlueprint:display_name") == len(VIEW_NAMES)  # the blueprint travels in the file
    # a tlog converts to the same recording
    rrd2 = tmp_path / "from_tlog.rrd"
    r = subprocess.run(UAV + ["view", "--tlog", str(out / "flight.tlog"), "--save", str(rrd2)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert rrd_row_counts(rrd2)["/world/drone"] == n_pos


def test_the_demo_tlog_reads_right_in_pymavlinks_log_tools(demo):
    from mavlink_links import mavutil

    out, _ = demo
    log = mavutil.mavlink_connection(str(out / "flight.tlog"), dialect="common")
    first = last = target = position = None
    while (m := log.recv_match(type=["LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED"])) is not None:
        if m.get_type() == "LOCAL_POSITION_NED":
            first = first or (m._timestamp, m.time_boot_ms)
            last = (m._timestamp, m.time_boot_ms)
            position = np.array([m.x, m.y, m.z])
        else:
            target = np.array([m.x, m.y, m.z])
    # stamped in vehicle time: the log's span is the flight's, not the lockstep run's few seconds
    assert (last[0] - first[0]) == pytest.approx((last[1] - first[1]) / 1000.0, abs=0.05)
    assert np.linalg.norm(target[:2] - position[:2]) < 0.05  # after landing the target is where it landed
    tools = Path(sys.executable).parent
    loss = subprocess.run([sys.executable, str(tools / "mavloss.py"), str(out / "flight.tlog")],
                          capture_output=True, text=True, timeout=120)
    assert re.search(r"\d+ packets, 0 lost 0\.0%", loss.stdout), loss.stdout[-2000:]  # each frame counted once
    summary = subprocess.run([sys.executable, str(tools / "mavsummarize.py"), str(out / "flight.tlog")],
                             capture_output=True, text=True, timeout=120)
    travelled = re.search(r"Total distance : ([\d.]+)m", summary.stdout)
    assert travelled and float(travelled.group(1)) > 2.0, summary.stdout[-2000:]  # GPS_RAW_INT: the square


def test_the_demo_recording_shows_the_blueprint_in_a_real_browser(demo):
    """Open the demo's .rrd in the Rerun web viewer in headless chromium, screenshot it beside the
    demo's outputs (viewer.png), and read the view names off the pixels (OCR): the viewer draws
    on a canvas, so the names a person reads are only in the picture."""
    from gcs.recording import VIEW_NAMES
    from gcs.sources import rerun_executable
    from mavlink_links.launch import ProcessGroup
    from tests import rerun_browser as B

    B.require_tools()
    out, _ = demo
    web, grpc = B.free_tcp_port(), B.free_tcp_port()
    group = ProcessGroup(log_dir=out)
    try:
        group.start("rerun-web", [rerun_executable(), "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port",
                                  str(web), "--port", str(grpc), str(out / "flight.rrd")])
        shot = out / "viewer.png"
        B.screenshot(B.viewer_url(web, grpc), shot, wait_s=25)
    finally:
        group.stop()
    lines = B.ocr_lines(shot)
    missing = [name for name in VIEW_NAMES if not B.seen(name, lines)]
    assert not missing, f"views not seen in {shot}: {missing}; OCR read:\n" + "\n".join(lines[:80])
