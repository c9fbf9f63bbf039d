"""The README's demo flight, run once: what it writes (recording, tlog, plot) is what its users'
tools read, and what a person sees in the Rerun web viewer is the blueprint's layout."""

from __future__ import annotations

import difflib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.sitl import ROOT, UAV

BROWSER_DIR = ROOT / "tests" / "browser"


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo_out")
    r = subprocess.run(UAV + ["demo", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:] + r.stdout[-3000:]
    return out, json.loads(r.stdout.strip().splitlines()[-1])


def test_demo_flies_with_the_companion_and_writes_a_recording_that_reads_back(demo, tmp_path):
    from gcs.viewer import rrd_row_counts
    from mavlink_links import mavutil

    out, result = demo
    assert result["landed"] and result["goto_error_m"] < 0.1
    assert result["controller"] == "sac" and result["mode_after_takeoff"] == "AUTO.LOITER"
    assert result["companion_alive"] and not result["failsafe"]
    for name in ("flight.rrd", "flight.tlog", "flight.png"):
        assert (out / name).stat().st_size > 1000
    counts = rrd_row_counts(out / "flight.rrd")
    log = mavutil.mavlink_connection(str(out / "flight.tlog"), dialect="common")
    n_pos = n_act = 0
    while (m := log.recv_match(type=["LOCAL_POSITION_NED", "ACTUATOR_OUTPUT_STATUS"])) is not None:
        n_pos += m.get_type() == "LOCAL_POSITION_NED"
        n_act += m.get_type() == "ACTUATOR_OUTPUT_STATUS"
    assert n_pos > 500
    # the tlog (pymavlink reads it) and the recording agree on what was flown
    assert counts["/world/drone"] == n_pos
    assert counts["/distance"] >= n_pos - 20
    for name in ("front_right", "front_left", "rear_left", "rear_right"):
        assert counts[f"/motors/{name}"] == n_act
    assert counts["/world/drone/rotors"] == n_act + 1  # coloured by PWM at each report (+ the initial one)
    for ent in ("/rates/p", "/world/target", "/world/velocity", "/position/north/flown", "/position/down/target",
                "/events"):
        assert counts[ent] > 0, ent
    trail = sorted(k for k in counts if k.startswith("/world/trail/"))
    assert len(trail) == -(-n_pos // 100)  # one segment entity per 100 positions: linear in the flight
    from gcs.viewer import VIEW_NAMES, rerun_executable

    printed = subprocess.run([rerun_executable(), "rrd", "print", "--verbose", str(out / "flight.rrd")],
                             capture_output=True, text=True, timeout=120).stdout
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


def _browser_tools() -> dict[str, str | None]:
    return {"chromium": shutil.which("chromium"), "node": shutil.which("node"), "tesseract": shutil.which("tesseract"),
            "playwright-core": str(BROWSER_DIR / "node_modules" / "playwright-core")
            if (BROWSER_DIR / "node_modules" / "playwright-core").exists() else None}


def test_the_demo_recording_shows_the_blueprint_in_a_real_browser(demo):
    """Open the demo's .rrd in the Rerun web viewer in headless chromium, screenshot it beside the
    demo's outputs (viewer.png), and read the view names off the pixels (OCR): the viewer draws
    on a canvas, so the names a person reads are only in the picture."""
    from gcs.viewer import VIEW_NAMES, rerun_executable
    from mavlink_links.launch import ProcessGroup
    from tests.test_interop import _require

    missing = [k for k, v in _browser_tools().items() if v is None]
    _require(not missing, f"browser test tools {missing} (scripts/setup.sh --dev installs them)")
    out, _ = demo
    web, grpc = _free_tcp_port(), _free_tcp_port()
    group = ProcessGroup(log_dir=out)
    try:
        group.start("rerun-web", [rerun_executable(), "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port",
                                  str(web), "--port", str(grpc), str(out / "flight.rrd")])
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        shot = out / "viewer.png"
        r = subprocess.run(["node", "look.mjs", url, str(shot), "25"], cwd=BROWSER_DIR, capture_output=True,
                           text=True, timeout=240, env=dict(os.environ, CHROMIUM=shutil.which("chromium")))
        assert r.returncode == 0, r.stderr[-2000:]
    finally:
        group.stop()
    text = ocr(shot)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    missing = [name for name in VIEW_NAMES if not _seen(name, lines)]
    assert not missing, f"views not seen in {shot}: {missing}; OCR read:\n" + "\n".join(lines[:80])


def ocr(png: Path) -> str:
    """Tesseract on the screenshot scaled 3x in grey (UI text is small)."""
    from PIL import Image

    up = png.with_name(png.stem + "_ocr.png")
    im = Image.open(png).convert("L")
    im.resize((im.width * 3, im.height * 3), Image.LANCZOS).save(up)
    r = subprocess.run(["tesseract", str(up), "-", "--psm", "11"], capture_output=True, text=True, timeout=120)
    up.unlink(missing_ok=True)
    assert r.returncode == 0, r.stderr
    return r.stdout


def _seen(name: str, lines: list[str]) -> bool:
    """``name`` on one OCR line, allowing a misread character or two (a bracket, a 'g' for 'q')."""
    want = name.lower()
    for line in lines:
        line = line.lower()
        if want in line:
            return True
        for i in range(max(1, len(line) - len(want) + 1)):
            if difflib.SequenceMatcher(None, want, line[i:i + len(want)]).ratio() >= 0.85:
                return True
    return False


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
