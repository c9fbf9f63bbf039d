"""``ArDroneGoToTarget-v0`` on the vectorised twin (flightsim/twin.py): a
``gymnasium.vector.VectorEnv`` (arrays in, arrays out), registered as ``ArDroneGoToTargetTwin-v0``
(``gymnasium.make_vec("training:ArDroneGoToTargetTwin-v0", num_envs=N)``).

What it shares with training/env.py, from the same definitions: the episode draw
(training.env.EpisodeDraws: both tasks, the start distributions, moving targets, target yaw,
the reset options, the perturbations and their domain randomisation, drawn per vehicle), the
command link (action delay, lost commands), the wind and gusts and the observation noise of
training.perturbations, the action->PWM map, the observation (one
policy.observation.ObservationBuilder per vehicle, either layout), the rewards
(training.rewards), the crash rule (a floor strike after being airborne) and ``info``'s distance
and evaluation return.  Vehicle i draws from its own generator, seeded ``seed + i`` by
``reset(seed=seed)`` (a SyncVectorEnv of ArDroneGoToTarget-v0's seeding), so vehicle i flies the
episodes of that env reset with ``seed + i``.  Autoreset as Gymnasium 1.x defines it, either mode
(``autoreset_mode``): NEXT_STEP (the default) -- the step after an episode ended resets that
vehicle (a fresh draw), ignores its action and returns its first observation with reward 0 and
neither flag; SAME_STEP (what training stores: training.vec_env.step_and_store) -- the step that
ends an episode returns the next episode's first observation, the last one in
``info["final_obs"]`` (rows of the vehicles that ended, ``info["_final_obs"]`` true there).

reset options: ArDroneGoToTarget-v0's reset options (for every vehicle), ``start_states`` (one
VehicleState per vehicle) and ``vehicles`` (one dict of reset options per vehicle).

Batched: the physics (compiled kernels), the observations (policy.observation's
BatchObservationBuilder), the rewards and the termination.  Per vehicle in Python: what draws from
a vehicle's own generator (a new episode, the command link's delay and losses, observation
noise, gusts) and a moving target's next point.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from flightsim import constants as C
from flightsim.frames import rotation_rows_from_euler
from flightsim.model import ModelOptions
from flightsim.paper import EPISODE_STEPS, TERMINATION_DISTANCE_M
from flightsim.paper import TARGET_NED as PAPER_TARGET_NED
from flightsim.twin import Twin
from policy.observation import BatchObservationBuilder
from training.env import EpisodeDraws, eval_return_step
from training.perturbations import CommandLink, DomainRandomization, Perturbations, observed_state, wind_force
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

    @property
    def target_velocity_ned(self) -> np.ndarray | None:
        return self._env.target_velocity_ned(self._i)


PRIVILEGED_VALUES = ("mass_scale", "inertia_scale_x", "inertia_scale_y", "inertia_scale_z", "thrust_scale_front_left",
                     "thrust_scale_front_right", "thrust_scale_rear_left", "thrust_scale_rear_right",
                     "motor_time_constant_s", "action_delay_steps", "wind_north_n", "wind_east_n", "wind_down_n",
                     "command_loss_probability")
"""An episode's model errors and link, as the asymmetric critic sees them (issue #23): the
domain randomisation's draws, one value each (the motors in flightsim.constants' order)."""


def privileged_values(model_options, perturbations: Perturbations) -> list[float]:
    """PRIVILEGED_VALUES of one episode (its model options and perturbations)."""
    m = ModelOptions.from_dict(model_options) if not isinstance(model_options, ModelOptions) else model_options
    wind = perturbations.wind_force_ned_n
    return [m.mass_scale, *m.inertia_scale, *m.thrust_scale, m.motor_time_constant_s,
            float(perturbations.action_delay_steps), *wind, perturbations.command_loss_probability]


class TwinGoToTargetVectorEnv(gym.vector.VectorEnv, EpisodeDraws):
    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 64, target_ned=PAPER_TARGET_NED, max_steps: int = EPISODE_STEPS,
                 termination_distance_m: float = TERMINATION_DISTANCE_M,
                 model_options: dict | ModelOptions | None = None, reward_fn: str = "paper",
                 reward_weights: dict | RewardWeights | None = None, observation: str = "paper",
                 perturbations: dict | Perturbations | None = None,
                 domain_randomization: dict | DomainRandomization | None = None, start_distribution: str = "paper",
                 task: str = "paper", autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP):
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self._same_step = mode is AutoresetMode.SAME_STEP
        if reward_fn not in REWARDS:
            raise ValueError(f"unknown reward_fn {reward_fn!r}; valid: {sorted(REWARDS)}")
        self._configure_episodes(target_ned, max_steps, termination_distance_m, model_options, perturbations,
                                 domain_randomization, start_distribution, task)
        self.num_envs = n = int(num_envs)
        self.builder = BatchObservationBuilder(observation, n)
        size = self.builder.size
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)
        self._reward = REWARDS[reward_fn]
        self._weights = reward_weights if isinstance(reward_weights, RewardWeights) else \
            RewardWeights(**(reward_weights or {}))
        self._heading_term = reward_fn == "general"
        self.twin = Twin(n)
        self.target_ned = np.tile(self._default_target, (n, 1))
        self.target_yaw_rad = np.zeros(n)
        self.max_steps = np.full(n, self._default_max_steps)
        self.termination_distance_m = np.full(n, self._default_term)
        self.steps = np.zeros(n, dtype=np.int64)
        self.airborne = np.ones(n, dtype=bool)
        self._autoreset = np.zeros(n, dtype=bool)
        self.obs = np.zeros((n, size), dtype=np.float32)
        self.perturbations = [self._default_perturbations] * n
        """Per vehicle, its episode's training.perturbations.Perturbations."""
        self.privileged = np.zeros((n, len(PRIVILEGED_VALUES)), dtype=np.float32)
        """Per vehicle, its episode's PRIVILEGED_VALUES: what an asymmetric critic sees beside the
        observation (SACConfig.privileged_critic); no controller flies from them."""
        self._rngs: list[np.random.Generator] = []
        self._links = [CommandLink(Perturbations(), None)] * n
        self._gusts: list = [None] * n
        self._paths: list = [None] * n
        self._path_vels: list = [None] * n
        self._linked = np.zeros(n, dtype=bool)  # a delay or lost commands
        self._windy = np.zeros(n, dtype=bool)  # wind or gusts
        self._noisy = np.zeros(n, dtype=bool)
        self._moving = np.zeros(n, dtype=bool)
        self.setpoints = [_Setpoint(self, i) for i in range(n)]
        """Per vehicle, what an agent reads from ``env.unwrapped`` (PidAgent.act's ``envs``)."""

    @property
    def envs(self) -> list[_Setpoint]:
        """:attr:`setpoints` under training.vec_env.VecArDrone's name (the demonstrator reads them)."""
        return self.setpoints

    def target_velocity_ned(self, i: int) -> np.ndarray | None:
        """Vehicle i's moving target's velocity where its path gave one (the PID's feed-forward)."""
        vel = self._path_vels[i]
        return None if vel is None else vel[min(self.steps[i], len(vel) - 1)]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """See the module docstring for the options."""
        if seed is not None or not self._rngs:
            self._rngs = [gym.utils.seeding.np_random(None if seed is None else seed + i)[0]
                          for i in range(self.num_envs)]
        common = dict(options or {})
        starts, each = common.pop("start_states", None), common.pop("vehicles", None)
        per = [dict(common) for _ in range(self.num_envs)]
        for i, opts in enumerate(per):
            if starts is not None:
                opts["start_state"] = starts[i]
            if each is not None:
                opts.update(each[i])
        self._reset(np.arange(self.num_envs), per)
        self._autoreset[:] = False
        return self.obs.copy(), {"distance_m": self._distance()}

    def _reset(self, index: np.ndarray, options: list | None = None) -> None:
        eps = [self.draw_episode(self._rngs[i], None if options is None else options[k]) for k, i in enumerate(index)]
        self.twin.reset_states(index, [e.start for e in eps], [e.model_options for e in eps])
        for e, i in zip(eps, index, strict=True):
            pert = e.perturbations
            self.target_ned[i], self._paths[i], self._path_vels[i] = e.target, e.path, e.path_velocity
            self.max_steps[i], self.termination_distance_m[i] = e.max_steps, e.termination_distance_m
            self.perturbations[i], self._gusts[i] = pert, e.gusts
            self._links[i] = CommandLink(pert, self._rngs[i])
            self._linked[i], self._noisy[i] = self._links[i].active, bool(pert.observation_noise)
            self._windy[i] = e.gusts is not None or pert.wind_force_ned_n != (0.0, 0.0, 0.0)
            self._moving[i] = e.path is not None
            self.privileged[i] = privileged_values(e.model_options, pert)
        self.builder.reset(index)
        self._apply_wind(index[self._windy[index]])
        self.steps[index] = 0
        _, euler, clearance = self.twin.attitude()
        self.airborne[index] = clearance[index] > 0.0
        yaw = euler[index, 2]
        self.target_yaw_rad[index] = [y if e.target_yaw_rad is None else e.target_yaw_rad
                                      for y, e in zip(yaw, eps, strict=True)]
        self._observe(index)

    def _apply_wind(self, index) -> None:
        for i in index:
            self.twin.external_force[:, i] = wind_force(self.perturbations[i], self._gusts[i])

    def _observe(self, index, attitude=None) -> None:
        """The observations of the vehicles ``index`` (what each sees: with its noise, if any);
        ``attitude``: the twin's :meth:`~flightsim.twin.Twin.attitude` of this state, if computed."""
        t = self.twin
        pos, vel, rates = t.pos.T[index], t.vel.T[index], t.rates.T[index]
        rot, euler, _ = attitude or t.attitude()
        euler, rot = euler[index], rot[index]
        for j in np.nonzero(self._noisy[index])[0]:
            i = index[j]
            p, v, w, e = observed_state(self.perturbations[i].observation_noise, self._rngs[i], pos[j], vel[j],
                                        rates[j], tuple(euler[j]))
            pos[j], vel[j], rates[j], euler[j] = p, v, w, e
            rot[j] = rotation_rows_from_euler(*e)
        target_vel = None
        moving = np.nonzero(self._moving[index])[0]
        if len(moving):
            target_vel = np.zeros((len(index), 3))
            for j in moving:
                v = self.target_velocity_ned(index[j])
                if v is not None:
                    target_vel[j] = v
        self.obs[index] = self.builder.observe(index, pos, self.target_ned[index], rot, rates, vel, euler[:, 2],
                                               target_vel, self.target_yaw_rad[index])

    def _distance(self) -> np.ndarray:
        return np.linalg.norm(self.twin.pos.T - self.target_ned, axis=1)

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 4)
        if not np.all(np.isfinite(a)):
            raise ValueError("actions contain NaN or infinity")
        a = np.clip(a, -1.0, 1.0)
        restart = np.nonzero(self._autoreset)[0]
        live = np.nonzero(~self._autoreset)[0]
        flown = a.copy()
        for i in np.nonzero(self._linked & ~self._autoreset)[0]:
            flown[i] = self._links[i].send(a[i].copy())
        pwm = C.action_to_pwm(flown)
        pwm[restart] = self.twin.pwm.T[restart]  # ignored: these vehicles are reset below
        self.twin.step(pwm)
        self.steps += 1
        change = self._weights.action_change * ((a - self.builder.previous_action) ** 2).sum(1) \
            if self._weights.action_change else 0.0
        self.builder.applied(live, a[live])
        self._apply_wind(np.nonzero(self._windy & ~self._autoreset)[0])
        for i in np.nonzero(self._moving & ~self._autoreset)[0]:
            self.target_ned[i] = self._paths[i][min(self.steps[i], len(self._paths[i]) - 1)]
        d = self._distance()
        attitude = self.twin.attitude()
        on_ground = attitude[2] <= 0.0
        crashed = on_ground & self.airborne
        self.airborne |= ~on_ground
        terminated = (d > self.termination_distance_m) | crashed
        truncated = ~terminated & (self.steps >= self.max_steps)
        rates = self.twin.rates
        reward = self._reward(d, rates[0], rates[1], rates[2], self._weights)  # every reward takes arrays
        if self._heading_term:
            reward = reward - self._weights.heading * (1.0 - np.cos(self.target_yaw_rad - attitude[1][:, 2]))
        reward = reward - change
        self._observe(live, attitude)
        if len(restart):
            self._reset(restart)
            d[restart] = self._distance()[restart]
        reward = np.asarray(reward, dtype=np.float64)
        reward[restart], terminated[restart], truncated[restart], crashed[restart] = 0.0, False, False, False
        ended = terminated | truncated
        info = {"distance_m": d, "eval_return": eval_return_step(d), "crashed": crashed}
        if self._same_step:
            info["final_obs"] = np.where(ended[:, None], self.obs, 0.0).astype(np.float32)
            info["_final_obs"] = ended
            if ended.any():
                self._reset(np.nonzero(ended)[0])
        else:
            self._autoreset = ended
        return self.obs.copy(), reward, terminated, truncated, info
