"""``uav export``: the ONNX graph (run by onnxruntime) and the C99 file (built by the system C
compiler) answer as the numpy actor does, across the envelope, for every shipped policy; each
carries the observation layout, the action map, the motor order and the provenance; an exported
``.onnx`` loads back as an actor; bad arguments are one-line errors."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from flightsim.constants import MOTOR_NAMES
from flightsim.frames import rotation_rows_from_euler
from policy.actor import SHIPPED, load_actor
from policy.export import observation_parts, weights_digest, write_c, write_onnx
from policy.observation import (
    INTEGRAL_LIMIT_M_S,
    OBSERVATION_LAYOUT,
    OBSERVATION_MEANINGS,
    OBSERVATION_VERSIONS,
    observation_size,
)
from tests.sitl import ROOT, UAV, env_rollout, offboard_flight

POLICIES = ("default", "clone", "paper", "wide")
PARITY_TOL = 1e-5
"""Max abs action difference allowed between an export and the numpy actor."""
N_OBS = 10_000
CC = shutil.which("cc") or shutil.which("gcc")

try:
    import onnxruntime  # noqa: F401

    HAVE_ORT = True
except ImportError:
    HAVE_ORT = False
needs_ort = pytest.mark.skipif(not HAVE_ORT, reason="onnxruntime not installed (pip install -e '.[export]')")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc or gcc) on PATH to build the exported C")

DRIVER = r"""
#include <stdio.h>
#include "actor.h"
/* observations (float32 rows) from argv[1] -> actions (float32 rows) to argv[2]; argv[3] = "batch" uses the batch
   helper on the whole file */
int main(int argc, char **argv)
{
    static float obs[%(n)d][UAV_ACTOR_OBS_SIZE], act[%(n)d][UAV_ACTOR_ACTION_SIZE];
    size_t n, i;
    FILE *in, *out;
    if (argc < 3) return 2;
    in = fopen(argv[1], "rb");
    out = fopen(argv[2], "wb");
    if (!in || !out) return 3;
    n = fread(obs, sizeof obs[0], %(n)d, in);
    if (argc > 3) uav_actor_batch(&obs[0][0], &act[0][0], n);
    else for (i = 0; i < n; ++i) uav_actor(obs[i], act[i]);
    if (fwrite(act, sizeof act[0], n, out) != n) return 4;
    fclose(in);
    fclose(out);
    return 0;
}
"""


def envelope_observations(layout: str, n: int, seed: int) -> np.ndarray:
    """``n`` observations a flight can produce, across the envelope: relative positions +-5 m,
    any attitude (upside down included) as a valid rotation matrix, rates +-10 rad/s, velocities
    +-5 m/s, previous actions in [-1, 1]; for 'general' target velocities +-2 m/s, any heading
    error, integrals within their clip."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, observation_size(layout)), dtype=np.float32)
    part = OBSERVATION_LAYOUT
    obs[:, part["relative_position_ned"]] = rng.uniform(-5.0, 5.0, (n, 3))
    euler = rng.uniform((-math.pi, -math.pi / 2, -math.pi), (math.pi, math.pi / 2, math.pi), (n, 3))
    obs[:, part["rotation_matrix"]] = [rotation_rows_from_euler(*e) for e in euler]
    obs[:, part["body_rates"]] = rng.uniform(-10.0, 10.0, (n, 3))
    obs[:, part["velocity_ned"]] = rng.uniform(-5.0, 5.0, (n, 3))
    obs[:, part["previous_action"]] = rng.uniform(-1.0, 1.0, (n, 4))
    if layout == "general":
        obs[:, part["target_velocity_ned"]] = rng.uniform(-2.0, 2.0, (n, 3))
        heading = rng.uniform(-math.pi, math.pi, n)
        obs[:, part["heading_error_sin_cos"]] = np.stack([np.sin(heading), np.cos(heading)], axis=1)
        obs[:, part["position_error_integral"]] = rng.uniform(-INTEGRAL_LIMIT_M_S, INTEGRAL_LIMIT_M_S, (n, 3))
    return obs


def exact_actions(actor, obs: np.ndarray) -> np.ndarray:
    """The network in float64: what every float32 implementation rounds (numpy's own float32
    sums are up to ~9e-6 from it on 'wide', whose pre-activations reach ~30)."""
    x = obs.astype(np.float64)
    for w, b in actor.layers[:-1]:
        x = np.maximum(x @ w.astype(np.float64) + b, 0.0)
    w, b = actor.layers[-1]
    return np.tanh(x @ w.astype(np.float64) + b)


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Each shipped policy exported once, both formats: name -> (actor, .onnx path, .c path)."""
    out = {}
    for name in POLICIES:
        folder = tmp_path_factory.mktemp(name)
        actor = load_actor(name)
        write_c(actor, folder / "actor.c", source=name)
        if HAVE_ORT:
            write_onnx(actor, folder / "actor.onnx", source=name)
        out[name] = (actor, folder / "actor.onnx", folder / "actor.c")
    return out


def _report(fmt: str, name: str, err: float, err_exact: float) -> None:
    print(f"export parity {fmt} {name}: max |action - numpy| = {err:.2e}, - float64 network = {err_exact:.2e}",
          file=sys.stderr)


@needs_ort
@pytest.mark.parametrize("name", POLICIES)
def test_onnx_acts_as_the_numpy_actor_across_the_envelope(exports, name):
    import onnxruntime as ort

    actor, onnx_path, _ = exports[name]
    obs = envelope_observations(actor.observation, N_OBS, seed=26)
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    (got,) = session.run(["action"], {"observation": obs})
    assert got.shape == (N_OBS, 4) and got.dtype == np.float32
    err = float(np.abs(got - actor.act_batch(obs)).max())
    _report("onnx", name, err, float(np.abs(got - exact_actions(actor, obs)).max()))
    assert err <= PARITY_TOL


@needs_cc
@pytest.mark.parametrize("name", POLICIES)
def test_c_acts_as_the_numpy_actor_across_the_envelope(exports, name, tmp_path):
    actor, _, c_path = exports[name]
    driver = tmp_path / "driver.c"
    driver.write_text(DRIVER % {"n": N_OBS})
    exe = tmp_path / "driver"
    r = subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror", f"-I{c_path.parent}",
                        str(driver), str(c_path), "-o", str(exe), "-lm"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    obs = envelope_observations(actor.observation, N_OBS, seed=27)
    obs.tofile(tmp_path / "obs.bin")
    want, exact = actor.act_batch(obs), exact_actions(actor, obs)
    for mode in ([], ["batch"]):
        subprocess.run([str(exe), str(tmp_path / "obs.bin"), str(tmp_path / "act.bin"), *mode], check=True,
                       timeout=60)
        got = np.fromfile(tmp_path / "act.bin", dtype=np.float32).reshape(-1, 4)
        assert got.shape == (N_OBS, 4)
        err, err_exact = float(np.abs(got - want).max()), float(np.abs(got - exact).max())
        _report("c" + ("-batch" if mode else ""), name, err, err_exact)
        assert err <= PARITY_TOL
        assert err_exact <= PARITY_TOL / 2  # double sums: only the float32 activations' rounding (~2e-6) is left


@needs_ort
def test_onnx_carries_layout_action_map_motor_order_and_provenance(exports):
    import onnx

    default, default_onnx, _ = exports["default"]
    props = {p.key: p.value for p in onnx.load(str(default_onnx)).metadata_props}
    assert props["observation_layout"] == "history" and int(props["observation_size"]) == default.obs_size == 46
    from policy.export import load_onnx_actor

    assert load_onnx_actor(default_onnx).trained_by == default.trained_by and "residual SAC" in default.trained_by
    actor, onnx_path, _ = exports["clone"]
    model = onnx.load(str(onnx_path))
    props = {p.key: p.value for p in model.metadata_props}
    assert props["observation_layout"] == "general"
    assert int(props["observation_version"]) == OBSERVATION_VERSIONS["general"]
    assert int(props["observation_size"]) == actor.obs_size == 30
    assert json.loads(props["observation_parts"]) == {k: [s.start, s.stop] for k, s in OBSERVATION_LAYOUT.items()
                                                      if s.stop <= 30}  # its layout's parts, not 'history''s
    assert "action_history" in OBSERVATION_LAYOUT
    assert load_onnx_actor(onnx_path).trained_by == actor.trained_by and "no SAC step" in actor.trained_by
    assert props["motor_order"] == ", ".join(f"{i} {m}" for i, m in enumerate(MOTOR_NAMES))
    assert "(action + 1) * 50" in props["action_map"]
    prov = json.loads(props["provenance"])
    assert prov["config"] == actor.metadata["config"] and prov["eval"] == actor.metadata["eval"]
    assert prov["weights_sha256"] == weights_digest(actor)
    assert [i.name for i in model.graph.input] == ["observation"]
    assert [o.name for o in model.graph.output] == ["action"]
    assert [d.dim_value for d in model.graph.output[0].type.tensor_type.shape.dim][1:] == [4]
    assert model.opset_import[0].version == 17


@needs_cc
def test_c_header_documents_every_part_the_action_map_and_the_motors(exports):
    for name in POLICIES:
        actor, _, c_path = exports[name]
        text = c_path.read_text()
        head = text[:text.index("*/")]
        for part, (start, stop) in observation_parts(actor.observation).items():
            assert f"obs[{start}..{stop - 1}] {part}:" in head
        assert f"version {OBSERVATION_VERSIONS[actor.observation]}" in head
        assert "pwm = (action + 1) * 50" in head and "0 front_right, 1 front_left, 2 rear_left, 3 rear_right" in head
        assert weights_digest(actor) in head
        assert "malloc" not in text and text.count("#include") == 2  # math.h, stddef.h
        assert f"#define UAV_ACTOR_OBS_SIZE {actor.obs_size}" in c_path.with_suffix(".h").read_text()


def test_every_observation_part_has_a_meaning_for_the_exports():
    assert set(OBSERVATION_MEANINGS) == set(OBSERVATION_LAYOUT)


@needs_ort
@pytest.mark.parametrize("name", POLICIES)
def test_an_exported_onnx_loads_back_as_an_actor(exports, name):
    actor, onnx_path, _ = exports[name]
    back = load_actor(onnx_path)
    assert (back.observation, back.obs_size) == (actor.observation, actor.obs_size)
    assert back.metadata["weights_sha256"] == weights_digest(actor)
    obs = envelope_observations(actor.observation, 64, seed=3)
    assert np.abs(back.act_batch(obs) - actor.act_batch(obs)).max() <= PARITY_TOL
    one = back.act(obs[0])
    assert one.shape == (4,) and np.abs(one - actor.act(obs[0])).max() <= PARITY_TOL
    with pytest.raises(ValueError, match=f"must have {actor.obs_size} values"):
        back.act(obs[0, :-1])
    with pytest.raises(ValueError, match="batch must be"):
        back.act_batch(obs[0])


@needs_ort
def test_an_onnx_file_that_is_not_an_exported_actor_is_a_clear_error(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="corrupt or not an ONNX model"):
        load_actor(junk)
    graph = helper.make_graph([helper.make_node("Identity", ["observation"], ["action"])], "g",
                              [helper.make_tensor_value_info("observation", TensorProto.FLOAT, [1, 22])],
                              [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 22])])
    other = tmp_path / "other.onnx"
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(other))
    with pytest.raises(ValueError, match="not an actor exported by `uav export`"):
        load_actor(other)


def test_without_onnxruntime_an_onnx_policy_says_what_to_install(monkeypatch, tmp_path):
    path = tmp_path / "any.onnx"
    path.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    with pytest.raises(ModuleNotFoundError, match=r"needs onnxruntime: pip install 'uav-sac\[export\]'"):
        load_actor(path)


def _uav(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(UAV + ["export", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


@needs_ort
def test_the_command_writes_an_onnx_file_the_companion_can_load(tmp_path):
    out = tmp_path / "paper.onnx"
    r = _uav("--policy", "paper", str(out))
    assert r.returncode == 0, r.stderr
    assert load_actor(out).metadata["exported_from"] == f"shipped policy 'paper' ({SHIPPED['paper'].relative_to(ROOT)})"


@pytest.mark.parametrize("args, message", [
    (["--policy", "nonesuch", "{tmp}/a.onnx"], "policy not found: nonesuch"),
    (["--format", "tflite", "{tmp}/a.onnx"], "unknown format 'tflite'; valid: onnx, c"),
    (["--format", "c", "{tmp}/a.onnx"], "--format c writes a .c file"),
    (["{tmp}/a.bin"], "cannot tell the format"),
    (["--format", "c", "{tmp}/file/a.c"], "cannot write"),  # its folder is a file
])
def test_bad_arguments_are_one_line_errors(tmp_path, args, message):
    (tmp_path / "file").write_text("")
    r = _uav(*[a.format(tmp=tmp_path) for a in args])
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not list(tmp_path.glob("a.*"))


@needs_ort
def test_an_onnx_companion_flies_the_mavlink_flight_of_the_numpy_actor_within_1mm(stack, exports):
    """``uav companion --policy FILE.onnx`` in the lockstep SITL loop: 250 steps from a tilted
    start to the target, beside the in-process rollout of the numpy actor (tests/test_sitl.py's
    parity flight, the policy swapped for its export)."""
    start, target = (0.6, -0.4, -1.2, 0.15, -0.1, 0.3), (0.0, 0.0, -1.7)
    actor, onnx_path, _ = exports["default"]
    ref = env_rollout(actor, start, target)
    got, _ = offboard_flight(stack, str(onnx_path), start, target)
    assert stack.alive("companion") and "policy " + str(onnx_path) in stack.log("companion"), stack.log("companion")
    err = np.linalg.norm(got - ref, axis=1)
    print(f"onnx companion vs numpy rollout: max deviation {err.max() * 1000:.4f} mm", file=sys.stderr)
    assert err.max() < 1e-3, f"max deviation {err.max() * 1000:.3f} mm at step {int(err.argmax()) + 1}"
    assert np.linalg.norm(ref[-1] - np.array(target)) < 0.2
