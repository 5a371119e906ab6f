"""The hand-written gradient of the PPO loss for stacked tanh MLPs (see :mod:`ppobr.fast`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from ppobr.functional import clip_outside, dual_clip_floor_binds, gaussian_entropy, gaussian_log_prob_z, kl_estimate
from ppobr.objectives import ClipObjective, DualClipObjective, KLPenaltyObjective, Objective

__all__ = ["GRADIENTS", "covers", "loss_and_grad"]

_ONE = torch.ones(())
_MINUS_ONE = -torch.ones(())

ObjectiveGrad = Callable[[Any, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None],
                         tuple[torch.Tensor, ...]]
"""(objective, new log-probs, old log-probs, advantages, coef, coef_high) of ``[K, mb]`` -> (loss
[K], d loss / d new log-probs [K, mb], clip fraction [K], approx KL [K], then the objective's
``extra_stats``), without a mask."""


def _clip_grad(objective, new_logp, old_logp, adv, coef, coef_high=None):
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    lo, hi = 1.0 - coef, 1.0 + (coef if coef_high is None else coef_high)
    # functional.clipped_objective, keeping the unclipped term its gradient needs
    unclipped = ratio * adv
    obj = torch.minimum(unclipped, torch.minimum(torch.maximum(ratio, lo), hi) * adv)
    n = new_logp.shape[1]
    # d min(r A, clip(r) A) / d log r = r A where the unclipped term is the one taken (inside
    # the range both terms are equal, and so are their gradients), 0 where the clip binds
    taken = unclipped <= obj
    if isinstance(objective, DualClipObjective):
        # functional.dual_clipped_objective: where c A is the larger, the objective is constant
        binds = dual_clip_floor_binds(obj, adv, objective.c)
        obj = torch.where(binds, objective.c * adv, obj)
        taken = taken & ~binds
        extras = (binds.to(ratio.dtype).mean(1),)
    else:
        extras = ()
    g = torch.where(taken, unclipped, 0.0) * (-1.0 / n)
    return -obj.mean(1), g, clip_outside(ratio, lo, hi).mean(1), kl_estimate(ratio, log_ratio).mean(1), *extras


def _kl_grad(objective, new_logp, old_logp, adv, coef, coef_high=None):
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    kl = kl_estimate(ratio, log_ratio)
    n = new_logp.shape[1]
    # d (r A - beta kl) / d log r = r A - beta (r - 1)
    g = (ratio * adv - coef * (ratio - 1.0)) * (-1.0 / n)
    approx_kl = kl.mean(1)
    return -(ratio * adv - coef * kl).mean(1), g, torch.zeros_like(approx_kl), approx_kl


GRADIENTS: dict[type[Objective], ObjectiveGrad] = {ClipObjective: _clip_grad, DualClipObjective: _clip_grad,
                                                   KLPenaltyObjective: _kl_grad}
"""The objectives whose gradient with respect to the new log-probs is written out. A subclass
is not covered (it may change the loss), so it takes autograd."""


def covers(objective: Objective) -> bool:
    return type(objective) in GRADIENTS


def _mlp_keep(pieces, layers, x):
    """The MLP forward of :func:`ppobr.functional.stacked_mlp`, keeping what the backward needs:
    per layer its input and, for a hidden layer, ``1 - tanh^2`` (the activation's derivative)."""
    saved = []
    last = len(layers) - 1
    for j, (w, b) in enumerate(layers):
        W, B = pieces[w], pieces[b]
        if W.shape[1] == 1:  # the value head, elementwise as in stacked_mlp
            saved.append((x, None))
            x = (x * W).sum(-1, keepdim=True) + B.unsqueeze(1)
            continue
        y = torch.baddbmm(B.unsqueeze(1), x, W.transpose(1, 2))
        if j < last:
            y = torch.tanh(y)
            saved.append((x, torch.addcmul(_ONE, y, y, value=-1.0)))
        else:
            saved.append((x, None))
        x = y
    return x, saved


def _mlp_grad(pieces, layers, saved, g, grads) -> None:
    for j in range(len(layers) - 1, -1, -1):
        w, b = layers[j]
        x, dact = saved[j]
        W = pieces[w]
        if dact is not None:
            g = g * dact
        if W.shape[1] == 1:
            grads[w] = (g * x).sum(1, keepdim=True)
            grads[b] = g.sum(1)
            if j:
                g = g * W
            continue
        grads[w] = torch.bmm(g.transpose(1, 2), x)
        grads[b] = g.sum(1)
        if j:
            g = torch.bmm(g, W)


def _forward_keep(net: Any, obs: torch.Tensor, actions: torch.Tensor):
    """The forward of ``net.evaluate`` without recording, keeping what :func:`_grad` needs:
    (pieces, saved, log-prob, entropy, value)."""
    pieces = net.views()
    head, saved_actor = _mlp_keep(pieces, net.actor_layers, obs)
    value, saved_critic = _mlp_keep(pieces, net.critic_layers, obs)
    if net.discrete:
        logp_all = torch.log_softmax(head, dim=-1)
        idx = actions.long().unsqueeze(-1)
        logp = logp_all.gather(-1, idx).squeeze(-1)
        p = logp_all.exp()
        entropy = -(p * logp_all).sum(-1)  # functional.categorical_log_prob_entropy, keeping p
        dist = (logp_all, p, entropy, idx)
    else:
        logstd = pieces[net.logstd_index]  # [K, A]
        inv_std = torch.exp(-logstd).unsqueeze(1)
        z = (actions - head) * inv_std
        logp = gaussian_log_prob_z(z, logstd.unsqueeze(1))
        entropy = gaussian_entropy(logstd).unsqueeze(1).expand(logp.shape)
        dist = (z, inv_std)
    return pieces, (saved_actor, saved_critic, dist), logp, entropy, value.squeeze(-1)


def _grad(net: Any, pieces, saved, g_logp, g_entropy, g_value) -> torch.Tensor:
    """The gradient ``[K, P]`` of a loss whose gradients with respect to the log-probs,
    entropies and values (``[K, B]`` each, or None for none) are given."""
    saved_actor, saved_critic, dist = saved
    K, B = net.K, saved_actor[0][0].shape[1]
    grads: list[torch.Tensor | None] = [None] * len(net.sizes)
    dev = saved_actor[0][0].device
    gl = (torch.zeros(K, B, device=dev) if g_logp is None else g_logp).unsqueeze(-1)
    if net.discrete:
        logp_all, p, entropy, idx = dist
        # d log p(a) / d logits = onehot(a) - p;  d H / d logits = -p (log p + H)
        g_head = (p * -gl).scatter_add_(-1, idx, gl)
        if g_entropy is not None:
            g_head = g_head - p * (logp_all + entropy.unsqueeze(-1)) * g_entropy.unsqueeze(-1)
    else:
        z, inv_std = dist
        # d log p / d mean = z / std;  d log p / d logstd = z^2 - 1;  d H / d logstd = 1
        g_head = gl * z * inv_std
        g_logstd = (gl * torch.addcmul(_MINUS_ONE, z, z)).sum(1)
        if g_entropy is not None:
            g_logstd = g_logstd + g_entropy.sum(1, keepdim=True)
        grads[net.logstd_index] = g_logstd
    _mlp_grad(pieces, net.actor_layers, saved_actor, g_head, grads)
    gv = torch.zeros(K, B, device=dev) if g_value is None else g_value
    _mlp_grad(pieces, net.critic_layers, saved_critic, gv.unsqueeze(-1), grads)
    return torch.cat([g.reshape(K, -1) for g in grads], 1)


@torch.no_grad()
def loss_and_grad(net: Any, part: dict[str, torch.Tensor], adv: torch.Tensor, coef: torch.Tensor,
                  objective: Objective, settings: Any, coef_high: torch.Tensor | None = None):
    """One minibatch's PPO loss of a :class:`~ppobr.learners.StackedActorCritic` ``net`` and its
    gradient: the forward, the objective's own gradient with respect to the new log-probs
    (:data:`GRADIENTS`), the value and entropy terms, then the backward through the MLPs.
    Returns (loss, policy loss, value loss, entropy, approx KL, clip fraction, then the
    objective's ``extra_stats``), each ``[K]``,
    and the gradient ``[K, P]``: the terms equal the engine's autograd path's, the gradient up
    to float rounding (tested)."""
    pieces, saved, logp, entropy, value = _forward_keep(net, part["obs"], part["act"])
    n = logp.shape[1]
    pg, g_logp, clip_frac, approx_kl, *extras = GRADIENTS[type(objective)](objective, logp, part["logp"], adv,
                                                                           coef, coef_high)
    # functional.value_error, written out once more to keep the pieces its gradient needs
    d = value - part["ret"]
    err = d * d
    g_err = d  # d (0.5 * err) / d value
    if settings.value_clip is not None:
        old = part["value"]
        step = value - old
        inside = step.abs() <= settings.value_clip
        dc = old + step.clamp(-settings.value_clip, settings.value_clip) - part["ret"]
        err_clipped = dc * dc
        use_clipped = err_clipped > err
        err = torch.maximum(err, err_clipped)
        g_err = torch.where(use_clipped, dc * inside, d)
    v_loss = 0.5 * err.mean(1)
    ent = entropy.mean(1)
    loss = pg - settings.ent_coef * ent + settings.vf_coef * v_loss
    g_value = g_err * (settings.vf_coef / n)
    g_entropy = torch.full_like(entropy, -settings.ent_coef / n) if settings.ent_coef else None
    grad = _grad(net, pieces, saved, g_logp, g_entropy, g_value)
    return (loss, pg, v_loss, ent, approx_kl, clip_frac, *extras), grad
