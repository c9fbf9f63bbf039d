"""Learning from a demonstrator (``SACConfig.imitation``, training.sac_config.ImitationConfig):
DAgger from the PID before SAC, and the behaviour-cloning anchor that fades out during SAC.

The demonstrator is firmware_bridge.pid_agents' PID flying beside the learner on the
learner's states (:class:`ExpertLabels`); its action in each state is stored with the
transition (the replay buffer's ``expert`` column).  :func:`imitate_expert` runs the DAgger
rounds (Ross, Gordon & Bagnell 2011) and fits the actor's mean to those labels
(:func:`cloning_loss`); SAC's actor loss then adds ``bc_weight`` |a - a_PID|^2
(training.sac.SAC.loss), weighted by :func:`anchor_weight`.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from policy.observation import HISTORY_STEPS, OBSERVATION_LAYOUT
from training.sac import SAC, Actor, ReplayBuffer
from training.sac_config import ImitationConfig, SACConfig
from training.vec_env import step_and_store

if TYPE_CHECKING:
    from training.trainer import RunState


class ExpertLabels:
    """The demonstrator flying beside the learner on the learner's states: its action in each.
    'pid' is the firmware's cascaded PID (it keeps its own integrators per environment, reset
    with each episode); 'observation_pid' the same cascade flying from the observation alone
    (firmware_bridge.pid_agents.ObservationPidAgent); 'predictor_pid' that one behind a Smith
    predictor for a known delay (PredictorPidAgent); 'delay_pid' the predictor for each
    vehicle's own drawn delay (the twin's privileged values: the learner does not see them), with
    ``expert_fast_gains`` where the link has no delay and the motors are fast."""

    def __init__(self, vec, cfg: SACConfig):
        from firmware_bridge.pid_agents import ObservationPidAgent, PidAgent, PredictorPidAgent

        self.vec = vec
        im = cfg.imitation
        gains = im.demonstrator_gains()
        if im.demonstrator == "delay_pid":
            self.agent = DelayPidAgent(vec, im)
        elif im.demonstrator in ("observation_pid", "predictor_pid"):
            self.agent = ObservationPidAgent(gains, im.expert_position_i, im.expert_collective_i)
            if im.demonstrator == "predictor_pid":
                self.agent = PredictorPidAgent(im.expert_delay_steps, self.agent)
        else:
            self.agent = PidAgent(gains)
        for i, env in enumerate(vec.envs):
            self.agent.reset(i, env)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.act(obs, self.vec.envs)

    def episodes_ended(self, done: np.ndarray) -> None:
        for i in np.flatnonzero(done):
            self.agent.reset(int(i), self.vec.envs[i])


class DelayPidAgent:
    """'delay_pid': each vehicle labelled by the controller for its own drawn delay and motors
    (the twin's privileged values, which the learner does not see): the observation PID with
    ``expert_fast_gains`` where there is no delay and the motors are fast, with its own gains
    under a slower motor, and behind the predictor for the drawn delay otherwise (with
    ``expert_flip_without_predictor``, not while turned over).  Its controllers keep no state."""

    def __init__(self, vec, im: ImitationConfig):
        from firmware_bridge.pid_agents import ObservationPidAgent, PredictorPidAgent
        from training.twin_env import PRIVILEGED_VALUES

        base = ObservationPidAgent(im.demonstrator_gains(), im.expert_position_i, im.expert_collective_i)
        self.fast = ObservationPidAgent(im.demonstrator_gains(fast=True), im.expert_position_i,
                                        im.expert_collective_i)
        self.by_delay = [base] + [PredictorPidAgent(d, base) for d in range(1, HISTORY_STEPS + 2)]
        self.fast_max_lag_s = im.expert_fast_max_lag_s
        self.flip_without_predictor = im.expert_flip_without_predictor
        self.vec = vec
        self._delay = PRIVILEGED_VALUES.index("action_delay_steps")
        self._lag = PRIVILEGED_VALUES.index("motor_time_constant_s")

    def reset(self, index: int, env) -> None:
        pass

    def act(self, obs: np.ndarray, envs: list) -> np.ndarray:
        priv = self.vec.privileged
        out = np.empty((obs.shape[0], 4), dtype=np.float32)
        for i, o in enumerate(obs):
            delay = int(round(float(priv[i, self._delay])))
            if self.flip_without_predictor and o[BODY_Z_DOWN] < 0.0:
                controller = self.by_delay[0]
            elif delay == 0 and priv[i, self._lag] <= self.fast_max_lag_s:
                controller = self.fast
            else:
                controller = self.by_delay[delay]
            out[i] = controller.action(o)
        return out


def anchor_weight(im: ImitationConfig, env_steps_since_imitation: int) -> float:
    """The weight of |a - a_PID|^2 in SAC's actor loss: ``bc_weight`` when SAC starts, falling
    linearly to 0 over ``bc_decay_env_steps``."""
    return im.bc_weight * max(0.0, 1.0 - env_steps_since_imitation / im.bc_decay_env_steps)


BODY_Z_DOWN = OBSERVATION_LAYOUT["rotation_matrix"].start + 8
"""The observation's R[2, 2]: the body z axis's downward component, cos(tilt); below 0 upside down."""


def cloning_loss(actor: Actor, obs: torch.Tensor, expert: torch.Tensor, im: ImitationConfig) -> torch.Tensor:
    """The distance of the actor's mean action to the expert's (``loss``: squared, or the tanh's
    matching loss, zero at the fit), states turned over weighted by ``inverted_weight``; with
    ``log_std`` also the log std's to it."""
    mean, log_std = actor(obs)
    weight = torch.where(obs[:, BODY_Z_DOWN] < 0.0, im.inverted_weight, 1.0)
    if im.loss == "matching":  # = BCE of logits 2*mean on p = (1 + a)/2, less its floor (p's entropy)
        p = (1.0 + expert) / 2.0
        entropy = -(torch.special.xlogy(p, p) + torch.special.xlogy(1.0 - p, 1.0 - p))
        per_motor = F.binary_cross_entropy_with_logits(2.0 * mean, p, reduction="none") - entropy
    else:
        per_motor = (torch.tanh(mean) - expert) ** 2
    loss = (weight * per_motor.sum(1)).sum() / weight.sum()
    if im.log_std is not None:
        loss = loss + ((log_std - im.log_std) ** 2).mean()
    return loss


CLONING_LOSS_WINDOW = 200
"""Cloning minibatches whose mean loss a round reports (one minibatch's is noise)."""


def cloning_lr(im: ImitationConfig, update: int) -> float:
    """The cloning step size at ``update`` of a round: ``lr``, or with ``final_lr`` a half
    cosine from it down to that over the round."""
    if im.final_lr is None:
        return im.lr
    progress = update / max(im.updates_per_round - 1, 1)
    span = im.lr - im.final_lr
    return im.final_lr + 0.5 * span * (1 + math.cos(math.pi * progress))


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
    im = cfg.imitation
    cloned = [*agent.actor.net.parameters(), *agent.actor.mean.parameters(),
              *(agent.actor.log_std.parameters() if im.log_std is not None else ())]
    opt = torch.optim.Adam(cloned, lr=im.lr)
    for round_ in range(im.rounds):
        ended = crashed = 0
        for _ in range(im.env_steps_per_round // cfg.num_envs):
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
        for update in range(im.updates_per_round):
            opt.param_groups[0]["lr"] = cloning_lr(im, update)
            o, *_, target = buffer.sample(im.batch_size, gen)
            loss = cloning_loss(agent.actor, o[:, :agent.actor_inputs], target, im)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            recent_losses.append(loss.item())
        log(f"imitation round {round_ + 1}/{im.rounds} ({'PID' if round_ == 0 else 'actor'} flying): "
            f"{ended} episodes ended, {crashed} terminated early; {buffer.size} labels, "
            f"cloning loss {np.mean(recent_losses) if recent_losses else float('nan'):.4f}")
    opt.zero_grad(set_to_none=True)
    agent.actor_frozen = True
    for _ in range(im.critic_warmup_updates if state.env_steps < cfg.total_env_steps else 0):  # SAC follows
        agent.update(buffer.sample(cfg.batch_size, gen))
    agent.actor_frozen = False
    state.imitation_env_steps = state.env_steps
    return obs
