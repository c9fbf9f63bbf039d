"""The paper's MDP on the JSBSim AR.Drone: go to a (possibly moving) target.

Observation: :func:`policy.observation.build_observation` (22 values).
Action: 4 values in [-1, 1] -> PWM by :func:`flightsim.constants.action_to_pwm`; values
outside [-1, 1] are clipped (documented), NaN/inf raise ``ValueError``.
Reward (paper): 1.5 - |e| - 0.05|p| - 0.05|q| - 0.1|r|.
``info["eval_return"]``: the paper's evaluation return of the step, 4.0 - 1.25 |e|.
Termination: distance > 6.5 m, or a ground strike after being airborne (our scene has a
floor, the paper's had none).  Truncation: 250 steps (a time-out is not a terminal).
``info["termination"]``: "distance", "crash" or "timeout" on the last step, else None.

Beyond the paper (each a constructor argument or a reset option, all off by default):
``observation="general"`` (the 30-value layout of policy.observation), ``perturbations``
(training.perturbations.Perturbations: action delay, lost commands, observation noise per
group, wind and gusts, model error), ``domain_randomization`` (a DomainRandomization drawn per episode from
the env's seed), ``target_yaw_rad`` (default: the start heading, held),
``start_distribution="envelope"`` (see :func:`sample_envelope_start`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from flightsim import constants as C
from flightsim.frames import rotation_rows_from_euler
from flightsim.model import ArDroneModel, ModelOptions, VehicleState, euler_to_quaternion
from flightsim.paper import EPISODE_STEPS, PATHS, TERMINATION_DISTANCE_M, trajectory
from flightsim.paper import TARGET_NED as PAPER_TARGET_NED
from policy.observation import ObservationBuilder
from training.perturbations import CommandLink, DomainRandomization, Gusts, Perturbations, observed_state, wind_force
from training.rewards import REWARDS, RewardWeights

START_XY_VALUES = tuple(np.round(np.arange(-1.5, 1.5001, 0.5), 6))
START_Z_UP_VALUES = tuple(np.round(np.arange(1.2, 2.2001, 0.1), 6))
START_ANGLE_VALUES = (0.0, 0.16, -0.16, 0.31, -0.31, 0.47, -0.47, 0.63, -0.63, 0.78, -0.78)
_PAPER_START_CHOICES = np.array([len(START_XY_VALUES)] * 2 + [len(START_Z_UP_VALUES)] + [len(START_ANGLE_VALUES)] * 3)
"""How many values each of a paper start's draws (x, y, z, roll, pitch, yaw) picks from."""


def eval_return_step(distance: float) -> float:
    return 4.0 - 1.25 * distance


def start_state_zup(xyz_up, rpy_up) -> VehicleState:
    """A start state from the paper's z-up position and attitude, converted once to NED/FRD."""
    pos = C.zup_to_ned(xyz_up)
    roll, pitch, yaw = C.zup_euler_to_ned(*rpy_up)
    return VehicleState(
        position_ned_m=pos,
        quaternion_wxyz=euler_to_quaternion(roll, pitch, yaw),
        motor_pwm=np.full(4, C.HOVER_PWM),
    )


def sample_paper_start(rng: np.random.Generator, target_ned=None) -> VehicleState:
    """The paper's training start distribution (SPEC §3); its target is fixed (``target_ned`` unused)."""
    # rng.choice(values, size=k) draws rng.integers(0, len(values), k) and indexes; the six
    # draws in one call are the same stream (tests/test_env.py pins it) at a fifth of the cost.
    i = rng.integers(0, _PAPER_START_CHOICES).tolist()
    xy, z_up, angles = START_XY_VALUES, START_Z_UP_VALUES, START_ANGLE_VALUES
    return start_state_zup((xy[i[0]], xy[i[1]], z_up[i[2]]), (angles[i[3]], angles[i[4]], angles[i[5]]))


def sample_envelope_start(rng: np.random.Generator, target_ned=PAPER_TARGET_NED, position_m: float = 2.0,
                          tilt_rad: float = math.radians(60.0), speed_mps: float = 1.0,
                          rate_radps: float = 1.0, min_tilt_rad: float = 0.0) -> VehicleState:
    """A start anywhere in the envelope around the target: position within +-position_m per axis
    (kept above the ground), any heading, tilt from min_tilt_rad up to tilt_rad, velocity and
    body rates up to the given magnitudes in random directions, motors at hover."""
    t = np.asarray(target_ned, dtype=np.float64)
    pos = t + rng.uniform(-position_m, position_m, 3)
    pos[2] = min(pos[2], -0.5)
    yaw = rng.uniform(-math.pi, math.pi)
    low = (min_tilt_rad / tilt_rad) ** 2 if tilt_rad > 0 else 0.0
    tilt = tilt_rad * math.sqrt(low + (1 - low) * rng.random())
    axis = rng.uniform(-math.pi, math.pi)
    roll, pitch = tilt * math.cos(axis), tilt * math.sin(axis)

    def ball(r):
        v = rng.normal(size=3)
        return v / (np.linalg.norm(v) + 1e-12) * r * rng.random() ** (1 / 3)

    return VehicleState(position_ned_m=pos, velocity_ned_mps=ball(speed_mps),
                        quaternion_wxyz=euler_to_quaternion(roll, pitch, yaw), body_rates_radps=ball(rate_radps),
                        motor_pwm=np.full(4, C.HOVER_PWM))


START_DISTRIBUTIONS = {"paper": sample_paper_start, "envelope": sample_envelope_start}


PAPER_SHAPE_SHARE = 0.4
"""Of the general task's moving targets, the share that follows one of the paper's shapes (the
rest a smooth random path): the square's corners and the sine's climbs at 1.5 m/s (up to
~5 m/s^2 vertically) are manoeuvres a smooth path at a 0.3 rad climb never asks for."""


def paper_shape_path(rng: np.random.Generator, start_ned, steps: int, dt: float = C.CONTROL_DT_S):
    """One of the paper's paths (line, square, sine) at a random speed of 0.2-2 m/s, turned to
    a random heading and starting at ``start_ned`` (raised where it would dip below 0.8 m):
    (positions (steps + 1, 3), velocities (steps + 1, 3)), NED."""
    path = trajectory(PATHS[int(rng.integers(len(PATHS)))], float(rng.uniform(0.2, 2.0)), steps=steps, dt=dt)
    heading = rng.uniform(-math.pi, math.pi)
    c, s = math.cos(heading), math.sin(heading)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pos = (path.positions_ned - path.positions_ned[0]) @ turn.T + np.asarray(start_ned, dtype=np.float64)
    pos[:, 2] -= max(0.0, pos[:, 2].max() + 0.8)
    return pos, path.velocities_ned @ turn.T


def sample_general_task(rng: np.random.Generator, steps: int, dt: float = C.CONTROL_DT_S) -> dict:
    """One episode of the general training distribution (reset options): a target anywhere in
    the fence; half the starts the paper's kind around it (+-1.5 m, tilt to 45 deg, any heading,
    at rest; a fifth of them on the target, level: a yaw step at hover when a target yaw is
    drawn), 40 % anywhere in the envelope (+-2 m, any heading, tilt to 90 deg, velocity to
    2 m/s, rates to 3 rad/s), at least 1 m up, and 10 % tilted beyond 90 deg up to upside down
    (the same otherwise, 3-7 m up: room to turn over); half the time a moving target (a smooth
    random path at 0-2 m/s or, PAPER_SHAPE_SHARE of them, one of the paper's shapes, with its
    velocity), half the time a target yaw to turn to."""
    target = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), -rng.uniform(1.5, 3.5)])
    kind = rng.random()
    if kind < 0.1:  # on the target, level, at rest
        start = sample_envelope_start(rng, target, position_m=0.0, tilt_rad=0.0, speed_mps=0.0, rate_radps=0.0)
    elif kind < 0.5:  # the paper's starts, around this target
        offset = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5)])
        start = sample_envelope_start(rng, target + offset, position_m=0.0, tilt_rad=math.radians(45.0),
                                      speed_mps=0.0, rate_radps=0.0)
    elif kind < 0.9:  # the whole envelope
        start = sample_envelope_start(rng, target, position_m=2.0, tilt_rad=math.radians(90.0), speed_mps=2.0,
                                      rate_radps=3.0)
    else:  # turned over
        start = sample_envelope_start(rng, target, position_m=2.0, tilt_rad=math.pi, speed_mps=2.0,
                                      rate_radps=3.0, min_tilt_rad=math.radians(90.0))
        start.position_ned_m[2] = -rng.uniform(3.0, 7.0)
    start.position_ned_m[2] = min(start.position_ned_m[2], -1.0)  # room to recover above the ground
    opts: dict[str, Any] = {"start_state": start}
    moving = rng.random() < 0.5
    if moving and rng.random() < PAPER_SHAPE_SHARE:
        pos, vel = paper_shape_path(rng, target, steps, dt)
        opts["target_path_ned"] = pos
        opts["target_velocity_ned"] = vel
        opts["max_steps"] = steps
    elif moving:
        speed = rng.uniform(0.0, 2.0)
        heading, climb = rng.uniform(-math.pi, math.pi), rng.uniform(-0.3, 0.3)
        turn = rng.normal(0.0, 0.3)  # rad/s, slowly varying: a smooth path
        pos, vel = [target], []
        for _ in range(steps + 1):
            turn = 0.95 * turn + rng.normal(0.0, 0.05)
            heading += turn * dt
            v = speed * np.array([math.cos(heading) * math.cos(climb), math.sin(heading) * math.cos(climb),
                                  -math.sin(climb)])
            if pos[-1][2] > -0.8 and v[2] > 0 or pos[-1][2] < -4.0 and v[2] < 0:
                climb = -climb
                v[2] = -v[2]
            vel.append(v)
            pos.append(pos[-1] + v * dt)
        opts["target_path_ned"] = np.array(pos[:-1])
        opts["target_velocity_ned"] = np.array(vel)
        opts["max_steps"] = steps
    else:
        opts["target_ned"] = target
    if rng.random() < 0.5:
        opts["target_yaw_rad"] = float(rng.uniform(-math.pi, math.pi))
    return opts


TASKS = ("paper", "general")
_NOMINAL_MODEL = ModelOptions()


@dataclass
class Episode:
    """One episode drawn from reset options (:meth:`EpisodeDraws.draw_episode`)."""

    start: VehicleState
    target: np.ndarray
    path: np.ndarray | None
    path_velocity: np.ndarray | None
    max_steps: int
    termination_distance_m: float
    perturbations: Perturbations
    model_options: ModelOptions
    target_yaw_rad: float | None  # None: the start's heading
    gusts: Gusts | None


class EpisodeDraws:
    """The episode distribution of ArDroneGoToTarget-v0 and its reset options, one definition
    for it and its twin (training/twin_env.py)."""

    RESET_OPTIONS = frozenset({"start_state", "target_ned", "target_path_ned", "target_velocity_ned", "target_yaw_rad",
                               "model_options", "perturbations", "max_steps", "termination_distance_m"})

    def _configure_episodes(self, target_ned, max_steps, termination_distance_m, model_options, perturbations,
                            domain_randomization, start_distribution, task) -> None:
        self._default_perturbations = Perturbations.from_dict(perturbations)
        self._dr = DomainRandomization.from_dict(domain_randomization)
        if start_distribution not in START_DISTRIBUTIONS:
            raise ValueError(f"unknown start_distribution {start_distribution!r}; valid: {sorted(START_DISTRIBUTIONS)}")
        self._sample_start = START_DISTRIBUTIONS[start_distribution]
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid: {list(TASKS)}")
        self._task = task
        self.general_task_share = 1.0
        """task 'general': the probability that a reset draws the general task rather than the
        paper's (its starts around its target): a training curriculum sets it."""
        self._default_target = self._check_target(target_ned)
        self._default_max_steps, self._default_term = int(max_steps), float(termination_distance_m)
        self._default_model_options = ModelOptions.from_dict(model_options)

    @staticmethod
    def _check_target(t) -> np.ndarray:
        arr = np.asarray(t, dtype=np.float64)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"target must be 3 finite NED values, got {t}")
        return arr

    def draw_episode(self, rng: np.random.Generator, options: dict[str, Any] | None) -> Episode:
        options = dict(options or {})
        if self._task == "general" and "start_state" not in options and (
                self.general_task_share >= 1.0 or rng.random() < self.general_task_share):
            options = {**sample_general_task(rng, self._default_max_steps), **options}
        unknown = set(options) - self.RESET_OPTIONS
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; valid: {sorted(self.RESET_OPTIONS)}")
        model_opts = options.get("model_options", self._default_model_options)
        path = path_vel = None
        if options.get("target_path_ned") is not None:
            path = np.asarray(options["target_path_ned"], dtype=np.float64)
            if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2 or not np.all(np.isfinite(path)):
                raise ValueError("target_path_ned must be a (T>=2, 3) finite array")
            if options.get("target_velocity_ned") is not None:
                vel = np.asarray(options["target_velocity_ned"], dtype=np.float64)
                if vel.shape != path.shape or not np.all(np.isfinite(vel)):
                    raise ValueError("target_velocity_ned must match target_path_ned's shape and be finite")
                path_vel = vel
            target = path[0].copy()
            max_steps = int(options.get("max_steps", len(path) - 1))
        else:
            target = self._check_target(options["target_ned"]) if "target_ned" in options else self._default_target
            max_steps = int(options.get("max_steps", self._default_max_steps))
        term = float(options.get("termination_distance_m", self._default_term))
        start = options.get("start_state")
        if start is None:
            start = self._sample_start(rng, target)
        elif not isinstance(start, VehicleState):
            raise ValueError("start_state must be a flightsim.model.VehicleState")
        if "perturbations" in options:
            pert = Perturbations.from_dict(options["perturbations"])
        else:
            pert = self._dr.sample(rng) if self._dr is not None else self._default_perturbations
        if not pert.model_options == _NOMINAL_MODEL:
            model_opts = pert.model_options
        gusts = Gusts(pert.gust_std_n, pert.gust_time_constant_s, rng) if pert.gust_std_n > 0 else None
        yaw = options.get("target_yaw_rad")
        if yaw is not None and not math.isfinite(yaw):
            raise ValueError("target_yaw_rad must be finite")
        return Episode(start, target, path, path_vel, max_steps, term, pert, model_opts, yaw, gusts)


class ArDroneGoToTargetEnv(gym.Env, EpisodeDraws):
    """Fly the AR.Drone to a target with per-motor PWM.  See module docstring.

    reset options (all optional): ``start_state`` (VehicleState), ``target_ned`` (3,),
    ``target_path_ned`` ((T, 3) target position per step; the episode then lasts T-1
    steps unless ``max_steps`` says otherwise), ``target_velocity_ned`` (its velocity),
    ``target_yaw_rad``, ``model_options`` (dict or ModelOptions), ``perturbations`` (dict or
    Perturbations; its model_options win over ``model_options``), ``max_steps``,
    ``termination_distance_m``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        target_ned=PAPER_TARGET_NED,
        max_steps: int = EPISODE_STEPS,
        termination_distance_m: float = TERMINATION_DISTANCE_M,
        model_options: dict | ModelOptions | None = None,
        reward_fn: str = "paper",
        reward_weights: dict | RewardWeights | None = None,
        observation: str = "paper",
        perturbations: dict | Perturbations | None = None,
        domain_randomization: dict | DomainRandomization | None = None,
        start_distribution: str = "paper",
        task: str = "paper",
    ):
        self.builder = ObservationBuilder(observation)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.builder.size,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self._configure_episodes(target_ned, max_steps, termination_distance_m, model_options, perturbations,
                                 domain_randomization, start_distribution, task)
        if reward_fn not in REWARDS:
            raise ValueError(f"unknown reward_fn {reward_fn!r}; valid: {sorted(REWARDS)}")
        self._reward = REWARDS[reward_fn]
        self._reward_weights = reward_weights if isinstance(reward_weights, RewardWeights) else \
            RewardWeights(**(reward_weights or {}))
        self._heading_term = reward_fn == "general"
        self.model = ArDroneModel()
        self._prev_action = self.builder.previous_action  # the action last flown (shared with the builder)
        self.perturbations = self._default_perturbations
        self._link, self._gusts, self._target_yaw = CommandLink(Perturbations(), None), None, 0.0
        self._target = np.array(self._default_target)
        self._target_xyz = tuple(self._target.tolist())  # the observation's copy: float arithmetic, no numpy
        self._path = self._path_vel = None
        self._steps = 0
        self._max_steps, self._term = self._default_max_steps, self._default_term
        self._airborne, self._raw = True, ()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        ep = self.draw_episode(self.np_random, options)
        self._target, self._path, self._path_vel = ep.target, ep.path, ep.path_velocity
        self._target_xyz = tuple(self._target.tolist())
        self._max_steps, self._term = ep.max_steps, ep.termination_distance_m
        self.perturbations = pert = ep.perturbations
        self.model.reset_fast(ep.start, ep.model_options)
        self._raw = self.model.raw_state()  # the wind set below moves nothing before the next step
        self._airborne = not self.model.on_ground(self._raw)
        self._steps = 0
        self.builder.reset()
        self._link = CommandLink(pert, self.np_random)
        self._gusts = ep.gusts
        self._apply_wind()
        self._target_yaw = float(self._raw[8] if ep.target_yaw_rad is None else ep.target_yaw_rad)
        obs = self._observe()
        return obs.copy(), {"distance_m": self._distance()}

    def _apply_wind(self) -> None:
        force = wind_force(self.perturbations, self._gusts)
        if force is not None:
            self.model.set_external_force(force)

    def _observe(self) -> np.ndarray:
        s = self._raw
        pos, vel, rates, (roll, pitch, yaw) = observed_state(self.perturbations.observation_noise, self.np_random,
                                                             s[0:3], s[3:6], s[9:12], s[6:9])
        return self.builder.observe(pos, self._target_xyz, rotation_rows_from_euler(roll, pitch, yaw), rates, vel,
                                    yaw, self.target_velocity_ned, self._target_yaw)

    def _distance(self) -> float:
        s = self._raw
        t = self._target
        return math.sqrt((s[0] - t[0]) ** 2 + (s[1] - t[1]) ** 2 + (s[2] - t[2]) ** 2)

    def step(self, action):
        a = action.tolist() if isinstance(action, np.ndarray) else list(action)
        if len(a) != 4 or isinstance(a[0], list):
            raise ValueError(f"action must have shape (4,), got {np.shape(action)}")
        if not all(map(math.isfinite, a)):
            raise ValueError(f"action contains NaN or infinity: {a}")
        a = [-1.0 if v < -1.0 else 1.0 if v > 1.0 else v for v in a]  # min(max(v, -1), 1), without the calls
        flown = self._link.send(a)
        self.model.step_unchecked(C.action_to_pwm_values(flown))
        w_change = self._reward_weights.action_change
        change = w_change * sum((x - y) ** 2 for x, y in zip(a, self._prev_action.tolist(), strict=True)) \
            if w_change else 0.0
        self.builder.applied(a)  # the controller's previous action: what it sent (it cannot see the delay)
        self._steps += 1
        self._apply_wind()
        if self._path is not None:
            self._target = self._path[min(self._steps, len(self._path) - 1)]
            self._target_xyz = tuple(self._target.tolist())
        self._raw = s = self.model.raw_state()
        d = self._distance()
        on_ground = self.model.on_ground(s)
        crashed = on_ground and self._airborne
        if not on_ground:
            self._airborne = True
        terminated = d > self._term or crashed
        truncated = (not terminated) and self._steps >= self._max_steps
        reward = self._reward(d, s[9], s[10], s[11], self._reward_weights)
        if self._heading_term:
            reward -= self._reward_weights.heading * (1.0 - math.cos(self._target_yaw - s[8]))
        reward -= change
        ending = ("crash" if crashed else "distance") if terminated else ("timeout" if truncated else None)
        info = {"distance_m": d, "eval_return": eval_return_step(d), "crashed": crashed, "termination": ending}
        return self._observe().copy(), reward, terminated, truncated, info

    # convenience for evaluation/plots
    @property
    def target_ned(self) -> np.ndarray:
        return np.array(self._target)

    @property
    def target_yaw_rad(self) -> float:
        return self._target_yaw

    @property
    def target_velocity_ned(self) -> np.ndarray | None:
        """Target velocity of a moving target when the path gave one (the PID's feed-forward)."""
        if self._path_vel is None:
            return None
        return self._path_vel[min(self._steps, len(self._path_vel) - 1)]

    @property
    def pwm(self) -> np.ndarray:
        """The PWM of the action last given (with an action delay: not yet the motors')."""
        return C.action_to_pwm(self._prev_action.astype(np.float64))
