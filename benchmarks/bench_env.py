"""Environment throughput: one env, vectorised layouts, the bare JSBSim FDM and the vectorised
twin (flightsim/twin.py) at several N (same run).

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


TWIN_SIZES = (64, 256, 1024, 4096)
TWIN_N = 4096
"""The twin's recommended batch (measured: the most steps/s of TWIN_SIZES on the 2-core host)."""


def _twin(n: int, steps: int, seed: int) -> float:
    """Vehicle control steps per second of the twin batched over ``n`` (random PWM about hover, high up)."""
    from flightsim import constants as C
    from flightsim.model import state_at
    from flightsim.paper import EPISODE_STEPS
    from flightsim.twin import Twin

    twin = Twin(n)
    start = [state_at((0, 0, -100.0))] * n
    pwm = np.random.default_rng(seed).uniform(C.HOVER_PWM - 5, C.HOVER_PWM + 5, (max(2, steps // n), n, 4))
    t = time.perf_counter()
    for k, p in enumerate(pwm):
        if k % EPISODE_STEPS == 0:  # episodes of the paper's length, resets timed too
            twin.reset_states(np.arange(n), start)
        twin.step(p)
    return len(pwm) * n / (time.perf_counter() - t)


TWIN_ENV_SIZES = (16, 256)
"""The twin's vector env at the fast recipe's 16 environments and at a wide batch."""


def _twin_env(n: int, steps: int, seed: int) -> float:
    """Env steps per second of ``ArDroneGoToTargetTwin-v0`` at ``n`` (random actions about hover,
    the training reward, Gymnasium's same-step autoreset as training uses it; resets timed too)."""
    from gymnasium.vector import AutoresetMode

    from flightsim import constants as C
    from training.twin_env import TwinGoToTargetVectorEnv

    env = TwinGoToTargetVectorEnv(n, reward_fn="precision", autoreset_mode=AutoresetMode.SAME_STEP)
    env.reset(seed=seed)
    hover = C.pwm_to_action(C.HOVER_PWM)
    acts = (hover + np.random.default_rng(seed).uniform(-0.05, 0.05, (max(2, steps // n), n, 4))).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        env.step(a)
    return len(acts) * n / (time.perf_counter() - t)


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
    twin = {n: statistics.median(_twin(n, steps * 10, seed + r) for r in range(repeats)) for n in TWIN_SIZES}
    twin_env = {n: statistics.median(_twin_env(n, steps, seed + r) for r in range(repeats)) for n in TWIN_ENV_SIZES}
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
        "twin_steps_per_s": round(twin[TWIN_N], 1),
        "twin_n": TWIN_N,
        "twin_steps_per_s_by_n": {str(n): round(v, 1) for n, v in twin.items()},
        "twin_vs_raw_ratio": round(twin[TWIN_N] / statistics.median(raw), 2),
        "twin_env_steps_per_s_by_n": {str(n): round(v, 1) for n, v in twin_env.items()},
        "repeats": repeats,
        "steps_per_repeat": steps,
    }


def main() -> None:
    print(json.dumps(run()))


if __name__ == "__main__":
    main()
