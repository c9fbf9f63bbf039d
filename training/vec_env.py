"""Vectorised environments for training and benchmarks.

:class:`VecArDrone` steps N environments in one process (the training default: SAC updates
own the CPU anyway).  :class:`SubprocVecArDrone` spreads N environments over W worker
processes, each stepping its share per message, so IPC is paid once per batch rather than
once per environment (gymnasium's AsyncVectorEnv pays it per environment).
Both auto-reset: a finished episode's final observation is in ``infos["final_obs"]``;
:func:`step_and_store` steps either and stores the transitions the training loop learns from.
"""

from __future__ import annotations

import multiprocessing as mp
from typing import Any

import numpy as np


class VecArDrone:
    def __init__(self, num_envs: int, seed: int = 0, env_kwargs: dict | None = None):
        from training.env import ArDroneGoToTargetEnv

        self.num_envs = num_envs
        self.envs = [ArDroneGoToTargetEnv(**(env_kwargs or {})) for _ in range(num_envs)]
        self._seed = seed
        self.obs_size = self.envs[0].observation_space.shape[0]
        self.obs = np.zeros((num_envs, self.obs_size), dtype=np.float32)

    @property
    def general_task_share(self) -> float:
        """The curriculum's share of general-task episodes (training.env.EpisodeDraws), every env's."""
        return self.envs[0].general_task_share

    @general_task_share.setter
    def general_task_share(self, share: float) -> None:
        for e in self.envs:
            e.general_task_share = share

    def reset(self) -> np.ndarray:
        for i, e in enumerate(self.envs):
            self.obs[i], _ = e.reset(seed=self._seed + i)
        return self.obs.copy()

    def step(self, actions: np.ndarray):
        n = self.num_envs
        rew = np.zeros(n, dtype=np.float32)
        term = np.zeros(n, dtype=bool)
        trunc = np.zeros(n, dtype=bool)
        final_obs = np.zeros((n, self.obs_size), dtype=np.float32)
        dist = np.zeros(n, dtype=np.float32)
        for i, e in enumerate(self.envs):
            o, r, te, tr, info = e.step(actions[i])
            rew[i], term[i], trunc[i], dist[i] = r, te, tr, info["distance_m"]
            if te or tr:
                final_obs[i] = o
                o, _ = e.reset()
            self.obs[i] = o
        return self.obs.copy(), rew, term, trunc, {"final_obs": final_obs, "distance_m": dist}

    def close(self) -> None:
        self.envs = []


def _worker(conn, n: int, seed: int, env_kwargs: dict) -> None:
    vec = VecArDrone(n, seed, env_kwargs)
    try:
        while True:
            cmd, data = conn.recv()
            if cmd == "reset":
                conn.send(vec.reset())
            elif cmd == "step":
                conn.send(vec.step(data))
            else:
                break
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        conn.close()


class SubprocVecArDrone:
    def __init__(self, num_workers: int, envs_per_worker: int, seed: int = 0, env_kwargs: dict | None = None):
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        self.num_envs = num_workers * envs_per_worker
        self._k = envs_per_worker
        self._conns = []
        self._procs = []
        for w in range(num_workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, envs_per_worker, seed + w * envs_per_worker,
                                                  env_kwargs or {}), daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)

    def reset(self) -> np.ndarray:
        for c in self._conns:
            c.send(("reset", None))
        return np.concatenate([c.recv() for c in self._conns])

    def step(self, actions: np.ndarray):
        k = self._k
        for w, c in enumerate(self._conns):
            c.send(("step", actions[w * k:(w + 1) * k]))
        parts = [c.recv() for c in self._conns]
        obs = np.concatenate([p[0] for p in parts])
        infos: dict[str, Any] = {key: np.concatenate([p[4][key] for p in parts]) for key in parts[0][4]}
        return (obs, np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]),
                np.concatenate([p[3] for p in parts]), infos)

    def close(self) -> None:
        for c in self._conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()


def step_and_store(vec, obs: np.ndarray, actions: np.ndarray, buffer, labels=None, expert=None):
    """Step the environments and store the transitions in ``buffer`` (training.sac.ReplayBuffer:
    the true last observation of an episode that ended, not the next episode's first); the
    expert's episodes (training.imitation.ExpertLabels) end with them.  Where the buffer's rows
    are wider than the observation (an asymmetric critic), each row also gets its episode's
    privileged values (``vec.privileged``, read before the step: a new episode draws new ones).
    Returns the next observations, rewards, terminations, truncations and their union."""
    privileged = vec.privileged.copy() if buffer.obs_size > obs.shape[1] else None
    next_obs, rew, term, trunc, infos = vec.step(actions)
    done = term | trunc
    real_next = next_obs.copy()
    if done.any():
        real_next[done] = infos["final_obs"][done]
        if expert is not None:
            expert.episodes_ended(done)
    if privileged is not None:
        obs, real_next = np.hstack([obs, privileged]), np.hstack([real_next, privileged])
    buffer.add(obs, actions, rew, real_next, term, labels)
    return next_obs, rew, term, trunc, done
