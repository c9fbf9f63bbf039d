"""Soft Actor-Critic for the AR.Drone, in one file (CleanRL's layout: config, networks, loop).

Named recipes:
- ``fast`` (shipped): twin Q with target networks, automatic entropy temperature, a small
  batch of in-process environments and fewer updates per environment step, small deep
  critics (3 x 64).  Learns the task in under two minutes on 2 CPU cores.
- ``wide``: the same with (256, 256) critics and batch 512 (slower, a tighter hover).
- ``paper``: the paper's variant to reproduce it: a V network with a target V, twin Q, a
  fixed temperature, Adam lr 1e-4, batch 4000, buffer 1e6, one update per env step.

Speed levers used (measured by ``uav bench train``): the twin critics are one batched
network (one bmm per layer for both); the twin-Q update's gradients are written out by
hand (``twin_q_gradients``, a pure function that torch.compile fuses; ``SAC._twin_q_loss``
is the same update as an autograd loss, and a test pins the two together); every trained
tensor is a view of one flat tensor, so Adam and the polyak average are a few kernels in
all; the replay buffer is one torch tensor (sampling is one gather); float32 everywhere;
a fixed small number of torch threads; environments stepped in-process with the
observation written straight into a preallocated array.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import threading
import time
import typing
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from flightsim.constants import ACTION_SIZE, MOTOR_NAMES
from policy.actor import actor_from_state_dict
from policy.observation import OBSERVATION_SIZES, OBSERVATION_VERSIONS, observation_size

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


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
    """twin_q: compute the update's gradients by hand (fast); False runs the same loss through
    autograd (the readable definition, for changing the loss)."""
    compile: bool = True
    """twin_q: torch.compile the hand-written gradient (fuses its small ops; ~10 s to compile
    once per process, cached on disk by torch)."""
    stop_at_bar: bool = False
    """Stop at the first evaluation that meets the bar (216/216, mean distance <= 0.20 m)."""
    max_wallclock_s: float = 0.0
    """Stop after this much wall-clock time (0 = no limit)."""
    reward: str = "precision"
    """Training reward: 'paper' (1.5 - d - rate terms) or 'precision' (paper + a bonus peaking at
    the target).  Evaluation always uses the paper's metrics."""
    reward_distance: float = 1.0
    """The reward's weight per metre from the target (training.env.RewardWeights, as the next four)."""
    reward_rates: float = 1.0
    """Scales the paper's body-rate weights (0.05, 0.05, 0.1 per rad/s)."""
    reward_precision_bonus: float = 0.5
    """'precision'/'general': the height of the bonus that peaks at the target."""
    reward_precision_scale_m: float = 0.1
    """Its width (m)."""
    reward_heading: float = 0.2
    """'general': the weight of (1 - cos(heading error to the target yaw))."""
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
    216 under a cycle of model errors, delay included) or 'envelope' ('general' and 216 seeded
    envelope starts, not those of `uav eval envelope`)."""

    @classmethod
    def from_dict(cls, values: dict) -> SACConfig:
        """A config from JSON-like values over the named recipe's: every field typed and checked,
        unknown names refused (ValueError, one line)."""
        if not isinstance(values, dict):
            raise ValueError(f"a config must be a JSON object of field: value, got {type(values).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown config field(s) {sorted(unknown)}; valid: {sorted(known)}")
        recipe = values.get("recipe", "fast")
        if recipe not in RECIPES:
            raise ValueError(f"unknown recipe {recipe!r}; valid: {sorted(RECIPES)}")
        hints = typing.get_type_hints(cls)
        conv = {k: _typed(k, hints[k], v) for k, v in values.items()}
        cfg = dataclasses.replace(RECIPES[recipe], **conv)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Ranges and choices; ValueError naming the field."""
        from training.env import TASKS
        from training.perturbations import DR_PRESETS

        choices = {"variant": VARIANTS, "reward": REWARDS, "observation": tuple(OBSERVATION_SIZES), "task": TASKS,
                   "domain_randomization": tuple(DR_PRESETS), "validation": VALIDATIONS}
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"{name} must be one of {list(valid)}, got {getattr(self, name)!r}")
        for name in ("total_env_steps", "num_envs", "batch_size", "buffer_size", "eval_every_env_steps",
                     "checkpoint_every_env_steps", "torch_threads", "policy_frequency"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "alpha", "updates_per_env_step"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v}")
        if self.learning_starts < 0 or self.max_wallclock_s < 0 or self.curriculum_env_steps < 0:
            raise ValueError("learning_starts, max_wallclock_s and curriculum_env_steps must be >= 0")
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

    def reward_weights(self):
        """The env's :class:`training.env.RewardWeights` (ValueError naming a bad weight)."""
        from training.env import RewardWeights

        return RewardWeights(distance=self.reward_distance, rates=self.reward_rates,
                             precision_bonus=self.reward_precision_bonus,
                             precision_scale_m=self.reward_precision_scale_m, heading=self.reward_heading)

    def domain_randomization_config(self):
        """The preset with ``domain_randomization_ranges`` over it (None: no randomisation)."""
        from training.perturbations import DR_PRESETS, DomainRandomization

        preset = DR_PRESETS[self.domain_randomization]
        if not self.domain_randomization_ranges:
            return preset
        over = DomainRandomization.from_dict(self.domain_randomization_ranges)  # checks names and ranges
        return dataclasses.replace(preset or DomainRandomization(),
                                   **{k: getattr(over, k) for k in self.domain_randomization_ranges})

    def differences(self, other: SACConfig) -> list[str]:
        """Fields whose values differ, as 'name: ours != theirs'."""
        return [f"{f.name}: {getattr(self, f.name)!r} != {getattr(other, f.name)!r}" for f in fields(self)
                if getattr(self, f.name) != getattr(other, f.name)]


VARIANTS = ("twin_q", "paper")
VALIDATIONS = ("paper", "general", "envelope")
REWARDS = ("precision", "paper", "general")


def _typed(name: str, hint, value):
    """``value`` as the field's declared type (JSON ints for floats are fine; bools are not numbers)."""
    def bad(what: str):
        return ValueError(f"config field {name!r} must be {what}, got {value!r}")

    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad("a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if hint is dict:
        if not isinstance(value, dict):
            raise bad("an object of name: value")
        return dict(value)
    if origin is tuple:
        if not isinstance(value, list | tuple) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise bad("a list of integers")
        return tuple(value)
    if type(None) in args:  # float | None
        return None if value is None else _typed(name, next(a for a in args if a is not type(None)), value)
    raise bad(str(hint))


RECIPES: dict[str, SACConfig] = {
    "fast": SACConfig(),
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
    # model error and latency in training, the 30-value observation
    "general": SACConfig(
        recipe="general", observation="general", task="general", domain_randomization="general", reward="general",
        validation="general", critic_hidden=(64, 64, 64), actor_hidden=(64, 64), batch_size=256,
        total_env_steps=2_000_000, learning_starts=20_000, eval_every_env_steps=100_000,
        checkpoint_every_env_steps=100_000, final_target_entropy=-8.0, max_wallclock_s=1200.0,
        curriculum_env_steps=300_000,
    ),
}


# ----------------------------------------------------------------------------- networks
class Actor(nn.Module):
    """Gaussian policy squashed by tanh; ``net.*`` and ``mean`` export to policy.actor."""

    def __init__(self, hidden: tuple[int, ...], obs_size: int = OBSERVATION_SIZES["paper"]):
        super().__init__()
        layers: list[nn.Module] = []
        size = obs_size
        for h in hidden:
            layers += [nn.Linear(size, h), nn.ReLU()]
            size = h
        self.net = nn.Sequential(*layers)
        self.mean = nn.Linear(size, ACTION_SIZE)
        self.log_std = nn.Linear(size, ACTION_SIZE)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.net(obs)
        log_std = torch.tanh(self.log_std(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(h), log_std

    def sample(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self(obs)
        std = log_std.exp()
        u = mean + std * (torch.randn_like(mean) if noise is None else noise)
        a = torch.tanh(u)
        # log N(u; mean, std) - sum log(1 - tanh(u)^2), the latter in a stable form
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp


class EnsembleMLP(nn.Module):
    """E independent MLPs evaluated with one batched matmul per layer."""

    def __init__(self, ensemble: int, in_size: int, hidden: tuple[int, ...], out_size: int = 1):
        super().__init__()
        sizes = [in_size, *hidden, out_size]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            w = torch.empty(ensemble, a, b)
            for e in range(ensemble):  # same init as nn.Linear
                nn.init.kaiming_uniform_(w[e].T, a=math.sqrt(5))
            bound = 1 / math.sqrt(a)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.empty(ensemble, 1, b).uniform_(-bound, bound)))
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in) shared by all members -> (E, B)."""
        return ensemble_forward(list(self.weights), list(self.biases), x.unsqueeze(0).expand(self.ensemble, -1, -1))


def ensemble_forward(weights: list[torch.Tensor], biases: list[torch.Tensor], h: torch.Tensor) -> torch.Tensor:
    """(E, B, in) -> (E, B): one baddbmm per layer for all members."""
    n = len(weights)
    for i in range(n):
        h = torch.baddbmm(biases[i], h, weights[i])
        if i < n - 1:
            h = torch.relu(h)
    return h.squeeze(-1)


def twin_q_gradients(nets: tuple, obs, act, rew, next_obs, done, noise, log_alpha, target_entropy,
                     gamma: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The gradient of ``SAC._twin_q_loss`` written out by hand, as one flat vector in the
    order of ``SAC.trained`` (critic weights, critic biases, actor layers, log alpha); plus
    the critic loss, actor loss and entropy.  A pure function of tensors, so torch.compile
    fuses it (``SACConfig.compile``).

    Actor: h = MLP(x), mean and t = tanh(head) from h, log_std = MIN + c (t + 1),
    u = mean + std * noise, a = tanh(u),
    logp = sum(-noise^2 / 2 - log_std - log(2 pi) / 2 + log(1 - tanh(u)^2)).
    With L_actor = mean(alpha logp - min_e Q_e(s, a)):
    dL/du = (alpha 2a - dQ/da (1 - a^2)) / B, dL/dmean = dL/du,
    dL/dlog_std = dL/du * std * noise - alpha / B.
    Critics: dL/dQ_e = 2 (Q_e - y) / B for each member.  Temperature:
    dL/dlog_alpha = -mean(logp + target_entropy).
    """
    actor_w, actor_b, mean_w, mean_b, std_w, std_b, q_w, q_b, target_w, target_b = nets
    b = obs.shape[0]
    alpha = log_alpha.exp()
    # actor on [s; s'] (the s' half feeds the target only)
    hidden = [torch.cat([obs, next_obs])]
    for w, v in zip(actor_w, actor_b, strict=True):
        hidden.append(torch.relu(torch.addmm(v, hidden[-1], w.t())))
    mean = torch.addmm(mean_b, hidden[-1], mean_w.t())
    t = torch.tanh(torch.addmm(std_b, hidden[-1], std_w.t()))
    c = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
    log_std = LOG_STD_MIN + c * (t + 1)
    std = log_std.exp()
    u = mean + std * noise
    a = torch.tanh(u)
    logp = (-0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)
            - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    a_pi, logp_pi = a[:b], logp[:b]
    # target
    q_next = ensemble_forward(target_w, target_b, torch.cat([next_obs, a[b:]], 1).expand(2, -1, -1)).min(0).values
    y = rew + gamma * (1 - done) * (q_next - alpha * logp[b:])
    # online critics on the data (critic loss) and on (s, pi(s)) (actor loss) in one pass of
    # 2B rows; the weight gradients take the data rows only, the input gradient the pi rows
    x = torch.cat([torch.cat([obs, act], 1), torch.cat([obs, a_pi], 1)]).expand(2, -1, -1)
    inputs = [x]
    for w, v in zip(q_w[:-1], q_b[:-1], strict=True):
        inputs.append(torch.relu(torch.baddbmm(v, inputs[-1], w)))
    q_both = torch.baddbmm(q_b[-1], inputs[-1], q_w[-1]).squeeze(-1)
    err = q_both[:, :b] - y
    q_pi, argmin = q_both[:, b:].min(0)
    d_pi = torch.zeros_like(q_pi).expand(2, -1).scatter(0, argmin.unsqueeze(0), -1.0 / b)
    g = torch.cat([err * (2.0 / b), d_pi], 1).unsqueeze(-1)
    grad_q_w, grad_q_b = [], []
    for i in reversed(range(len(q_w))):
        grad_q_w.insert(0, torch.bmm(inputs[i][:, :b].transpose(1, 2), g[:, :b]))
        grad_q_b.insert(0, g[:, :b].sum(1, keepdim=True))
        g = torch.bmm(g, q_w[i].transpose(1, 2))
        if i > 0:
            g = torch.ops.aten.threshold_backward(g, inputs[i], 0)
    # actor through the critics' input gradient, the squash and the heads
    d_a = g[:, b:, -ACTION_SIZE:].sum(0)  # the critics' input is [obs | action]
    d_u = d_a * (1 - a_pi * a_pi) + (2.0 / b) * alpha * a_pi
    d_log_std = d_u * std[:b] * noise[:b] - alpha / b
    d_t = d_log_std * c * (1 - t[:b] * t[:b])
    h = hidden[-1][:b]
    grad_actor = [d_u.t() @ h, d_u.sum(0), d_t.t() @ h, d_t.sum(0)]  # mean, log_std heads
    d_h = d_u @ mean_w + d_t @ std_w
    for i in reversed(range(len(actor_w))):
        d_h = torch.ops.aten.threshold_backward(d_h, hidden[i + 1][:b], 0)
        grad_actor[:0] = [d_h.t() @ hidden[i][:b], d_h.sum(0)]
        if i > 0:
            d_h = d_h @ actor_w[i]
    grad_alpha = -(logp_pi + target_entropy).mean()
    flat = torch.cat([*(p.reshape(-1) for p in (*grad_q_w, *grad_q_b, *grad_actor)), grad_alpha.reshape(1)])
    return flat, (err ** 2).mean(1).sum(), (alpha * logp_pi - q_pi).mean(), -logp_pi.mean()


# ----------------------------------------------------------------------------- buffer
class ReplayBuffer:
    """Transitions as rows of one tensor ``[obs | act | rew | done | next_obs]``: sampling a
    minibatch is one gather, and the fields are column views of it."""

    def __init__(self, capacity: int, obs_size: int = OBSERVATION_SIZES["paper"]):
        self.capacity = capacity
        self.obs_size = n = obs_size
        self._OBS = slice(0, n)
        self._ACT = slice(n, n + ACTION_SIZE)
        self._REW = n + ACTION_SIZE
        self._DONE = self._REW + 1
        self._NEXT = slice(self._DONE + 1, self._DONE + 1 + n)
        self.rows = torch.zeros(capacity, 2 * n + ACTION_SIZE + 2)
        self.pos = 0
        self.size = 0

    def add(self, obs, act, rew, next_obs, done) -> None:
        n = len(obs)
        block = torch.empty(n, self.rows.shape[1])
        block[:, self._OBS] = torch.from_numpy(np.asarray(obs, np.float32))
        block[:, self._ACT] = torch.from_numpy(np.asarray(act, np.float32))
        block[:, self._REW] = torch.from_numpy(np.asarray(rew, np.float32))
        block[:, self._DONE] = torch.from_numpy(np.asarray(done, np.float32))
        block[:, self._NEXT] = torch.from_numpy(np.asarray(next_obs, np.float32))
        idx = (torch.arange(n) + self.pos) % self.capacity
        self.rows[idx] = block
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int, gen: torch.Generator):
        """(obs, act, rew, next_obs, done) of ``batch`` uniformly drawn transitions."""
        rows = self.rows.index_select(0, torch.randint(0, self.size, (batch,), generator=gen))
        return (rows[:, self._OBS], rows[:, self._ACT], rows[:, self._REW], rows[:, self._NEXT],
                rows[:, self._DONE])

    def state(self) -> dict:
        rows = self.rows[:self.size]
        return {"obs": rows[:, self._OBS].clone(), "act": rows[:, self._ACT].clone(),
                "rew": rows[:, self._REW].clone(), "next_obs": rows[:, self._NEXT].clone(),
                "done": rows[:, self._DONE].clone(), "pos": self.pos}

    def load(self, st: dict) -> None:
        n = len(st["rew"])
        if n > self.capacity:
            raise ValueError("checkpoint buffer larger than the configured capacity")
        self.pos = 0
        self.size = 0
        self.add(st["obs"].numpy(), st["act"].numpy(), st["rew"].numpy(), st["next_obs"].numpy(),
                 st["done"].numpy())
        self.pos = int(st["pos"]) % self.capacity


# ----------------------------------------------------------------------------- flat parameters
def flatten_into_one(tensors: list[torch.Tensor]) -> torch.Tensor:
    """Re-home each tensor as a view of one new flat tensor (values kept) and return it, so
    an optimiser step or a polyak average over all of them is one kernel per operation."""
    flat = torch.cat([t.detach().reshape(-1) for t in tensors])
    views_of(flat, tensors, rebind=True)
    return flat


def views_of(flat: torch.Tensor, like: list[torch.Tensor], rebind: bool = False) -> list[torch.Tensor]:
    """Views of ``flat`` shaped like ``like``, in order (``rebind``: make them the tensors' data)."""
    out, off = [], 0
    for t in like:
        view = flat[off:off + t.numel()].view_as(t)
        if rebind:
            t.data = view
        out.append(view)
        off += t.numel()
    return out


class FlatAdam:
    """torch.optim.Adam's update (eps added to sqrt(v_hat)) for one flat parameter tensor,
    with a per-element learning rate so the actor, critics and temperature keep their own."""

    def __init__(self, param: torch.Tensor, lr: torch.Tensor, betas=(0.9, 0.999), eps: float = 1e-8):
        self.param, self.lr, self.betas, self.eps = param, lr, betas, eps
        self.grad = torch.zeros_like(param)
        self.m = torch.zeros_like(param)
        self.v = torch.zeros_like(param)
        self.steps = 0

    def step(self) -> None:
        b1, b2 = self.betas
        self.steps += 1
        self.m.lerp_(self.grad, 1 - b1)
        self.v.mul_(b2).addcmul_(self.grad, self.grad, value=1 - b2)
        denom = (self.v / (1 - b2 ** self.steps)).sqrt_().add_(self.eps)
        self.param.addcmul_(self.m / denom, self.lr, value=-1 / (1 - b1 ** self.steps))

    def state_dict(self) -> dict:
        return {"m": self.m.clone(), "v": self.v.clone(), "steps": self.steps}

    def load_state_dict(self, st: dict) -> None:
        self.m.copy_(st["m"])
        self.v.copy_(st["v"])
        self.steps = int(st["steps"])


# ----------------------------------------------------------------------------- agent
class SAC:
    """Networks, optimisers and the update step for both variants."""

    def __init__(self, cfg: SACConfig):
        self.cfg = cfg
        obs_size = observation_size(cfg.observation)
        in_q = obs_size + ACTION_SIZE
        self.actor = Actor(cfg.actor_hidden, obs_size)
        self.q = EnsembleMLP(2, in_q, cfg.critic_hidden)
        self.q_target = None  # twin_q bootstraps from target Qs; the paper's variant from a target V
        if cfg.variant == "twin_q":
            self.q_target = EnsembleMLP(2, in_q, cfg.critic_hidden)
            self.q_target.load_state_dict(self.q.state_dict())
        critic_params = list(self.q.parameters())
        if cfg.variant == "paper":
            self.v = EnsembleMLP(1, obs_size, cfg.critic_hidden)
            self.v_target = EnsembleMLP(1, obs_size, cfg.critic_hidden)
            self.v_target.load_state_dict(self.v.state_dict())
            critic_params += list(self.v.parameters())
            self._target_pairs = (list(self.v_target.parameters()), list(self.v.parameters()))
        self.log_alpha = torch.tensor(math.log(cfg.alpha), requires_grad=cfg.autotune_alpha)
        self._target_entropy = torch.tensor(float(cfg.target_entropy))  # a tensor: no recompiles as it moves
        if cfg.variant == "twin_q":
            # critics first, so the polyak average is one lerp over the head of the flat tensor
            self.trained = [*critic_params, *self.actor.parameters(), self.log_alpha]
            self.flat = flatten_into_one(self.trained)
            self.flat_target = flatten_into_one(list(self.q_target.parameters()))
            self.n_critic = self.flat_target.numel()
            lr = torch.full_like(self.flat, cfg.actor_lr)
            lr[:self.n_critic] = cfg.critic_lr
            lr[-1] = cfg.alpha_lr if cfg.autotune_alpha else 0.0
            self.opt = FlatAdam(self.flat, lr)
            self.grads = dict(zip(self.trained, views_of(self.opt.grad, self.trained), strict=True))
            linears = [m for m in self.actor.net if isinstance(m, nn.Linear)]
            self.nets = ([m.weight for m in linears], [m.bias for m in linears], self.actor.mean.weight,
                         self.actor.mean.bias, self.actor.log_std.weight, self.actor.log_std.bias,
                         list(self.q.weights), list(self.q.biases), list(self.q_target.weights),
                         list(self.q_target.biases))
            self._gradients = torch.compile(twin_q_gradients, dynamic=False) if cfg.compile else twin_q_gradients
        else:
            self.critic_opt = torch.optim.Adam(critic_params, lr=cfg.critic_lr, foreach=True)
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, foreach=True)
            self.alpha_opt = (torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
                              if cfg.autotune_alpha else None)
        self.updates = 0

    @property
    def target_entropy(self) -> float:
        return float(self._target_entropy)

    @target_entropy.setter
    def target_entropy(self, value: float) -> None:
        self._target_entropy.fill_(value)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def update(self, batch) -> dict:
        if self.cfg.variant == "twin_q":
            return self._update_twin_q(batch)
        return self._update_paper(batch)

    def _update_twin_q(self, batch) -> dict:
        """One step of the critics, the actor and the temperature on one minibatch."""
        noise = torch.randn(2 * batch[0].shape[0], ACTION_SIZE)
        if self.cfg.manual_gradients:
            with torch.no_grad():
                flat, critic_loss, actor_loss, entropy = self._hand_gradients(batch, noise)
            self.opt.grad.copy_(flat)
            stats = {"critic_loss": critic_loss, "actor_loss": actor_loss, "entropy": entropy}
        else:
            loss, stats = self._twin_q_loss(batch, noise)
            wrt = [p for p in self.trained if p.requires_grad]
            for p, g in zip(wrt, torch.autograd.grad(loss, wrt), strict=True):
                self.grads[p].copy_(g)
        self.opt.step()
        with torch.no_grad():
            self.flat_target.lerp_(self.flat[:self.n_critic], self.cfg.tau)
        self.updates += 1
        return stats

    def _hand_gradients(self, batch, noise: torch.Tensor):
        """``twin_q_gradients`` on this agent's networks (compiled when configured; if the
        compiler is unavailable, e.g. no C++ toolchain, it says so once and runs eagerly)."""
        args = (self.nets, *batch, noise, self.log_alpha, self._target_entropy, self.cfg.gamma)
        try:
            return self._gradients(*args)
        except Exception as exc:  # torch.compile's backends raise assorted errors
            if self._gradients is twin_q_gradients:
                raise
            warnings.warn(f"torch.compile unavailable ({type(exc).__name__}: {exc}); running eagerly",
                          stacklevel=2)
            self._gradients = twin_q_gradients
            return twin_q_gradients(*args)

    def _twin_q_loss(self, batch, noise: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The update's definition: critic, actor and temperature losses in one sum.

        The actor runs once on [s; s'] (the s' half, detached, feeds the target); the twin
        critics run as one batched network per pass (target on s', online with detached
        weights on (s, pi(s)) for the actor, online on the batch).  The actor thus sees the
        critic from before this step's critic update (a simultaneous rather than sequential
        update), which is SAC's original formulation.
        """
        obs, act, rew, next_obs, done = batch
        cfg = self.cfg
        b = obs.shape[0]
        alpha = self.log_alpha.detach().exp()
        a_all, logp_all = self.actor.sample(torch.cat([obs, next_obs]), noise)
        a_pi, logp_pi = a_all[:b], logp_all[:b]
        a_next, logp_next = a_all[b:].detach(), logp_all[b:].detach()
        with torch.no_grad():
            q_next = self.q_target(torch.cat([next_obs, a_next], 1)).min(0).values
            y = rew + cfg.gamma * (1 - done) * (q_next - alpha * logp_next)
        # the actor's gradient flows through the critics' detached weights into a_pi only
        x_pi = torch.cat([obs, a_pi], 1).unsqueeze(0).expand(2, -1, -1)
        q_pi = ensemble_forward([w.detach() for w in self.q.weights], [v.detach() for v in self.q.biases],
                                x_pi).min(0).values
        q_data = self.q(torch.cat([obs, act], 1))
        critic_loss = ((q_data - y) ** 2).mean(1).sum()
        actor_loss = (alpha * logp_pi - q_pi).mean()
        loss = critic_loss + actor_loss
        if cfg.autotune_alpha:
            loss = loss - (self.log_alpha * (logp_pi.detach() + self.target_entropy)).mean()
        return loss, {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                      "entropy": -logp_pi.detach().mean()}

    def _update_paper(self, batch) -> dict:
        """The paper's SAC (v1): V and target V, twin Q, fixed or tuned alpha, sequential steps."""
        obs, act, rew, next_obs, done = batch
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            y = rew + cfg.gamma * (1 - done) * self.v_target(next_obs)[0]
            a_new, logp_new = self.actor.sample(obs)
            v_y = self.q(torch.cat([obs, a_new], 1)).min(0).values - alpha * logp_new
        q = self.q(torch.cat([obs, act], 1))
        v = self.v(obs)[0]
        critic_loss = ((q - y) ** 2).mean(1).sum() + 0.5 * ((v - v_y) ** 2).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        out = {"critic_loss": critic_loss.detach()}
        if self.updates % cfg.policy_frequency == 0:
            for p in self.q.parameters():
                p.requires_grad_(False)
            a, logp = self.actor.sample(obs)
            q_pi = self.q(torch.cat([obs, a], 1)).min(0).values
            actor_loss = (alpha * logp - q_pi).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            for p in self.q.parameters():
                p.requires_grad_(True)
            out["actor_loss"] = actor_loss.detach()
            out["entropy"] = -logp.detach().mean()
            if self.alpha_opt is not None:
                alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
                self.alpha_opt.zero_grad(set_to_none=True)
                alpha_loss.backward()
                self.alpha_opt.step()
        self._polyak()
        return out

    def _polyak(self) -> None:
        """Target networks <- tau * online + (1 - tau) * target (paper variant), as foreach kernels."""
        with torch.no_grad():
            tgt, src = self._target_pairs
            torch._foreach_mul_(tgt, 1 - self.cfg.tau)
            torch._foreach_add_(tgt, src, alpha=self.cfg.tau)
        self.updates += 1

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a, _ = self.actor.sample(torch.from_numpy(obs))
        return a.numpy()

    def numpy_actor(self, metadata: dict | None = None):
        """A snapshot of the actor as policy.actor's numpy network."""
        meta = {"observation_layout": self.cfg.observation,
                "observation_version": OBSERVATION_VERSIONS[self.cfg.observation], **(metadata or {})}
        return actor_from_state_dict({k: v.clone() for k, v in self.actor.state_dict().items()}, meta)

    def state(self) -> dict:
        def copy(module: nn.Module) -> dict:  # detached from the live (flat) tensors
            return {k: v.clone() for k, v in module.state_dict().items()}

        st = {"actor": copy(self.actor), "q": copy(self.q),
              "log_alpha": self.log_alpha.detach().clone(), "updates": self.updates,
              "target_entropy": self.target_entropy}
        if self.cfg.variant == "paper":
            st["v"] = self.v.state_dict()
            st["v_target"] = self.v_target.state_dict()
            st["critic_opt"] = self.critic_opt.state_dict()
            st["actor_opt"] = self.actor_opt.state_dict()
            if self.alpha_opt is not None:
                st["alpha_opt"] = self.alpha_opt.state_dict()
        else:
            st["q_target"] = copy(self.q_target)
            st["opt"] = self.opt.state_dict()
        return st

    def load(self, st: dict) -> None:
        self.actor.load_state_dict(st["actor"])
        self.q.load_state_dict(st["q"])
        if self.q_target is not None:
            self.q_target.load_state_dict(st["q_target"])
        with torch.no_grad():
            self.log_alpha.copy_(st["log_alpha"])
        self.updates = int(st["updates"])
        self.target_entropy = float(st["target_entropy"])
        if self.cfg.variant == "paper":
            self.v.load_state_dict(st["v"])
            self.v_target.load_state_dict(st["v_target"])
            self.critic_opt.load_state_dict(st["critic_opt"])
            self.actor_opt.load_state_dict(st["actor_opt"])
            if self.alpha_opt is not None and "alpha_opt" in st:
                self.alpha_opt.load_state_dict(st["alpha_opt"])
        else:
            self.opt.load_state_dict(st["opt"])


# ----------------------------------------------------------------------------- training loop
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
VALIDATION_ENVELOPE_STARTS, VALIDATION_ENVELOPE_SEED = 216, 1001
"""'envelope' validation: its own seeded starts (`uav eval envelope` draws seed 0): a checkpoint
is not chosen on the starts it is judged on."""


def evaluate_actor(actor, pool=None, validation: str = "paper") -> dict:
    """The periodic evaluation: the 216 robustness starts; with 'general' validation also the
    216 starts each under one of VALIDATION_ERRORS in turn (``perturbed_*`` keys); with
    'envelope' those and the envelope starts (``envelope_*`` keys)."""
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
    summary, _ = robustness(agent, parallel=EVAL_ENVS, env_pool=pool)
    if validation == "envelope":
        res = run_episodes(agent, envelope_specs(VALIDATION_ENVELOPE_STARTS, VALIDATION_ENVELOPE_SEED),
                           parallel=EVAL_ENVS, env_pool=pool)
        summary["envelope_survived"] = int(sum(r.survived for r in res))
        summary["envelope_mean_distance_m"] = float(np.mean([r.mean_distance_m for r in res]))
    if validation in ("general", "envelope"):
        errors = model_errors()
        specs = [EpisodeSpec(s, {**PAPER_EPISODE,
                                 "perturbations": errors[VALIDATION_ERRORS[i % len(VALIDATION_ERRORS)]]})
                 for i, s in enumerate(robustness_start_states())]
        res = run_episodes(agent, specs, parallel=EVAL_ENVS, env_pool=pool)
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
    """Train; writes config.json, metrics.csv, learning_curve.png, checkpoint.pt, best_actor.npz.

    ``on_eval(metrics)`` is called after each periodic evaluation with that evaluation's figures
    (env steps, wall clock, survived, distances, best, bar) — how a sweep reports a trial."""
    from tqdm import tqdm

    from training.env import ArDroneGoToTargetEnv
    from training.vec_env import VecArDrone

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
    agent = SAC(cfg)
    buffer = ReplayBuffer(min(cfg.buffer_size, cfg.total_env_steps + cfg.num_envs), observation_size(cfg.observation))
    state = RunState()
    if resume:
        ckpt = load_checkpoint(ckpt_path)
        saved = SACConfig.from_dict(ckpt["config"])
        differing = cfg.differences(saved)
        if differing:  # a resumed run is the same run: a changed config would be another experiment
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
        cfg_path.write_text(json.dumps(_jsonable(cfg), indent=2))
        with metrics_path.open("w", newline="") as fh:
            csv.writer(fh).writerow(CSV_FIELDS)
    # in-flight episodes restart on resume (JSBSim state is not picklable); a seed offset by the
    # env-step count keeps the resumed start states fresh
    vec = VecArDrone(cfg.num_envs, seed=cfg.seed * 1000 + state.env_steps, env_kwargs={
        "reward_fn": cfg.reward, "reward_weights": cfg.reward_weights(), "observation": cfg.observation,
        "task": cfg.task, "domain_randomization": cfg.domain_randomization_config()})
    obs = vec.reset()
    eval_pool = [ArDroneGoToTargetEnv(observation=cfg.observation) for _ in range(EVAL_ENVS)]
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
            "config": _jsonable(cfg), "agent": agent.state(), "buffer": buffer.state(),
            "run_state": dataclasses.asdict(state), "torch_rng": torch.get_rng_state(),
            "gen_rng": gen.get_state(), "np_rng": np_rng.bit_generator.state,
        }, ckpt_path)

    bar = tqdm(total=cfg.total_env_steps, initial=state.env_steps, disable=not progress, unit="step",
               dynamic_ncols=True, mininterval=1.0)
    try:
        while state.env_steps < cfg.total_env_steps and not stop["flag"]:
            if state.env_steps < cfg.learning_starts:
                actions = np_rng.uniform(-1, 1, (cfg.num_envs, ACTION_SIZE)).astype(np.float32)
            else:
                actions = agent.act(obs)
            next_obs, rew, term, trunc, infos = vec.step(actions)
            done = term | trunc
            real_next = next_obs.copy()
            if done.any():
                real_next[done] = infos["final_obs"][done]
            buffer.add(obs, actions, rew, real_next, term)
            obs = next_obs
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
                share = min(1.0, state.env_steps / cfg.curriculum_env_steps)
                for env in vec.envs:
                    env.general_task_share = share
            if state.env_steps >= cfg.learning_starts:
                if cfg.final_target_entropy is not None and cfg.autotune_alpha:
                    frac = min(1.0, state.env_steps / cfg.total_env_steps)
                    agent.target_entropy = cfg.target_entropy + frac * (cfg.final_target_entropy - cfg.target_entropy)
                debt += cfg.num_envs * cfg.updates_per_env_step
                while debt >= 1.0:
                    last_losses = agent.update(buffer.sample(cfg.batch_size, gen))
                    debt -= 1.0
            if state.env_steps >= next_eval or state.env_steps >= cfg.total_env_steps:
                next_eval += cfg.eval_every_env_steps
                state.wallclock_s = time.perf_counter() - t0
                ev = evaluate_actor(agent.numpy_actor(), eval_pool, cfg.validation)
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
                if bar_met and cfg.stop_at_bar:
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
    return state


def _num(x) -> float | None:
    return None if x is None else round(float(x), 5)


def _mean(xs) -> float:
    return float(np.mean(xs)) if len(xs) else float("nan")


def _jsonable(cfg: SACConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["actor_hidden"] = list(cfg.actor_hidden)
    d["critic_hidden"] = list(cfg.critic_hidden)
    return d


def _provenance(cfg: SACConfig, state: RunState, ev: dict) -> dict:
    return {"config": _jsonable(cfg), "env_steps": state.env_steps, "wallclock_s": round(state.wallclock_s, 1),
            "eval": ev, "observation_layout": cfg.observation,
            "observation_version": OBSERVATION_VERSIONS[cfg.observation],
            "observation": f"policy.observation.ObservationBuilder({cfg.observation!r}, "
                           f"{observation_size(cfg.observation)} values)",
            "action_map": "flightsim.constants.action_to_pwm: pwm = (a + 1) * 50",
            "motor_order": ", ".join(MOTOR_NAMES)}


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
