"""Soft Actor-Critic for the AR.Drone, the algorithm alone, top to bottom (CleanRL's
``sac_continuous_action.py`` layout): the networks, the replay buffer, the losses and one
``update`` per minibatch, by autograd, so the code reads as the paper's equations.

Two variants (``SACConfig.variant``): 'twin_q', modern SAC (Haarnoja et al. 2018b: twin Q
with target Qs, an automatic temperature), the shipped policies' algorithm; and 'paper', the
SAC of the paper (Haarnoja et al. 2018a, v1: a V network with a target V), kept as a short
update of its own so the paper's recipe can be reproduced.

Around it: the config and recipes in training/sac_config.py; the same twin-Q update as a
hand-written gradient, flat Adam and torch.compile in training/sac_fast.py (``FastSAC``, what
training runs by default, pinned to :meth:`SAC.loss` by tests/test_sac.py); learning from a
demonstrator in training/imitation.py; the training loop in training/trainer.py.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from flightsim.constants import ACTION_SIZE
from policy.actor import actor_from_state_dict
from policy.observation import OBSERVATION_LAYOUT, OBSERVATION_SIZES, OBSERVATION_VERSIONS, observation_size
from training.sac_config import LOG_STD_MAX, LOG_STD_MIN, SACConfig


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
        """a = tanh(u), u = mean + std * noise, and log pi(a | s)."""
        mean, log_std = self(obs)
        std = log_std.exp()
        u = mean + std * (torch.randn_like(mean) if noise is None else noise)
        a = torch.tanh(u)
        # log N(u; mean, std) - sum log(1 - tanh(u)^2), the latter in a stable form
        logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, logp


def residual_actor(base, hidden: tuple[int, ...], obs_size: int, log_std: float) -> tuple[Actor, dict]:
    """An actor that starts as ``base`` (a policy.actor.NumpyActor, frozen) with a trainable branch
    of ``hidden`` beside it: residual SAC (Johannink et al. 2019) in the squash's input,
    tanh(mean_base(s) + mean_branch(s)), as ONE network, so it saves, flies and exports as any
    actor.  Each layer is block-structured: the base's units read only the base's inputs (its
    observation is a prefix of ``obs_size``'s layout) and its own units, with its weights; the
    branch's units read everything (the base's features too); the mean head sums both, the
    branch's part zero at the start, so the actor's mean IS the base's until SAC moves it.  The
    log-std head starts flat at ``log_std``.  Returns the actor and, per parameter name, a mask
    of the entries SAC may change (the base's entries and the zeros that keep it apart: False)."""
    base_layers = base.layers
    if len(base_layers) - 1 != len(hidden):
        raise ValueError(f"residual_base has {len(base_layers) - 1} hidden layers; actor_hidden (the branch) must "
                         f"have as many, got {list(hidden)}")
    base_in = base_layers[0][0].shape[0]
    if base_in > obs_size:
        raise ValueError(f"residual_base reads {base_in} observation values, more than the actor's {obs_size}")
    sizes = [w.shape[1] for w, _ in base_layers[:-1]]
    actor = Actor(tuple(b + h for b, h in zip(sizes, hidden, strict=True)), obs_size)
    linears = [m for m in actor.net if isinstance(m, nn.Linear)]
    masks: dict[str, torch.Tensor] = {}
    names = {id(m): f"net.{i}" for i, m in enumerate(actor.net)} | {id(actor.mean): "mean"}
    with torch.no_grad():
        prev_base = base_in
        for layer, (w, b), nb in zip([*linears, actor.mean], base_layers, [*sizes, ACTION_SIZE], strict=True):
            keep = torch.ones_like(layer.weight, dtype=torch.bool)
            layer.weight[:nb, :] = 0.0
            layer.weight[:nb, :prev_base] = torch.from_numpy(np.ascontiguousarray(w.T))
            keep[:nb, :] = False  # the base's rows: its weights, and zeros for what it does not read
            keep_b = torch.ones_like(layer.bias, dtype=torch.bool)
            layer.bias[:nb] = torch.from_numpy(np.asarray(b))
            if layer is actor.mean:
                layer.weight[:, prev_base:] = 0.0  # the branch's share of the mean: zero at the start
                keep[:, prev_base:] = True
            else:
                keep_b[:nb] = False
            masks[f"{names[id(layer)]}.weight"], masks[f"{names[id(layer)]}.bias"] = keep, keep_b
            prev_base = nb
        actor.log_std.weight.zero_()
        c = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
        actor.log_std.bias.fill_(math.atanh((log_std - LOG_STD_MIN) / c - 1.0))
    return actor, masks


def ensemble_forward(weights: list[torch.Tensor], biases: list[torch.Tensor], h: torch.Tensor,
                     layer_norm: bool = False) -> torch.Tensor:
    """(E, B, in) -> (E, B): one baddbmm per layer for all members (``layer_norm``: a
    parameter-free LayerNorm before each hidden ReLU)."""
    n = len(weights)
    for i in range(n):
        h = torch.baddbmm(biases[i], h, weights[i])
        if i < n - 1:
            if layer_norm:
                h = F.layer_norm(h, h.shape[-1:])
            h = torch.relu(h)
    return h.squeeze(-1)


class EnsembleMLP(nn.Module):
    """E independent MLPs evaluated with one batched matmul per layer (the twin critics)."""

    def __init__(self, ensemble: int, in_size: int, hidden: tuple[int, ...], out_size: int = 1,
                 layer_norm: bool = False):
        super().__init__()
        self.layer_norm = layer_norm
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
        return ensemble_forward(list(self.weights), list(self.biases), x.unsqueeze(0).expand(self.ensemble, -1, -1),
                                self.layer_norm)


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

def anchor_gate(obs: torch.Tensor, radius_m: float, floor: float = 0.0) -> torch.Tensor:
    """The anchor's share per state (SACConfig.anchor_radius_m, anchor_floor):
    floor + (1 - floor) exp(-(d / radius)^2) with d the distance to the target, the
    observation's position - target."""
    bump = torch.exp(-(obs[:, OBSERVATION_LAYOUT["relative_position_ned"]] ** 2).sum(1) / (radius_m * radius_m))
    return floor + (1.0 - floor) * bump  # floor 0: the bump itself, bit for bit


class SAC:
    """The actor, the twin critics, their targets (or the paper's V and target V), the
    temperature alpha = exp(log_alpha), and one update per minibatch."""

    def __init__(self, cfg: SACConfig):
        self.cfg = cfg
        obs_size = observation_size(cfg.observation)
        self.actor_inputs = obs_size
        """The first columns of a stored observation, what the actor sees (the rest: the critics'
        privileged values, SACConfig.privileged_critic)."""
        obs_size = cfg.critic_observation_size()  # the critics' (and V's) view
        in_q = obs_size + ACTION_SIZE
        self.actor = Actor(cfg.actor_hidden, self.actor_inputs)
        self.trainable: dict[str, torch.Tensor] = {}
        """Residual SAC (``cfg.residual_base``): per actor parameter, the entries SAC may change."""
        if cfg.residual_base:
            from policy.actor import load_actor

            self.actor, self.trainable = residual_actor(load_actor(cfg.residual_base), cfg.actor_hidden,
                                                        self.actor_inputs, cfg.residual_log_std)
        self.q = EnsembleMLP(2, in_q, cfg.critic_hidden, layer_norm=cfg.critic_layer_norm)
        self.q_target = None  # twin_q bootstraps from target Qs; the paper's variant from a target V
        if cfg.variant == "twin_q":
            self.q_target = EnsembleMLP(2, in_q, cfg.critic_hidden, layer_norm=cfg.critic_layer_norm)
            self.q_target.load_state_dict(self.q.state_dict())
        else:
            self.v = EnsembleMLP(1, obs_size, cfg.critic_hidden)
            self.v_target = EnsembleMLP(1, obs_size, cfg.critic_hidden)
            self.v_target.load_state_dict(self.v.state_dict())
        self.log_alpha = torch.tensor(math.log(cfg.alpha), requires_grad=cfg.autotune_alpha)
        self._target_entropy = torch.tensor(float(cfg.target_entropy))  # a tensor: no recompiles as it moves
        self._bc_weight = torch.tensor(0.0)
        self.actor_frozen = False
        """Critics learn, the actor and temperature do not (the critic warm-up after imitation)."""
        self.updates = 0
        self._make_optimisers()

    def _make_optimisers(self) -> None:
        cfg = self.cfg
        alpha = [self.log_alpha] if cfg.autotune_alpha else []
        for name, p in self.actor.named_parameters():  # residual SAC: the base's entries get no gradient
            if name in self.trainable:
                p.register_hook(lambda g, keep=self.trainable[name]: g * keep)
        if cfg.variant == "twin_q":  # one simultaneous step: one Adam, a learning rate per part
            groups = [{"params": list(self.q.parameters()), "lr": cfg.critic_lr},
                      {"params": list(self.actor.parameters()), "lr": cfg.actor_lr}]
            self.opt = torch.optim.Adam(groups + ([{"params": alpha, "lr": cfg.alpha_lr}] if alpha else []))
            return
        self.critic_opt = torch.optim.Adam([*self.q.parameters(), *self.v.parameters()], lr=cfg.critic_lr,
                                           foreach=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, foreach=True)
        self.alpha_opt = torch.optim.Adam(alpha, lr=cfg.alpha_lr) if alpha else None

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

    def set_actor_lr_scale(self, scale: float) -> None:
        """The actor's learning rate is ``scale`` x its configured one (SACConfig.actor_lr_ramp_env_steps)."""
        self.opt.param_groups[1]["lr"] = self.cfg.actor_lr * scale

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def loss(self, batch, noise: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The twin-Q update's definition: critic, actor and temperature losses in one sum.

            a' ~ pi(.|s'),  y = r + gamma (1 - d) (min_j Qtarget_j(s', a') - alpha log pi(a'|s'))
            L_Q  = sum_j mean (Q_j(s, a) - y)^2
            L_pi = mean (alpha log pi(a~|s) - min_j Q_j(s, a~)) + bc_weight mean g(s) |a~ - a_expert|^2
            L_alpha = -mean log_alpha (log pi(a~|s) + target_entropy)

        with a~ ~ pi(.|s) drawn by ``noise`` (the first half for s, the second for s').  The actor
        sees the critics from before this step's critic update (a simultaneous update, SAC's
        original formulation): its gradient flows through the critics' detached weights into a~
        only.  The ``bc_weight`` term is TD3+BC's anchor (Fujimoto & Gu 2021) on the sampled action;
        g(s) = 1, or :func:`anchor_gate` with ``anchor_radius_m`` and ``anchor_floor``.
        """
        obs, act, rew, next_obs, done, expert = batch
        b = obs.shape[0]
        alpha = self.log_alpha.detach().exp()
        a_all, logp_all = self.actor.sample(torch.cat([obs, next_obs])[:, :self.actor_inputs], noise)  # [s; s']
        a_pi, logp_pi = a_all[:b], logp_all[:b]
        a_next, logp_next = a_all[b:].detach(), logp_all[b:].detach()
        with torch.no_grad():
            q_next = self.q_target(torch.cat([next_obs, a_next], 1)).min(0).values
            y = rew + self.cfg.gamma * (1 - done) * (q_next - alpha * logp_next)
        x_pi = torch.cat([obs, a_pi], 1).unsqueeze(0).expand(2, -1, -1)
        q_pi = ensemble_forward([w.detach() for w in self.q.weights], [v.detach() for v in self.q.biases],
                                x_pi, self.q.layer_norm).min(0).values
        q_data = self.q(torch.cat([obs, act], 1))
        critic_loss = ((q_data - y) ** 2).mean(1).sum()
        if self.cfg.anchor_radius_m:  # (the else branch keeps the ungated runs' floats as they were)
            gate = anchor_gate(obs, self.cfg.anchor_radius_m, self.cfg.anchor_floor)
            anchor = self._bc_weight * (gate * ((a_pi - expert) ** 2).sum(1)).mean()
        else:
            anchor = self._bc_weight * ((a_pi - expert) ** 2).sum(1).mean()
        actor_loss = (alpha * logp_pi - q_pi).mean() + anchor
        loss = critic_loss + actor_loss
        if self.cfg.autotune_alpha:
            loss = loss - (self.log_alpha * (logp_pi.detach() + self.target_entropy)).mean()
        return loss, {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                      "entropy": -logp_pi.detach().mean()}

    def update(self, batch) -> dict:
        """One step of the critics, the actor and the temperature on one minibatch; then the
        target critics move toward the critics by ``tau``."""
        if self.cfg.variant == "paper":
            return self.update_paper(batch)
        loss, stats = self.loss(batch, torch.randn(2 * batch[0].shape[0], ACTION_SIZE))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.actor_frozen:  # zero from the start, so Adam's moments keep them still
            for group in self.opt.param_groups[1:]:  # the actor's and the temperature's
                for p in group["params"]:
                    p.grad.zero_()
        self.opt.step()
        polyak(self.q_target, self.q, self.cfg.tau)
        self.updates += 1
        return stats

    def update_paper(self, batch) -> dict:
        """The paper's SAC (v1), sequential steps: twin Q toward r + gamma (1 - d) Vtarget(s'),
        V toward min_j Q_j(s, a~) - alpha log pi(a~|s); the actor (every ``policy_frequency``)
        by mean(alpha log pi - min_j Q_j) and the temperature as in :meth:`loss`; Vtarget by tau."""
        obs, act, rew, next_obs, done, _ = batch
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            y = rew + cfg.gamma * (1 - done) * self.v_target(next_obs)[0]
            a_new, logp_new = self.actor.sample(obs[:, :self.actor_inputs])
            v_y = self.q(torch.cat([obs, a_new], 1)).min(0).values - alpha * logp_new
        q = self.q(torch.cat([obs, act], 1))
        v = self.v(obs)[0]
        critic_loss = ((q - y) ** 2).mean(1).sum() + 0.5 * ((v - v_y) ** 2).mean()
        _step(self.critic_opt, critic_loss)
        out = {"critic_loss": critic_loss.detach()}
        if self.updates % cfg.policy_frequency == 0:
            self.q.requires_grad_(False)
            a, logp = self.actor.sample(obs[:, :self.actor_inputs])
            actor_loss = (alpha * logp - self.q(torch.cat([obs, a], 1)).min(0).values).mean()
            _step(self.actor_opt, actor_loss)
            self.q.requires_grad_(True)
            out["actor_loss"] = actor_loss.detach()
            out["entropy"] = -logp.detach().mean()
            if self.alpha_opt is not None:
                _step(self.alpha_opt, -(self.log_alpha * (logp.detach() + self.target_entropy)).mean())
        polyak(self.v_target, self.v, cfg.tau)
        self.updates += 1
        return out

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a, _ = self.actor.sample(torch.from_numpy(obs))
        return a.numpy()

    def numpy_actor(self, metadata: dict | None = None):
        """A snapshot of the actor as policy.actor's numpy network."""
        meta = {"observation_layout": self.cfg.observation,
                "observation_version": OBSERVATION_VERSIONS[self.cfg.observation], **(metadata or {})}
        return actor_from_state_dict({k: v.clone() for k, v in self.actor.state_dict().items()}, meta)

    def _parts(self) -> dict:
        """What a checkpoint holds beside the actor, critics and temperature: name -> module or optimiser."""
        if self.cfg.variant == "twin_q":
            return {"q_target": self.q_target, "opt": self.opt}
        parts = {"v": self.v, "v_target": self.v_target, "critic_opt": self.critic_opt, "actor_opt": self.actor_opt}
        return parts | ({"alpha_opt": self.alpha_opt} if self.alpha_opt is not None else {})

    def state(self) -> dict:
        def copy(part) -> dict:  # detached from the live tensors
            st = part.state_dict()
            return {k: v.clone() for k, v in st.items()} if isinstance(part, nn.Module) else st

        return {"actor": copy(self.actor), "q": copy(self.q), "log_alpha": self.log_alpha.detach().clone(),
                "updates": self.updates, "target_entropy": self.target_entropy,
                **{name: copy(part) for name, part in self._parts().items()}}

    def load(self, st: dict) -> None:
        self.actor.load_state_dict(st["actor"])
        self.q.load_state_dict(st["q"])
        with torch.no_grad():
            self.log_alpha.copy_(st["log_alpha"])
        self.updates = int(st["updates"])
        self.target_entropy = float(st["target_entropy"])
        for name, part in self._parts().items():
            if name in st:  # runs from before the temperature's optimiser was saved have none
                part.load_state_dict(st[name])


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, as foreach kernels."""
    with torch.no_grad():
        tgt, src = list(target.parameters()), list(online.parameters())
        torch._foreach_mul_(tgt, 1 - tau)
        torch._foreach_add_(tgt, src, alpha=tau)
