"""Sweeps on Ray Tune: the smoke sweep runs both trials, writes the table, the best recipe and the
curves; a resumed sweep does not re-run finished trials; bad specs and addresses are one-line
errors that start nothing; a second, separately started Ray head runs the same sweep."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.sitl import ROOT, UAV, wait_until

SMOKE = ROOT / "sweeps" / "smoke.yaml"


def _need_ray() -> None:
    from tests.test_interop import _require

    _require(importlib.util.find_spec("ray") is not None, "Ray Tune (the sweep extra)")


def _sweep(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(UAV + ["sweep", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, **(env or {})))


def _rows(exp: Path) -> list[dict]:
    with (exp / "results.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_the_smoke_sweep_reports_both_trials_and_writes_its_table_and_best_recipe(tmp_path):
    _need_ray()
    from training.sac_config import SACConfig

    r = _sweep(str(SMOKE), "--out", str(tmp_path), "--json", str(tmp_path / "summary.json"))
    assert r.returncode == 0, r.stderr[-3000:]
    exp = tmp_path / "smoke"
    rows = _rows(exp)
    assert sorted(row["seed"] for row in rows) == ["1", "2"]
    assert all(row["status"] == "done" and int(row["evaluations"]) == 2 for row in rows), rows
    assert all(int(row["env_steps"]) == 3200 for row in rows)
    best = [float(row["best mean_distance_m"]) for row in rows]
    assert best == sorted(best)  # sorted by the metric
    recipe = json.loads((exp / "best_recipe.json").read_text())
    assert SACConfig.from_dict(recipe).seed == int(rows[0]["seed"])  # a ready recipe: uav train --config
    assert (exp / "learning_curves.png").stat().st_size > 1000
    assert "| trial | seed |" in (exp / "results.md").read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["trials"] == 2 and summary["best_recipe"].endswith("best_recipe.json")


def test_a_killed_sweep_resumes_and_runs_only_its_unfinished_trials(tmp_path):
    _need_ray()
    spec = tmp_path / "two.yaml"
    spec.write_text(SMOKE.read_text().replace("name: smoke", "name: two").replace("max_concurrent: 2",
                                                                                  "max_concurrent: 1"))
    p = subprocess.Popen(UAV + ["sweep", str(spec), "--out", str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    exp = tmp_path / "two"
    try:  # kill once the first trial has finished
        first_done = wait_until(lambda: next((d for d in exp.glob("_trial*") if (d / "result.json").exists()
                                              and _finished(d)), None), 240, "a first finished trial", poll_s=0.5)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the driver and the local Ray it started (its process group)
        p.wait()
    finished_lines = (first_done / "result.json").read_text().count("\n")
    r = _sweep("--resume", str(exp))
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _rows(exp)
    assert sorted(row["seed"] for row in rows) == ["1", "2"] and all(row["status"] == "done" for row in rows)
    assert (first_done / "result.json").read_text().count("\n") == finished_lines  # not run again


def _finished(trial_dir: Path) -> bool:
    lines = [json.loads(x) for x in (trial_dir / "result.json").read_text().splitlines() if x.strip()]
    return bool(lines) and lines[-1].get("env_steps", 0) >= 3200


@pytest.mark.parametrize("body, message", [
    ("name: x\nsearch: {bogus_field: {grid: [1, 2]}}\n", "unknown config field 'bogus_field'"),
    ("name: x\nsearch: {actor_lr: {loguniform: [0.1]}}\n", "must be [low, high]"),
    ("name: x\nsearch: {seed: {grid: [1]}}\nsearcher: annealing\n", "unknown searcher 'annealing'"),
    ("name: x\nconfig: {batch_size: big}\n", "'batch_size' must be an integer"),
    ("name: x\nsearch: {reward_distance: {grid: [1.0, -1.0]}}\n", "reward weight distance must be"),
    ("name: x\nsearch: {domain_randomization_ranges: {grid: [{}, {wind: [0, 1]}]}}\n",
     "unknown domain randomisation field(s) ['wind']"),
])
def test_bad_sweep_files_are_one_line_errors_that_start_nothing(tmp_path, body, message):
    spec = tmp_path / "bad.yaml"
    spec.write_text(body)
    r = _sweep(str(spec), "--out", str(tmp_path / "out"), timeout=60)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_an_unreachable_cluster_is_a_one_line_error(tmp_path):
    r = _sweep(str(SMOKE), "--out", str(tmp_path), "--address", "127.0.0.1:1", timeout=60)
    assert r.returncode == 1 and "no Ray cluster answers at 127.0.0.1:1" in r.stderr, r.stderr
    assert not (tmp_path / "smoke").exists()


def test_the_same_sweep_runs_on_a_separately_started_ray_head(tmp_path):
    """`ray start --head` in another process (its own session, stopped with it), then the same
    `uav sweep` pointed at it with --address: the cluster path this machine allows."""
    import shutil
    import tempfile

    _need_ray()
    from mavlink_links import free_udp_port

    port = free_udp_port()
    short = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # Ray's socket paths must stay under 107 bytes
    ray = str(Path(sys.executable).parent / "ray")
    head = subprocess.Popen([ray, "start", "--head", "--block", "--port", str(port), "--num-cpus", "2",
                             "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", str(short)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_until(lambda: _listening(port), 90, f"the Ray head listening on port {port}", poll_s=0.5)
        r = _sweep(str(SMOKE), "--out", str(tmp_path / "out"), "--address", f"127.0.0.1:{port}")
        assert r.returncode == 0, r.stderr[-3000:]
        assert len(_rows(tmp_path / "out" / "smoke")) == 2
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # --block: the head stops its processes on SIGTERM
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
        shutil.rmtree(short, ignore_errors=True)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.parametrize("path", sorted((ROOT / "sweeps").glob("*.yaml")), ids=lambda p: p.name)
def test_every_committed_sweep_file_is_a_valid_sweep(path):
    """What the README and docs point at starts: every field known, every range and value valid
    (reward weights and randomisation ranges included), checked as `uav sweep` checks it."""
    from training.sweep import SweepSpec

    spec = SweepSpec.load(path)
    spec.validate()
    assert spec.search, path
