"""A live `uav view --web` keeps up with a real-time flight: the web viewer's time cursor, read off
screenshots in a real browser, is under a second behind the vehicle's clock when each captured
frame was drawn (at the latest: the bound is conservative), after the viewer has caught up with
the history it receives on connecting, and stays there over the shots."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests import rerun_browser as B
from tests.sitl import ROOT, UAV

LAG_BAR_S = 1.0
CATCH_UP_S = 40.0
"""The viewer receives the flight so far when it connects and takes this long to catch up here."""
SHOTS, EVERY_S = 4, 3.0


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="not reached on this 2-core machine: software-rendered (Mesa llvmpipe, ~2 frames/s at "
                          "1600x1000) the web viewer keeps up with a real-time flight but its cursor stays 1.0-1.9 s "
                          "behind once caught up (3 runs: 1.0-3.6 s; one had not caught up at 40 s) (issue #14's "
                          "bar is < 1 s; see docs/results.md)")
def test_a_live_web_view_stays_under_a_second_behind(stack, tmp_path):
    from gcs.client import VehicleClient
    from mavlink_links import free_udp_port

    B.require_tools()
    view_port, web, grpc = free_udp_port(), B.free_tcp_port(), B.free_tcp_port()
    stack.start_sim("--realtime", "--controller", "pid", "--gcs-port", str(view_port))
    viewer = subprocess.Popen(UAV + ["view", "--web", "--port", str(view_port), "--web-port", str(web),
                                     "--grpc-port", str(grpc), "--save", str(tmp_path / "live.rrd")],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True)
    try:
        c = VehicleClient(stack.gcs, timeout_s=20)
        c.arm()
        c.takeoff(1.5)
        clock: list[tuple[float, float]] = []  # (wall s since the epoch, vehicle s) as the vehicle speaks
        done = threading.Event()

        def follow() -> None:
            while not done.is_set():
                m = c.pump(0.05, until=lambda m: m.get_type() == "LOCAL_POSITION_NED")
                if m is not None:
                    clock.append((time.time(), m.time_boot_ms / 1000.0))

        thread = threading.Thread(target=follow, daemon=True)
        thread.start()
        info = B.screenshot(B.viewer_url(web, grpc), tmp_path / "live.png", wait_s=CATCH_UP_S, shots=SHOTS,
                            every_s=EVERY_S)
        done.set()
        thread.join(5)
        walls, vehicle = np.array(clock).T
        lags = []
        for s in info["shots"]:
            vehicle_at_frame = float(np.interp(s["frame_wall_ms"] / 1000.0, walls, vehicle))
            shown = B.cursor_time_s(B.ocr_lines(Path(s["screenshot"])))
            assert shown is not None, f"no time cursor read in {s['screenshot']}"
            lags.append(vehicle_at_frame - shown)
            print(f"live view lag {lags[-1]:.3f} s (vehicle {vehicle_at_frame:.3f} s, viewer {shown:.3f} s, "
                  f"{s['fps']:.1f} frames/s)")
        assert all(-0.5 < lag < LAG_BAR_S for lag in lags), lags
    finally:
        import os
        import signal

        os.killpg(viewer.pid, signal.SIGTERM)
        try:
            viewer.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()
