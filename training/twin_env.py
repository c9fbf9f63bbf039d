"""``ArDroneGoToTarget-v0``'s paper task on the vectorised twin (flightsim/twin.py): a
``gymnasium.vector.VectorEnv`` (arrays in, arrays out), registered as ``ArDroneGoToTargetTwin-v0``
(``gymnasium.make_vec("training:ArDroneGoToTargetTwin-v0", num_envs=N)``).

What it shares with training/env.py, from the same definitions: the start distribution
(``sample_paper_start``), the target, episode and termination distance (flightsim.paper), the
action->PWM map, the observation (one policy.observation.ObservationBuilder per vehicle, either
layout), the rewards (training.rewards), the crash rule (a floor strike after being airborne) and
``info``'s distance and evaluation return.  Autoreset is Gymnasium 1.x's default, NEXT_STEP: the
step after an episode ended resets that vehicle, ignores its action and returns its first
observation with reward 0 and neither flag.

Not yet here (the next step of issue 24): the general task, the perturbations (the twin takes
model options per vehicle; delay, lost commands, noise and gusts are not wired), moving targets,
and a batched observation (the builders are stepped in a loop over vehicles; the physics is not).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from flightsim import constants as C
from flightsim.paper import EPISODE_STEPS, TERMINATION_DISTANCE_M
from flightsim.paper import TARGET_NED as PAPER_TARGET_NED
from flightsim.twin import Twin
from policy.observation import ObservationBuilder
from training.env import eval_return_step, sample_paper_start
from training.rewards import REWARDS, RewardWeights


class _Setpoint:
    """One vehicle's setpoint, as an agent reads it from ``env.unwrapped`` (the PID does)."""

    def __init__(self, env: TwinGoToTargetVectorEnv, i: int):
        self.unwrapped, self._env, self._i = self, env, i

    @property
    def target_ned(self) -> np.ndarray:
        return self._env.target_ned[self._i].copy()

    @property
    def target_yaw_rad(self) -> float:
        return float(self._env.target_yaw_rad[self._i])

    target_velocity_ned = None


class TwinGoToTargetVectorEnv(gym.vector.VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 64, target_ned=PAPER_TARGET_NED, max_steps: int = EPISODE_STEPS,
                 termination_distance_m: float = TERMINATION_DISTANCE_M, reward_fn: str = "paper",
                 reward_weights: dict | RewardWeights | None = None, observation: str = "paper"):
        if reward_fn not in REWARDS:
            raise ValueError(f"unknown reward_fn {reward_fn!r}; valid: {sorted(REWARDS)}")
        self.num_envs = n = int(num_envs)
        self.builders = [ObservationBuilder(observation) for _ in range(n)]
        size = self.builders[0].size
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)
        self._reward = REWARDS[reward_fn]
        self._weights = reward_weights if isinstance(reward_weights, RewardWeights) else \
            RewardWeights(**(reward_weights or {}))
        self._heading_term = reward_fn == "general"
        self._default_target = np.asarray(target_ned, dtype=np.float64)
        self.max_steps, self.termination_distance_m = int(max_steps), float(termination_distance_m)
        self.twin = Twin(n)
        self.target_ned = np.tile(self._default_target, (n, 1))
        self.target_yaw_rad = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self.airborne = np.ones(n, dtype=bool)
        self._autoreset = np.zeros(n, dtype=bool)
        self.obs = np.zeros((n, size), dtype=np.float32)
        self.setpoints = [_Setpoint(self, i) for i in range(n)]
        """Per vehicle, what an agent reads from ``env.unwrapped`` (PidAgent.act's ``envs``)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``options["start_states"]``: one flightsim.model.VehicleState per vehicle (default:
        the paper's start distribution, drawn per vehicle)."""
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        starts = (options or {}).get("start_states")
        self._reset(np.arange(self.num_envs), starts)
        self._autoreset[:] = False
        return self.obs.copy(), {"distance_m": self._distance()}

    def _reset(self, index: np.ndarray, starts=None) -> None:
        if starts is None:
            starts = [sample_paper_start(self.np_random) for _ in index]
        self.twin.reset_states(index, starts)
        self.target_ned[index] = self._default_target
        self.steps[index] = 0
        self.airborne[index] = self.twin.ground_clearance_m()[index] > 0.0
        self.target_yaw_rad[index] = self.twin.euler()[index, 2]
        for i in index:
            self.builders[i].reset()
        self._observe(index)

    def _observe(self, index) -> None:
        t = self.twin
        rot, euler = t.rotation(), t.euler()
        pos, vel, rates = t.pos.T, t.vel.T, t.rates.T
        for i in index:
            self.obs[i] = self.builders[i].observe(pos[i], self.target_ned[i], rot[i], rates[i], vel[i], euler[i, 2],
                                                   None, self.target_yaw_rad[i])

    def _distance(self) -> np.ndarray:
        return np.linalg.norm(self.twin.pos.T - self.target_ned, axis=1)

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 4)
        if not np.all(np.isfinite(a)):
            raise ValueError("actions contain NaN or infinity")
        a = np.clip(a, -1.0, 1.0)
        restart = np.nonzero(self._autoreset)[0]
        live = np.nonzero(~self._autoreset)[0]
        pwm = C.action_to_pwm(a)
        pwm[restart] = self.twin.pwm.T[restart]  # ignored: these vehicles are reset below
        self.twin.step(pwm)
        self.steps += 1
        for i in live:
            self.builders[i].applied(a[i])
        d = self._distance()
        on_ground = self.twin.on_ground()
        crashed = on_ground & self.airborne
        self.airborne |= ~on_ground
        terminated = (d > self.termination_distance_m) | crashed
        truncated = ~terminated & (self.steps >= self.max_steps)
        rates = self.twin.rates
        if self._reward is REWARDS["paper"]:  # plain arithmetic: it takes arrays
            reward = self._reward(d, rates[0], rates[1], rates[2], self._weights)
        else:
            reward = np.array([self._reward(d[i], *rates[:, i], self._weights) for i in range(self.num_envs)])
        if self._heading_term:
            reward = reward - self._weights.heading * (1.0 - np.cos(self.target_yaw_rad - self.twin.euler()[:, 2]))
        self._observe(live)
        if len(restart):
            self._reset(restart)
            d[restart] = self._distance()[restart]
        reward = np.asarray(reward, dtype=np.float64)
        reward[restart], terminated[restart], truncated[restart], crashed[restart] = 0.0, False, False, False
        self._autoreset = terminated | truncated
        info = {"distance_m": d, "eval_return": eval_return_step(d), "crashed": crashed}
        return self.obs.copy(), reward, terminated, truncated, info
