"""The SAC update's speed machinery, apart from the algorithm (training/sac.py):

- the twin critics are one batched network: ``ensemble_forward``, one baddbmm per layer for
  both members;
- the twin-Q update's gradients written out by hand (``twin_q_gradients``, a pure function
  that torch.compile fuses; ``SAC._twin_q_loss`` in training/sac.py is the same update as an
  autograd loss, and tests pin the two together);
- every trained tensor a view of one flat tensor (``flatten_into_one``, ``views_of``), so Adam
  (``FlatAdam``) and the polyak average are a few kernels in all.

Measured by ``uav bench train``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from flightsim.constants import ACTION_SIZE
from training.sac_config import LOG_STD_MAX, LOG_STD_MIN


def ensemble_forward(weights: list[torch.Tensor], biases: list[torch.Tensor], h: torch.Tensor) -> torch.Tensor:
    """(E, B, in) -> (E, B): one baddbmm per layer for all members."""
    n = len(weights)
    for i in range(n):
        h = torch.baddbmm(biases[i], h, weights[i])
        if i < n - 1:
            h = torch.relu(h)
    return h.squeeze(-1)


def twin_q_gradients(nets: tuple, obs, act, rew, next_obs, done, expert, noise, log_alpha, target_entropy,
                     bc_weight, gamma: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The gradient of ``SAC._twin_q_loss`` written out by hand, as one flat vector in the
    order of ``SAC.trained`` (critic weights, critic biases, actor layers, log alpha); plus
    the critic loss, actor loss and entropy.  A pure function of tensors, so torch.compile
    fuses it (``SACConfig.compile``).

    Actor: h = MLP(x), mean and t = tanh(head) from h, log_std = MIN + c (t + 1),
    u = mean + std * noise, a = tanh(u),
    logp = sum(-noise^2 / 2 - log_std - log(2 pi) / 2 + log(1 - tanh(u)^2)).
    With L_actor = mean(alpha logp - min_e Q_e(s, a) + bc_weight |a - expert|^2):
    dL/du = (alpha 2a - (dQ/da - 2 bc_weight (a - expert)) (1 - a^2)) / B, dL/dmean = dL/du,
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
    d_a = g[:, b:, -ACTION_SIZE:].sum(0) + (2.0 / b) * bc_weight * (a_pi - expert)  # critics' input: [obs | action]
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
    actor_loss = (alpha * logp_pi - q_pi).mean() + bc_weight * ((a_pi - expert) ** 2).sum(1).mean()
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
