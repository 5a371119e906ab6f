"""The reference math of PPO, once: every other path calls these or is tested against them.

Pure functions of tensors, elementwise or over the last axis, with no reduction over samples
(the callers reduce: one run's mean, a mask's mean, or one mean per population member):

* the clipped surrogate: :func:`clipped_objective` (and :func:`dual_clipped_objective`),
  :func:`clip_outside`, :func:`kl_estimate`;
* the value loss: :func:`value_error` (squared error, optionally clipped around the rollout's
  prediction);
* the action distributions: :func:`gaussian_log_prob`, :func:`gaussian_entropy`,
  :func:`categorical_log_prob_entropy`;
* the MLP forward of K stacked networks: :func:`stacked_mlp`;
* the means: :func:`masked_mean` (one run) and :func:`member_mean` (``[K, ...]``: one per member).

The hand-written-gradient update (:mod:`ppobr.fast`) and the numpy rollout policies are fast
paths; their tests compare them with these functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = [
    "LOG_2PI", "masked_mean", "member_mean", "clipped_objective", "dual_clipped_objective", "dual_clip_floor_binds",
    "clip_outside",
    "kl_estimate",
    "value_error", "gaussian_log_prob", "gaussian_log_prob_z", "gaussian_entropy",
    "categorical_log_prob_entropy", "stacked_mlp",
]

LOG_2PI = math.log(2 * math.pi)

Bound = float | torch.Tensor


# ---------------------------------------------------------------------------- means
def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``x`` over the elements where ``mask`` is true (all elements if None)."""
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def member_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over each member's elements (every axis after the first of ``[K, mb, ...]``), over
    the masked ones if given."""
    if mask is None:
        return x.flatten(1).mean(1)
    m = mask.to(x.dtype)
    return (x * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp(min=1.0)


# ---------------------------------------------------------------------------- the surrogate
def clipped_objective(ratio: torch.Tensor, adv: torch.Tensor, low: Bound, high: Bound) -> torch.Tensor:
    """``min(r A, clip(r, low, high) A)`` elementwise; ``low`` / ``high`` are the ratio's bounds
    (``1 - eps_low``, ``1 + eps_high``): numbers, or tensors that broadcast against the ratio
    (one per sample, per token, per agent or per member)."""
    if isinstance(low, torch.Tensor) or isinstance(high, torch.Tensor):
        clipped = torch.minimum(torch.maximum(ratio, torch.as_tensor(low, dtype=ratio.dtype)),
                                torch.as_tensor(high, dtype=ratio.dtype))
    else:
        clipped = ratio.clamp(low, high)
    return torch.minimum(ratio * adv, clipped * adv)


def dual_clipped_objective(ratio: torch.Tensor, adv: torch.Tensor, low: Bound, high: Bound, c: float) -> torch.Tensor:
    """Dual-clip PPO (Ye et al. 2020): :func:`clipped_objective`, and for negative advantages at
    least ``c * A`` (c > 1), so that a ratio far above the clip cannot drive the loss without bound."""
    obj = clipped_objective(ratio, adv, low, high)
    return torch.where(adv < 0, torch.maximum(obj, c * adv), obj)


def dual_clip_floor_binds(clipped: torch.Tensor, adv: torch.Tensor, c: float) -> torch.Tensor:
    """Where dual-clip's floor ``c * A`` is the objective: a negative advantage whose clipped
    objective (:func:`clipped_objective`) is below it, i.e. a ratio above ``c``. Its mean is the
    share of samples the floor bounds (verl logs it as ``pg_clipfrac_lower``)."""
    return (adv < 0) & (c * adv > clipped)


def clip_outside(ratio: torch.Tensor, low: Bound, high: Bound) -> torch.Tensor:
    """1 where the ratio left ``[low, high]`` (the clip fraction's numerator), else 0."""
    return ((ratio < low) | (ratio > high)).to(ratio.dtype)


def kl_estimate(ratio: torch.Tensor, log_ratio: torch.Tensor) -> torch.Tensor:
    """``(r - 1) - log r``: the non-negative (k3) estimate of KL(old || new) per sample."""
    return (ratio - 1.0) - log_ratio


# ---------------------------------------------------------------------------- the value loss
def value_error(values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor | None = None,
                clip: float | None = None) -> torch.Tensor:
    """``(V - R)^2`` elementwise; with ``clip``, the pessimistic max of it and the error of the
    prediction clipped to ``old_values +- clip`` (as the PPO reference implementations). The
    value loss is half its mean."""
    d = values - returns
    err = d * d  # not ** 2: its backward builds scalar tensors, a few ops more per step
    if clip is not None:
        if old_values is None:
            raise ValueError("value clipping needs old_values (the values stored in the rollout)")
        dc = old_values + (values - old_values).clamp(-clip, clip) - returns
        err = torch.maximum(err, dc * dc)
    return err


# ---------------------------------------------------------------------------- distributions
def gaussian_log_prob_z(z: torch.Tensor, logstd: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Log-density of a diagonal Gaussian from the standardised residual ``z = (a - mean) / std``,
    summed over the last axis (over the ``mask``-ed action entries if given: padding)."""
    t = -0.5 * z * z - logstd - 0.5 * LOG_2PI
    return (t if mask is None else t * mask).sum(-1)


def gaussian_log_prob(mean: torch.Tensor, logstd: torch.Tensor, actions: torch.Tensor,
                      mask: torch.Tensor | None = None) -> torch.Tensor:
    """Log-density of ``actions`` under ``N(mean, exp(logstd)^2)``, summed over the last axis."""
    return gaussian_log_prob_z((actions - mean) * torch.exp(-logstd), logstd, mask)


def gaussian_entropy(logstd: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over the last axis."""
    t = logstd + 0.5 * (1.0 + LOG_2PI)
    return (t if mask is None else t * mask).sum(-1)


def categorical_log_prob_entropy(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(log-prob of ``actions``, entropy) of the categorical distribution over the last axis.
    Written out rather than through ``torch.distributions``: skipping the distribution objects'
    argument checks roughly halves a minibatch step on these small networks."""
    logp_all = torch.log_softmax(logits, dim=-1)
    logp = logp_all.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    return logp, entropy


# ---------------------------------------------------------------------------- the MLP
def stacked_mlp(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    """K tanh MLPs at once: ``layers`` are ``(weight [K, out, in], bias [K, out])``, ``x`` is
    ``[K, B, in]``; tanh after every layer but the last.

    A width-1 layer (a value head) is computed elementwise: a batched matmul with one output
    column takes another kernel for K = 1 than for K > 1 and rounds differently, and the
    elementwise form gives every member the same bits whatever K is."""
    last = len(layers) - 1
    for j, (w, b) in enumerate(layers):
        if w.shape[1] == 1:
            x = (x * w).sum(-1, keepdim=True) + b.unsqueeze(1)
            continue
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if j < last:
            x = torch.tanh(x)
    return x
