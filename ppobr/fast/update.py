"""The hand-written gradient of the PPO loss for stacked tanh MLPs (see :mod:`ppobr.fast`).

Composed from :mod:`ppobr.functional` and the objectives' :meth:`~ppobr.objectives.Objective.terms`:
each formula and its derivative are written there, once; this module only chains them."""

from __future__ import annotations

from typing import Any

import torch

from ppobr.functional import (
    categorical_backward,
    categorical_log_prob_entropy,
    gaussian_backward,
    gaussian_entropy,
    gaussian_log_prob,
    kl_estimate,
    stacked_mlp,
    stacked_mlp_backward,
    value_error,
)
from ppobr.objectives import ClipObjective, DualClipObjective, KLPenaltyObjective, Objective

__all__ = ["COVERED", "covers", "objective_grad", "loss_and_grad"]

COVERED: frozenset[type[Objective]] = frozenset({ClipObjective, DualClipObjective, KLPenaltyObjective})
"""The objectives whose :meth:`~ppobr.objectives.Objective.terms` give their derivative. A
subclass is not covered (it may change the loss, as a ``member_loss`` override does), so it
takes autograd."""


def covers(objective: Objective) -> bool:
    return type(objective) in COVERED


def objective_grad(objective: Objective, new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
                   coef: torch.Tensor, coef_high: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
    """(objective, new log-probs, old log-probs, advantages, coef, coef_high) of ``[K, mb]``, no
    mask -> (loss [K], d loss / d new log-probs [K, mb], clip fraction [K], approx KL [K], then the
    objective's ``extra_stats``): :meth:`Objective.member_loss`'s terms, with their gradient."""
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    obj, g, outside, extras = objective.terms(ratio, log_ratio, adv, coef, coef_high, grad=True)
    n = new_logp.shape[1]
    approx_kl = kl_estimate(ratio, log_ratio).mean(1)
    clip_frac = torch.zeros_like(approx_kl) if outside is None else outside.mean(1)
    return (-obj.mean(1), g * (-1.0 / n), clip_frac, approx_kl, *(e.to(ratio.dtype).mean(1) for e in extras))


def _forward_keep(net: Any, obs: torch.Tensor, actions: torch.Tensor):
    """The forward of ``net.evaluate`` without recording, keeping what :func:`_grad` needs:
    (pieces, saved, log-prob, entropy, value)."""
    pieces = net.views()
    saved_actor: list = []
    saved_critic: list = []
    head = stacked_mlp([(pieces[w], pieces[b]) for w, b in net.actor_layers], obs, saved_actor)
    value = stacked_mlp([(pieces[w], pieces[b]) for w, b in net.critic_layers], obs, saved_critic)
    if net.discrete:
        logp, entropy, dist = categorical_log_prob_entropy(head, actions, keep=True)
    else:
        logstd = pieces[net.logstd_index]  # [K, A]
        logp, dist = gaussian_log_prob(head, logstd.unsqueeze(1), actions, keep=True)
        entropy = gaussian_entropy(logstd).unsqueeze(1).expand(logp.shape)
    return pieces, (saved_actor, saved_critic, dist), logp, entropy, value.squeeze(-1)


def _scatter(pieces, layers, layer_grads, grads) -> None:
    for (w, b), (gw, gb) in zip(layers, layer_grads):
        grads[w], grads[b] = gw, gb


def _grad(net: Any, pieces, saved, g_logp, g_entropy, g_value) -> torch.Tensor:
    """The gradient ``[K, P]`` of a loss whose gradients with respect to the log-probs,
    entropies and values (``[K, B]`` each, or None for none) are given."""
    saved_actor, saved_critic, dist = saved
    K, B = net.K, saved_actor[0][0].shape[1]
    grads: list[torch.Tensor | None] = [None] * len(net.sizes)
    dev = saved_actor[0][0].device
    gl = torch.zeros(K, B, device=dev) if g_logp is None else g_logp
    if net.discrete:
        g_head = categorical_backward(dist, gl, g_entropy)
    else:
        g_head, g_logstd = gaussian_backward(dist, gl)
        g_logstd = g_logstd.sum(1)  # one logstd per member, shared by its samples
        if g_entropy is not None:
            g_logstd = g_logstd + g_entropy.sum(1, keepdim=True)
        grads[net.logstd_index] = g_logstd
    actor = [(pieces[w], pieces[b]) for w, b in net.actor_layers]
    _scatter(pieces, net.actor_layers, stacked_mlp_backward(actor, saved_actor, g_head), grads)
    gv = torch.zeros(K, B, device=dev) if g_value is None else g_value
    critic = [(pieces[w], pieces[b]) for w, b in net.critic_layers]
    _scatter(pieces, net.critic_layers, stacked_mlp_backward(critic, saved_critic, gv.unsqueeze(-1)), grads)
    return torch.cat([g.reshape(K, -1) for g in grads], 1)


@torch.no_grad()
def loss_and_grad(net: Any, part: dict[str, torch.Tensor], adv: torch.Tensor, coef: torch.Tensor,
                  objective: Objective, settings: Any, coef_high: torch.Tensor | None = None):
    """One minibatch's PPO loss of a :class:`~ppobr.learners.StackedActorCritic` ``net`` and its
    gradient: the forward, the objective's own gradient with respect to the new log-probs
    (:func:`objective_grad`), the value and entropy terms, then the backward through the MLPs.
    Returns (loss, policy loss, value loss, entropy, approx KL, clip fraction, then the
    objective's ``extra_stats``), each ``[K]``,
    and the gradient ``[K, P]``: the terms equal the engine's autograd path's, the gradient up
    to float rounding (tested)."""
    pieces, saved, logp, entropy, value = _forward_keep(net, part["obs"], part["act"])
    n = logp.shape[1]
    pg, g_logp, clip_frac, approx_kl, *extras = objective_grad(objective, logp, part["logp"], adv, coef, coef_high)
    err, g_err = value_error(value, part["ret"], part.get("value"), settings.value_clip, grad=True)
    v_loss = 0.5 * err.mean(1)
    ent = entropy.mean(1)
    loss = pg - settings.ent_coef * ent + settings.vf_coef * v_loss
    g_value = g_err * (settings.vf_coef / n)
    g_entropy = torch.full_like(entropy, -settings.ent_coef / n) if settings.ent_coef else None
    grad = _grad(net, pieces, saved, g_logp, g_entropy, g_value)
    return (loss, pg, v_loss, ent, approx_kl, clip_frac, *extras), grad
