"""Environment throughput: one env, vectorised layouts, and the bare JSBSim FDM (same run).

Each figure is the median of ``repeats`` timed runs.  Random actions, resets included.
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np


def _single_env(steps: int, seed: int) -> float:
    from training.env import ArDroneGoToTargetEnv

    env = ArDroneGoToTargetEnv()
    env.reset(seed=seed)
    acts = np.random.default_rng(seed).uniform(-1, 1, (steps, 4)).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        _, _, te, tr, _ = env.step(a)
        if te or tr:
            env.reset()
    return steps / (time.perf_counter() - t)


def _vector(vec, steps: int, seed: int) -> float:
    vec.reset()
    n = vec.num_envs
    acts = np.random.default_rng(seed).uniform(-1, 1, (steps // n + 1, n, 4)).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        vec.step(a)
    return len(acts) * n / (time.perf_counter() - t)


def _gym_async(steps: int, seed: int, n: int) -> float:
    import gymnasium as gym

    vec = gym.vector.AsyncVectorEnv([lambda: gym.make("training:ArDroneGoToTarget-v0").unwrapped] * n)
    vec.reset(seed=seed)
    acts = np.random.default_rng(seed).uniform(-1, 1, (steps // n + 1, n, 4)).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        vec.step(a)
    rate = len(acts) * n / (time.perf_counter() - t)
    vec.close()
    return rate


def _raw_jsbsim(periods: int) -> float:
    from flightsim.model import ArDroneModel, state_at

    m = ArDroneModel()
    m.reset(state_at((0, 0, -100.0)))
    run = m._fdm.run
    sub = m.substeps
    t = time.perf_counter()
    for _ in range(periods):
        for _ in range(sub):
            run()
    return periods / (time.perf_counter() - t)


def run(steps: int = 20000, repeats: int = 3, seed: int = 0) -> dict:
    from flightsim import constants as C
    from training.vec_env import SubprocVecArDrone, VecArDrone

    single = [_single_env(steps, seed + r) for r in range(repeats)]
    raw = [_raw_jsbsim(steps) for _ in range(repeats)]
    layouts: dict[str, float] = {}
    inproc = VecArDrone(8, seed)
    layouts["inprocess_8"] = statistics.median(_vector(inproc, steps, seed + r) for r in range(repeats))
    sub = SubprocVecArDrone(2, 32, seed)
    try:
        layouts["subproc_2x32"] = statistics.median(_vector(sub, steps * 2, seed + r) for r in range(repeats))
    finally:
        sub.close()
    layouts["gymnasium_async_2"] = _gym_async(steps // 2, seed, 2)
    best = max(layouts, key=layouts.get)
    return {
        "benchmark": "env",
        "physics_dt_s": C.PHYSICS_DT_S,
        "control_dt_s": C.CONTROL_DT_S,
        "env_steps_per_s": round(statistics.median(single), 1),
        "vector_env_steps_per_s": round(layouts[best], 1),
        "vector_env_layout": best,
        "vector_layouts_steps_per_s": {k: round(v, 1) for k, v in layouts.items()},
        "raw_jsbsim_steps_per_s": round(statistics.median(raw), 1),
        "env_vs_raw_ratio": round(statistics.median(single) / statistics.median(raw), 3),
        "repeats": repeats,
        "steps_per_repeat": steps,
    }


def main() -> None:
    print(json.dumps(run()))


if __name__ == "__main__":
    main()
