"""SAC gradient updates/s: ours vs stable-baselines3's SAC at the same network sizes and batch,
in the same run; with LayerNorm critics on the hand-written and the autograd update
(``layer_norm_critics``); the same beside one busy core, per torch thread count and OpenMP wait policy
(``contention``); the shipped recipe's time to the bar as its training log recorded it
(``logged_*``: read, not measured); and named recipes trained on the twin to their bar, timed
(``twin_recipes``: the wall clock from the start of the run, torch's compile included, and the
best actor judged on JSBSim).

Both agents train on buffers filled with the same environment's transitions; each figure is
the median of ``repeats`` timed blocks of ``updates`` updates (after a warm-up).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

SHIPPED_LOG = Path(__file__).resolve().parents[1] / "policy" / "weights" / "train_metrics.csv"


def _ours(cfg, obs, act, rew, nxt, done, updates: int, repeats: int) -> float:
    from training.sac import ReplayBuffer
    from training.sac_fast import make_agent

    agent = make_agent(cfg)
    buf = ReplayBuffer(len(obs))
    buf.add(obs, act, rew, nxt, done)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        agent.update(buf.sample(cfg.batch_size, gen))
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(updates):
            agent.update(buf.sample(cfg.batch_size, gen))
        rates.append(updates / (time.perf_counter() - t))
    return statistics.median(rates)


def _sb3(cfg, obs, act, rew, nxt, done, updates: int, repeats: int) -> float | None:
    try:
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return None
    from training.env import ArDroneGoToTargetEnv

    env = ArDroneGoToTargetEnv()
    model = SB3SAC("MlpPolicy", env, batch_size=cfg.batch_size, learning_starts=0, buffer_size=len(obs) + 10,
                   learning_rate=cfg.critic_lr, gamma=cfg.gamma, tau=cfg.tau, device="cpu", verbose=0,
                   policy_kwargs={"net_arch": {"pi": list(cfg.actor_hidden), "qf": list(cfg.critic_hidden)}},
                   seed=0)
    for i in range(len(obs)):
        model.replay_buffer.add(obs[i:i + 1], nxt[i:i + 1], act[i:i + 1], rew[i:i + 1], done[i:i + 1],
                                [{}])
    model._setup_learn(total_timesteps=1)
    model.train(gradient_steps=20, batch_size=cfg.batch_size)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        model.train(gradient_steps=updates, batch_size=cfg.batch_size)
        rates.append(updates / (time.perf_counter() - t))
    return statistics.median(rates)


def _transitions(n: int, seed: int = 0):
    from training.vec_env import VecArDrone

    vec = VecArDrone(16, seed)
    o = vec.reset()
    rng = np.random.default_rng(seed)
    obs, act, rew, nxt, done = [], [], [], [], []
    while len(obs) * 16 < n:
        a = rng.uniform(-1, 1, (16, 4)).astype(np.float32)
        o2, r, te, tr, info = vec.step(a)
        real = o2.copy()
        d = te | tr
        real[d] = info["final_obs"][d]
        obs.append(o), act.append(a), rew.append(r), nxt.append(real), done.append(te)
        o = o2
    return (np.concatenate(obs), np.concatenate(act), np.concatenate(rew), np.concatenate(nxt),
            np.concatenate(done))


def bar_from_log(path: Path = SHIPPED_LOG) -> dict:
    """The shipped recipe's time to the bar as its training log recorded it (read, not measured here)."""
    out = {"logged_wallclock_to_bar_s": None, "logged_env_steps_to_bar": None,
           "logged_bar_source": str(path.relative_to(path.parents[2])) if path.exists() else None}
    if not path.exists():
        return out
    with path.open() as fh:
        for row in csv.DictReader(fh):
            if row.get("bar_met") == "1":
                out.update(logged_wallclock_to_bar_s=float(row["wallclock_s"]),
                           logged_env_steps_to_bar=int(row["env_steps"]))
                break
    return out


def updates_per_s(threads: int, updates: int, repeats: int, compile: bool = True) -> float:
    """Our updates/s at the shipped sizes (a fresh process: OMP_WAIT_POLICY is read at start)."""
    from training.sac_config import SACConfig

    torch.set_num_threads(threads)
    return _ours(SACConfig(compile=compile), *_transitions(4_000), updates, repeats)


def contention(updates: int, repeats: int, compile: bool = True) -> list[dict]:
    """Updates/s alone and beside one busy core, per torch thread count and OpenMP wait policy:
    the case a sweep (or any other work) puts the trainer in."""
    import subprocess
    import sys

    code = ("import sys; from benchmarks.bench_train import updates_per_s; "
            "print(updates_per_s(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == '1'))")
    root = Path(__file__).resolve().parents[1]
    rows = []
    for threads in (1, 2):
        for policy in ("ACTIVE", "PASSIVE"):
            env = {**__import__("os").environ, "OMP_WAIT_POLICY": policy}
            rates = {}
            for busy in (False, True):
                burner = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
                try:
                    r = subprocess.run([sys.executable, "-c", code, str(threads), str(updates), str(repeats),
                                        str(int(compile))],
                                       cwd=root, env=env, capture_output=True, text=True, timeout=600)
                finally:
                    if burner is not None:
                        burner.kill()
                        burner.wait()
                rates["busy" if busy else "alone"] = float(r.stdout.strip().splitlines()[-1])
            rows.append({"torch_threads": threads, "omp_wait_policy": policy,
                         "updates_per_s_alone": round(rates["alone"], 1),
                         "updates_per_s_beside_a_busy_core": round(rates["busy"], 1),
                         "slowdown": round(rates["alone"] / rates["busy"], 2)})
    return rows


def recipe_on_twin(recipe: str, total_env_steps: int | None = None, compile: bool = True) -> dict:
    """A named recipe trained on the twin until its bar (``stop_at_bar``), timed in this process;
    ``total_env_steps`` shortens it (a smoke run: learning and evaluation start within it)."""
    import tempfile

    from training.sac_config import SACConfig
    from training.trainer import train

    over: dict = {"recipe": recipe, "simulator": "twin", "stop_at_bar": True, "compile": compile}
    if total_env_steps is not None:
        base = SACConfig.from_dict({"recipe": recipe})
        over.update(total_env_steps=total_env_steps, learning_starts=min(base.learning_starts, total_env_steps // 2),
                    eval_every_env_steps=min(base.eval_every_env_steps, total_env_steps))
    cfg = SACConfig.from_dict(over)
    with tempfile.TemporaryDirectory() as run_dir:
        t = time.perf_counter()
        state = train(cfg, Path(run_dir), progress=False, log_fn=lambda _msg: None)
        wall = time.perf_counter() - t
    judged = state.jsbsim_eval
    return {"recipe": recipe, "total_env_steps": cfg.total_env_steps, "env_steps": state.env_steps,
            "wallclock_s": round(wall, 1), "bar_env_steps": state.bar_env_steps,
            "bar_wallclock_s": None if state.bar_wallclock_s is None else round(state.bar_wallclock_s, 1),
            "jsbsim_survived": judged.get("survived"), "jsbsim_mean_distance_m": judged.get("mean_distance_m"),
            "jsbsim_median_final_distance_m": judged.get("median_final_distance_m")}


def run(updates: int = 100, repeats: int = 5, threads: int = 2, with_contention: bool = True,
        transitions: int = 20_000, compile: bool = True, twin_recipes: tuple[str, ...] = ("fast", "fast-twin"),
        twin_steps: int | None = None) -> dict:
    """``compile``: our update as the recipes run it (torch.compile, ``SACConfig.compile``);
    off, the same update eagerly (a smoke run's choice: compiling costs seconds per size)."""
    from training.sac_config import SACConfig

    if updates < 1 or repeats < 1:
        raise ValueError(f"updates and repeats must be >= 1 (got {updates}, {repeats})")
    torch.set_num_threads(threads)
    cfg = SACConfig(compile=compile)  # the shipped recipe's sizes and batch
    data = _transitions(transitions)
    ours = _ours(cfg, *data, updates, repeats)
    sb3 = _sb3(cfg, *data, updates, repeats)
    sizes = []
    for critic, batch in (((256, 256), 512), ((128, 128), 512), ((64, 64), 256)):
        other = SACConfig(critic_hidden=critic, batch_size=batch, compile=compile)
        o, s = _ours(other, *data, updates, repeats), _sb3(other, *data, updates, repeats)
        sizes.append({"critic_hidden": list(critic), "batch_size": batch, "updates_per_s": round(o, 1),
                      "sb3_updates_per_s": None if s is None else round(s, 1),
                      "ratio": None if not s else round(o / s, 2)})
    layer_norm = {}  # --policy sac's critics (SACConfig.critic_layer_norm) on both updates, shipped sizes
    for key, manual in (("updates_per_s", True), ("autograd_updates_per_s", False)):
        ln = dataclasses.replace(cfg, critic_layer_norm=True, manual_gradients=manual)
        layer_norm[key] = round(_ours(ln, *data, updates, repeats), 1)
    out = {
        "benchmark": "train",
        "critic_hidden": list(cfg.critic_hidden), "actor_hidden": list(cfg.actor_hidden),
        "batch_size": cfg.batch_size, "torch_threads": threads, "compile": compile,
        "transitions": len(data[0]),
        "updates_per_s": round(ours, 1), "sb3_updates_per_s": None if sb3 is None else round(sb3, 1),
        "ratio": None if not sb3 else round(ours / sb3, 2),
        "other_sizes": sizes,
        "layer_norm_critics": layer_norm,
    }
    out.update(bar_from_log())
    out["twin_recipes"] = [recipe_on_twin(r, twin_steps, compile) for r in twin_recipes]
    if with_contention:
        out["contention"] = contention(updates, repeats, compile)
    return out


def main() -> None:
    print(json.dumps(run()))


if __name__ == "__main__":
    main()
