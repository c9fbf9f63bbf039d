"""The SAC actor for flight: a numpy forward pass of the trained network, no torch needed.

Weights ship as ``.npz`` (layer matrices) with a JSON sidecar (sizes, observation layout,
action map, provenance).  Training checkpoints (``.pt``) load too, through torch.
Deterministic action = tanh(mean), the evaluation protocol's choice.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightsim.constants import ACTION_SIZE
from policy.observation import OBSERVATION_VERSIONS, observation_size

PAPER_WEIGHTS = Path(__file__).parent / "weights" / "sac_ardrone.npz"
"""The paper-observation policy (the reproduction of the paper)."""
GENERAL_WEIGHTS = PAPER_WEIGHTS.parent / "general" / PAPER_WEIGHTS.name
"""The general-observation policy of the 'general' recipe (the whole envelope, yaw, moving targets)."""
SAC_WEIGHTS = PAPER_WEIGHTS.parent / "sac" / PAPER_WEIGHTS.name
"""Residual SAC on the general policy (issue #23): the first SAC phase that improves its start."""
DELAY_CLONE_WEIGHTS = PAPER_WEIGHTS.parent / "delay_clone" / PAPER_WEIGHTS.name
"""The DAgger clone of the delay demonstrator (each vehicle labelled by the predictor PID for its
own drawn action delay): the start of the 'delay' policy."""
DELAY_WEIGHTS = PAPER_WEIGHTS.parent / "delay" / PAPER_WEIGHTS.name
"""Residual SAC on the delay clone (issue #23): flies through 100 ms of action delay, which no
PID here survives; policy/weights/delay/TRAINING.md."""
ORACLE_CLONE_WEIGHTS = PAPER_WEIGHTS.parent / "oracle_clone" / PAPER_WEIGHTS.name
"""DAgger on the oracle's sampling planner (training.oracle_clone), from the delay clone, with
action delays of 0-2 steps in its rounds: the start of the 'oracle' policy."""
ORACLE_WEIGHTS = PAPER_WEIGHTS.parent / "oracle" / PAPER_WEIGHTS.name
"""Residual SAC on the oracle clone (issue #23): the first shipped controller closer to the target
than the best classical controller on the 216 nominal, and it flies through 100 ms of action
delay; not the default (its 90-degree yaw step strays 0.116 m, issue #11's bar 0.1 m);
policy/weights/oracle/TRAINING.md."""
ORACLE_YAW_CLONE_WEIGHTS = PAPER_WEIGHTS.parent / "oracle_yaw_clone" / PAPER_WEIGHTS.name
"""The oracle clone after one more DAgger round with yaw steps at hover, labelled by the best
classical controller (the planner's cost has no heading): the start of the 'oracle_yaw' policy."""
ORACLE_YAW_WEIGHTS = PAPER_WEIGHTS.parent / "oracle_yaw" / PAPER_WEIGHTS.name
"""Residual SAC on the yaw-step oracle clone (issue #23), the default until 'oracle_path': closer to
the target than the best classical controller on the 216, through 100 ms of action delay, and a
90-degree yaw step within issue #11's 0.1 m; policy/weights/oracle_yaw/TRAINING.md."""
ORACLE_PATH_CLONE_WEIGHTS = PAPER_WEIGHTS.parent / "oracle_path_clone" / PAPER_WEIGHTS.name
"""The yaw-step oracle clone after two more DAgger rounds with moving-target flights on the paper's
paths, labelled by the best classical controller (its feed-forward of the target's velocity): the
start of the 'oracle_path' policy."""
ORACLE_PATH_WEIGHTS = PAPER_WEIGHTS.parent / "oracle_path" / PAPER_WEIGHTS.name
"""Residual SAC on the moving-target oracle clone (issue #23), the default: 'oracle_yaw''s SAC config
and seed on a start that also learnt the best classical controller's moving-target flights;
policy/weights/oracle_path/TRAINING.md."""
DEFAULT_WEIGHTS = ORACLE_PATH_WEIGHTS
"""What ``--policy default`` flies."""


class NumpyActor:
    """MLP obs -> ReLU hidden layers -> mean; action = tanh(mean)."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], metadata: dict | None = None):
        if not layers:
            raise ValueError("actor has no layers")
        self.layers = [(np.ascontiguousarray(w, dtype=np.float32), np.ascontiguousarray(b, dtype=np.float32))
                       for w, b in layers]
        in_size = self.layers[0][0].shape[0]
        out_size = self.layers[-1][0].shape[1]
        self.metadata = metadata or {}
        self.observation = self.metadata.get("observation_layout", "paper")
        """The observation layout this actor was trained on (policy.observation)."""
        expected = observation_size(self.observation)
        if in_size != expected:
            raise ValueError(f"policy expects {in_size} observation values, its recorded layout "
                             f"{self.observation!r} has {expected} (policy.observation): wrong or stale policy")
        version = int(self.metadata.get("observation_version", 1))
        if version != OBSERVATION_VERSIONS[self.observation]:
            raise ValueError(f"policy was trained on observation {self.observation!r} version {version}; this build "
                             f"defines version {OBSERVATION_VERSIONS[self.observation]} (policy.observation): retrain")
        if out_size != ACTION_SIZE:
            raise ValueError(f"policy outputs {out_size} values, expected {ACTION_SIZE} motor actions")
        for (w1, _), (w2, _b2) in zip(self.layers, self.layers[1:], strict=False):
            if w1.shape[1] != w2.shape[0]:
                raise ValueError("actor layer shapes do not chain")
        self.obs_size = expected

    @property
    def trained_by(self) -> str:
        """What trained this actor, in one line (:func:`trained_by`)."""
        return trained_by(self.metadata)

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_size:
            raise ValueError(f"observation batch must be (N, {self.obs_size}), got {x.shape}")
        for w, b in self.layers[:-1]:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        w, b = self.layers[-1]
        return np.tanh(x @ w + b)

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if x.shape != (self.obs_size,):
            raise ValueError(f"observation must have {self.obs_size} values, got shape {x.shape}")
        for w, b in self.layers[:-1]:
            x = np.maximum(x @ w + b, 0.0)
        w, b = self.layers[-1]
        return np.tanh(x @ w + b)

    def save(self, path: Path, metadata: dict | None = None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {}
        for i, (w, b) in enumerate(self.layers):
            arrays[f"w{i}"] = w
            arrays[f"b{i}"] = b
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
        meta = dict(self.metadata)
        meta.update(metadata or {})
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2))


def trained_by(metadata: dict) -> str:
    """What trained an actor, in one line (the companion prints it, the demo's JSON carries it):
    the run's own record (``trained_by``, written since issue #23), else read off its config."""
    if metadata.get("trained_by"):
        return str(metadata["trained_by"])
    config = metadata.get("config")
    if isinstance(config, str):
        import ast

        try:
            config = ast.literal_eval(config)
        except (ValueError, SyntaxError):
            config = None
    if not isinstance(config, dict):
        return "unknown (no training record)"
    steps = metadata.get("env_steps", "?")
    if config.get("residual_base"):
        return f"residual SAC on {config['residual_base']!r}, {steps} env steps"
    if (config.get("imitation") or {}).get("demonstrator", "none") != "none":
        return f"imitation of the {config['imitation']['demonstrator']} demonstrator, then SAC (split not recorded)"
    return f"SAC from scratch, {steps} env steps (recipe {config.get('recipe')!r})"


SHIPPED = {"default": DEFAULT_WEIGHTS,
           "oracle_path": ORACLE_PATH_WEIGHTS, "oracle_path_clone": ORACLE_PATH_CLONE_WEIGHTS,
           "oracle_yaw": ORACLE_YAW_WEIGHTS, "oracle_yaw_clone": ORACLE_YAW_CLONE_WEIGHTS,
           "delay": DELAY_WEIGHTS, "delay_clone": DELAY_CLONE_WEIGHTS,
           "oracle": ORACLE_WEIGHTS, "oracle_clone": ORACLE_CLONE_WEIGHTS, "clone": GENERAL_WEIGHTS,
           "general": GENERAL_WEIGHTS, "paper": PAPER_WEIGHTS,
           "wide": PAPER_WEIGHTS.parent / "wide" / PAPER_WEIGHTS.name, "sac": SAC_WEIGHTS}
"""Named shipped policies: 'oracle_path' (the default) residual SAC on 'oracle_path_clone', the
DAgger of the oracle's planner with yaw steps and moving targets; 'oracle_yaw' the same on
'oracle_yaw_clone', that DAgger with yaw steps only; 'oracle' residual SAC on 'oracle_clone', the same
DAgger without them; 'delay' (the default until 2026-12-25) residual SAC on 'delay_clone', the clone
of the delay demonstrator (all eight the 'history' observation); 'clone' (also 'general', the default
before issue #23) the DAgger clone of the best classical controller, the 'general' recipe's
policy; 'sac' residual SAC on 'clone' with LayerNorm critics (the 'history' observation;
policy/weights/sac/TRAINING.md); 'paper' the paper-observation policy (the reproduction);
'wide' the paper-observation policy of the 'wide' recipe."""


def shipped_names() -> str:
    """The shipped names for a CLI's help, aliases together: 'default = oracle_path, oracle_yaw, ...'."""
    by_path: dict[Path, list[str]] = {}
    for name, path in SHIPPED.items():
        by_path.setdefault(path, []).append(name)
    return ", ".join(" = ".join(names) for names in by_path.values())


def load_actor(spec: str | Path) -> NumpyActor:
    """A shipped policy by name (``SHIPPED``), a weights ``.npz``, a training checkpoint ``.pt``, or
    an actor exported by ``uav export`` as ``.onnx`` (run by onnxruntime, the same interface)."""
    path = SHIPPED.get(str(spec), Path(spec))
    if not path.exists():
        raise FileNotFoundError(f"policy not found: {path}")
    if path.suffix == ".pt":
        return _load_checkpoint(path)
    if path.suffix == ".onnx":
        from policy.export import load_onnx_actor

        return load_onnx_actor(path)
    import zipfile

    try:
        with np.load(path) as data:
            n = len([k for k in data.files if k.startswith("w")])
            if n == 0:
                raise ValueError("no layers")
            layers = [(data[f"w{i}"], data[f"b{i}"]) for i in range(n)]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        why = str(exc).split(". If you trust")[0]  # numpy's advice to load it unsafely is not ours to pass on
        if "pickled" in why or "Object arrays" in why:
            why = "it holds pickled objects, not weight arrays (a weights file is an .npz of w0, b0, ...)"
        raise ValueError(f"policy file {path} is corrupt or not a weights file: {why}") from None
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return NumpyActor(layers, meta)


def _load_checkpoint(path: Path) -> NumpyActor:
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)  # a user's file: tensors only, no code
    except Exception as exc:  # torch raises many types for a bad file
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"checkpoint {path} is corrupt or not a training checkpoint: {first}") from exc
    try:
        state = ckpt["agent"]["actor"] if "agent" in ckpt else ckpt["actor"]
        layout = (ckpt.get("config") or {}).get("observation", "paper")
        version = (ckpt.get("config") or {}).get("observation_version", OBSERVATION_VERSIONS.get(layout, 1))
        return actor_from_state_dict(state, {"source": str(path), "observation_layout": layout,
                                             "observation_version": version})
    except (KeyError, TypeError, IndexError, ValueError, AttributeError) as exc:
        raise ValueError(f"checkpoint {path} has no SAC actor in the expected layout "
                         f"(agent.actor or actor with net.*/mean layers): {exc!r}") from None


def actor_from_state_dict(state: dict, metadata: dict | None = None) -> NumpyActor:
    """Torch actor state dict (Linear layers named ``net.{i}`` and ``mean``) -> NumpyActor."""
    layers = []
    idx = sorted({int(k.split(".")[1]) for k in state if k.startswith("net.") and k.endswith(".weight")})
    for i in idx:
        layers.append((_np(state[f"net.{i}.weight"]).T, _np(state[f"net.{i}.bias"])))
    layers.append((_np(state["mean.weight"]).T, _np(state["mean.bias"])))
    return NumpyActor(layers, metadata)


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy()
