"""The training loop around training/sac.py's algorithm (CleanRL's loop, with what a run
needs beside it): act -> step -> store -> sample -> update, the imitation before SAC when a
demonstrator is configured (training/imitation.py), the periodic evaluation that keeps the best
actor, resumable checkpoints, metrics.csv, learning_curve.png and SIGTERM handling.

A run folder holds config.json (the config, ``SACConfig.to_json``), metrics.csv (one row per
evaluation), learning_curve.png, checkpoint.pt (everything a resume needs: agent, buffer, run
state, the three random generators) and best_actor.npz (policy.actor's weights with provenance).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from flightsim.constants import ACTION_SIZE, MOTOR_NAMES
from policy.actor import NumpyActor, actor_from_state_dict, load_actor
from policy.observation import OBSERVATION_VERSIONS, observation_size
from training.imitation import ExpertLabels, anchor_weight, imitate_expert
from training.sac import ReplayBuffer
from training.sac_config import SACConfig
from training.sac_fast import make_agent
from training.vec_env import step_and_store

BAR_MEAN_DISTANCE_M = 0.20
CSV_FIELDS = ["wallclock_s", "env_steps", "updates", "episodes", "train_return", "train_success",
              "critic_loss", "actor_loss", "alpha", "entropy", "eval_survived", "eval_mean_distance_m",
              "eval_median_final_distance_m", "eval_mean_eval_return", "best", "bar_met"]


@dataclass
class RunState:
    env_steps: int = 0
    episodes: int = 0
    wallclock_s: float = 0.0
    best_score: tuple = (-1, -1e9)
    bar_env_steps: int | None = None
    bar_wallclock_s: float | None = None
    last_eval: dict = field(default_factory=dict)
    imitation_env_steps: int | None = None
    """Env steps when the imitation ended (None: not done, or no demonstrations)."""
    jsbsim_eval: dict = field(default_factory=dict)
    """A twin run's best actor evaluated on JSBSim at the end (:func:`judge_on_jsbsim`)."""


def _atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict:
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"checkpoint {path} is corrupt or not a training checkpoint: {str(exc).splitlines()[0]}") \
            from exc


EVAL_ENVS = 27
"""Environments stepped together in the periodic evaluation (216 = 8 batches of 27)."""
VALIDATION_ERRORS = ("mass +20%", "mass -20%", "front_right -15%", "rear_left -15%", "motor lag 50 ms",
                     "wind 0.3 N", "noise 1 cm, 0.05 rad/s", "delay 1 step")
VALIDATION_DELAY_ERRORS = (*VALIDATION_ERRORS, "delay 2 steps", "delay 2 steps")
"""'delay' validation: the cycle of 'general' with two steps (100 ms) of delay in a fifth of the starts."""
VALIDATION_ENVELOPE_STARTS, VALIDATION_ENVELOPE_SEED = 216, 1001
"""'envelope' validation: its own seeded starts (`uav eval envelope` draws seed 0): a checkpoint
is not chosen on the starts it is judged on."""


def evaluate_actor(actor, pool=None, validation: str = "paper", simulator: str = "jsbsim") -> dict:
    """The periodic evaluation: the 216 robustness starts; with 'general' validation also the
    216 starts each under one of VALIDATION_ERRORS in turn (``perturbed_*`` keys); with
    'envelope' those and the envelope starts (``envelope_*`` keys); with 'delay' the 'general'
    ones with VALIDATION_DELAY_ERRORS' cycle; on ``simulator``."""
    from training.evaluate import (
        PAPER_EPISODE,
        EpisodeSpec,
        PolicyAgent,
        envelope_specs,
        model_errors,
        robustness,
        run_episodes,
    )
    from training.protocols import robustness_start_states

    agent = PolicyAgent(actor)
    summary, _ = robustness(agent, parallel=EVAL_ENVS, env_pool=pool, simulator=simulator)
    if validation == "envelope":
        res = run_episodes(agent, envelope_specs(VALIDATION_ENVELOPE_STARTS, VALIDATION_ENVELOPE_SEED),
                           parallel=EVAL_ENVS, env_pool=pool, simulator=simulator)
        summary["envelope_survived"] = int(sum(r.survived for r in res))
        summary["envelope_mean_distance_m"] = float(np.mean([r.mean_distance_m for r in res]))
    if validation in ("general", "envelope", "delay"):
        errors = model_errors()
        cycle = VALIDATION_DELAY_ERRORS if validation == "delay" else VALIDATION_ERRORS
        specs = [EpisodeSpec(s, {**PAPER_EPISODE, "perturbations": errors[cycle[i % len(cycle)]]})
                 for i, s in enumerate(robustness_start_states())]
        res = run_episodes(agent, specs, parallel=EVAL_ENVS, env_pool=pool, simulator=simulator)
        summary["perturbed_survived"] = int(sum(r.survived for r in res))
        summary["perturbed_mean_distance_m"] = float(np.mean([r.mean_distance_m for r in res]))
        summary["perturbed_median_final_distance_m"] = float(np.median([r.final_distance_m for r in res]))
    return summary


def validation_score(ev: dict) -> tuple[float, float]:
    """Higher is better: survivors first, then precision (nominal and perturbed alike)."""
    if "perturbed_survived" not in ev:
        return ev["survived"], -ev["mean_distance_m"]
    return (ev["survived"] + ev["perturbed_survived"] + ev.get("envelope_survived", 0),
            -(ev["mean_distance_m"] + ev["perturbed_mean_distance_m"]) / 2 - ev["perturbed_median_final_distance_m"])


def train(cfg: SACConfig, run_dir: Path, resume: bool = False, progress: bool = True,
          log_fn=None, on_eval=None) -> RunState:
    """Train; writes config.json, metrics.csv, learning_curve.png, checkpoint.pt, best_actor.npz
    and final_actor.npz (the last actor, :func:`final_actor`).

    ``on_eval(metrics)`` is called after each periodic evaluation with that evaluation's figures
    (env steps, wall clock, survived, distances, best, bar) — how a sweep reports a trial."""
    from tqdm import tqdm

    from training.env import ArDroneGoToTargetEnv

    cfg.validate()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    ckpt_path = run_dir / "checkpoint.pt"
    cfg_path = run_dir / "config.json"
    metrics_path = run_dir / "metrics.csv"
    torch.manual_seed(cfg.seed)
    np_rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    agent = make_agent(cfg)
    buffer = ReplayBuffer(min(cfg.buffer_size, cfg.total_env_steps + cfg.num_envs), cfg.critic_observation_size())
    state = RunState()
    if resume:
        ckpt = load_checkpoint(ckpt_path)
        saved = SACConfig.from_dict(ckpt["config"])
        # a resumed run is the same run: a changed config would be another experiment; how long
        # this process may run is not part of it (a run stopped by its limit is given more time)
        differing = cfg.differences(dataclasses.replace(saved, max_wallclock_s=cfg.max_wallclock_s))
        if differing:
            raise ValueError(f"--resume: the config differs from the saved run's ({'; '.join(differing)}); "
                             "drop those options or train into a new --run-dir")
        agent.load(ckpt["agent"])
        buffer.load(ckpt["buffer"])
        state = RunState(**ckpt["run_state"])
        state.best_score = tuple(state.best_score)
        torch.set_rng_state(ckpt["torch_rng"])
        gen.set_state(ckpt["gen_rng"])
        np_rng = np.random.default_rng()
        np_rng.bit_generator.state = ckpt["np_rng"]
    else:
        cfg_path.write_text(json.dumps(cfg.to_json(), indent=2))
        with metrics_path.open("w", newline="") as fh:
            csv.writer(fh).writerow(CSV_FIELDS)
    # in-flight episodes restart on resume (JSBSim state is not picklable); a seed offset by the
    # env-step count keeps the resumed start states fresh
    vec = make_training_envs(cfg, seed=cfg.seed * 1000 + state.env_steps)
    obs = vec.reset()
    eval_pool = [ArDroneGoToTargetEnv(observation=cfg.observation) for _ in range(EVAL_ENVS)] \
        if cfg.simulator == "jsbsim" else None
    im = cfg.imitation
    expert = ExpertLabels(vec, cfg) if im.demonstrator != "none" else None
    anchor_base = load_actor(cfg.residual_base) if cfg.residual_anchor else None  # residual SAC's anchor
    ep_ret = np.zeros(cfg.num_envs)
    recent_ret: list[float] = []
    recent_success: list[float] = []
    last_losses: dict = {}
    debt = 0.0
    t0 = time.perf_counter() - state.wallclock_s
    next_eval = (state.env_steps // cfg.eval_every_env_steps + 1) * cfg.eval_every_env_steps
    next_ckpt = (state.env_steps // cfg.checkpoint_every_env_steps + 1) * cfg.checkpoint_every_env_steps
    stop = {"flag": False}

    def on_term(signum, frame):
        stop["flag"] = True

    in_main = threading.current_thread() is threading.main_thread()  # a Tune trial runs in a thread
    old = signal.signal(signal.SIGTERM, on_term) if in_main else None

    def save_checkpoint() -> None:
        state.wallclock_s = time.perf_counter() - t0
        _atomic_torch_save({
            "config": cfg.to_json(), "agent": agent.state(), "buffer": buffer.state(),
            "run_state": dataclasses.asdict(state), "torch_rng": torch.get_rng_state(),
            "gen_rng": gen.get_state(), "np_rng": np_rng.bit_generator.state,
        }, ckpt_path)

    def periodic_evaluation() -> bool:
        """Evaluate the actor (deterministic), keep it if best, log; True when the bar is met."""
        state.wallclock_s = time.perf_counter() - t0
        ev = evaluate_actor(agent.numpy_actor(), eval_pool, cfg.validation, cfg.simulator)
        score = validation_score(ev)
        best = score > tuple(state.best_score)
        bar_met = ev["survived"] == ev["episodes"] and ev["mean_distance_m"] <= BAR_MEAN_DISTANCE_M
        if bar_met and state.bar_env_steps is None:
            state.bar_env_steps = state.env_steps
            state.bar_wallclock_s = state.wallclock_s
        if best:
            state.best_score = score
            agent.numpy_actor(_provenance(cfg, state, ev)).save(run_dir / "best_actor.npz")
        state.last_eval = ev
        row = [round(state.wallclock_s, 1), state.env_steps, agent.updates, state.episodes,
               _mean(recent_ret), _mean(recent_success), _num(last_losses.get("critic_loss")),
               _num(last_losses.get("actor_loss")), agent.alpha, _num(last_losses.get("entropy")),
               ev["survived"],
               ev["mean_distance_m"], ev["median_final_distance_m"], ev["mean_eval_return"], int(best),
               int(bar_met)]
        with metrics_path.open("a", newline="") as fh:
            csv.writer(fh).writerow(row)
        msg = (f"[{state.wallclock_s:7.1f}s {state.env_steps:>8d} steps] eval survived "
               f"{ev['survived']}/{ev['episodes']} mean dist {ev['mean_distance_m']:.3f} m median final "
               f"{ev['median_final_distance_m']:.3f} m")
        if "perturbed_survived" in ev:
            msg += (f"; perturbed {ev['perturbed_survived']}/{ev['episodes']} mean "
                    f"{ev['perturbed_mean_distance_m']:.3f} m median final "
                    f"{ev['perturbed_median_final_distance_m']:.3f} m")
        if "envelope_survived" in ev:
            msg += f"; envelope {ev['envelope_survived']}/{VALIDATION_ENVELOPE_STARTS}"
        msg += " *best*" if best else ""
        (log_fn or bar.write)(msg)
        plot_learning_curve(metrics_path, run_dir / "learning_curve.png")
        if on_eval is not None:
            on_eval({"env_steps": state.env_steps, "wallclock_s": round(state.wallclock_s, 1),
                     "survived": ev["survived"], "episodes": ev["episodes"],
                     "mean_distance_m": ev["mean_distance_m"],
                     "median_final_distance_m": ev["median_final_distance_m"],
                     "best": bool(best), "bar_met": bool(bar_met),
                     **{k: v for k, v in ev.items() if k.startswith(("perturbed_", "envelope_"))}})
        return bar_met

    bar = tqdm(total=cfg.total_env_steps, initial=state.env_steps, disable=not progress, unit="step",
               dynamic_ncols=True, mininterval=1.0)
    try:
        if expert is not None and state.imitation_env_steps is None:
            obs = imitate_expert(agent, vec, obs, expert, buffer, cfg, state, gen, bar, log_fn or bar.write,
                                 stopped=lambda: stop["flag"])
            next_eval = (state.env_steps // cfg.eval_every_env_steps + 1) * cfg.eval_every_env_steps
            if state.imitation_env_steps is not None:
                periodic_evaluation()  # the imitation's actor is a candidate for the best
                save_checkpoint()
        while state.env_steps < cfg.total_env_steps and not stop["flag"]:
            labels = None
            if expert is not None:  # the anchor to the expert fades out after the imitation
                agent.bc_weight = weight = anchor_weight(im, state.env_steps - state.imitation_env_steps)
                if weight > 0:
                    labels = expert(obs)
            elif anchor_base is not None:
                agent.bc_weight = cfg.residual_anchor
                labels = anchor_base.act_batch(obs[:, :anchor_base.obs_size])
            if state.env_steps < cfg.learning_starts and not cfg.residual_base:
                actions = np_rng.uniform(-1, 1, (cfg.num_envs, ACTION_SIZE)).astype(np.float32)
            else:  # (residual SAC: its start policy flies from the first step)
                actions = agent.act(obs)
            obs, rew, term, trunc, done = step_and_store(vec, obs, actions, buffer, labels, expert)
            ep_ret += rew
            for i in np.flatnonzero(done):
                recent_ret.append(float(ep_ret[i]))
                recent_success.append(float(trunc[i]))
                ep_ret[i] = 0.0
                state.episodes += 1
            recent_ret = recent_ret[-50:]
            recent_success = recent_success[-50:]
            state.env_steps += cfg.num_envs
            bar.update(cfg.num_envs)
            if cfg.curriculum_env_steps:
                vec.general_task_share = min(1.0, state.env_steps / cfg.curriculum_env_steps)
            if state.env_steps >= cfg.learning_starts:
                if cfg.final_target_entropy is not None and cfg.autotune_alpha:
                    frac = min(1.0, state.env_steps / cfg.total_env_steps)
                    agent.target_entropy = cfg.target_entropy + frac * (cfg.final_target_entropy - cfg.target_entropy)
                release = max(cfg.actor_release_env_steps, cfg.learning_starts)
                agent.actor_frozen = state.env_steps < release  # the critics' burn-in
                if cfg.actor_lr_ramp_env_steps and not agent.actor_frozen:
                    agent.set_actor_lr_scale(min(1.0, (state.env_steps - release) / cfg.actor_lr_ramp_env_steps))
                debt += cfg.num_envs * cfg.updates_per_env_step
                while debt >= 1.0:
                    last_losses = agent.update(buffer.sample(cfg.batch_size, gen))
                    debt -= 1.0
            if state.env_steps >= next_eval or state.env_steps >= cfg.total_env_steps:
                next_eval += cfg.eval_every_env_steps
                if periodic_evaluation() and cfg.stop_at_bar:
                    break
            if state.env_steps >= next_ckpt:
                next_ckpt += cfg.checkpoint_every_env_steps
                save_checkpoint()
            if cfg.max_wallclock_s and time.perf_counter() - t0 > cfg.max_wallclock_s:
                break
            bar.set_postfix(ret=f"{_mean(recent_ret):.0f}", success=f"{_mean(recent_success):.2f}",
                            alpha=f"{agent.alpha:.3f}", refresh=False)
    finally:
        bar.close()
        if in_main:
            signal.signal(signal.SIGTERM, old)
    save_checkpoint()
    agent.numpy_actor(_final_provenance(cfg, state)).save(run_dir / "final_actor.npz")
    if cfg.simulator != "jsbsim" and (run_dir / "best_actor.npz").exists():
        judge_on_jsbsim(cfg, run_dir, state, log_fn or print)
    return state


def make_training_envs(cfg: SACConfig, seed: int):
    """The ``num_envs`` training environments on ``cfg.simulator``, seeded ``seed + i`` each:
    training.vec_env.VecArDrone over JSBSim, or the twin's vector env in Gymnasium's same-step
    autoreset (the shape training.vec_env.step_and_store stores)."""
    kwargs = {"reward_fn": cfg.reward, "reward_weights": cfg.reward_weights(), "observation": cfg.observation,
              "task": cfg.task, "domain_randomization": cfg.domain_randomization_config()}
    if cfg.simulator == "jsbsim":
        from training.vec_env import VecArDrone

        return VecArDrone(cfg.num_envs, seed=seed, env_kwargs=kwargs)
    from gymnasium.vector import AutoresetMode

    from training.twin_env import TwinGoToTargetVectorEnv

    return _SeededTwin(TwinGoToTargetVectorEnv(cfg.num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs), seed)


class _SeededTwin:
    """The twin's vector env with VecArDrone's ``reset()`` (seeded once, at construction)."""

    def __init__(self, env, seed: int):
        self.env, self._seed, self.num_envs, self.envs = env, seed, env.num_envs, env.envs

    def reset(self) -> np.ndarray:
        return self.env.reset(seed=self._seed)[0]

    def step(self, actions: np.ndarray):
        return self.env.step(actions)

    @property
    def privileged(self) -> np.ndarray:
        return self.env.privileged

    @property
    def general_task_share(self) -> float:
        return self.env.general_task_share

    @general_task_share.setter
    def general_task_share(self, share: float) -> None:
        self.env.general_task_share = share


def final_actor(run_dir: Path) -> NumpyActor:
    """The run's last actor (``checkpoint.pt``) with the provenance ``best_actor.npz`` carries.

    The trainer keeps the best actor by validation; the last one can be the better one on rows
    the validation does not fly (issue #23's delay and moving-target rows). Its ``eval`` is the
    run's last periodic evaluation when that evaluation was of this actor (the run reached its
    ``total_env_steps``), else absent."""
    run_dir = Path(run_dir)
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    cfg = SACConfig.from_dict(ckpt["config"])
    state = RunState(**ckpt["run_state"])
    return actor_from_state_dict(ckpt["agent"]["actor"], _final_provenance(cfg, state))


def _final_provenance(cfg: SACConfig, state: RunState) -> dict:
    provenance = _provenance(cfg, state, state.last_eval)
    if state.env_steps < cfg.total_env_steps or not state.last_eval:
        provenance.pop("eval")  # the last evaluation was of an earlier actor
    return provenance


def judge_on_jsbsim(cfg: SACConfig, run_dir: Path, state: RunState, log) -> dict:
    """A twin run's best actor on JSBSim, the reference (the same evaluation as its periodic
    one): into jsbsim_eval.json, the RunState and the log, beside the twin's figures."""

    ev = evaluate_actor(load_actor(str(run_dir / "best_actor.npz")), None, cfg.validation, "jsbsim")
    state.jsbsim_eval = ev
    log(f"best actor on JSBSim: survived {ev['survived']}/{ev['episodes']} mean dist "
        f"{ev['mean_distance_m']:.4f} m median final {ev['median_final_distance_m']:.4f} m")
    (run_dir / "jsbsim_eval.json").write_text(json.dumps(ev, indent=2))
    return ev


def _num(x) -> float | None:
    return None if x is None else round(float(x), 5)


def _mean(xs) -> float:
    return float(np.mean(xs)) if len(xs) else float("nan")


def _provenance(cfg: SACConfig, state: RunState, ev: dict) -> dict:
    imitation = state.imitation_env_steps or 0
    return {"config": cfg.to_json(), "env_steps": state.env_steps, "wallclock_s": round(state.wallclock_s, 1),
            "imitation_env_steps": imitation, "sac_env_steps": state.env_steps - imitation,
            "trained_by": trained_by(cfg, imitation, state.env_steps - imitation),
            "eval": ev, "observation_layout": cfg.observation,
            "observation_version": OBSERVATION_VERSIONS[cfg.observation],
            "observation": f"policy.observation.ObservationBuilder({cfg.observation!r}, "
                           f"{observation_size(cfg.observation)} values)",
            "action_map": "flightsim.constants.action_to_pwm: pwm = (a + 1) * 50",
            "motor_order": ", ".join(MOTOR_NAMES)}


def trained_by(cfg: SACConfig, imitation_env_steps: int, sac_env_steps: int) -> str:
    """One line saying what trained an actor: how much imitation, how much SAC and on what start."""
    im = cfg.imitation
    if cfg.residual_base:
        start = f"residual SAC on the frozen {cfg.residual_base!r}"
        base = _trained_by_of(cfg.residual_base)
        start += f" ({base})" if base else ""
        anchor = f" (anchor {cfg.residual_anchor:g})" if cfg.residual_anchor else ""
        return f"{start}, {sac_env_steps} env steps{anchor}"
    if im.demonstrator != "none":
        clone = f"DAgger ({im.rounds} rounds, {imitation_env_steps} env steps) from the {im.demonstrator} demonstrator"
        return clone + (f", then SAC for {sac_env_steps} env steps" if sac_env_steps else ", no SAC step")
    return f"SAC from scratch, {sac_env_steps} env steps"


def _trained_by_of(policy: str) -> str | None:
    """What trained a residual base, as its own record says (None when it has no record)."""
    try:
        line = load_actor(policy).trained_by
    except (FileNotFoundError, ValueError):
        return None
    return None if line.startswith("unknown") else line


def plot_learning_curve(metrics_csv: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with metrics_csv.open() as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return
    steps = [int(r["env_steps"]) for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(steps, [float(r["train_return"] or "nan") for r in rows])
    axes[0].set_title("training return (last 50 episodes)")
    axes[1].plot(steps, [int(r["eval_survived"]) for r in rows])
    axes[1].set_title("robustness: survived of 216")
    axes[2].plot(steps, [float(r["eval_mean_distance_m"]) for r in rows], label="mean distance")
    axes[2].plot(steps, [float(r["eval_median_final_distance_m"]) for r in rows], label="median final")
    axes[2].axhline(BAR_MEAN_DISTANCE_M, color="k", ls="--", lw=0.8, label="bar 0.20 m")
    axes[2].set_yscale("log")
    axes[2].legend(fontsize=8)
    axes[2].set_title("robustness distance [m]")
    for ax in axes:
        ax.set_xlabel("env steps")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
