"""``uav bench soak`` (benchmarks/soak.py) in short: the whole stack flies its looping mission for
~25 s of wall clock at the fastest lockstep; one JSON line with the figures, a sample of every
process in every CSV row, and nothing left running afterwards, also when it is stopped by
SIGTERM midway or refused for a port in use."""

from __future__ import annotations

import csv
import json
import signal
import socket
import subprocess
import time

import pytest

from tests.sitl import ROOT, UAV

KEYS = {"benchmark", "end", "error", "final_error_m", "final_target_error_m", "final_mode", "wall_s", "vehicle_s",
        "vehicle_hours", "speed_x", "speed_x_min", "speed_x_max", "samples", "warmup", "rss_mb", "files", "rates",
        "loops", "items_reached", "tracking_error_m", "recorder", "config", "processes", "pids", "total_wall_s",
        "csv", "out", "recordings"}
PROCESSES = {"firmware", "simulator", "companion", "recorder", "gcs"}
RSS_KEYS = {"start", "warmup", "end", "max", "growth_pct", "slope_mb_per_vehicle_hour"}
RATE_KEYS = {"heartbeat_hz_vehicle", "heartbeat_hz_wall", "position_hz_vehicle", "position_share_pct",
             "messages_per_s_wall", "link_loss_pct"}


def _soak(tmp_path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(UAV + ["bench", "soak", "--out", str(tmp_path), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _gone(pids: dict[str, int]) -> list[str]:
    """The processes still running (a zombie counts as gone: it runs nothing)."""
    left = []
    for name, pid in pids.items():
        try:
            with open(f"/proc/{pid}/stat") as fh:
                if fh.read().rsplit(")", 1)[1].split()[0] != "Z":
                    left.append(f"{name} ({pid})")
        except OSError:
            pass
    return left


def _one_json_line(stdout: str) -> dict:
    lines = stdout.splitlines()
    assert len(lines) == 1, f"stdout must be one JSON line, got {len(lines)}:\n{stdout[-2000:]}"
    return json.loads(lines[0])


def test_a_short_soak_reports_every_process_and_leaves_none(tmp_path):
    proc = _soak(tmp_path, "--wall-minutes", "0.4", "--sample-every", "5", "--warmup", "10")
    stdout, stderr = proc.communicate(timeout=150)
    assert proc.returncode == 0, stderr[-3000:]
    r = _one_json_line(stdout)
    assert set(r) == KEYS and r["benchmark"] == "soak" and r["end"] == "done" and r["error"] is None
    assert set(r["processes"]) == PROCESSES and set(r["pids"]) == PROCESSES
    assert 20 <= r["wall_s"] <= 40 and r["vehicle_s"] > r["wall_s"] and r["speed_x"] > 1
    assert r["samples"] >= 5 and r["loops"] >= 1 and r["items_reached"] >= 4
    assert r["warmup"]["rule"].startswith("10 s") and r["warmup"]["wall_s"] >= 10
    assert set(r["rss_mb"]) == PROCESSES
    for name, rss in r["rss_mb"].items():
        assert set(rss) == RSS_KEYS and rss["start"] > 10 and rss["end"] > 10, name
    assert set(r["rates"]) == RATE_KEYS and 0.9 < r["rates"]["heartbeat_hz_vehicle"] < 2.0
    assert r["rates"]["position_share_pct"] > 90
    assert set(r["files"]) == {"tlog", "rrd", "ulg"}
    for kind, f in r["files"].items():
        assert f["mb"] > 0 and f["mb_per_vehicle_hour"] > 0, kind
    assert r["final_mode"] == "AUTO.LOITER" and r["final_error_m"] < 0.2
    assert r["recorder"]["positions"] > 0 and r["tracking_error_m"]["mean"] < 0.2
    with open(r["csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == r["samples"]
    for row in rows:
        for name in PROCESSES:
            assert float(row[f"rss_mb_{name}"]) > 10, (name, row)
    assert not _gone(r["pids"]), f"still running after the soak: {_gone(r['pids'])}"


def test_sigterm_midway_stops_everything_and_still_reports(tmp_path):
    proc = _soak(tmp_path, "--wall-minutes", "5", "--sample-every", "2")
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (tmp_path / "soak.csv").exists():
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        time.sleep(0.2)
    time.sleep(3.0)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-3000:]
    r = _one_json_line(stdout)
    assert r["end"] == "interrupted" and r["samples"] >= 2 and set(r["pids"]) == PROCESSES
    assert not _gone(r["pids"]), f"still running after SIGTERM: {_gone(r['pids'])}"


@pytest.mark.parametrize("option", ["--gcs-port", "--hil-port"])
def test_a_port_in_use_is_an_error(tmp_path, option):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        proc = _soak(tmp_path, "--wall-minutes", "1", option, str(port))
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1 and f"UDP port {port} is in use" in stderr
    r = _one_json_line(stdout)
    assert r["end"] == "error" and r["pids"] == {} and not list(tmp_path.glob("*.log"))
