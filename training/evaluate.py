"""The paper's evaluation protocols (SPEC §3) for any agent: a SAC policy or the PID baseline
(firmware_bridge.pid_agents).

Episodes run in lock-step over a pool of environments so a policy is evaluated in batches.
Deterministic actions (the policy's mean).  Results use the paper's metrics: survival,
distance to the target, and the evaluation return 4.0 - 1.25 d per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flightsim import constants as C
from flightsim.frames import quaternion_to_euler
from flightsim.model import VehicleState
from flightsim.paper import EPISODE_STEPS, PATHS, SPEEDS, TARGET_NED, TERMINATION_DISTANCE_M, trajectory
from training import SIMULATORS
from training import protocols as P
from training.env import ArDroneGoToTargetEnv
from training.perturbations import Perturbations
from training.report import PROTOCOLS

PAPER_EPISODE = {"max_steps": EPISODE_STEPS, "termination_distance_m": TERMINATION_DISTANCE_M}
"""The reset options of one of the paper's evaluation episodes."""


class Agent(Protocol):
    name: str

    def reset(self, index: int, env: ArDroneGoToTargetEnv) -> None: ...

    def act(self, obs: np.ndarray, envs: list[ArDroneGoToTargetEnv]) -> np.ndarray:
        """(N, 22) observations -> (N, 4) actions in [-1, 1]."""


class PolicyAgent:
    """A SAC actor (deterministic mean action), evaluated in batches."""

    name = "sac"

    def __init__(self, actor):
        self.actor = actor
        self.observation = getattr(actor, "observation", "paper")

    def reset(self, index: int, env: ArDroneGoToTargetEnv) -> None:
        pass

    def act(self, obs: np.ndarray, envs, slots=None) -> np.ndarray:
        return self.actor.act_batch(obs)


def agent_for(name: str):
    """A classical controller by name (firmware_bridge.pid_agents.CLASSICAL_CONTROLLERS) or a
    policy: a shipped name or a weights/checkpoint path (policy.actor.load_actor; its
    FileNotFoundError / ValueError)."""
    from firmware_bridge.pid_agents import CLASSICAL_CONTROLLERS, classical_agent
    from policy.actor import load_actor

    if name in CLASSICAL_CONTROLLERS:
        return classical_agent(name)
    return PolicyAgent(load_actor(name))


@dataclass
class EpisodeSpec:
    start: VehicleState
    options: dict = field(default_factory=dict)


@dataclass
class EpisodeResult:
    survived: bool
    steps: int
    distances: np.ndarray
    eval_return: float
    trace: dict | None = None

    @property
    def mean_distance_m(self) -> float:
        return float(np.mean(self.distances)) if len(self.distances) else float("nan")

    @property
    def final_distance_m(self) -> float:
        return float(self.distances[-1]) if len(self.distances) else float("nan")


def make_env(agent, **kwargs) -> ArDroneGoToTargetEnv:
    """An environment whose observation is the agent's layout (the PID reads either)."""
    return ArDroneGoToTargetEnv(observation=getattr(agent, "observation", "paper"), **kwargs)


def run_episodes(agent, specs: list[EpisodeSpec], parallel: int = 24, record: bool = False,
                 env_pool: list | None = None, make=None, simulator: str = "jsbsim",
                 seed: int = 0) -> list[EpisodeResult]:
    """Run every spec to its end (termination or truncation), ``parallel`` at a time.

    ``make``: a factory of (possibly wrapped) Gymnasium envs; default :func:`make_env`.
    ``simulator`` 'twin': all specs at once on the twin (no ``record``: a trace reads JSBSim).
    Spec i's episode is reset with seed ``seed + i`` (on either simulator), so what it draws --
    observation noise, lost commands -- is the same in every run."""
    if simulator not in SIMULATORS:
        raise ValueError(f"unknown simulator {simulator!r}; valid: {list(SIMULATORS)}")
    if simulator == "twin":
        if record:
            raise ValueError("record=True needs the JSBSim simulator (a trace reads its model)")
        return run_episodes_on_twin(agent, specs, seed)
    results: list[EpisodeResult | None] = [None] * len(specs)
    n = min(parallel, len(specs))
    layout = getattr(agent, "observation", "paper")
    if env_pool and len(env_pool) >= n and env_pool[0].unwrapped.builder.name == layout:
        envs = env_pool[:n]
    else:
        envs = [(make or (lambda: make_env(agent)))() for _ in range(n)]
    queue = list(range(len(specs)))
    slot_spec: list[int | None] = [None] * n
    obs = np.zeros((n, envs[0].observation_space.shape[0]), dtype=np.float32)
    dists: list[list[float]] = [[] for _ in range(n)]
    rets = [0.0] * n
    traces: list[dict | None] = [None] * n

    def start(slot: int) -> None:
        idx = queue.pop(0)
        slot_spec[slot] = idx
        spec = specs[idx]
        opts = dict(spec.options)
        opts["start_state"] = spec.start
        obs[slot], info = envs[slot].reset(seed=seed + idx, options=opts)
        agent.reset(slot, envs[slot])
        dists[slot] = []
        rets[slot] = 0.0
        traces[slot] = _new_trace(envs[slot]) if record else None

    for s in range(n):
        if queue:
            start(s)
    while any(x is not None for x in slot_spec):
        active = [s for s in range(n) if slot_spec[s] is not None]
        acts = agent.act(obs[active], [envs[s] for s in active], active)
        for j, s in enumerate(active):
            o, _, term, trunc, info = envs[s].step(acts[j])
            obs[s] = o
            dists[s].append(info["distance_m"])
            rets[s] += info["eval_return"]
            if record:
                _append_trace(traces[s], envs[s])
            if term or trunc:
                results[slot_spec[s]] = EpisodeResult(
                    survived=not term, steps=len(dists[s]), distances=np.array(dists[s]),
                    eval_return=rets[s], trace=_finish_trace(traces[s]) if record else None)
                slot_spec[s] = None
                if queue:
                    start(s)
    return results  # type: ignore[return-value]


def run_episodes_on_twin(agent, specs: list[EpisodeSpec], seed: int = 0) -> list[EpisodeResult]:
    """:func:`run_episodes` on the twin: one vehicle per spec, stepped together (vehicle i seeded
    ``seed + i``, as JSBSim's episode i); a vehicle's result is its first episode (the vector
    env's autoreset after it is ignored)."""
    from training.twin_env import TwinGoToTargetVectorEnv

    n = len(specs)
    env = TwinGoToTargetVectorEnv(n, observation=getattr(agent, "observation", "paper"))
    obs, _ = env.reset(seed=seed, options={"start_states": [s.start for s in specs],
                                "vehicles": [dict(s.options) for s in specs]})
    for i in range(n):
        agent.reset(i, env.setpoints[i])
    dists: list[list[float]] = [[] for _ in range(n)]
    rets = np.zeros(n)
    results: list[EpisodeResult | None] = [None] * n
    live = np.arange(n)
    actions = np.zeros((n, 4), dtype=np.float32)
    while len(live):
        actions[:] = 0.0
        actions[live] = agent.act(obs[live], [env.setpoints[i] for i in live], live.tolist())
        obs, _, term, trunc, info = env.step(actions)
        rets[live] += info["eval_return"][live]
        for i in live:
            dists[i].append(float(info["distance_m"][i]))
            if term[i] or trunc[i]:
                results[i] = EpisodeResult(survived=not term[i], steps=len(dists[i]), distances=np.array(dists[i]),
                                           eval_return=float(rets[i]))
        live = live[~(term[live] | trunc[live])]
    return results  # type: ignore[return-value]


def _new_trace(env) -> dict:
    t = {k: [] for k in ("time_s", "position_ned", "target_ned", "euler_rad", "body_rates", "pwm")}
    _append_trace(t, env, initial=True)
    return t


def _append_trace(t: dict, env, initial: bool = False) -> None:
    s = env.model.raw_state()
    t["time_s"].append(env.model.time_s)
    t["position_ned"].append(s[0:3])
    t["target_ned"].append(tuple(env.target_ned))
    t["euler_rad"].append(s[6:9])
    t["body_rates"].append(s[9:12])
    t["pwm"].append(tuple(env.model.motor_pwm))


def _finish_trace(t: dict) -> dict:
    return {k: np.asarray(v) for k, v in t.items()}


# --- protocols ---------------------------------------------------------------------

def robustness(agent, record: bool = False, parallel: int = 24, env_pool=None,
               simulator: str = "jsbsim") -> tuple[dict, list[EpisodeResult]]:
    specs = [EpisodeSpec(s, dict(PAPER_EPISODE)) for s in P.robustness_start_states()]
    res = run_episodes(agent, specs, parallel=parallel, record=record, env_pool=env_pool, simulator=simulator)
    rets = np.array([r.eval_return for r in res])
    summary = {
        **episodes_summary(res),
        "mean_eval_return": float(np.mean(rets)),
        "median_eval_return": float(np.median(rets)),
        "std_eval_return": float(np.std(rets)),
        "min_eval_return": float(np.min(rets)),
    }
    return summary, res


def trajectories(agent, record: bool = False, speeds=SPEEDS, paths=PATHS,
                 simulator: str = "jsbsim") -> tuple[list[dict], list[EpisodeResult]]:
    trajs = [trajectory(p, v) for p in paths for v in speeds]
    specs = [
        EpisodeSpec(P.trajectory_start_state(t), {
            "target_path_ned": t.positions_ned, "target_velocity_ned": t.velocities_ned,
            "max_steps": t.steps, "termination_distance_m": P.TRAJECTORY_ABORT_DISTANCE_M})
        for t in trajs
    ]
    res = run_episodes(agent, specs, parallel=len(specs), record=record, simulator=simulator)
    out = [
        {"path": t.path, "speed_mps": t.speed_mps, "steps": t.steps, "survived": r.survived,
         "steps_flown": r.steps, "mean_distance_m": r.mean_distance_m,
         "paper_mean_distance_m": P.PAPER_TRAJECTORY_MEAN_DISTANCE_M[(t.path, t.speed_mps)]}
        for t, r in zip(trajs, res, strict=True)
    ]
    return out, res


def recovery(agent, record: bool = False, simulator: str = "jsbsim") -> tuple[dict, list[EpisodeResult]]:
    """The paper's recovery start (pitch 90 deg), and beside it the upside-down one (roll 180 deg)."""
    specs = [EpisodeSpec(P.recovery_start_state(upside_down), dict(PAPER_EPISODE))
             for upside_down in (False, True)]
    res = run_episodes(agent, specs, parallel=2, record=record, simulator=simulator)

    def one(r):
        return {"survived": r.survived, "final_distance_m": r.final_distance_m,
                "mean_distance_m": r.mean_distance_m, "steps": r.steps}

    return {**one(res[0]), "upside_down": one(res[1])}, res


# --- beyond the paper: model error and the envelope ------------------------------

def model_errors() -> dict[str, Perturbations]:
    """Each perturbation alone, as issue-measured: mass +-20 %, each motor -15 %, motor lag
    50 ms, wind 0.3 N, observation noise (1 cm, 0.05 rad/s), action delay of 1 and 2 steps, a
    lossy link (20 % of the commands lost: 5 % on each leg of the MAVLink loop)."""
    from flightsim.model import ModelOptions

    out = {"nominal": Perturbations(),
           "mass +20%": Perturbations(model_options=ModelOptions(mass_scale=1.2)),
           "mass -20%": Perturbations(model_options=ModelOptions(mass_scale=0.8))}
    for i, name in enumerate(C.MOTOR_NAMES):
        scale = tuple(0.85 if k == i else 1.0 for k in range(4))
        out[f"{name} -15%"] = Perturbations(model_options=ModelOptions(thrust_scale=scale))
    out["motor lag 50 ms"] = Perturbations(model_options=ModelOptions(motor_time_constant_s=0.05))
    out["wind 0.3 N"] = Perturbations(wind_force_ned_n=(0.3, 0.0, 0.0))
    out["noise 1 cm, 0.05 rad/s"] = Perturbations(observation_noise={"position_m": 0.01, "rates_radps": 0.05})
    out["delay 1 step"] = Perturbations(action_delay_steps=1)
    out["delay 2 steps"] = Perturbations(action_delay_steps=2)
    out["command loss 20%"] = Perturbations(command_loss_probability=0.2)
    return out


TIME_WINDOWS_S = (0.0, 0.5, 1.0, 2.0, 4.0)
"""Edges of :func:`mean_distance_by_time`'s windows (the last runs to the episode's end)."""


def mean_distance_by_time(res: list[EpisodeResult], edges_s=TIME_WINDOWS_S) -> dict[str, float]:
    """Where in time the protocol's mean distance comes from: each window's share of it (the
    mean over episodes of the distance summed over the window's steps, divided by the episode's
    steps), so the shares add up to the mean distance.  On the paper's 216 starts the first
    second is 87 % of the best classical controller's (0.122 of 0.1405 m: the flight from 2.2 m
    away), the rest the approach's tail (docs/results.md, "Where the mean distance goes")."""
    if not res:
        raise ValueError("no episodes")
    bounds = [round(e / C.CONTROL_DT_S) for e in edges_s] + [None]
    out = {}
    for i, (a, b) in enumerate(zip(bounds, bounds[1:], strict=False)):
        label = f"{edges_s[i]:g}-{edges_s[i + 1]:g} s" if b is not None else f"{edges_s[i]:g} s-end"
        out[label] = float(np.mean([r.distances[a:b].sum() / len(r.distances) if len(r.distances) else 0.0
                                    for r in res]))
    return out


def episodes_summary(res: list[EpisodeResult]) -> dict:
    """A protocol's figures over its episodes (every summary here starts from these)."""
    return {"episodes": len(res), "survived": int(sum(r.survived for r in res)),
            "mean_distance_m": float(np.mean([r.mean_distance_m for r in res])),
            "median_final_distance_m": float(np.median([r.final_distance_m for r in res])),
            "mean_distance_by_time_m": mean_distance_by_time(res)}


def model_error(agent, parallel: int = 27, names: list[str] | None = None,
                simulator: str = "jsbsim") -> dict[str, dict]:
    """The 216 robustness starts under each perturbation alone."""
    out = {}
    for name, pert in model_errors().items():
        if names is not None and name not in names:
            continue
        specs = [EpisodeSpec(s, {**PAPER_EPISODE, "perturbations": pert})
                 for s in P.robustness_start_states()]
        out[name] = episodes_summary(run_episodes(agent, specs, parallel=parallel, simulator=simulator))
    return out


def envelope_specs(n: int = 1000, seed: int = 0) -> list[EpisodeSpec]:
    """Seeded random starts across the envelope around the paper's target: position +-2 m,
    any heading, tilt <= 60 deg, velocity <= 1 m/s, rates <= 1 rad/s."""
    from training.env import sample_envelope_start

    rng = np.random.default_rng(seed)
    return [EpisodeSpec(sample_envelope_start(rng, TARGET_NED),
                        {"target_ned": TARGET_NED, "max_steps": 250, "termination_distance_m": 6.5})
            for _ in range(n)]


def envelope(agent, n: int = 1000, seed: int = 0, parallel: int = 32,
             simulator: str = "jsbsim") -> tuple[dict, list[dict]]:
    """Survival over the envelope, binned by start |heading| and tilt."""
    specs = envelope_specs(n, seed)
    res = run_episodes(agent, specs, parallel=parallel, simulator=simulator)
    rows = []
    for spec, r in zip(specs, res, strict=True):
        roll, pitch, yaw = (float(a) for a in quaternion_to_euler(spec.start.quaternion_wxyz))
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch)))))
        rows.append({"survived": r.survived, "heading_deg": abs(math.degrees(yaw)), "tilt_deg": tilt,
                     "final_distance_m": r.final_distance_m, "mean_distance_m": r.mean_distance_m})
    summary = episodes_summary(res)
    summary["survival_rate"] = summary["survived"] / summary["episodes"]

    def binned(key: str, edges) -> list[dict]:
        out = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = [x for x in rows if lo <= x[key] < hi or (hi == edges[-1] and x[key] == hi)]
            out.append({"from": lo, "to": hi, "episodes": len(sel), "survived": sum(x["survived"] for x in sel)})
        return out

    summary["by_heading_deg"] = binned("heading_deg", [0, 30, 60, 90, 120, 150, 180])
    summary["by_tilt_deg"] = binned("tilt_deg", [0, 15, 30, 45, 60])
    return summary, rows


def yaw_step(agent, step_rad: float = math.pi / 2, seconds: float = 6.0) -> dict:
    """Hovering on the target, the target yaw steps by ``step_rad``: the sim seconds until the
    heading is within 5 deg of it (and stays), and the worst distance from the target meanwhile."""

    env = make_env(agent)
    obs, _ = env.reset(options={"start_state": VehicleState(position_ned_m=np.array(TARGET_NED),
                                                            motor_pwm=np.full(4, C.HOVER_PWM)),
                                "target_ned": TARGET_NED, "target_yaw_rad": step_rad,
                                "max_steps": int(seconds / C.CONTROL_DT_S)})
    agent.reset(0, env)
    within_since, worst, steps = None, 0.0, 0
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs[None], [env], [0])[0])
        steps += 1
        s = env.unwrapped.model.raw_state()
        worst = max(worst, info["distance_m"])
        inside = abs(math.remainder(s[8] - step_rad, 2 * math.pi)) < math.radians(5.0)
        within_since = (within_since if within_since is not None else steps * C.CONTROL_DT_S) if inside else None
        if term or trunc:
            break
    return {"step_deg": math.degrees(step_rad), "reached_s": within_since, "max_distance_m": worst,
            "survived": not term}


def every_protocol(agent, protocols: tuple[str, ...] = PROTOCOLS, envelope_episodes: int = 1000) -> dict:
    """Each named protocol's summary for one agent (default: all of ``training.report.PROTOCOLS``,
    issue #11's whole table), as `uav eval all` writes it and ``training.report.bars_table`` reads it."""
    run = {"robustness": lambda: robustness(agent)[0], "envelope": lambda: envelope(agent, n=envelope_episodes)[0],
           "model_error": lambda: model_error(agent), "trajectories": lambda: trajectories(agent)[0],
           "yaw_step": lambda: yaw_step(agent), "recovery": lambda: recovery(agent)[0]}
    return {p: run[p]() for p in protocols}
