"""A live `uav view --web` keeps up with a real-time flight: the web viewer's time cursor, read off
screenshots in a real browser, is under a second behind the vehicle's clock for as long as each
captured frame is on screen, until the next one replaces it.  The page stamps every frame with
its wall clock, in pixels the screenshot carries, and a Chrome trace follows that frame to the
screen (tests/browser/look.mjs; here a frame reaches the screen ~0.25-0.35 s after its callback,
composited in software).  After the viewer has caught up with the history it receives on connecting,
it stays there over the shots."""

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
VIEWPORT = (1280, 800)
"""A 13" laptop's browser window.  What bounds the lag here is the software rasteriser's time per
pixel (llvmpipe, ~80 % of a frame scales with the window's area; a layout of the 3D view alone or
of the plots alone draws barely faster than the whole one): at 1600x1000 this 2-core host draws
~2.9 frames/s and the lag reads 0.73-1.01 s, at 1280x800 ~3.5 frames/s (docs/history/results-2026.md)."""
CATCH_UP_S = 15.0
"""The first shot this long after the page opens: the viewer receives the flight so far when it
connects and catches up with it (measured here: by 15 s in most runs, ~20 s in some)."""
SHOTS, EVERY_S = 8, 3.0
SHOTS_CAUGHT_UP = 4
"""The viewer must have caught up by the shot that leaves this many, and stay under the bar in
every shot from the first one under it."""


@pytest.mark.parametrize("run", range(2))  # timing-dependent: more than one run
def test_a_live_web_view_stays_under_a_second_behind(stack, tmp_path, run):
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
        trace = tmp_path / "trace.json"
        info = B.screenshot(B.viewer_url(web, grpc), tmp_path / "live.png", wait_s=CATCH_UP_S, shots=SHOTS,
                            every_s=EVERY_S, stamp=True, trace=trace, viewport=VIEWPORT)
        done.set()
        thread.join(5)
        walls, vehicle = np.array(clock).T
        stamps = [B.frame_stamp_ms(Path(s["screenshot"]), info) for s in info["shots"]]
        assert None not in stamps, f"a frame stamp not read: {stamps}"
        on_screen = B.presented_wall_ms(trace, stamps)
        lags = []
        for s, frame_ms in zip(info["shots"], stamps, strict=True):
            assert frame_ms in s["frames_ms"], (frame_ms, s)
            assert frame_ms in on_screen and on_screen[frame_ms][1] is not None, f"frame {frame_ms} not in the trace"
            presented_ms, replaced_ms = on_screen[frame_ms]
            shown = B.read_cursor_s(Path(s["screenshot"]))
            assert shown is not None, f"no time cursor read in {s['screenshot']}"

            def behind(wall_ms: float, shown: float = shown) -> float:
                return float(np.interp(wall_ms / 1000.0, walls, vehicle)) - shown

            lags.append(behind(replaced_ms))  # the most it is behind while on screen
            print(f"live view behind: {behind(frame_ms):.3f} s when the frame was computed, "
                  f"{behind(presented_ms):.3f} s when it reached the screen ({presented_ms - frame_ms:.0f} ms later), "
                  f"{lags[-1]:.3f} s when the next one replaced it ({replaced_ms - presented_ms:.0f} ms on); "
                  f"cursor {shown:.3f} s, {s['fps']:.1f} frames/s")
        under = [-0.5 < lag < LAG_BAR_S for lag in lags]
        caught = under.index(True) if any(under) else None
        assert caught is not None and caught <= SHOTS - SHOTS_CAUGHT_UP, f"not caught up: {lags}"
        assert all(under[caught:]), f"fell behind again after catching up at shot {caught}: {lags}"
        print(f"caught up by shot {caught}, "
              f"{(info['shots'][caught]['shot_wall_ms'] - info['opened_wall_ms']) / 1000:.1f} s after the page opened")
    finally:
        import os
        import signal

        os.killpg(viewer.pid, signal.SIGTERM)
        try:
            viewer.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()


def _stamped_png(path: Path, ms: int, bits: int = 24, cell: int = 8, flip: int | None = None) -> None:
    """A viewport-sized image with look.mjs's strip drawn as the page draws it."""
    from PIL import Image

    payload = [(ms >> (bits - 1 - i)) & 1 for i in range(bits)]
    cells = [1, 0, *payload, sum(payload) % 2]
    if flip is not None:
        cells[flip] ^= 1
    im = Image.new("L", (1600, 1000), 90)
    for i, on in enumerate(cells):
        x0 = 1600 - (bits + 3) * cell + i * cell
        im.paste(255 if on else 0, (x0, 0, x0 + cell, cell))
    im.save(path)


def test_the_frame_stamp_reads_back_and_a_misread_is_refused(tmp_path):
    info = {"stamp_t0_ms": 1_765_000_000_000, "stamp_bits": 24, "stamp_cell_px": 8}
    png = tmp_path / "s.png"
    for ms in (0, 1, 41_237, 2**24 - 1):
        _stamped_png(png, ms)
        assert B.frame_stamp_ms(png, info) == info["stamp_t0_ms"] + ms
    for flip in (0, 1, 7, 26):  # the sync pair, a payload bit, the parity cell
        _stamped_png(png, 41_237, flip=flip)
        assert B.frame_stamp_ms(png, info) is None, flip
    from PIL import Image

    Image.new("L", (1600, 1000), 90).save(png)  # no strip at all (a grey viewer corner)
    assert B.frame_stamp_ms(png, info) is None


def test_the_cursor_is_read_through_a_misread_unit():
    assert B.cursor_time_s(["sim_time ~", "+18.800s"]) == 18.8
    assert B.cursor_time_s(["i rs |", "+32.2995"]) == 32.299  # read off a shot of the live test
    assert B.cursor_time_s(["+1.6s", "+10s", "INFO | AUTO.LOITER ARMED"]) is None  # no cursor: not a time


def _windowed_views(blueprint_file: Path) -> int:
    return sum("/VisibleTimeRanges - data columns" in line for line in B.rrd_printed(blueprint_file).splitlines())


def test_a_live_views_plots_scroll_and_a_replays_show_the_flight(tmp_path):
    """The blueprint that travels with a live recording bounds each plot to a window up to the time
    cursor (each frame draws what the window holds, not the flight so far); a tlog's does not."""
    from gcs.recording import AXES, ground_grid_lines
    from gcs.recording import blueprint as layout

    plots = 3 + len(AXES)  # motors, rates, distance and one per axis
    for window_s, windowed in ((20.0, plots), (None, 0)):
        layout(window_s).save("uav_sac_flight", str(tmp_path / "bp.rbl"))
        assert _windowed_views(tmp_path / "bp.rbl") == windowed, window_s
    lines = np.array(ground_grid_lines(2.5))
    assert lines.shape == (10, 2, 3) and np.all(lines[..., 2] == 0.0)  # on the ground, inside its square
    assert lines[:5, 0, 0].tolist() == [-2.0, -1.0, 0.0, 1.0, 2.0] == lines[5:, 0, 1].tolist()  # a metre apart
    assert np.all(np.abs(lines) <= 2.5)
