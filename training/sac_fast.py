"""The SAC update's speed path (training/sac.py is the algorithm; this is the same twin-Q
update, made fast), chosen by ``SACConfig.manual_gradients`` (:func:`make_agent`):

- the twin-Q update's gradients written out by hand (``twin_q_gradients``, a pure function
  that torch.compile fuses; :meth:`training.sac.SAC.loss` is the same update as an autograd
  loss, and tests/test_sac.py pins the two together, gradients and training steps);
- every trained tensor a view of one flat tensor (``flatten_into_one``, ``views_of``), so Adam
  (``FlatAdam``) and the polyak average are a few kernels in all;
- the twin critics as one batched network (training.sac.ensemble_forward, one baddbmm per
  layer for both members) in the autograd update as well.

Measured by ``uav bench train``.
"""

from __future__ import annotations

import math
import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from flightsim.constants import ACTION_SIZE
from training.sac import SAC, anchor_gate, ensemble_forward
from training.sac_config import LOG_STD_MAX, LOG_STD_MIN, SACConfig


def make_agent(cfg: SACConfig) -> SAC:
    """The agent a config asks for: twin_q with ``manual_gradients`` (the default) the fast
    path, :class:`FastSAC`; otherwise training.sac.SAC's autograd update."""
    return FastSAC(cfg) if cfg.variant == "twin_q" and cfg.manual_gradients else SAC(cfg)


class FastSAC(SAC):
    """:class:`training.sac.SAC`'s twin-Q update by ``twin_q_gradients`` (compiled when
    ``SACConfig.compile``) and one :class:`FlatAdam` over one flat tensor of every trained
    parameter, critics first, so the polyak average is one lerp over its head."""

    def _make_optimisers(self) -> None:
        cfg = self.cfg
        self.trained = [*self.q.parameters(), *self.actor.parameters(), self.log_alpha]
        self.flat = flatten_into_one(self.trained)
        self.flat_target = flatten_into_one(list(self.q_target.parameters()))
        self.n_critic = self.flat_target.numel()
        lr = torch.full_like(self.flat, cfg.actor_lr)
        lr[:self.n_critic] = cfg.critic_lr
        lr[-1] = cfg.alpha_lr if cfg.autotune_alpha else 0.0
        off = self.n_critic
        for name, p in self.actor.named_parameters():  # residual SAC: the base's entries stay as they are
            if name in self.trainable:
                lr[off:off + p.numel()] *= self.trainable[name].reshape(-1)
            off += p.numel()
        self.actor_lr = lr[self.n_critic:-1].clone()
        """The actor's per-entry learning rates (0 where frozen): SACConfig.actor_lr_ramp_env_steps scales them."""
        self.opt = FlatAdam(self.flat, lr)
        linears = [m for m in self.actor.net if isinstance(m, nn.Linear)]
        self.nets = ([m.weight for m in linears], [m.bias for m in linears], self.actor.mean.weight,
                     self.actor.mean.bias, self.actor.log_std.weight, self.actor.log_std.bias,
                     list(self.q.weights), list(self.q.biases), list(self.q_target.weights),
                     list(self.q_target.biases))
        self._gradients = torch.compile(twin_q_gradients, dynamic=False) if cfg.compile else twin_q_gradients

    def set_actor_lr_scale(self, scale: float) -> None:
        self.opt.lr[self.n_critic:-1] = self.actor_lr * scale

    def update(self, batch) -> dict:
        noise = torch.randn(2 * batch[0].shape[0], ACTION_SIZE)
        with torch.no_grad():
            flat, critic_loss, actor_loss, entropy = self.hand_gradients(batch, noise)
        self.opt.grad.copy_(flat)
        if self.actor_frozen:  # zero from the start, so Adam's moments keep them still
            self.opt.grad[self.n_critic:].zero_()
        self.opt.step()
        with torch.no_grad():
            self.flat_target.lerp_(self.flat[:self.n_critic], self.cfg.tau)
        self.updates += 1
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "entropy": entropy}

    def hand_gradients(self, batch, noise: torch.Tensor):
        """``twin_q_gradients`` on this agent's networks (compiled when configured; if the
        compiler is unavailable, e.g. no C++ toolchain, it says so once and runs eagerly)."""
        args = (self.nets, *batch, noise, self.log_alpha, self._target_entropy, self._bc_weight, self.cfg.gamma,
                self.cfg.critic_layer_norm, self.cfg.anchor_radius_m, self.cfg.anchor_floor)
        try:
            return self._gradients(*args)
        except Exception as exc:  # torch.compile's backends raise assorted errors
            if self._gradients is twin_q_gradients:
                raise
            warnings.warn(f"torch.compile unavailable ({type(exc).__name__}: {exc}); running eagerly",
                          stacklevel=2)
            self._gradients = twin_q_gradients
            return twin_q_gradients(*args)


def twin_q_gradients(nets: tuple, obs, act, rew, next_obs, done, expert, noise, log_alpha, target_entropy,
                     bc_weight, gamma: float, layer_norm: bool = False, anchor_radius_m: float = 0.0,
                     anchor_floor: float = 0.0
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The gradient of ``training.sac.SAC.loss`` written out by hand, as one flat vector in the
    order of ``FastSAC.trained`` (critic weights, critic biases, actor layers, log alpha); plus
    the critic loss, actor loss and entropy.  A pure function of tensors, so torch.compile
    fuses it (``SACConfig.compile``).

    Actor: h = MLP(x), mean and t = tanh(head) from h, log_std = MIN + c (t + 1),
    u = mean + std * noise, a = tanh(u),
    logp = sum(-noise^2 / 2 - log_std - log(2 pi) / 2 + log(1 - tanh(u)^2)).
    With L_actor = mean(alpha logp - min_e Q_e(s, a) + bc_weight |a - expert|^2):
    dL/du = (alpha 2a - (dQ/da - 2 bc_weight (a - expert)) (1 - a^2)) / B, dL/dmean = dL/du,
    dL/dlog_std = dL/du * std * noise - alpha / B.
    Critics: dL/dQ_e = 2 (Q_e - y) / B for each member.  Temperature:
    dL/dlog_alpha = -mean(logp + target_entropy).  ``layer_norm`` (SACConfig.critic_layer_norm):
    each hidden layer n = (z - mean z) r with r = 1 / sqrt(var z + eps) before its ReLU, so
    dL/dz = r (dL/dn - mean(dL/dn) - n mean(dL/dn n)) over the layer's units.
    ``anchor_radius_m``, ``anchor_floor`` (SACConfig's): bc_weight is scaled per state by
    training.sac.anchor_gate.
    """
    actor_w, actor_b, mean_w, mean_b, std_w, std_b, q_w, q_b, target_w, target_b = nets
    b = obs.shape[0]
    alpha = log_alpha.exp()
    # actor on [s; s'] (the s' half feeds the target only): the first columns, its observation (the
    # rest are the critics' privileged values, SACConfig.privileged_critic)
    hidden = [torch.cat([obs, next_obs])[:, :actor_w[0].shape[1]]]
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
    q_next = ensemble_forward(target_w, target_b, torch.cat([next_obs, a[b:]], 1).expand(2, -1, -1),
                              layer_norm).min(0).values
    y = rew + gamma * (1 - done) * (q_next - alpha * logp[b:])
    # online critics on the data (critic loss) and on (s, pi(s)) (actor loss) in one pass of
    # 2B rows; the weight gradients take the data rows only, the input gradient the pi rows
    x = torch.cat([torch.cat([obs, act], 1), torch.cat([obs, a_pi], 1)]).expand(2, -1, -1)
    inputs, normed, rstd = [x], [None], [None]
    for w, v in zip(q_w[:-1], q_b[:-1], strict=True):
        z = torch.baddbmm(v, inputs[-1], w)
        if layer_norm:  # F.layer_norm's: biased variance, eps 1e-5
            r = torch.rsqrt(z.var(-1, unbiased=False, keepdim=True) + 1e-5)
            z = (z - z.mean(-1, keepdim=True)) * r
            normed.append(z)
            rstd.append(r)
        inputs.append(torch.relu(z))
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
            if layer_norm:
                n = normed[i]
                g = rstd[i] * (g - g.mean(-1, keepdim=True) - n * (g * n).mean(-1, keepdim=True))
    # actor through the critics' input gradient, the squash and the heads
    anchor_weight = (bc_weight * anchor_gate(obs, anchor_radius_m, anchor_floor).unsqueeze(1) if anchor_radius_m
                     else bc_weight)
    d_a = g[:, b:, -ACTION_SIZE:].sum(0) + (2.0 / b) * anchor_weight * (a_pi - expert)  # critics' input: [obs | action]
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
    if anchor_radius_m:
        anchor = (anchor_weight * (a_pi - expert) ** 2).sum(1).mean()
    else:
        anchor = bc_weight * ((a_pi - expert) ** 2).sum(1).mean()
    actor_loss = (alpha * logp_pi - q_pi).mean() + anchor
    return flat, (err ** 2).mean(1).sum(), actor_loss, -logp_pi.mean()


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
