"""The recorder holds a bounded amount however long the flight: the trail and the target path
keep only their last segment (each earlier one is logged and left), and each segment logged is
the one a list of every point would have given (the previous segment's last point first)."""

from __future__ import annotations

import os

from gcs.recording import TRAIL_SEGMENT, FlightRecorder, Segments
from mavlink_links import mavlink


def test_segments_log_what_the_whole_list_gave():
    every: list[list[float]] = []
    kept = Segments()
    for i in range(5 * TRAIL_SEGMENT + 7):
        p = [float(i), 0.0, -1.0]
        every.append(p)
        kept.append(p)
        k = (len(every) - 1) // TRAIL_SEGMENT
        assert len(kept) == len(every)
        assert kept.last == every[max(0, k * TRAIL_SEGMENT - 1):]
        assert len(kept.last) <= TRAIL_SEGMENT + 1


def test_a_long_flight_keeps_one_segment(monkeypatch):
    from gcs.sources import new_recording

    rec = new_recording(save=os.devnull)
    fr = FlightRecorder(rec)
    logged: list[str] = []
    real_log = fr.rr.log
    monkeypatch.setattr(fr.rr, "log", lambda path, *a, **kw: (logged.append(path), real_log(path, *a, **kw)))
    n = 12 * TRAIL_SEGMENT
    for i in range(n):
        fr.on_message(mavlink.MAVLink_position_target_local_ned_message(i * 100, 1, 0, 0.01 * i, 0, -1.7,
                                                                        0, 0, 0, 0, 0, 0, 0, 0))
        fr.on_message(mavlink.MAVLink_local_position_ned_message(i * 100, 0.01 * i, 0, -1.7, 0, 0, 0))
    assert fr.rows == n and len(fr.trail) == n and len(fr.targets) == n
    assert len(fr.trail.last) <= TRAIL_SEGMENT + 1 and len(fr.targets.last) <= TRAIL_SEGMENT + 1
    assert f"world/trail/{n // TRAIL_SEGMENT - 1:04d}" in logged
    assert f"world/target_path/{n // TRAIL_SEGMENT - 1:04d}" in logged
