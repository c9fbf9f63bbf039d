"""The actor outside Python: an ONNX graph for any runtime, a C99 file for a flight controller.

Both carry what a reader needs to feed the network and use its answer, so neither needs this
repository: the observation layout (each part's indices and meaning, its version), the
action -> PWM map, the motor order, and where the weights came from.  :func:`load_onnx_actor`
reads an exported ``.onnx`` back as an actor with :class:`~policy.actor.NumpyActor`'s
interface (``load_actor("FILE.onnx")``), so ``uav companion --policy FILE.onnx`` flies it.
"""

from __future__ import annotations

import hashlib
import json
import math
import textwrap
from pathlib import Path

import numpy as np

from flightsim.constants import ACTION_SIZE, MOTOR_NAMES, PWM_MAX, PWM_MIN, PWM_PER_ACTION
from policy.actor import NumpyActor, trained_by
from policy.observation import OBSERVATION_LAYOUT, OBSERVATION_MEANINGS, OBSERVATION_VERSIONS, observation_size

FORMATS = {"onnx": ".onnx", "c": ".c"}
"""Export format -> the suffix its file must have (``load_actor`` recognises an ONNX actor by it)."""
ONNX_OPSET = 17
"""ONNX opset of the graph: Gemm, Relu and Tanh only, so any runtime since 2022 (ONNX 1.12) reads it."""
ONNX_IR_VERSION = 8
"""The IR version that goes with opset 17 (the onnx package would write its newest by default)."""
EXPORT_VERSION = 1
"""Version of what an exported file carries (its metadata keys, tensor names); a reader checks it."""
MARKER_KEY = "uav_actor_export_version"
"""The metadata key that says an ONNX file is an actor exported here."""

ACTION_MAP = (f"pwm = (action + 1) * {PWM_PER_ACTION:g}{f' + {PWM_MIN:g}' if PWM_MIN else ''}, action clipped "
              f"to [-1, 1] (PWM {PWM_MIN:g}..{PWM_MAX:g} %; flightsim.constants.action_to_pwm)")
MOTOR_ORDER = ", ".join(f"{i} {name}" for i, name in enumerate(MOTOR_NAMES))


def observation_parts(layout: str) -> dict[str, tuple[int, int]]:
    """The parts of ``layout``, name -> (start, stop), in index order."""
    size = observation_size(layout)
    parts = {name: (s.start, s.stop) for name, s in OBSERVATION_LAYOUT.items() if s.stop <= size}
    return dict(sorted(parts.items(), key=lambda kv: kv[1]))


def weights_digest(actor: NumpyActor) -> str:
    """SHA-256 of the float32 layer arrays w0, b0, w1, ... (what identifies a network across formats)."""
    h = hashlib.sha256()
    for w, b in actor.layers:
        h.update(np.ascontiguousarray(w, dtype="<f4").tobytes())
        h.update(np.ascontiguousarray(b, dtype="<f4").tobytes())
    return h.hexdigest()


def source_of(spec: str) -> str:
    """How an export names its policy: a shipped name with its weights file, or the path given."""
    from policy.actor import SHIPPED

    if spec not in SHIPPED:
        return str(spec)
    root = Path(__file__).resolve().parents[1]
    return f"shipped policy {spec!r} ({SHIPPED[spec].resolve().relative_to(root).as_posix()})"


def provenance(actor: NumpyActor, source: str) -> dict:
    """The actor's own metadata (recipe, seed, steps, evaluation, ...) with what it was exported from."""
    meta = dict(actor.metadata)
    meta.update(observation_layout=actor.observation,
                observation_version=int(meta.get("observation_version", OBSERVATION_VERSIONS[actor.observation])),
                exported_from=source, weights_sha256=weights_digest(actor),
                hidden_sizes=[w.shape[1] for w, _ in actor.layers[:-1]], trained_by=actor.trained_by)
    return meta


def describe(actor: NumpyActor, source: str) -> dict[str, str]:
    """The facts an exported file carries, as strings (ONNX metadata_props; the C header's text)."""
    meta = provenance(actor, source)
    parts = observation_parts(actor.observation)
    return {
        MARKER_KEY: str(EXPORT_VERSION),
        "observation_layout": actor.observation,
        "observation_version": str(meta["observation_version"]),
        "observation_size": str(actor.obs_size),
        "observation_parts": json.dumps({name: list(span) for name, span in parts.items()}),
        "observation_meanings": json.dumps({name: OBSERVATION_MEANINGS[name]
                                            for name in parts}),
        "action_map": ACTION_MAP,
        "motor_order": MOTOR_ORDER,
        "provenance": json.dumps(meta, sort_keys=True),
    }


# --- ONNX ---------------------------------------------------------------------------------------

def to_onnx(actor: NumpyActor, source: str):
    """The actor as an ``onnx.ModelProto``: observation [N, size] -> (Gemm, Relu)* -> Gemm, Tanh -> action [N, 4]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []
    x = "observation"
    for i, (w, b) in enumerate(actor.layers):
        inits += [numpy_helper.from_array(w, f"layer{i}.weight"), numpy_helper.from_array(b, f"layer{i}.bias")]
        last = i == len(actor.layers) - 1
        y = f"layer{i}.linear"
        nodes.append(helper.make_node("Gemm", [x, f"layer{i}.weight", f"layer{i}.bias"], [y], name=f"layer{i}"))
        x = "action" if last else f"layer{i}.relu"
        nodes.append(helper.make_node("Tanh" if last else "Relu", [y], [x], name=f"layer{i}.activation"))
    graph = helper.make_graph(
        nodes, "uav_actor",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["N", actor.obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", ACTION_SIZE])],
        inits)
    model = helper.make_model(graph, producer_name="uav-sac", opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
                              doc_string=f"SAC actor (deterministic: tanh of the mean), observation "
                                         f"{actor.observation!r}; action map: {ACTION_MAP}; motors: {MOTOR_ORDER}")
    model.ir_version = ONNX_IR_VERSION
    helper.set_model_props(model, describe(actor, source))
    onnx.checker.check_model(model, full_check=True)
    return model


def write_onnx(actor: NumpyActor, path: Path, source: str) -> None:
    _write_atomic(Path(path), to_onnx(actor, source).SerializeToString())


class OnnxActor:
    """An exported actor run by onnxruntime, with NumpyActor's interface (act, act_batch,
    observation, obs_size, metadata)."""

    def __init__(self, path: Path):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ModuleNotFoundError(f"running the ONNX policy {path} needs onnxruntime: "
                                      "pip install 'uav-sac[export]'", name="onnxruntime") from None
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # one observation per step: threads only add wake-ups to the loop
        options.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for a bad file
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ValueError(f"policy file {path} is corrupt or not an ONNX model: {first}") from None
        props = self._session.get_modelmeta().custom_metadata_map
        if props.get(MARKER_KEY) != str(EXPORT_VERSION):
            raise ValueError(f"policy file {path} is an ONNX model but not an actor exported by `uav export` "
                             f"(its metadata has no {MARKER_KEY}={EXPORT_VERSION})")
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if [i.name for i in inputs] != ["observation"] or [o.name for o in outputs] != ["action"]:
            raise ValueError(f"policy file {path}: expected input 'observation' and output 'action'")
        self.metadata = json.loads(props["provenance"])
        self.trained_by = trained_by(self.metadata)
        """What trained the actor it was exported from (policy.actor.trained_by)."""
        self.observation = props["observation_layout"]
        """The observation layout this actor was trained on (policy.observation)."""
        self.obs_size = observation_size(self.observation)
        version = int(props["observation_version"])
        if inputs[0].shape[1] != self.obs_size or int(props["observation_size"]) != self.obs_size:
            raise ValueError(f"policy expects {inputs[0].shape[1]} observation values, its recorded layout "
                             f"{self.observation!r} has {self.obs_size} (policy.observation): wrong or stale policy")
        if version != OBSERVATION_VERSIONS[self.observation]:
            raise ValueError(f"policy was trained on observation {self.observation!r} version {version}; this build "
                             f"defines version {OBSERVATION_VERSIONS[self.observation]} (policy.observation): retrain")
        self._run = self._session.run

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_size:
            raise ValueError(f"observation batch must be (N, {self.obs_size}), got {x.shape}")
        return self._run(None, {"observation": x})[0]

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if x.shape != (self.obs_size,):
            raise ValueError(f"observation must have {self.obs_size} values, got shape {x.shape}")
        return self._run(None, {"observation": x[None, :]})[0][0]


def load_onnx_actor(path: Path) -> OnnxActor:
    return OnnxActor(Path(path))


# --- C99 ----------------------------------------------------------------------------------------

def to_c(actor: NumpyActor, source: str) -> tuple[str, str]:
    """(the .c file, its .h): one self-contained C99 file, weights as ``static const float``,
    float activations, dot products summed in double (``-DUAV_ACTOR_ACCUM=float`` for a target
    without a double FPU), no allocation, only libm's tanhf."""
    for i, (w, b) in enumerate(actor.layers):
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ValueError(f"layer {i} has non-finite weights: nothing to export")
    facts = describe(actor, source)
    widest = max(w.shape[1] for w, _ in actor.layers)
    comment = _c_comment(actor, facts)
    defines = (f"#define UAV_ACTOR_OBS_SIZE {actor.obs_size}\n#define UAV_ACTOR_ACTION_SIZE {ACTION_SIZE}\n"
               f"#define UAV_ACTOR_OBSERVATION_VERSION {facts['observation_version']}\n")
    prototypes = ("void uav_actor(const float obs[UAV_ACTOR_OBS_SIZE], float action[UAV_ACTOR_ACTION_SIZE]);\n"
                  "void uav_actor_batch(const float *obs, float *action, size_t n);\n")
    out = [comment, "#include <math.h>\n#include <stddef.h>\n\n", defines, "\n"]
    for i, (w, b) in enumerate(actor.layers):
        rows = w.T  # one row of inputs per output: each output a contiguous dot product
        out.append(f"static const float W{i}[{rows.shape[0]}][{rows.shape[1]}] = {{\n")
        out += ["    {" + ", ".join(_c_float(v) for v in row) + "},\n" for row in rows]
        out.append("};\n")
        out.append(f"static const float B{i}[{b.shape[0]}] = {{" + ", ".join(_c_float(v) for v in b) + "};\n\n")
    out.append(
        "/* The dot products' accumulator.  double (the default) keeps each layer within float32's rounding\n"
        " * of the exact network; a target without a double FPU may build with -DUAV_ACTOR_ACCUM=float\n"
        " * (then about 1e-5 from it: float32 sums of 64..256 terms of size ~10). */\n"
        "#ifndef UAV_ACTOR_ACCUM\n#define UAV_ACTOR_ACCUM double\n#endif\n\n"
        "/* y = W x + b over n_out rows of n_in weights; ReLU when relu != 0. */\n"
        "static void uav_actor_dense(const float *w, const float *b, const float *x, float *y,\n"
        "                            int n_in, int n_out, int relu)\n"
        "{\n"
        "    int i, j;\n"
        "    for (i = 0; i < n_out; ++i) {\n"
        "        UAV_ACTOR_ACCUM s = 0;\n"
        "        const float *row = w + (size_t)i * (size_t)n_in;\n"
        "        for (j = 0; j < n_in; ++j) s += (UAV_ACTOR_ACCUM)row[j] * (UAV_ACTOR_ACCUM)x[j];\n"
        "        s += (UAV_ACTOR_ACCUM)b[i];\n"
        "        y[i] = (relu && s < 0) ? 0.0f : (float)s;\n"
        "    }\n"
        "}\n\n")
    out.append("/* One observation (UAV_ACTOR_OBS_SIZE floats, layout above) -> four actions in [-1, 1]. */\n"
               "void uav_actor(const float obs[UAV_ACTOR_OBS_SIZE], float action[UAV_ACTOR_ACTION_SIZE])\n{\n"
               + "".join(f"    float {buf}[{widest}];\n" for buf in ("a", "h")[:min(2, len(actor.layers) - 1)])
               + "    int k;\n")
    x = "obs"
    for i, (w, _) in enumerate(actor.layers):
        last = i == len(actor.layers) - 1
        y = "action" if last else ("a" if i % 2 == 0 else "h")
        relu = 0 if last else 1
        out.append(f"    uav_actor_dense(&W{i}[0][0], B{i}, {x}, {y}, {w.shape[0]}, {w.shape[1]}, {relu});\n")
        x = y
    out.append("    for (k = 0; k < UAV_ACTOR_ACTION_SIZE; ++k) action[k] = tanhf(action[k]);\n")
    out.append("}\n\n")
    out.append("/* n observations, row after row, -> n rows of four actions. */\n"
               "void uav_actor_batch(const float *obs, float *action, size_t n)\n{\n"
               "    size_t i;\n"
               "    for (i = 0; i < n; ++i)\n"
               "        uav_actor(obs + i * UAV_ACTOR_OBS_SIZE, action + i * UAV_ACTOR_ACTION_SIZE);\n"
               "}\n")
    guard = "UAV_ACTOR_H"
    header = (f"{comment}#ifndef {guard}\n#define {guard}\n\n#include <stddef.h>\n\n{defines}\n{prototypes}\n"
              f"#endif /* {guard} */\n")
    return "".join(out), header


def write_c(actor: NumpyActor, path: Path, source: str) -> tuple[Path, Path]:
    """Write ``path`` (the .c) and the .h beside it; returns both paths."""
    path = Path(path)
    code, header = to_c(actor, source)
    h_path = path.with_suffix(".h")
    _write_atomic(path, code.encode())
    _write_atomic(h_path, header.encode())
    return path, h_path


def _c_comment(actor: NumpyActor, facts: dict[str, str]) -> str:
    meta = json.loads(facts["provenance"])
    config = meta.get("config") or {}
    lines = ["uav_actor: the SAC actor (deterministic action = tanh of the mean), generated by `uav export`",
             f"from {meta['exported_from']};",
             f"weights sha256 {meta['weights_sha256']}.",
             "C99, no allocation, no dependency beyond libm (tanhf); float weights and activations.",
             "",
             f"Network: {actor.obs_size} -> " + " -> ".join(f"{w.shape[1]} ReLU" for w, _ in actor.layers[:-1])
             + f" -> {ACTION_SIZE} tanh.",
             "",
             f"Observation: layout {actor.observation!r}, version {facts['observation_version']}, "
             f"{actor.obs_size} floats (policy/observation.py):"]
    meanings = json.loads(facts["observation_meanings"])
    for name, (start, stop) in json.loads(facts["observation_parts"]).items():
        lines += textwrap.wrap(f"obs[{start}..{stop - 1}] {name}: {meanings[name]}", 96,
                               initial_indent="  ", subsequent_indent="      ")
    lines += [""] + textwrap.wrap(f"Action: {ACTION_SIZE} values in [-1, 1], one per motor; {facts['action_map']}.",
                                  96, subsequent_indent="  ")
    lines += [f"Motor order (X layout, counter-clockwise from above): {facts['motor_order']}.", "", "Provenance:"]
    for key in ("recipe", "seed", "total_env_steps", "actor_hidden", "reward", "demonstrations"):
        if key in config:
            lines.append(f"  config.{key}: {json.dumps(config[key])}")
    for key in ("env_steps", "wallclock_s"):
        if key in meta:
            lines.append(f"  {key}: {json.dumps(meta[key])}")
    for key, value in (meta.get("eval") or {}).items():
        lines.append(f"  eval.{key}: {json.dumps(value)}")
    text = "\n".join((" * " + line).rstrip() for line in lines).replace("*/", "* /")
    return f"/*\n{text}\n */\n"


def _c_float(v: float) -> str:
    """A float32 as a C literal that reads back to the same bits (9 significant digits)."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"non-finite weight {v}")
    return f"{v:.8e}f"


def _write_atomic(path: Path, data: bytes) -> None:
    """All of the file or none of it: a reader never sees half an actor."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
