"""Bad input gets a one-line error and a non-zero exit, and starts nothing."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
import torch

from policy.actor import load_actor
from tests.sitl import ROOT, UAV
from training.sac_config import SACConfig


@pytest.mark.parametrize("values, message", [
    ([1, 2], "JSON object"),
    ({"batch_size": "big"}, "'batch_size' must be an integer"),
    ({"actor_lr": True}, "'actor_lr' must be a number"),
    ({"critic_hidden": [64, "x"]}, "list of integers"),
    ({"recipe": "bogus"}, "unknown recipe 'bogus'"),
    ({"reward": "bogus"}, "reward must be one of"),
    ({"tau": 7}, "tau must be in"),
    ({"actor_lr": -1e-3}, "actor_lr must be a finite number > 0"),
    ({"gamma": 1.0}, "gamma must be in"),
    ({"critic_hidden": []}, "critic_hidden must be"),
])
def test_config_values_are_typed_and_checked(values, message):
    with pytest.raises(ValueError, match=message):
        SACConfig.from_dict(values)


def _uav(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(UAV + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _one_line_error(r: subprocess.CompletedProcess, code: int, text: str) -> None:
    assert r.returncode == code, (r.returncode, r.stderr[-2000:])
    assert text in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_config_files_that_are_not_objects_or_have_bad_values(tmp_path):
    (tmp_path / "list.json").write_text("[1, 2]")
    _one_line_error(_uav("train", "--run-dir", str(tmp_path / "r"), "--config", str(tmp_path / "list.json")), 2,
                    "must be a JSON object")
    (tmp_path / "big.json").write_text(json.dumps({"batch_size": "big"}))
    _one_line_error(_uav("train", "--run-dir", str(tmp_path / "r"), "--config", str(tmp_path / "big.json")), 2,
                    "'batch_size' must be an integer")
    _one_line_error(_uav("train", "--run-dir", str(tmp_path / "r"), "--recipe", "bogus"), 2, "unknown recipe")
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_a_torch_file_with_the_wrong_layout_is_a_clear_error(tmp_path):
    wrong = tmp_path / "wrong.pt"
    torch.save({"weights": torch.zeros(3)}, wrong)
    with pytest.raises(ValueError, match="no SAC actor in the expected layout"):
        load_actor(wrong)
    _one_line_error(_uav("eval", "robustness", "--policy", str(wrong)), 2, "no SAC actor")


def test_a_torch_file_that_runs_code_is_refused(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("code ran on load",))

    evil = tmp_path / "evil.pt"
    torch.save({"actor": Payload()}, evil)
    with pytest.raises(ValueError, match="corrupt or not a training checkpoint"):
        load_actor(evil)


def test_track_speed_must_be_finite():
    _one_line_error(_uav("gcs", "track", "square", "--speed", "inf"), 2, "--speed must be a finite number")
    _one_line_error(_uav("gcs", "track", "square", "--speed", "nan"), 2, "--speed must be a finite number")
    _one_line_error(_uav("gcs", "track", "square", "--period", "0"), 2, "--period must be a finite number > 0")


def test_sim_start_must_be_finite_and_is_checked_before_anything_starts():
    t0 = time.monotonic()
    _one_line_error(_uav("sim", "--start", "nan,0,-1"), 2, "--start values must be finite")
    assert time.monotonic() - t0 < 30


def test_sim_exits_non_zero_when_a_child_dies(stack):
    """`uav sim` with its simulator killed: it stops the firmware and exits 1, saying which."""
    p = stack.start_sim()
    from gcs.client import VehicleClient

    VehicleClient(stack.gcs, timeout_s=20).close()
    sims = [pid for pid in stack.group.child_pids() if "simulator" in _cmdline(pid)]
    assert len(sims) == 1
    import os
    import signal

    os.kill(sims[0], signal.SIGKILL)
    assert p.wait(timeout=20) == 1
    assert "the simulator exited" in stack.log("sim")
    assert not [pid for pid in stack.group.child_pids() if "firmware" in _cmdline(pid)]


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_a_port_in_use_is_an_error_not_a_shared_socket(stack):
    import socket

    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", stack.api))
    try:
        r = _uav("companion", "--port", str(stack.api))
        _one_line_error(r, 1, f"UDP port {stack.api}")
        assert "in use" in r.stderr
        holder2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        holder2.bind(("127.0.0.1", stack.hil))
        try:
            _one_line_error(_uav("sim", "--hil-port", str(stack.hil)), 1, f"UDP port {stack.hil} is in use")
        finally:
            holder2.close()
    finally:
        holder.close()


def test_the_cli_speaks_one_way_everywhere(tmp_path, stack):
    """--version; usage errors exit 2, refusals 1; the ground station's link options after the
    subcommand too; a negative value reaches the vehicle (which names its range); no empty .rrd."""
    r = _uav("--version")
    assert r.returncode == 0 and r.stdout.startswith("uav ")
    _one_line_error(_uav("sim", "--speed-factor", "fast"), 2, "--speed-factor must be a number > 0 or 'max'")
    _one_line_error(_uav("sim", "--realtime", "--speed-factor", "4"), 2, "--speed-factor paces lockstep")
    missing = tmp_path / "none.tlog"
    rrd = tmp_path / "out.rrd"
    _one_line_error(_uav("view", "--tlog", str(missing), "--save", str(rrd)), 2, f"tlog not found: {missing}")
    assert not rrd.exists()
    for window in ("-1", "nan"):
        _one_line_error(_uav("view", "--save", str(rrd), "--plot-window", window), 2,
                        f"--plot-window must be >= 0 s, got {float(window)}")
    assert not rrd.exists()
    not_a_tlog = tmp_path / "bad.tlog"
    not_a_tlog.write_bytes(b"\x00" * 10)
    r = _uav("view", "--tlog", str(not_a_tlog), "--save", str(rrd))
    assert r.returncode == 0 and "0 messages" in r.stdout, r.stderr  # nothing in it is a frame: an empty flight
    for args in (["gcs", "params", "list", "--help"], ["gcs", "params", "set", "--help"], ["gcs", "land", "--help"],
                 ["view", "--help"], ["demo", "--help"]):
        r = _uav(*args)
        assert r.returncode == 0 and len(r.stdout.split()) > 20, args
    from gcs.recording import PLOT_WINDOW_S

    assert f"PLOT_WINDOW_S, {PLOT_WINDOW_S:g} s" in " ".join(_uav("view", "--help").stdout.split())  # its one value
    assert "s (wall clock) to wait for touchdown" in " ".join(_uav("gcs", "land", "--help").stdout.split())
    stack.start_sim("--controller", "pid")
    r = stack.gcs_cli("params", "set", "GF_RADIUS", "-5")
    _one_line_error(r, 1, "GF_RADIUS")
    assert "-5 outside [0.5, 1000]" in r.stderr, r.stderr
    r = subprocess.run(UAV + ["gcs", "params", "list", "--port", str(stack.gcs)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("GF_RADIUS"))
    assert line.split()[1:3] == ["10", "m"] and "geofence radius" in line  # value, unit, meaning
    r = subprocess.run(UAV + ["gcs", "status", "--port", str(stack.gcs)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "POSCTL" in r.stdout, r.stderr


def test_a_policy_file_of_pickled_objects_is_refused_without_numpys_unsafe_advice(tmp_path):
    import numpy as np

    obj = tmp_path / "obj.npz"
    with obj.open("wb") as fh:
        np.save(fh, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    for f in (obj, text):
        r = _uav("companion", "--policy", str(f))
        _one_line_error(r, 2, "is corrupt or not a weights file")
        assert "unsafely" not in r.stderr and "allow_pickle" not in r.stderr, r.stderr
