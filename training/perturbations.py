"""What the real world does to a controller that the nominal model does not: sensor noise,
action latency, lost commands, wind and gusts, and model error, fixed per episode or drawn
per episode from a seeded domain-randomisation config.

:class:`Perturbations` is one episode's set (a reset option of the environment);
:class:`DomainRandomization` draws one per episode from ranges (reproducible from the env's
seed).  Model error (mass, inertia, per-motor thrust, motor lag) goes through
:class:`flightsim.model.ModelOptions`, the model's own options.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from flightsim import constants as C
from flightsim.model import ModelOptions

NOISE_GROUPS = ("position_m", "velocity_mps", "attitude_rad", "rates_radps")


@dataclass(frozen=True)
class Perturbations:
    """One episode's perturbations; the defaults are none (the paper's nominal MDP)."""

    action_delay_steps: int = 0
    """The action given at step k reaches the motors at step k + this (the hold is the
    previous action; before the first, the start's hover)."""
    command_loss_probability: float = 0.0
    """Each step, the chance that the step's command is lost or late (a dropped datagram on a
    real link): the motors keep the previous step's command; the controller's previous action is
    still the one it sent (it cannot see the loss)."""
    observation_noise: dict = field(default_factory=dict)
    """Gaussian standard deviation per group (``NOISE_GROUPS``) added to what the controller
    sees; the physics is unaffected."""
    wind_force_ned_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant external force (a steady wind), NED newtons."""
    gust_std_n: float = 0.0
    """Gusts: a first-order (Ornstein-Uhlenbeck) random force per axis with this standard deviation..."""
    gust_time_constant_s: float = 1.0
    """...and this correlation time."""
    model_options: ModelOptions = field(default_factory=ModelOptions)

    @classmethod
    def from_dict(cls, values: dict | Perturbations | None) -> Perturbations:
        if values is None:
            return cls()
        if isinstance(values, Perturbations):
            return values.validated()
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown perturbation(s) {sorted(unknown)}; valid: {sorted(known)}")
        conv = dict(values)
        if "model_options" in conv:
            conv["model_options"] = ModelOptions.from_dict(conv["model_options"])
        if "wind_force_ned_n" in conv:
            conv["wind_force_ned_n"] = tuple(conv["wind_force_ned_n"])
        return replace(cls(), **conv).validated()

    def validated(self) -> Perturbations:
        if not isinstance(self.action_delay_steps, int) or isinstance(self.action_delay_steps, bool) \
                or not 0 <= self.action_delay_steps <= 20:
            raise ValueError(f"action_delay_steps must be an integer in [0, 20], got {self.action_delay_steps!r}")
        p = self.command_loss_probability
        if isinstance(p, bool) or not isinstance(p, int | float) or not 0 <= p < 1:
            raise ValueError(f"command_loss_probability must be in [0, 1), got {p!r}")
        unknown = set(self.observation_noise) - set(NOISE_GROUPS)
        if unknown:
            raise ValueError(f"unknown observation noise group(s) {sorted(unknown)}; valid: {list(NOISE_GROUPS)}")
        for k, v in self.observation_noise.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"observation noise {k} must be a finite number >= 0, got {v}")
        if len(self.wind_force_ned_n) != 3 or not all(math.isfinite(v) for v in self.wind_force_ned_n):
            raise ValueError(f"wind_force_ned_n must be 3 finite values, got {self.wind_force_ned_n}")
        if not (math.isfinite(self.gust_std_n) and self.gust_std_n >= 0):
            raise ValueError(f"gust_std_n must be >= 0, got {self.gust_std_n}")
        if not (math.isfinite(self.gust_time_constant_s) and self.gust_time_constant_s > 0):
            raise ValueError(f"gust_time_constant_s must be > 0, got {self.gust_time_constant_s}")
        self.model_options.validated()
        return self

    @property
    def nominal(self) -> bool:
        return self == Perturbations()


def _range(name: str, v) -> tuple[float, float]:
    lo, hi = (float(x) for x in v)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"domain randomisation {name} must be a [low, high] range, got {v}")
    return lo, hi


@dataclass(frozen=True)
class DomainRandomization:
    """Ranges to draw one episode's :class:`Perturbations` from (uniform; a draw per episode)."""

    probability: float = 1.0
    """Share of episodes perturbed at all (the rest are nominal)."""
    mass_scale: tuple[float, float] = (1.0, 1.0)
    inertia_scale: tuple[float, float] = (1.0, 1.0)
    motor_thrust_scale: tuple[float, float] = (1.0, 1.0)
    """Per motor, drawn independently."""
    literature_fits_probability: float = 0.0
    """Share of episodes whose four motors take the identification's four thrust fits (shuffled)."""
    motor_time_constant_s: tuple[float, float] = (0.0, 0.0)
    action_delay_steps: tuple[int, int] = (0, 0)
    """Inclusive integer range."""
    command_loss_probability: tuple[float, float] = (0.0, 0.0)
    wind_force_n: tuple[float, float] = (0.0, 0.0)
    """Magnitude of a horizontal steady wind force, random direction."""
    gust_std_n: tuple[float, float] = (0.0, 0.0)
    position_noise_m: tuple[float, float] = (0.0, 0.0)
    velocity_noise_mps: tuple[float, float] = (0.0, 0.0)
    attitude_noise_rad: tuple[float, float] = (0.0, 0.0)
    rates_noise_radps: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_dict(cls, values: dict | DomainRandomization | None) -> DomainRandomization | None:
        if values is None or isinstance(values, DomainRandomization):
            return values
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown domain randomisation field(s) {sorted(unknown)}; valid: {sorted(known)}")
        conv = {}
        for k, v in values.items():
            if k in ("probability", "literature_fits_probability"):
                if not (isinstance(v, int | float) and 0 <= v <= 1):
                    raise ValueError(f"domain randomisation {k} must be in [0, 1], got {v!r}")
                conv[k] = float(v)
            elif k == "action_delay_steps":
                lo, hi = _range(k, v)
                if lo < 0 or lo != int(lo) or hi != int(hi):
                    raise ValueError(f"action_delay_steps must be a [low, high] range of integers >= 0, got {v}")
                conv[k] = (int(lo), int(hi))
            else:
                lo, hi = _range(k, v)
                if k == "command_loss_probability" and hi >= 1:
                    raise ValueError(f"command_loss_probability must be a range in [0, 1), got {v}")
                if lo < 0:
                    raise ValueError(f"domain randomisation {k} must be >= 0, got {v}")
                conv[k] = (lo, hi)
        return replace(cls(), **conv)

    def sample(self, rng: np.random.Generator) -> Perturbations:
        if rng.random() >= self.probability:
            return Perturbations()

        def u(r):
            return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])

        fits = None
        if self.literature_fits_probability > 0 and rng.random() < self.literature_fits_probability:
            fits = tuple(C.PER_MOTOR_THRUST_FITS[i] for i in rng.permutation(4))
        ix, iy, iz = (u(self.inertia_scale) for _ in range(3))
        jx, jy, jz = (s * i for s, i in zip((ix, iy, iz), C.INERTIA_KGM2, strict=True))
        iz = min(iz, 0.98 * (jx + jy) / C.INERTIA_KGM2[2])  # a physical body: Izz <= Ixx + Iyy
        model = ModelOptions(
            motor_time_constant_s=u(self.motor_time_constant_s),
            mass_scale=u(self.mass_scale),
            inertia_scale=(ix, iy, iz),
            thrust_scale=tuple(u(self.motor_thrust_scale) for _ in range(4)),
            thrust_fits=fits,
        )
        wind = u(self.wind_force_n)
        heading = float(rng.uniform(-math.pi, math.pi))
        noise = {"position_m": u(self.position_noise_m), "velocity_mps": u(self.velocity_noise_mps),
                 "attitude_rad": u(self.attitude_noise_rad), "rates_radps": u(self.rates_noise_radps)}
        return Perturbations(
            action_delay_steps=int(rng.integers(self.action_delay_steps[0], self.action_delay_steps[1] + 1)),
            command_loss_probability=u(self.command_loss_probability),
            observation_noise={k: v for k, v in noise.items() if v > 0},
            wind_force_ned_n=(wind * math.cos(heading), wind * math.sin(heading), 0.0),
            gust_std_n=u(self.gust_std_n),
            model_options=model,
        )


class Gusts:
    """Ornstein-Uhlenbeck force, stepped once per control period."""

    def __init__(self, std_n: float, time_constant_s: float, rng: np.random.Generator, dt: float = C.CONTROL_DT_S):
        self.std = std_n
        self.decay = math.exp(-dt / time_constant_s)
        self.rng = rng
        self.force = rng.normal(0.0, std_n, 3) if std_n > 0 else np.zeros(3)
        self.force[2] *= 0.5  # vertical gusts are weaker

    def step(self) -> np.ndarray:
        if self.std > 0:
            shock = self.rng.normal(0.0, self.std * math.sqrt(1 - self.decay ** 2), 3)
            shock[2] *= 0.5
            self.force = self.decay * self.force + shock
        return self.force


class CommandLink:
    """One episode's link from the controller to the motors (:class:`Perturbations`' action
    delay and lost commands): :meth:`send` takes the action sent and returns the one flown."""

    def __init__(self, perturbations: Perturbations, rng: np.random.Generator):
        hover = [0.0] * 4
        self._delayed = [hover] * perturbations.action_delay_steps
        self._last_flown = hover
        self._loss = perturbations.command_loss_probability
        self._rng = rng
        self.active = bool(self._delayed) or self._loss > 0
        """False: every action flies as sent (send is the identity)."""

    def send(self, action):
        flown = action
        if self._delayed:  # latency: this step's motors get the action of delay steps ago
            self._delayed.append(action)
            flown = self._delayed.pop(0)
        if self._loss > 0 and self._rng.random() < self._loss:  # lost: the motors hold the last command
            flown = self._last_flown
        self._last_flown = flown
        return flown


def wind_force(perturbations: Perturbations, gusts: Gusts | None) -> np.ndarray | None:
    """This step's external force (NED N) of the steady wind and the gusts (stepping them);
    None where there is neither (the model options' own force stays)."""
    if gusts is None and perturbations.wind_force_ned_n == (0.0, 0.0, 0.0):
        return None
    force = np.asarray(perturbations.wind_force_ned_n, dtype=np.float64)
    return force + gusts.step() if gusts is not None else force


def observed_state(noise: dict, rng: np.random.Generator, pos, vel, rates, euler):
    """What the controller sees of (position, velocity, rates, (roll, pitch, yaw)): the state
    with :class:`Perturbations`' observation noise added per group (none drawn when ``noise``
    is empty)."""
    if not noise:
        return pos, vel, rates, euler
    pos = np.asarray(pos) + rng.normal(0.0, noise.get("position_m", 0.0), 3)
    vel = np.asarray(vel) + rng.normal(0.0, noise.get("velocity_mps", 0.0), 3)
    rates = np.asarray(rates) + rng.normal(0.0, noise.get("rates_radps", 0.0), 3)
    att = noise.get("attitude_rad", 0.0)
    if att > 0:
        euler = tuple(a + rng.normal(0.0, att) for a in euler)
    return pos, vel, rates, euler


DR_PRESETS: dict[str, DomainRandomization | None] = {
    "none": None,
    # the model errors and latencies a controller must fly through (issue #11's): mass and
    # inertia +-20 %, motors -15..0 %, sometimes the identification's other thrust fits, motor lag
    # to 50 ms, an action delay of up to one step, wind to 0.3 N, light gusts, sensor noise; half
    # the episodes nominal.  (A harsher set -- delay to 2 steps, lag to 60 ms, motors to -20 %,
    # 80 % perturbed -- crashed the PID in half its episodes and SAC learned nothing in 200k steps.)
    "general": DomainRandomization(
        probability=0.5, mass_scale=(0.8, 1.2), inertia_scale=(0.8, 1.2), motor_thrust_scale=(0.85, 1.0),
        literature_fits_probability=0.1, motor_time_constant_s=(0.0, 0.05), action_delay_steps=(0, 1),
        wind_force_n=(0.0, 0.3), gust_std_n=(0.0, 0.05), position_noise_m=(0.0, 0.01),
        velocity_noise_mps=(0.0, 0.03), attitude_noise_rad=(0.0, 0.01), rates_noise_radps=(0.0, 0.05)),
    # issue #23's: the latencies a learned controller with memory of its commands must beat --
    # an action delay of 0-3 steps (0-150 ms) -- and mass +-40 %, with the general set's other
    # errors; a fifth of the episodes nominal
    "delay": DomainRandomization(
        probability=0.8, mass_scale=(0.6, 1.4), inertia_scale=(0.8, 1.2), motor_thrust_scale=(0.85, 1.0),
        literature_fits_probability=0.1, motor_time_constant_s=(0.0, 0.05), action_delay_steps=(0, 3),
        wind_force_n=(0.0, 0.3), gust_std_n=(0.0, 0.05), position_noise_m=(0.0, 0.01),
        velocity_noise_mps=(0.0, 0.03), attitude_noise_rad=(0.0, 0.01), rates_noise_radps=(0.0, 0.05)),
    # a lossy control link: each step's command lost (the motors hold the last one) with a
    # chance drawn per episode up to 30 % -- 5 % loss on each of the four legs of the MAVLink
    # loop (simulator -> firmware -> companion -> firmware -> simulator) is ~19 % of the steps;
    # a quarter of the episodes loss-free.  Measured (12-15): the shipped recipe trained with it
    # was no more robust to lost commands (0.09-0.10 m on replayed SITL drop patterns) and less
    # precise (0.226 m mean on the 216); the companion's plan is what fixed the lossy link.
    "lossy_link": DomainRandomization(probability=0.75, command_loss_probability=(0.0, 0.3)),
}
"""Named domain-randomisation configs (SACConfig.domain_randomization)."""
