"""The benchmarks can't break unnoticed: every ``uav bench`` command runs as a real process
at a tiny size, prints its one JSON line on stdout, and that line has every key, with the
figures finite and positive where they must be.  ``uav bench loop`` flies one shipped policy of
each kind the companion can meet: each observation layout and network shape.

The runs start together (one module fixture) and each test waits for its own: most of a
loop run is processes coming up, so together they take about as long as the longest alone.
``uav bench train`` runs eagerly (``--no-compile``: compiling costs ~10 s a network size) and
without the contention table (``--no-contention``: eight fresh processes, minutes); SB3 stays
in (a few seconds at these sizes).
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import time

import pytest

from mavlink_links.launch import ProcessGroup
from policy.actor import SHIPPED, load_actor
from tests.sitl import ROOT, UAV

_FIRST_NAME: dict = {}
for _name in SHIPPED:
    _actor = load_actor(_name)
    _FIRST_NAME.setdefault((_actor.observation, tuple(w.shape for w, _ in _actor.layers)), _name)
POLICIES = list(_FIRST_NAME.values())
"""One shipped policy of each observation layout and network shape, by its first name: 'default'
(the residual actors), 'oracle_path_clone' (the history-layout clones), 'clone', 'paper'.  (Every
shipped name at once, 13 loop runs, missed the deadline on a loaded host.)"""

RUNS = {
    "env": ["env", "--steps", "64", "--repeats", "1"],
    "train": ["train", "--updates", "2", "--repeats", "1", "--transitions", "512", "--threads", "1",
              "--no-compile", "--no-contention", "--twin-recipe", "fast", "--twin-steps", "1600"],
    **{f"loop-{p}": ["loop", "--window", "0.2", "--repeats", "1", "--policy", p] for p in POLICIES},
}
DEADLINE_S = 300

ENV_KEYS = {"benchmark", "physics_dt_s", "control_dt_s", "env_steps_per_s", "vector_env_steps_per_s",
            "vector_env_layout", "vector_layouts_steps_per_s", "raw_jsbsim_steps_per_s", "env_vs_raw_ratio",
            "twin_steps_per_s", "twin_n", "twin_steps_per_s_by_n", "twin_vs_raw_ratio", "twin_env_steps_per_s_by_n",
            "repeats", "steps_per_repeat"}
ENV_LAYOUTS = {"inprocess_8", "subproc_2x32", "gymnasium_async_2"}
TRAIN_KEYS = {"benchmark", "critic_hidden", "actor_hidden", "batch_size", "torch_threads", "compile",
              "transitions", "updates_per_s", "sb3_updates_per_s", "ratio", "other_sizes",
              "logged_wallclock_to_bar_s", "logged_env_steps_to_bar", "logged_bar_source", "twin_recipes",
              "layer_norm_critics"}
TWIN_RECIPE_KEYS = {"recipe", "total_env_steps", "env_steps", "wallclock_s", "bar_env_steps", "bar_wallclock_s",
                    "jsbsim_survived", "jsbsim_mean_distance_m", "jsbsim_median_final_distance_m"}
TRAIN_SIZE_KEYS = {"critic_hidden", "batch_size", "updates_per_s", "sb3_updates_per_s", "ratio"}
LOOP_FIGURES = {"lockstep_steps_per_s", "lockstep_steps_per_s_sac", "lockstep_steps_per_s_sac_unpinned",
                "lockstep_realtime_factor_sac", "latency_p50_ms", "latency_p99_ms", "floor_pingpong_p50_ms",
                "floor_pingpong_p99_ms", "processing_p99_ms", "processing_p99_ms_firmware",
                "processing_p99_ms_companion", "latency_p50_ms_no_plan", "latency_p99_ms_no_plan",
                "processing_p99_ms_companion_no_plan", "latency_p50_ms_no_warm_up", "latency_p99_ms_no_warm_up",
                "processing_p99_ms_no_warm_up", "lockstep_latency_p50_ms", "lockstep_latency_p99_ms",
                "realtime_steps_per_s", "inference_us_p50", "window_s"}
LOOP_KEYS = LOOP_FIGURES | {"benchmark", "policy", "layout", "bars", "still_flying", "repeats", "companion_step_cpu_us"}
STEP_WAYS = {"hot", "after_sleep", "rehearsed"}
LOOP_BARS = {"processing_p99_ms<=0.5", "latency_p50_ms<=floor_p50+0.3", "latency_p99_ms<=floor_p99+0.5"}
HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Every run started at once; ``result(name)`` waits for one and returns its JSON line."""
    tmp = tmp_path_factory.mktemp("bench")
    group = ProcessGroup(new_session=False)  # stop() reaches the benchmarks' own children too
    files = {}
    for name, args in RUNS.items():
        out, err = (tmp / f"{name}.out").open("w"), (tmp / f"{name}.err").open("w")
        files[name] = (out, err)
        group.procs[name] = subprocess.Popen(UAV + ["bench", *args], cwd=ROOT, stdout=out, stderr=err)
    deadline = time.monotonic() + DEADLINE_S

    def result(name: str) -> dict:
        proc = group.procs[name]
        try:
            rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pytest.fail(f"uav bench {' '.join(RUNS[name])}: still running after {DEADLINE_S} s")
        stdout, stderr = ((tmp / f"{name}.{s}").read_text() for s in ("out", "err"))
        assert rc == 0, f"uav bench {' '.join(RUNS[name])} exited {rc}:\n{stderr[-3000:]}"
        lines = stdout.splitlines()
        assert len(lines) == 1, f"stdout must be one JSON line, got {len(lines)}:\n{stdout[-2000:]}"
        return json.loads(lines[0])

    yield result
    group.stop()
    for out, err in files.values():
        out.close()
        err.close()


def _positive(result: dict, keys) -> None:
    for k in keys:
        v = result[k]
        assert isinstance(v, (int, float)) and not isinstance(v, bool), (k, v)
        assert math.isfinite(v) and v > 0, (k, v)


def test_every_bench_command_has_a_smoke_run():
    from uav_cli.bench import app

    commands = {c.name or c.callback.__name__ for c in app.registered_commands}
    assert commands == {args[0] for args in RUNS.values()} | {"soak"}  # soak: tests/test_soak.py (a flight)


def test_bench_env(runs):
    r = runs("env")
    assert set(r) == ENV_KEYS and r["benchmark"] == "env"
    assert set(r["vector_layouts_steps_per_s"]) == ENV_LAYOUTS and r["vector_env_layout"] in ENV_LAYOUTS
    _positive(r, ENV_KEYS - {"benchmark", "vector_env_layout", "vector_layouts_steps_per_s",
                             "twin_steps_per_s_by_n", "twin_env_steps_per_s_by_n"})
    _positive(r["vector_layouts_steps_per_s"], ENV_LAYOUTS)
    assert str(r["twin_n"]) in r["twin_steps_per_s_by_n"]
    _positive(r["twin_steps_per_s_by_n"], r["twin_steps_per_s_by_n"])
    _positive(r["twin_env_steps_per_s_by_n"], {"16", "256"})
    assert (r["repeats"], r["steps_per_repeat"]) == (1, 64)


def test_bench_train(runs):
    r = runs("train")
    assert set(r) == TRAIN_KEYS and r["benchmark"] == "train"
    figures = ["updates_per_s", "batch_size", "torch_threads", "transitions", "logged_wallclock_to_bar_s",
               "logged_env_steps_to_bar"]
    _positive(r, figures + (["sb3_updates_per_s", "ratio"] if HAS_SB3 else []))
    assert r["compile"] is False and r["torch_threads"] == 1 and r["transitions"] >= 512
    assert all(isinstance(n, int) and n > 0 for n in r["critic_hidden"] + r["actor_hidden"])
    assert isinstance(r["logged_bar_source"], str) and (ROOT / r["logged_bar_source"]).exists()
    assert len(r["other_sizes"]) == 3
    assert set(r["layer_norm_critics"]) == {"updates_per_s", "autograd_updates_per_s"}
    _positive(r["layer_norm_critics"], ["updates_per_s", "autograd_updates_per_s"])
    (twin,) = r["twin_recipes"]  # the fast recipe, shortened: trained on the twin, judged on JSBSim
    assert set(twin) == TWIN_RECIPE_KEYS and (twin["recipe"], twin["total_env_steps"]) == ("fast", 1600)
    assert twin["env_steps"] >= 1600 and twin["wallclock_s"] > 0 and 0 <= twin["jsbsim_survived"] <= 216
    for row in r["other_sizes"]:
        assert set(row) == TRAIN_SIZE_KEYS
        _positive(row, ["batch_size", "updates_per_s"] + (["sb3_updates_per_s", "ratio"] if HAS_SB3 else []))


@pytest.mark.parametrize("policy", POLICIES)
def test_bench_loop_flies_each_shipped_policy(runs, policy):
    r = runs(f"loop-{policy}")
    assert set(r) == LOOP_KEYS and r["benchmark"] == "loop" and r["policy"] == policy
    _positive(r, LOOP_FIGURES | {"repeats"})
    assert set(r["bars"]) == LOOP_BARS and all(isinstance(v, bool) for v in r["bars"].values())
    steps = r["companion_step_cpu_us"]
    assert set(steps) == STEP_WAYS, steps
    for p50, p99 in steps.values():
        assert 0 < p50 <= p99 and math.isfinite(p99), steps
    assert r["still_flying"] is True
