"""``uav eval all`` and ``uav eval bars``: issue #11's table from the data, a short real run, and
a one-line error with exit 2 for each wrong argument (nothing written)."""

from __future__ import annotations

import json
import subprocess

from policy.actor import DEFAULT_WEIGHTS, GENERAL_WEIGHTS
from tests.sitl import ROOT, UAV
from training.report import bars_table

SHIPPED_EVAL = GENERAL_WEIGHTS.parent / "eval.json"
"""The clone's evaluation (the default before issue #23), beside the PIDs of its day."""
DEFAULT_EVAL = DEFAULT_WEIGHTS.parent / "eval.json"
"""The default's ('oracle_path'), beside the best classical controller and the firmware PID of the same code."""


def _uav(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(UAV + ["eval", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def _usage_error(r: subprocess.CompletedProcess, text: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert text in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_bars_of_the_shipped_evaluation_are_the_ones_the_results_page_claims():
    r = _uav("bars", str(SHIPPED_EVAL))
    assert r.returncode == 0, r.stderr
    rows = {line.split(" | ")[0].strip("| "): line for line in r.stdout.splitlines() if line.startswith("| ")}
    # the firmware's PID is retuned (issue #23): it beats the default's 1.5 m/s line and sine, so the
    # default misses that bar against it; against the PID it was measured beside on 12-17, 9/9
    assert rows["default"].endswith("| 8/9 |") and rows["pid"].endswith("| 9/9 |")
    assert rows["pid (first gains)"].endswith("| 7/9 |")
    fast = "0.111 / 0.391 / 0.367 m"  # the 1.5 m/s paths
    assert fast in rows["default"] and fast in (ROOT / "docs" / "results.md").read_text()
    assert "the 'pid' entry of these files" in r.stdout


def test_the_bars_of_the_default_are_the_ones_the_results_page_claims():
    r = _uav("bars", str(DEFAULT_EVAL))
    assert r.returncode == 0, r.stderr
    rows = {line.split(" | ")[0].strip("| "): line for line in r.stdout.splitlines() if line.startswith("| ")}
    assert set(rows) >= {"default", "best-classical", "pid"}
    # the retuned firmware PID is the closest on the 1.5 m/s line and sine: neither the default nor
    # the best classical controller meets issue #11's "1.5 m/s <= the PID's"
    assert rows["default"].endswith("| 8/9 |") and rows["best-classical"].endswith("| 8/9 |")
    assert rows["pid"].endswith("| 9/9 |")
    fast = "0.102 / 0.368 / 0.363 m"  # the default's 1.5 m/s paths
    assert fast in rows["default"] and fast in (ROOT / "docs" / "results.md").read_text()
    assert "1.00 s, 0.035 m" in rows["default"]  # the 90° yaw step: issue #11's bar 0.1 m
    assert "the 'pid' entry of these files" in r.stdout


def test_without_a_pid_entry_the_bars_take_the_recorded_one():
    default = {"default": json.loads(SHIPPED_EVAL.read_text())["default"]}
    table = bars_table(default)  # the recorded PID is the retuned firmware's: the default misses its 1.5 m/s bar
    assert "| 8/9 |" in table and "not measured in this run" in table


def test_a_short_run_writes_every_named_protocol_and_the_bars_refuse_a_partial_file(tmp_path):
    out = tmp_path / "out.json"
    r = _uav("all", str(out), "pid", "--only", "yaw-step", "--only", "recovery")
    assert r.returncode == 0, r.stderr
    pid = json.loads(out.read_text())["pid"]
    assert set(pid) == {"yaw_step", "recovery"} and pid["recovery"]["survived"]
    _usage_error(_uav("bars", str(out)), "missing pid: robustness")


def test_wrong_arguments_are_one_line_errors_with_exit_2(tmp_path):
    out = tmp_path / "out.json"
    _usage_error(_uav("all", str(out), "pid", "--only", "bogus"), "unknown protocol 'bogus'")
    _usage_error(_uav("all", str(out), "no-such-policy"), "policy not found")
    assert not out.exists()
    _usage_error(_uav("bars", str(tmp_path / "missing.json")), "No such file")
    (tmp_path / "list.json").write_text("[1, 2]")
    _usage_error(_uav("bars", str(tmp_path / "list.json")), "not `uav eval all` output")
    _usage_error(_uav("robustness"), "give --policy")


def test_a_protocol_shows_the_best_classical_controller_beside_the_firmware_pid_and_flies_on_the_twin(tmp_path):
    out = tmp_path / "robustness.json"
    r = _uav("robustness", "--policy", "paper", "--simulator", "twin", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    head = next(line for line in r.stdout.splitlines() if line.startswith("robustness"))
    assert head.split()[-4:] == ["sac", "best-classical", "pid", "paper"], head
    data = json.loads(out.read_text())
    assert data["simulator"] == "twin" and set(data["others"]) == {"best-classical", "pid"}
    best, pid = data["others"]["best-classical"], data["others"]["pid"]
    # the best classical controller is the better one (JSBSim: 0.140 m against 0.164 m)
    assert best["survived"] == pid["survived"] == 216 and best["mean_distance_m"] < pid["mean_distance_m"]
    _usage_error(_uav("robustness", "--controller", "lqr"), "unknown controller 'lqr'; valid: best-classical, pid")
    _usage_error(_uav("robustness", "--controller", "pid", "--simulator", "gazebo"), "unknown simulator 'gazebo'")
