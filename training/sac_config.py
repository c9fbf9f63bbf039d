"""The SAC trainer's typed config (every knob, one docstring each) and its named recipes.

``SACConfig`` holds the algorithm's and the run's fields flat; everything about learning from a
demonstrator (DAgger from the PID, the cloning, the anchor) is its nested section
``SACConfig.imitation``, an :class:`ImitationConfig`.  A config loads from JSON-like values
(``SACConfig.from_dict``: ``uav train --config C.json``, a run's config.json, a sweep's trials)
over a named recipe's; the section is given nested (``{"imitation": {"rounds": 8}}``) or dotted
(``{"imitation.rounds": 8}``), and the flat names of configs written before the section
(``imitation_rounds``, ``demonstrations``, ``bc_weight``, ...: ``FLAT_IMITATION_KEYS``) still load.

Named recipes:
- ``fast`` (shipped): twin Q with target networks, automatic entropy temperature, a small
  batch of in-process environments and fewer updates per environment step, small deep
  critics (3 x 64).  Learns the task in under two minutes on 2 CPU cores.
- ``wide``: the same with (256, 256) critics and batch 512 (slower, a tighter hover).
- ``paper``: the paper's variant to reproduce it: a V network with a target V, twin Q, a
  fixed temperature, Adam lr 1e-4, batch 4000, buffer 1e6, one update per env step.
- ``general``: the default policy's: the learned controller for the whole envelope (issue #11),
  DAgger from the observation PID; it ends with the clone (SAC after it with a longer
  ``total_env_steps``).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field, fields

from firmware_bridge.pid_agents import BEST_CLASSICAL_COLLECTIVE_I, BEST_CLASSICAL_GAINS, BEST_CLASSICAL_POSITION_I
from policy.observation import HISTORY_STEPS, OBSERVATION_SIZES, observation_size
from training import SIMULATORS
from training.config_types import check_fields, jsonable, typed
from training.rewards import REWARDS, RewardWeights

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
"""The actor's log standard deviation is squashed into this range (CleanRL's bounds)."""


@dataclass
class ImitationConfig:
    """Learning from a demonstrator (training/imitation.py): DAgger before SAC, the anchor during it."""

    demonstrator: str = "none"
    """'none', 'pid' or 'observation_pid': before SAC the actor imitates a demonstrator by DAgger
    (training.imitation.imitate_expert) and those flights fill the replay buffer; it keeps labelling
    the states SAC visits while ``bc_weight`` is above 0.  'pid' is the firmware's cascaded PID
    (its labels depend on its integrators, which no observation holds); 'observation_pid' the
    same cascade flying from the 'general' observation alone, the observation's error integral
    in place of its integrators (firmware_bridge.pid_agents.ObservationPidAgent), so its labels
    are a function of what the actor sees; 'predictor_pid' that one behind a Smith predictor for
    ``expert_delay_steps`` of action delay (firmware_bridge.pid_agents.PredictorPidAgent: the
    'history' observation's sent actions flown forward on the rigid body), again a function of
    the observation; 'delay_pid' (the twin only) the predictor for each episode's own drawn
    delay (0: the observation PID alone), so the learner must tell the delay from what it sees
    (issue #23: one policy for every delay).  twin_q only."""
    expert_delay_steps: int = 1
    """'predictor_pid': the action delay (control steps) its predictor is built for."""
    expert_gains: dict = field(default_factory=dict)
    """The demonstrator's gains over the firmware's (firmware_bridge.controller.Gains fields,
    e.g. {"pos_p": [2.6, 2.6, 2.8]}); the firmware's own baseline keeps its defaults."""
    expert_fast_gains: dict = field(default_factory=dict)
    """'delay_pid': gains over ``expert_gains`` it flies in the episodes with no delay and motors
    no slower than ``expert_fast_max_lag_s`` (a stiffer attitude loop flies those better, and
    crashes under a delay or a 30 ms motor lag); {} = the same gains everywhere."""
    expert_fast_max_lag_s: float = 0.01
    """'delay_pid': the slowest motor time constant (s) ``expert_fast_gains`` are flown with."""
    expert_flip_without_predictor: bool = False
    """'delay_pid': states turned over (body z axis above the horizon) labelled by the observation
    PID whatever the drawn delay.  The flip back is full torque and least collective, which the
    predictors label differently from one delay to the next; a clone that must tell the delay
    in those rare states learned their average and fell (the dA clone: no upside-down recovery)."""
    expert_position_i: tuple[float, ...] = (1.0, 1.0, 0.0)
    """'observation_pid': the velocity command per m*s of the observation's position-error
    integral (north, east, down): its I term, which removes a steady offset under model error."""
    expert_collective_i: float = 0.8
    """'observation_pid': the collective's fractional change per m*s of the integral's down
    component (a mass estimate: the vertical I term)."""
    rounds: int = 5
    """DAgger rounds: the first flies the PID, the later ones the actor (its mean action); the
    PID labels every state either way."""
    env_steps_per_round: int = 40_000
    """Env steps (all envs together) flown in each DAgger round; they count as training env steps."""
    updates_per_round: int = 2_000
    """Behaviour-cloning minibatch steps after each round, on every label so far."""
    batch_size: int = 512
    """Minibatch size of the behaviour cloning."""
    lr: float = 1e-3
    """Adam learning rate of the behaviour cloning (the actor's mean)."""
    loss: str = "squared"
    """The cloning loss per motor: 'squared' ((tanh(mean) - a_PID)^2) or 'matching' (the
    matching loss of the tanh, log cosh(mean) - a_PID * mean: its gradient is tanh(mean) - a_PID
    without tanh's own slope, so labels at a motor's limit - the PID cutting or flooring a motor -
    still pull the actor's mean all the way out)."""
    final_lr: float | None = None
    """Each round's cloning anneals its learning rate from ``lr`` to this along a half cosine, so
    every round ends on a settled fit rather than on one noisy step at the full rate (None: constant)."""
    inverted_weight: float = 1.0
    """The cloning loss's weight of states tilted beyond 90 degrees over the others: they are
    ~0.4 % of the general task's flights, and the flip back (least collective, full torque) is
    unlike anything upright."""
    log_std: float | None = None
    """The behaviour cloning also fits the actor's (pre-tanh) log std to this value, so SAC starts
    exploring near the expert at a chosen width instead of the width the untrained log-std head
    happens to give (None: left as initialised)."""
    critic_warmup_updates: int = 10_000
    """After imitation: critic-only SAC updates on the flights so far, so the actor's first SAC
    steps follow a critic of the policy it is rather than a random one."""
    bc_weight: float = 0.0
    """The weight of |a - a_PID|^2 in the SAC actor's loss when SAC starts (TD3+BC's anchor),
    falling linearly to 0 over ``bc_decay_env_steps``."""
    bc_decay_env_steps: int = 300_000
    """Env steps after imitation over which ``bc_weight`` falls to 0."""

    def validate(self, cfg: SACConfig) -> None:
        """Ranges and choices, and what the demonstrator needs of ``cfg``; ValueError naming the field."""
        check_fields(self, "imitation.", {"demonstrator": DEMONSTRATORS, "loss": IMITATION_LOSSES},
               counts=("rounds", "env_steps_per_round", "batch_size", "bc_decay_env_steps"),
               positive=("lr", "inverted_weight"),
               non_negative=("updates_per_round", "critic_warmup_updates", "bc_weight", "expert_collective_i",
                             "expert_fast_max_lag_s"))
        if self.final_lr is not None and not (math.isfinite(self.final_lr) and 0 < self.final_lr <= self.lr):
            raise ValueError(f"imitation.final_lr must be a finite number in (0, imitation.lr={self.lr}], "
                             f"got {self.final_lr}")
        if self.log_std is not None and not LOG_STD_MIN <= self.log_std <= LOG_STD_MAX:
            raise ValueError(f"imitation.log_std must be in [{LOG_STD_MIN}, {LOG_STD_MAX}], got {self.log_std}")
        if len(self.expert_position_i) != 3 or any(not (math.isfinite(v) and v >= 0) for v in self.expert_position_i):
            raise ValueError(f"imitation.expert_position_i must be 3 finite numbers >= 0, got "
                             f"{list(self.expert_position_i)}")
        if self.demonstrator == "observation_pid" and cfg.observation not in ("general", "history"):
            raise ValueError(f"imitation.demonstrator 'observation_pid' flies from the 'general' observation (or "
                             f"'history', which begins with it), got observation {cfg.observation!r}")
        if self.demonstrator in ("predictor_pid", "delay_pid"):
            if cfg.observation != "history":
                raise ValueError(f"imitation.demonstrator {self.demonstrator!r} reads the sent actions of the "
                                 f"'history' observation, got observation {cfg.observation!r}")
            if self.demonstrator == "delay_pid" and cfg.simulator != "twin":
                raise ValueError("imitation.demonstrator 'delay_pid' reads each episode's drawn delay from the twin's "
                                 f"privileged values: it needs simulator 'twin', got {cfg.simulator!r}")
            dr = cfg.domain_randomization_config()
            if self.demonstrator == "delay_pid" and dr and dr.action_delay_steps[1] > HISTORY_STEPS + 1:
                raise ValueError(f"imitation.demonstrator 'delay_pid' predicts up to {HISTORY_STEPS + 1} steps of "
                                 f"delay (the sent actions the 'history' observation holds); the randomisation "
                                 f"draws up to {dr.action_delay_steps[1]}")
            from firmware_bridge.pid_agents import PredictorPidAgent

            PredictorPidAgent(self.expert_delay_steps)  # ValueError on a delay it cannot predict
        if self.demonstrator != "none" and cfg.variant != "twin_q":
            raise ValueError(f"imitation.demonstrator {self.demonstrator!r} needs variant 'twin_q', got "
                             f"{cfg.variant!r}")
        self.demonstrator_gains()
        self.demonstrator_gains(fast=True)

    def demonstrator_gains(self, fast: bool = False):
        """The PID demonstrator's firmware_bridge.controller.Gains (ValueError naming a bad field);
        ``fast``: 'delay_pid''s with no delay and fast motors (``expert_fast_gains`` over them)."""
        from firmware_bridge.controller import DEFAULT_GAINS, Gains

        known = {f.name: f for f in fields(Gains)}
        over = {}
        for section, given in (("expert_gains", self.expert_gains),
                               ("expert_fast_gains", self.expert_fast_gains if fast else {})):
            for name, value in given.items():
                if name not in known:
                    raise ValueError(f"unknown imitation.{section} field {name!r}; valid: {sorted(known)}")
                default = getattr(DEFAULT_GAINS, name)
                size = len(default) if isinstance(default, tuple) else None
                values = value if isinstance(value, list | tuple) else [value]
                if any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0
                       for v in values) or (size or 1) != len(values):
                    raise ValueError(f"imitation.{section} {name} must be {size or 1} finite number(s) >= 0, "
                                     f"got {value!r}")
                over[name] = tuple(float(v) for v in values) if size else float(values[0])
        return dataclasses.replace(DEFAULT_GAINS, **over)


@dataclass
class SACConfig:
    """Every knob of a training run.  Unknown names are refused when loading a config."""

    recipe: str = "fast"
    """Name of the recipe this config came from (informational)."""
    variant: str = "twin_q"
    """'twin_q': twin Q + target Qs + auto alpha (modern SAC); 'paper': V network + target V."""
    seed: int = 1
    """Seeds torch, numpy and the environments; the same seed reproduces a run."""
    total_env_steps: int = 400_000
    """Environment steps (all envs together) before the run stops."""
    num_envs: int = 16
    """Environments stepped in lock-step in this process."""
    learning_starts: int = 10_000
    """Uniform-random actions for this many env steps before learning."""
    updates_per_env_step: float = 0.25
    """Gradient updates per environment step (the update-to-data ratio)."""
    batch_size: int = 256
    """Minibatch size of each update."""
    buffer_size: int = 1_000_000
    """Replay capacity (transitions)."""
    gamma: float = 0.99
    """Discount."""
    tau: float = 0.005
    """Polyak factor of the target networks."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics (and V)."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log(alpha) when autotuned."""
    actor_hidden: tuple[int, ...] = (64, 64)
    """Actor hidden layers (ReLU); the paper's policy is (64, 64)."""
    critic_hidden: tuple[int, ...] = (64, 64, 64)
    """Q (and V) hidden layers (ReLU); the paper's are (256, 256)."""
    critic_layer_norm: bool = False
    """A parameter-free LayerNorm before each hidden ReLU of the critics (RLPD, Ball et al. 2023):
    it bounds how far a critic extrapolates to actions off the data, the error the actor follows
    when it leaves its start.  Both updates have it (the hand-written gradient's LayerNorm
    backward is pinned to autograd's by tests/test_sac.py)."""
    autotune_alpha: bool = True
    """Learn the entropy temperature toward ``target_entropy``."""
    alpha: float = 0.2
    """Fixed temperature (or the initial one when autotuned)."""
    target_entropy: float = -4.0
    """Entropy target per step when autotuned (-|A| is the usual choice)."""
    final_target_entropy: float | None = -12.0
    """If set, the target entropy moves linearly to this value over the run (sharper hover)."""
    policy_frequency: int = 1
    """Paper variant: actor/alpha update every this many critic updates (twin_q updates all
    three together every step)."""
    eval_every_env_steps: int = 25_000
    """Evaluate on the 216 robustness starts this often; the best checkpoint is kept by it."""
    checkpoint_every_env_steps: int = 50_000
    """Write the resumable checkpoint this often (and at the end / on SIGTERM)."""
    torch_threads: int = 2
    """torch intra-op threads (the machine has 2 cores)."""
    manual_gradients: bool = True
    """twin_q: the fast path, the update's hand-written gradient and a flat Adam
    (training.sac_fast.FastSAC); False runs training.sac.SAC's autograd loss with torch.optim.Adam
    (the readable definition, for changing the loss; tests pin the two together)."""
    compile: bool = True
    """The fast path: torch.compile the hand-written gradient (fuses its small ops; ~10 s to
    compile once per process, cached on disk by torch)."""
    stop_at_bar: bool = False
    """Stop at the first evaluation that meets the bar (216/216, mean distance <= 0.20 m)."""
    max_wallclock_s: float = 0.0
    """Stop after this much wall-clock time (0 = no limit)."""
    reward: str = "precision"
    """Training reward: 'paper' (1.5 - d - rate terms) or 'precision' (paper + a bonus peaking at
    the target).  Evaluation always uses the paper's metrics."""
    reward_distance: float = RewardWeights.distance
    """The reward's weight per metre from the target (training.rewards.RewardWeights, as the next four)."""
    reward_rates: float = RewardWeights.rates
    """Scales the paper's body-rate weights (0.05, 0.05, 0.1 per rad/s)."""
    reward_precision_bonus: float = RewardWeights.precision_bonus
    """'precision'/'general': the height of the bonus that peaks at the target."""
    reward_precision_scale_m: float = RewardWeights.precision_scale_m
    """Its width (m)."""
    reward_precision_cusp: float = RewardWeights.precision_cusp
    """'precision'/'general': a second bonus, exp(-d / scale), whose slope stays at the target."""
    reward_distance_cap_m: float = RewardWeights.distance_cap_m
    """'general': the distance (m) beyond which the reward stops counting it (its alive constant
    grows with it so a step alive still pays)."""
    reward_heading: float = RewardWeights.heading
    """'general': the weight of (1 - cos(heading error to the target yaw))."""
    reward_action_change: float = RewardWeights.action_change
    """Any reward: the weight of the squared change of the action from the previous step's."""
    simulator: str = "jsbsim"
    """Where the training episodes and the periodic evaluation fly: 'jsbsim' (training.env's
    ArDroneGoToTarget-v0, the reference model, one JSBSim per env) or 'twin' (training.twin_env,
    the vectorised twin of the same model: one batched step for all ``num_envs``, the same episode
    draws from the same seeds, figures within rounding of JSBSim's).  `uav eval` judges either on
    JSBSim; the twin run's best actor is also evaluated there at the end (``jsbsim_eval``)."""
    observation: str = "paper"
    """The actor's observation layout (policy.observation): 'paper' (22 values) or 'general' (30:
    + target velocity, heading error, error integral)."""
    task: str = "paper"
    """Training episodes: 'paper' (the paper's starts, fixed target) or 'general' (the whole
    envelope, targets anywhere, moving targets, target yaws: training.env.sample_general_task)."""
    curriculum_env_steps: int = 0
    """task 'general': the share of general-task episodes grows linearly from 0 (the paper's
    starts around its target, which the fast recipe learns in ~350k steps) to 1 over this many
    env steps; 0 = the general task from the start."""
    domain_randomization: str = "none"
    """'none', or a preset of training.perturbations.DR_PRESETS drawn per episode."""
    domain_randomization_ranges: dict = field(default_factory=dict)
    """Ranges over the preset's (training.perturbations.DomainRandomization fields, e.g.
    {"wind_force_n": [0, 0.5]}); over 'none' they start from a nominal model, every episode drawn."""
    validation: str = "paper"
    """Best-checkpoint selection: 'paper' (the 216 starts), 'general' (the 216 nominal and the
    216 under a cycle of model errors, delay included), 'envelope' ('general' and 216 seeded
    envelope starts, not those of `uav eval envelope`) or 'delay' ('general' with two steps of
    delay in a fifth of the perturbed starts)."""
    privileged_critic: bool = False
    """Asymmetric actor-critic: the critics also see the episode's privileged values
    (training.twin_env.PRIVILEGED_VALUES: mass, inertia, motor scales, motor lag, delay steps,
    wind, command loss), stored beside the observation in the replay buffer; the actor sees the
    observation only, so nothing privileged is needed to fly.  Twin only."""
    residual_base: str = ""
    """Residual SAC (training.sac.residual_actor): a policy (a shipped name or a weights file) the
    actor starts as and keeps, frozen, with a trainable branch of ``actor_hidden`` beside it whose
    share of the mean starts at zero; its observation must be a prefix of ``observation``'s
    (e.g. 'general' under 'history').  Before ``learning_starts`` it flies, not uniform noise, so
    the critics first learn from the start policy's own flights.  '' = an actor from scratch."""
    residual_log_std: float = -2.0
    """Residual SAC: the log std (pre-tanh) the actor explores with at the start."""
    actor_release_env_steps: int = 0
    """The actor (and the temperature) stay as they are, the critics learning alone, until this many
    env steps: a critic burn-in on the start policy's flights before it follows them (WSRL,
    PIRLNav).  0 = from ``learning_starts``."""
    actor_lr_ramp_env_steps: int = 0
    """After its release the actor's learning rate ramps linearly from 0 to ``actor_lr`` over this
    many env steps (0 = at once)."""
    residual_anchor: float = 0.0
    """Residual SAC: the weight of |a - a_base(s)|^2 in the actor's loss, the frozen start policy's
    own action in each stored state (TD3+BC's anchor, Fujimoto & Gu 2021): the residual pays for
    each change it makes, so the actor moves off its start only where the critics agree it gains
    more than that (0 = none)."""
    anchor_radius_m: float = 0.0
    """The actor's anchor (``residual_anchor``, or the imitation's fading one) holds in full at the
    target and fades with the state's distance d to it, as exp(-(d / radius)^2): the start policy
    is kept where it is precise (the hover, slow targets) and SAC is free where it lags (far off,
    fast targets). 0 = the same weight everywhere."""
    anchor_floor: float = 0.0
    """With ``anchor_radius_m``: the share of the anchor that stays however far the state is from
    the target, floor + (1 - floor) exp(-(d / radius)^2), so SAC is loosened off the target, not
    let go (the gate alone cost the delayed vehicles their clone's delay handling)."""
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    """Learning from a demonstrator before and beside SAC (off unless ``imitation.demonstrator``)."""

    @classmethod
    def from_dict(cls, *layers: dict) -> SACConfig:
        """A config from JSON-like values over the named recipe's, each layer over the one before
        (a run's saved config, then the options given): every field typed and checked, unknown
        names refused (ValueError, one line)."""
        merged: dict = {}
        for layer in layers:
            for name, value in _nested(layer).items():
                merged[name] = {**merged.get(name, {}), **value} if name == "imitation" else value
        recipe = merged.get("recipe", "fast")
        if recipe not in RECIPES:
            raise ValueError(f"unknown recipe {recipe!r}; valid: {sorted(RECIPES)}")
        hints, inner = typing.get_type_hints(cls), typing.get_type_hints(ImitationConfig)
        section = {k: typed(f"imitation.{k}", inner[k], v) for k, v in merged.pop("imitation", {}).items()}
        base = RECIPES[recipe]
        cfg = dataclasses.replace(base, **{k: typed(k, hints[k], v) for k, v in merged.items()},
                                  imitation=dataclasses.replace(base.imitation, **section))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Ranges and choices, then the imitation section's; ValueError naming the field."""
        from training.env import TASKS
        from training.perturbations import DR_PRESETS

        check_fields(self, "", {"variant": VARIANTS, "reward": tuple(REWARDS), "observation": tuple(OBSERVATION_SIZES),
                          "task": TASKS, "domain_randomization": tuple(DR_PRESETS), "validation": VALIDATIONS,
                          "simulator": tuple(SIMULATORS)},
               counts=("total_env_steps", "num_envs", "batch_size", "buffer_size", "eval_every_env_steps",
                       "checkpoint_every_env_steps", "torch_threads", "policy_frequency"),
               positive=("actor_lr", "critic_lr", "alpha_lr", "alpha", "updates_per_env_step"),
               non_negative=("learning_starts", "max_wallclock_s", "curriculum_env_steps", "actor_release_env_steps",
                             "actor_lr_ramp_env_steps", "residual_anchor"))
        if self.critic_layer_norm and self.variant != "twin_q":
            raise ValueError("critic_layer_norm needs variant 'twin_q' (the paper variant's V has none)")
        if self.residual_base:
            if self.variant != "twin_q" or self.imitation.demonstrator != "none":
                raise ValueError("residual_base needs variant 'twin_q' and no imitation (it starts from the policy)")
            from policy.actor import load_actor

            try:
                base = load_actor(self.residual_base)
            except (FileNotFoundError, ValueError) as exc:
                raise ValueError(f"residual_base: {exc}") from None
            if base.obs_size > observation_size(self.observation):  # the layouts nest: paper, general, history
                raise ValueError(f"residual_base flies observation {base.observation!r} ({base.obs_size} values), "
                                 f"which is not a prefix of {self.observation!r}")
            if len(base.layers) - 1 != len(self.actor_hidden):
                raise ValueError(f"residual_base has {len(base.layers) - 1} hidden layers; actor_hidden (the "
                                 f"branch beside them) must have as many, got {list(self.actor_hidden)}")
        if self.residual_anchor and not self.residual_base:
            raise ValueError("residual_anchor needs residual_base (the policy whose actions it anchors to)")
        if not self.anchor_radius_m >= 0:
            raise ValueError(f"anchor_radius_m must be >= 0, got {self.anchor_radius_m}")
        if not 0.0 <= self.anchor_floor < 1.0 or (self.anchor_floor and not self.anchor_radius_m):
            raise ValueError(f"anchor_floor must be in [0, 1) and needs anchor_radius_m, got {self.anchor_floor}")
        if not LOG_STD_MIN < self.residual_log_std < LOG_STD_MAX:
            raise ValueError(f"residual_log_std must be in ({LOG_STD_MIN}, {LOG_STD_MAX}), got {self.residual_log_std}")
        if self.privileged_critic and self.simulator != "twin":
            raise ValueError(f"privileged_critic needs simulator 'twin' (its env keeps the episodes' privileged "
                             f"values), got {self.simulator!r}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("actor_hidden", "critic_hidden"):
            sizes = getattr(self, name)
            if not sizes or any(n <= 0 for n in sizes):
                raise ValueError(f"{name} must be a non-empty list of layer sizes > 0, got {list(sizes)}")
        for name in ("target_entropy", "final_target_entropy"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} must be finite")
        self.reward_weights()
        self.domain_randomization_config()
        self.imitation.validate(self)

    def critic_observation_size(self) -> int:
        """What the critics see: the observation, and the privileged values when asymmetric."""
        from training.twin_env import PRIVILEGED_VALUES

        return observation_size(self.observation) + (len(PRIVILEGED_VALUES) if self.privileged_critic else 0)

    def reward_weights(self):
        """The env's :class:`training.rewards.RewardWeights` (ValueError naming a bad weight)."""
        return RewardWeights(distance=self.reward_distance, rates=self.reward_rates,
                             precision_bonus=self.reward_precision_bonus,
                             precision_scale_m=self.reward_precision_scale_m,
                             precision_cusp=self.reward_precision_cusp,
                             distance_cap_m=self.reward_distance_cap_m, heading=self.reward_heading,
                             action_change=self.reward_action_change)

    def domain_randomization_config(self):
        """The preset with ``domain_randomization_ranges`` over it (None: no randomisation)."""
        from training.perturbations import DR_PRESETS, DomainRandomization

        preset = DR_PRESETS[self.domain_randomization]
        if not self.domain_randomization_ranges:
            return preset
        over = DomainRandomization.from_dict(self.domain_randomization_ranges)  # checks names and ranges
        return dataclasses.replace(preset or DomainRandomization(),
                                   **{k: getattr(over, k) for k in self.domain_randomization_ranges})

    def to_json(self) -> dict:
        """The config as JSON values (lists for tuples, the section nested): config.json,
        checkpoints, recipes."""
        return jsonable(dataclasses.asdict(self))

    def differences(self, other: SACConfig) -> list[str]:
        """Fields whose values differ, as 'name: ours != theirs' (the section's as 'imitation.name')."""
        ours, theirs = _flat(self), _flat(other)
        return [f"{k}: {v!r} != {theirs[k]!r}" for k, v in ours.items() if v != theirs[k]]


VARIANTS = ("twin_q", "paper")
VALIDATIONS = ("paper", "general", "envelope", "delay")
DEMONSTRATORS = ("none", "pid", "observation_pid", "predictor_pid", "delay_pid")
IMITATION_LOSSES = ("squared", "matching")
FLAT_IMITATION_KEYS = {
    "demonstrations": "demonstrator",
    **{f"imitation_{k}": k for k in ("rounds", "env_steps_per_round", "updates_per_round", "batch_size", "lr",
                                     "loss", "final_lr", "inverted_weight", "log_std")},
    **{k: k for k in ("expert_gains", "expert_position_i", "expert_collective_i", "critic_warmup_updates",
                      "bc_weight", "bc_decay_env_steps")},
}
"""The flat names of configs from before the imitation section (run folders, the shipped
weights' train_config.json, commands in docs/) -> the section's field."""


def config_names() -> set[str]:
    """Every name a config may give: the fields, the section's dotted ('imitation.rounds'), the
    section itself and the flat names of FLAT_IMITATION_KEYS."""
    return {*_flat(SACConfig()), "imitation", *FLAT_IMITATION_KEYS}


def _flat(cfg: SACConfig) -> dict:
    """name -> value, the section's fields as 'imitation.name'."""
    out = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name != "imitation"}
    return out | {f"imitation.{f.name}": getattr(cfg.imitation, f.name) for f in fields(cfg.imitation)}


def _nested(values: dict) -> dict:
    """One layer of config values with the section as one dict (nested, dotted and flat names
    merged in that order); unknown names refused."""
    if not isinstance(values, dict):
        raise ValueError(f"a config must be a JSON object of field: value, got {type(values).__name__}")
    section = values.get("imitation", {})
    if not isinstance(section, dict):
        raise ValueError(f"config field 'imitation' must be an object of name: value, got {section!r}")
    section = {f"imitation.{k}": v for k, v in section.items()}
    section |= {k: v for k, v in values.items() if k.startswith("imitation.")}
    section |= {f"imitation.{FLAT_IMITATION_KEYS[k]}": v for k, v in values.items() if k in FLAT_IMITATION_KEYS}
    out = {k: v for k, v in values.items() if k != "imitation" and k not in FLAT_IMITATION_KEYS
           and not k.startswith("imitation.")}
    known = set(_flat(SACConfig()))
    unknown = {*out, *section} - known
    if unknown:
        raise ValueError(f"unknown config field(s) {sorted(unknown)}; valid: {sorted(known)}")
    if section:
        out["imitation"] = {k.removeprefix("imitation."): v for k, v in section.items()}
    return out


RECIPES: dict[str, SACConfig] = {
    "fast": SACConfig(),
    # "fast" where env steps are nearly free (the twin): 8x the vehicles and a quarter of the
    # updates per env step, so the replay fills 4x faster per update; the 216 bar (judged on
    # JSBSim) in 24-30k updates instead of 35-85k; one torch thread (two were slower at these
    # sizes: 80-110 s to the bar against 82-106 s with one in the same stretch of a slow host,
    # 43-53 s earlier; docs/results.md, "The training twin")
    "fast-twin": SACConfig(recipe="fast-twin", simulator="twin", num_envs=128, updates_per_env_step=0.0625,
                           total_env_steps=1_600_000, eval_every_env_steps=100_000,
                           checkpoint_every_env_steps=400_000, torch_threads=1),
    # the first shipped recipe: wider critics, larger batch; a tighter hover (0.146 m mean
    # distance, 0.007 m median final) at about a third of the update rate of "fast"
    "wide": SACConfig(recipe="wide", critic_hidden=(256, 256), batch_size=512),
    "paper": SACConfig(
        recipe="paper", variant="paper", num_envs=1, learning_starts=4000, updates_per_env_step=1.0,
        batch_size=4000, buffer_size=1_000_000, actor_lr=1e-4, critic_lr=1e-4, autotune_alpha=False,
        alpha=0.2, total_env_steps=1_000_000, critic_hidden=(256, 256), actor_hidden=(64, 64),
        eval_every_env_steps=50_000, final_target_entropy=None, reward="paper",
    ),
    # the learned controller to fly instead of the PID: the whole envelope, moving targets, yaw,
    # model error and latency in training, the 30-value observation; it imitates a PID that
    # flies from that observation alone (DAgger, 8 rounds, each round's cloning annealed; its
    # integral the observation's, its outer loops retuned: fast vertical velocity loop for the
    # sine's climbs) and ends there, its one evaluation kept as the best checkpoint.  A longer
    # total_env_steps goes on into SAC with a fading anchor to the PID's actions (every run of
    # that so far scored worse than the clone: docs/results.md)
    "general": SACConfig(
        recipe="general", observation="general", task="general", domain_randomization="general", reward="general",
        validation="envelope", critic_hidden=(64, 64, 64), actor_hidden=(256, 256), batch_size=256,
        total_env_steps=320_000, learning_starts=20_000, eval_every_env_steps=100_000,
        checkpoint_every_env_steps=100_000, final_target_entropy=-8.0, max_wallclock_s=1200.0,
        actor_lr=1e-4,
        imitation=ImitationConfig(
            demonstrator="observation_pid", rounds=8, updates_per_round=4000, final_lr=1e-5, inverted_weight=10.0,
            bc_weight=10.0, bc_decay_env_steps=1_500_000,
            expert_gains={k: list(v) if isinstance(v, tuple) else v for k, v in BEST_CLASSICAL_GAINS.items()},
            expert_position_i=BEST_CLASSICAL_POSITION_I, expert_collective_i=BEST_CLASSICAL_COLLECTIVE_I,
        ),
    ),
}
