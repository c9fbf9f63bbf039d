"""Soft Actor-Critic for the AR.Drone, top to bottom (CleanRL's layout): networks, replay
buffer, the agent's losses and update, the training loop.

The config and its recipes are in training/sac_config.py; the update's speed machinery (the
hand-written gradient that torch.compile fuses, one flat parameter tensor, a flat Adam) in
training/sac_fast.py, pinned to this file's autograd loss by tests.  Other speed levers: the
replay buffer is one torch tensor (sampling is one gather); float32 everywhere; a fixed small
number of torch threads; environments stepped in-process with the observation written
straight into a preallocated array.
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
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from flightsim.constants import ACTION_SIZE, MOTOR_NAMES
from policy.actor import actor_from_state_dict
from policy.observation import OBSERVATION_LAYOUT, OBSERVATION_SIZES, OBSERVATION_VERSIONS, observation_size
from training.sac_config import LOG_STD_MAX, LOG_STD_MIN, SACConfig
from training.sac_fast import FlatAdam, ensemble_forward, flatten_into_one, twin_q_gradients, views_of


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


# ----------------------------------------------------------------------------- buffer
class ReplayBuffer:
    """Transitions as rows of one tensor ``[obs | act | rew | done | next_obs | expert]``:
    sampling a minibatch is one gather, and the fields are column views of it.  ``expert`` is
    the demonstrator's action in that state (zeros where none was asked)."""

    def __init__(self, capacity: int, obs_size: int = OBSERVATION_SIZES["paper"]):
        self.capacity = capacity
        self.obs_size = n = obs_size
        self._OBS = slice(0, n)
        self._ACT = slice(n, n + ACTION_SIZE)
        self._REW = n + ACTION_SIZE
        self._DONE = self._REW + 1
        self._NEXT = slice(self._DONE + 1, self._DONE + 1 + n)
        self._EXPERT = slice(self._NEXT.stop, self._NEXT.stop + ACTION_SIZE)
        self.rows = torch.zeros(capacity, self._EXPERT.stop)
        self.pos = 0
        self.size = 0

    def add(self, obs, act, rew, next_obs, done, expert=None) -> None:
        n = len(obs)
        block = torch.zeros(n, self.rows.shape[1])
        block[:, self._OBS] = torch.from_numpy(np.asarray(obs, np.float32))
        block[:, self._ACT] = torch.from_numpy(np.asarray(act, np.float32))
        block[:, self._REW] = torch.from_numpy(np.asarray(rew, np.float32))
        block[:, self._DONE] = torch.from_numpy(np.asarray(done, np.float32))
        block[:, self._NEXT] = torch.from_numpy(np.asarray(next_obs, np.float32))
        if expert is not None:
            block[:, self._EXPERT] = torch.from_numpy(np.asarray(expert, np.float32))
        idx = (torch.arange(n) + self.pos) % self.capacity
        self.rows[idx] = block
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int, gen: torch.Generator):
        """(obs, act, rew, next_obs, done, expert) of ``batch`` uniformly drawn transitions."""
        rows = self.rows.index_select(0, torch.randint(0, self.size, (batch,), generator=gen))
        return (rows[:, self._OBS], rows[:, self._ACT], rows[:, self._REW], rows[:, self._NEXT],
                rows[:, self._DONE], rows[:, self._EXPERT])

    def state(self) -> dict:
        rows = self.rows[:self.size]
        return {"obs": rows[:, self._OBS].clone(), "act": rows[:, self._ACT].clone(),
                "rew": rows[:, self._REW].clone(), "next_obs": rows[:, self._NEXT].clone(),
                "done": rows[:, self._DONE].clone(), "expert": rows[:, self._EXPERT].clone(), "pos": self.pos}

    def load(self, st: dict) -> None:
        n = len(st["rew"])
        if n > self.capacity:
            raise ValueError("checkpoint buffer larger than the configured capacity")
        self.pos = 0
        self.size = 0
        expert = st.get("expert")  # checkpoints from before demonstrations have none
        self.add(st["obs"].numpy(), st["act"].numpy(), st["rew"].numpy(), st["next_obs"].numpy(),
                 st["done"].numpy(), None if expert is None else expert.numpy())
        self.pos = int(st["pos"]) % self.capacity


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
        self._bc_weight = torch.tensor(0.0)
        self.actor_frozen = False
        """Critics learn, the actor and temperature do not (the critic warm-up after imitation)."""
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
    def bc_weight(self) -> float:
        """Weight of the behaviour-cloning term in the actor's loss (0: plain SAC)."""
        return float(self._bc_weight)

    @bc_weight.setter
    def bc_weight(self, value: float) -> None:
        self._bc_weight.fill_(value)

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
        if self.actor_frozen:  # zero from the start, so Adam's moments keep them still
            self.opt.grad[self.n_critic:].zero_()
        self.opt.step()
        with torch.no_grad():
            self.flat_target.lerp_(self.flat[:self.n_critic], self.cfg.tau)
        self.updates += 1
        return stats

    def _hand_gradients(self, batch, noise: torch.Tensor):
        """``twin_q_gradients`` on this agent's networks (compiled when configured; if the
        compiler is unavailable, e.g. no C++ toolchain, it says so once and runs eagerly)."""
        args = (self.nets, *batch, noise, self.log_alpha, self._target_entropy, self._bc_weight, self.cfg.gamma)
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
        update), which is SAC's original formulation.  With demonstrations the actor's loss adds
        ``bc_weight`` times the squared distance of its action to the expert's (TD3+BC's anchor,
        Fujimoto & Gu 2021, on the sampled action).
        """
        obs, act, rew, next_obs, done, expert = batch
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
        actor_loss = (alpha * logp_pi - q_pi).mean() + self._bc_weight * ((a_pi - expert) ** 2).sum(1).mean()
        loss = critic_loss + actor_loss
        if cfg.autotune_alpha:
            loss = loss - (self.log_alpha * (logp_pi.detach() + self.target_entropy)).mean()
        return loss, {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                      "entropy": -logp_pi.detach().mean()}

    def _update_paper(self, batch) -> dict:
        """The paper's SAC (v1): V and target V, twin Q, fixed or tuned alpha, sequential steps."""
        obs, act, rew, next_obs, done, _ = batch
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


def step_and_store(vec, obs: np.ndarray, actions: np.ndarray, buffer: ReplayBuffer, labels=None, expert=None):
    """Step the environments and store the transitions (the true last observation of an
    episode that ended, not the next episode's first); the expert's episodes end with them.
    Returns the next observations, rewards, terminations, truncations and their union."""
    next_obs, rew, term, trunc, infos = vec.step(actions)
    done = term | trunc
    real_next = next_obs.copy()
    if done.any():
        real_next[done] = infos["final_obs"][done]
        if expert is not None:
            expert.episodes_ended(done)
    buffer.add(obs, actions, rew, real_next, term, labels)
    return next_obs, rew, term, trunc, done


# ----------------------------------------------------------------------------- demonstrations
class ExpertLabels:
    """The demonstrator flying beside the learner on the learner's states: its action in each.
    'pid' is the firmware's cascaded PID (it keeps its own integrators per environment, reset
    with each episode); 'observation_pid' the same cascade flying from the observation alone
    (training.evaluate.ObservationPidAgent)."""

    def __init__(self, vec, cfg: SACConfig):
        from training.evaluate import ObservationPidAgent, PidAgent

        self.vec = vec
        gains = cfg.demonstrator_gains()
        if cfg.demonstrations == "observation_pid":
            self.agent = ObservationPidAgent(gains, cfg.expert_position_i, cfg.expert_collective_i)
        else:
            self.agent = PidAgent(gains)
        for i, env in enumerate(vec.envs):
            self.agent.reset(i, env)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.act(obs, self.vec.envs)

    def episodes_ended(self, done: np.ndarray) -> None:
        for i in np.flatnonzero(done):
            self.agent.reset(int(i), self.vec.envs[i])


BODY_Z_DOWN = OBSERVATION_LAYOUT["rotation_matrix"].start + 8
"""The observation's R[2, 2]: the body z axis's downward component, cos(tilt); below 0 upside down."""


def cloning_loss(actor: Actor, obs: torch.Tensor, expert: torch.Tensor, cfg: SACConfig) -> torch.Tensor:
    """The distance of the actor's mean action to the expert's (``imitation_loss``: squared, or
    the tanh's matching loss, zero at the fit), states turned over weighted by
    ``imitation_inverted_weight``; with ``imitation_log_std`` also the log std's to it."""
    mean, log_std = actor(obs)
    weight = torch.where(obs[:, BODY_Z_DOWN] < 0.0, cfg.imitation_inverted_weight, 1.0)
    if cfg.imitation_loss == "matching":  # = BCE of logits 2*mean on p = (1 + a)/2, less its floor (p's entropy)
        p = (1.0 + expert) / 2.0
        entropy = -(torch.special.xlogy(p, p) + torch.special.xlogy(1.0 - p, 1.0 - p))
        per_motor = F.binary_cross_entropy_with_logits(2.0 * mean, p, reduction="none") - entropy
    else:
        per_motor = (torch.tanh(mean) - expert) ** 2
    loss = (weight * per_motor.sum(1)).sum() / weight.sum()
    if cfg.imitation_log_std is not None:
        loss = loss + ((log_std - cfg.imitation_log_std) ** 2).mean()
    return loss


CLONING_LOSS_WINDOW = 200
"""Cloning minibatches whose mean loss a round reports (one minibatch's is noise)."""


def cloning_lr(cfg: SACConfig, update: int) -> float:
    """The cloning step size at ``update`` of a round: ``imitation_lr``, or with
    ``imitation_final_lr`` a half cosine from it down to that over the round."""
    if cfg.imitation_final_lr is None:
        return cfg.imitation_lr
    progress = update / max(cfg.imitation_updates_per_round - 1, 1)
    span = cfg.imitation_lr - cfg.imitation_final_lr
    return cfg.imitation_final_lr + 0.5 * span * (1 + math.cos(math.pi * progress))


def imitate_expert(agent: SAC, vec, obs: np.ndarray, expert: ExpertLabels, buffer: ReplayBuffer, cfg: SACConfig,
                   state: RunState, gen: torch.Generator, bar, log, stopped=lambda: False) -> np.ndarray:
    """DAgger (Ross, Gordon & Bagnell 2011): round 0 flies the expert, later rounds the actor's
    mean action; the expert labels every state either way, and after each round the actor's
    mean is fitted to all labels so far (they are the buffer's ``expert`` column).  Every
    transition stays in the replay buffer, so SAC starts from a policy that flies and a buffer
    of its flights; a critic warm-up then fits the critics to that policy with the actor held
    (when SAC follows: a run that ends with the imitation skips it).
    Returns the environments' current observations; if ``stopped()`` turns true (SIGTERM) it
    returns at once, unfinished (a resumed run imitates again from the start)."""
    fit_std = cfg.imitation_log_std is not None
    cloned = [*agent.actor.net.parameters(), *agent.actor.mean.parameters(),
              *(agent.actor.log_std.parameters() if fit_std else ())]
    opt = torch.optim.Adam(cloned, lr=cfg.imitation_lr)
    for round_ in range(cfg.imitation_rounds):
        ended = crashed = 0
        for _ in range(cfg.imitation_env_steps_per_round // cfg.num_envs):
            if stopped():
                return obs
            labels = expert(obs)
            if round_ == 0:
                actions = labels
            else:
                with torch.no_grad():
                    actions = torch.tanh(agent.actor(torch.from_numpy(obs))[0]).numpy()
            obs, _, term, _, done = step_and_store(vec, obs, actions, buffer, labels, expert)
            ended += int(done.sum())
            crashed += int(term.sum())
            state.env_steps += cfg.num_envs
            bar.update(cfg.num_envs)
        recent_losses: deque[float] = deque(maxlen=CLONING_LOSS_WINDOW)
        for update in range(cfg.imitation_updates_per_round):
            opt.param_groups[0]["lr"] = cloning_lr(cfg, update)
            o, *_, target = buffer.sample(cfg.imitation_batch_size, gen)
            loss = cloning_loss(agent.actor, o, target, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            recent_losses.append(loss.item())
        log(f"imitation round {round_ + 1}/{cfg.imitation_rounds} ({'PID' if round_ == 0 else 'actor'} flying): "
            f"{ended} episodes ended, {crashed} terminated early; {buffer.size} labels, "
            f"cloning loss {np.mean(recent_losses) if recent_losses else float('nan'):.4f}")
    opt.zero_grad(set_to_none=True)
    agent.actor_frozen = True
    for _ in range(cfg.critic_warmup_updates if state.env_steps < cfg.total_env_steps else 0):  # SAC follows
        agent.update(buffer.sample(cfg.batch_size, gen))
    agent.actor_frozen = False
    state.imitation_env_steps = state.env_steps
    return obs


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
    imitation_env_steps: int | None = None
    """Env steps when the imitation ended (None: not done, or no demonstrations)."""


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
        cfg_path.write_text(json.dumps(cfg.to_json(), indent=2))
        with metrics_path.open("w", newline="") as fh:
            csv.writer(fh).writerow(CSV_FIELDS)
    # in-flight episodes restart on resume (JSBSim state is not picklable); a seed offset by the
    # env-step count keeps the resumed start states fresh
    vec = VecArDrone(cfg.num_envs, seed=cfg.seed * 1000 + state.env_steps, env_kwargs={
        "reward_fn": cfg.reward, "reward_weights": cfg.reward_weights(), "observation": cfg.observation,
        "task": cfg.task, "domain_randomization": cfg.domain_randomization_config()})
    obs = vec.reset()
    eval_pool = [ArDroneGoToTargetEnv(observation=cfg.observation) for _ in range(EVAL_ENVS)]
    expert = ExpertLabels(vec, cfg) if cfg.demonstrations != "none" else None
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
            "config": cfg.to_json(), "agent": agent.state(), "buffer": buffer.state(),
            "run_state": dataclasses.asdict(state), "torch_rng": torch.get_rng_state(),
            "gen_rng": gen.get_state(), "np_rng": np_rng.bit_generator.state,
        }, ckpt_path)

    def periodic_evaluation() -> bool:
        """Evaluate the actor (deterministic), keep it if best, log; True when the bar is met."""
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
        return bar_met

    bar = tqdm(total=cfg.total_env_steps, initial=state.env_steps, disable=not progress, unit="step",
               dynamic_ncols=True, mininterval=1.0)
    try:
        if expert is not None and state.imitation_env_steps is None:
            obs = imitate_expert(agent, vec, obs, expert, buffer, cfg, state, gen, bar, log_fn or bar.write,
                                 stopped=lambda: stop["flag"])
            next_eval = (state.env_steps // cfg.eval_every_env_steps + 1) * cfg.eval_every_env_steps
            if state.imitation_env_steps is not None:
                periodic_evaluation()  # the imitation's actor is a candidate for the best
                save_checkpoint()
        while state.env_steps < cfg.total_env_steps and not stop["flag"]:
            labels = None
            if expert is not None:  # the anchor to the expert fades out after the imitation
                since = state.env_steps - state.imitation_env_steps
                weight = cfg.bc_weight * max(0.0, 1.0 - since / cfg.bc_decay_env_steps)
                agent.bc_weight = weight
                if weight > 0:
                    labels = expert(obs)
            if state.env_steps < cfg.learning_starts:
                actions = np_rng.uniform(-1, 1, (cfg.num_envs, ACTION_SIZE)).astype(np.float32)
            else:
                actions = agent.act(obs)
            obs, rew, term, trunc, done = step_and_store(vec, obs, actions, buffer, labels, expert)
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
                if periodic_evaluation() and cfg.stop_at_bar:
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


def _provenance(cfg: SACConfig, state: RunState, ev: dict) -> dict:
    return {"config": cfg.to_json(), "env_steps": state.env_steps, "wallclock_s": round(state.wallclock_s, 1),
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
