"""The reference math of PPO, once: every other path calls these.

Pure functions of tensors, elementwise or over the last axis, with no reduction over samples
(the callers reduce: one run's mean, a mask's mean, or one mean per population member). Where
the hand-written-gradient update (:mod:`ppobr.fast`) needs a formula's derivative, it is written
here, beside the formula (``grad=True``, ``keep=True`` and the ``*_backward`` functions), so the
fast path composes these functions and re-types none:

* the trust region: :func:`upper_threshold` and :func:`clip_bounds` (a missing upper threshold
  means the symmetric clip: decided here, once);
* the policy objectives: :func:`clipped_objective`, :func:`dual_clipped_objective` (with
  :func:`dual_clip_floor_binds`), :func:`kl_penalty_objective`; their diagnostics
  :func:`clip_outside` and :func:`kl_estimate`;
* the value loss: :func:`value_error` (squared error, optionally clipped around the rollout's
  prediction);
* the action distributions: :func:`gaussian_log_prob`, :func:`gaussian_entropy`,
  :func:`categorical_log_prob_entropy` (tensors), :func:`np_log_softmax` and
  :func:`np_categorical_entropy` (the numpy rollout policies; the Gaussian ones take arrays too);
* the MLP forward of K stacked networks: :func:`stacked_mlp`, and its backward;
* the means: :func:`masked_mean` (one run) and :func:`member_mean` (``[K, ...]``: one per member).

``tests/test_fused_update.py`` checks the composed gradient against autograd of the same
functions; ``tests/test_layout.py`` fails if one of these formulas is written a second time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = [
    "LOG_2PI", "masked_mean", "member_mean", "upper_threshold", "clip_bounds", "clipped_objective",
    "dual_clipped_objective", "dual_clip_floor_binds", "kl_penalty_objective", "clip_outside",
    "kl_estimate", "value_error", "value_clip_binds", "gaussian_log_prob", "gaussian_log_prob_z",
    "gaussian_entropy", "gaussian_backward", "categorical_log_prob_entropy", "categorical_backward",
    "categorical_entropy", "np_log_softmax", "np_categorical_entropy", "stacked_mlp",
    "stacked_mlp_backward", "MASKED_LOGIT", "masked_logits", "masked_max_entropy",
    "bernoulli_log_prob_entropy", "LOG_2",
]

LOG_2PI = math.log(2 * math.pi)

Bound = float | torch.Tensor

_ONE = torch.ones(())
_MINUS_ONE = -torch.ones(())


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


# ---------------------------------------------------------------------------- the trust region
def upper_threshold(eps: Any, eps_high: Any = None) -> Any:
    """The upper clip threshold: ``eps_high``, or ``eps`` when there is none (the symmetric
    clip). Numbers, tensors or lists of either."""
    return eps if eps_high is None else eps_high


def clip_bounds(eps: Bound, eps_high: Bound | None = None) -> tuple[Bound, Bound]:
    """The ratio's bounds ``(1 - eps, 1 + eps_high)`` (``eps_high`` None: ``eps``), numbers or
    tensors that broadcast against the ratio."""
    return 1.0 - eps, 1.0 + upper_threshold(eps, eps_high)


# ---------------------------------------------------------------------------- the objectives
def clipped_objective(ratio: torch.Tensor, adv: torch.Tensor, low: Bound, high: Bound, *, grad: bool = False):
    """``min(r A, clip(r, low, high) A)`` elementwise; ``low`` / ``high`` are the ratio's bounds
    (:func:`clip_bounds`): numbers, or tensors that broadcast against the ratio (one per sample,
    per token, per agent or per member).

    With ``grad``: ``(objective, d objective / d log r)``. The derivative is ``r A`` where the
    unclipped term is the one taken (inside the range both terms are equal, and so are their
    derivatives) and 0 where the clip binds."""
    if isinstance(low, torch.Tensor) or isinstance(high, torch.Tensor):
        clipped = torch.minimum(torch.maximum(ratio, torch.as_tensor(low, dtype=ratio.dtype)),
                                torch.as_tensor(high, dtype=ratio.dtype))
    else:
        clipped = ratio.clamp(low, high)
    unclipped = ratio * adv
    obj = torch.minimum(unclipped, clipped * adv)
    if not grad:
        return obj
    return obj, torch.where(unclipped <= obj, unclipped, 0.0)


def dual_clip_floor_binds(clipped: torch.Tensor, adv: torch.Tensor, c: float) -> torch.Tensor:
    """Where dual-clip's floor ``c * A`` is the objective: a negative advantage whose clipped
    objective (:func:`clipped_objective`) is below it, i.e. a ratio above ``c``. Its mean is the
    share of samples the floor bounds (verl logs it as ``pg_clipfrac_lower``)."""
    return (adv < 0) & (c * adv > clipped)


def dual_clipped_objective(ratio: torch.Tensor, adv: torch.Tensor, low: Bound, high: Bound, c: float, *,
                           grad: bool = False):
    """Dual-clip PPO (Ye et al. 2020): :func:`clipped_objective`, and for negative advantages at
    least ``c * A`` (c > 1), so that a ratio far above the clip cannot drive the loss without bound.

    Returns ``(objective, floor)``, ``floor`` being :func:`dual_clip_floor_binds` (where the
    objective is the constant ``c A``); with ``grad``, ``(objective, d objective / d log r, floor)``
    (the derivative is 0 where the floor binds)."""
    out = clipped_objective(ratio, adv, low, high, grad=grad)
    clipped, g = out if grad else (out, None)
    floor = dual_clip_floor_binds(clipped, adv, c)
    obj = torch.where(floor, c * adv, clipped)
    if not grad:
        return obj, floor
    return obj, torch.where(floor, 0.0, g), floor


def kl_penalty_objective(ratio: torch.Tensor, log_ratio: torch.Tensor, adv: torch.Tensor, beta: Bound, *,
                         grad: bool = False):
    """The PPO paper's KL-penalised objective ``r A - beta KL`` elementwise, no clipping, with the
    per-sample :func:`kl_estimate`. Returns ``(objective, kl)``; with ``grad``, ``(objective,
    d objective / d log r, kl)``, the derivative being ``r A - beta (r - 1)``."""
    kl = kl_estimate(ratio, log_ratio)
    unpenalised = ratio * adv
    obj = unpenalised - beta * kl
    if not grad:
        return obj, kl
    return obj, unpenalised - beta * (ratio - 1.0), kl


def clip_outside(ratio: torch.Tensor, low: Bound, high: Bound) -> torch.Tensor:
    """1 where the ratio left ``[low, high]`` (the clip fraction's numerator), else 0."""
    return ((ratio < low) | (ratio > high)).to(ratio.dtype)


def kl_estimate(ratio: torch.Tensor, log_ratio: torch.Tensor) -> torch.Tensor:
    """``(r - 1) - log r``: the non-negative (k3) estimate of KL(old || new) per sample."""
    return (ratio - 1.0) - log_ratio


# ---------------------------------------------------------------------------- the value loss
def _value_terms(values, returns, old_values, clip):
    d = values - returns
    err = d * d  # not ** 2: its backward builds scalar tensors, a few ops more per step
    if clip is None:
        return d, err, None
    if old_values is None:
        raise ValueError("value clipping needs old_values (the values stored in the rollout)")
    step = values - old_values
    dc = old_values + step.clamp(-clip, clip) - returns
    return d, err, (step, dc, dc * dc)


def value_error(values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor | None = None,
                clip: float | None = None, *, grad: bool = False):
    """``(V - R)^2`` elementwise; with ``clip``, the pessimistic max of it and the error of the
    prediction clipped to ``old_values +- clip`` (as the PPO reference implementations). The
    value loss is half its mean.

    With ``grad``: ``(error, d (error / 2) / d V)``: ``V - R``, or where the clipped error is the
    larger, the clipped residual while the step stays inside the clip (0 beyond it)."""
    d, err, clipped = _value_terms(values, returns, old_values, clip)
    g = d
    if clipped is not None:
        step, dc, err_clipped = clipped
        if grad:
            g = torch.where(err_clipped > err, dc * (step.abs() <= clip), d)
        err = torch.maximum(err, err_clipped)
    return (err, g) if grad else err


def value_clip_binds(values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor,
                     clip: float) -> torch.Tensor:
    """Where :func:`value_error`'s clipped error is the larger one (TRL's ``vf_clipfrac``
    numerator)."""
    _, err, (_, _, err_clipped) = _value_terms(values, returns, old_values, clip)
    return err_clipped > err


# ---------------------------------------------------------------------------- distributions
def gaussian_log_prob_z(z: Any, logstd: Any, mask: Any = None) -> Any:
    """Log-density of a diagonal Gaussian from the standardised residual ``z = (a - mean) / std``,
    summed over the last axis (over the ``mask``-ed action entries if given: padding). Tensors or
    numpy arrays (the rollout policies)."""
    t = -0.5 * z * z - logstd - 0.5 * LOG_2PI
    return (t if mask is None else t * mask).sum(-1)


def gaussian_log_prob(mean: torch.Tensor, logstd: torch.Tensor, actions: torch.Tensor,
                      mask: torch.Tensor | None = None, *, keep: bool = False):
    """Log-density of ``actions`` under ``N(mean, exp(logstd)^2)``, summed over the last axis.
    With ``keep``: ``(log-density, saved)``, what :func:`gaussian_backward` needs."""
    inv_std = torch.exp(-logstd)
    z = (actions - mean) * inv_std
    logp = gaussian_log_prob_z(z, logstd, mask)
    return (logp, (z, inv_std)) if keep else logp


def gaussian_backward(saved: tuple[torch.Tensor, torch.Tensor], g_logp: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """The gradient of a loss through :func:`gaussian_log_prob` (no mask), given ``d loss /
    d log-density``: ``(d / d mean, d / d logstd)``, elementwise (sum the second over the axes a
    shared logstd broadcast along). ``d log p / d mean = z / std``, ``d log p / d logstd = z^2 - 1``;
    :func:`gaussian_entropy`'s derivative with respect to each logstd entry is 1."""
    z, inv_std = saved
    gl = g_logp.unsqueeze(-1)
    return gl * z * inv_std, gl * torch.addcmul(_MINUS_ONE, z, z)


def gaussian_entropy(logstd: Any, mask: Any = None) -> Any:
    """Entropy of a diagonal Gaussian, summed over the last axis. Tensors or numpy arrays."""
    t = logstd + 0.5 * (1.0 + LOG_2PI)
    return (t if mask is None else t * mask).sum(-1)


def categorical_log_prob_entropy(logits: torch.Tensor, actions: torch.Tensor, *, keep: bool = False):
    """(log-prob of ``actions``, entropy) of the categorical distribution over the last axis.
    Written out rather than through ``torch.distributions``: skipping the distribution objects'
    argument checks roughly halves a minibatch step on these small networks. With ``keep``, a
    third item: what :func:`categorical_backward` needs."""
    logp_all = torch.log_softmax(logits, dim=-1)
    idx = actions.long().unsqueeze(-1)
    logp = logp_all.gather(-1, idx).squeeze(-1)
    p = logp_all.exp()
    entropy = -(p * logp_all).sum(-1)
    return (logp, entropy, (logp_all, p, entropy, idx)) if keep else (logp, entropy)


def categorical_backward(saved: tuple[torch.Tensor, ...], g_logp: torch.Tensor,
                         g_entropy: torch.Tensor | None = None) -> torch.Tensor:
    """The gradient with respect to the logits of a loss through
    :func:`categorical_log_prob_entropy`, given its gradients with respect to the log-probs and
    (None: none) the entropies: ``d log p(a) / d logits = onehot(a) - p`` and
    ``d H / d logits = -p (log p + H)``."""
    logp_all, p, entropy, idx = saved
    gl = g_logp.unsqueeze(-1)
    g = (p * -gl).scatter_add_(-1, idx, gl)
    if g_entropy is not None:
        g = g - p * (logp_all + entropy.unsqueeze(-1)) * g_entropy.unsqueeze(-1)
    return g


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy of the categorical distribution over the last axis, from logits alone (a language
    model's per-token entropy). Logits of ``-inf`` (tokens a logits processor suppressed) count
    as probability 0, not NaN."""
    logp = torch.log_softmax(logits, dim=-1)
    p = logp.exp()
    return -torch.where(p > 0, p * logp, torch.zeros_like(p)).sum(-1)


def np_log_softmax(logits: np.ndarray) -> np.ndarray:
    """Log-probabilities over the last axis of a numpy array (the rollout policies' categorical)."""
    z = logits - logits.max(-1, keepdims=True)
    return z - np.log(np.exp(z).sum(-1, keepdims=True))


def np_categorical_entropy(logp_all: np.ndarray) -> np.ndarray:
    """Entropy over the last axis from :func:`np_log_softmax`'s log-probabilities."""
    return -(np.exp(logp_all) * logp_all).sum(-1)


# ---------------------------------------------------------------------------- the MLP
def stacked_mlp(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor,
                saved: list | None = None) -> torch.Tensor:
    """K tanh MLPs at once: ``layers`` are ``(weight [K, out, in], bias [K, out])``, ``x`` is
    ``[K, B, in]``; tanh after every layer but the last. Given a list ``saved``, it appends what
    :func:`stacked_mlp_backward` needs: per layer its input and, for a hidden layer,
    ``1 - tanh^2`` (the activation's derivative).

    A width-1 layer (a value head) is computed elementwise: a batched matmul with one output
    column takes another kernel for K = 1 than for K > 1 and rounds differently, and the
    elementwise form gives every member the same bits whatever K is."""
    last = len(layers) - 1
    for j, (w, b) in enumerate(layers):
        if w.shape[1] == 1:
            y = (x * w).sum(-1, keepdim=True) + b.unsqueeze(1)
            if saved is not None:
                saved.append((x, None))
            x = y
            continue
        y = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if j < last:
            y = torch.tanh(y)
        if saved is not None:
            saved.append((x, torch.addcmul(_ONE, y, y, value=-1.0) if j < last else None))
        x = y
    return x


def stacked_mlp_backward(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], saved: list,
                         g: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The backward of :func:`stacked_mlp` from ``d loss / d output`` ``[K, B, out]``: the
    gradient ``(d / d weight, d / d bias)`` of each layer, in the layers' order."""
    grads: list[tuple[torch.Tensor, torch.Tensor]] = [None] * len(layers)  # type: ignore[list-item]
    for j in range(len(layers) - 1, -1, -1):
        w, _ = layers[j]
        x, dact = saved[j]
        if dact is not None:
            g = g * dact
        if w.shape[1] == 1:
            grads[j] = ((g * x).sum(1, keepdim=True), g.sum(1))
            if j:
                g = g * w
            continue
        grads[j] = (torch.bmm(g.transpose(1, 2), x), g.sum(1))
        if j:
            g = torch.bmm(g, w)
    return grads


# ---------------------------------------------------------------------------- masks, Bernoullis
# (used by ppobr.spaces: masked categoricals for action masks, Bernoullis for MultiBinary actions)
MASKED_LOGIT = -1e8
"""The logit an illegal action gets: finite, so ``exp`` gives 0 and ``0 * logp`` stays 0 in the
entropy (``-inf`` would give ``0 * -inf = NaN``), and far enough below any real logit that
softmax puts exactly 0 on it in float32."""

LOG_2 = math.log(2.0)
"""The largest entropy of one Bernoulli (p = 1/2), in nats."""


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``logits`` where ``mask`` is true, :data:`MASKED_LOGIT` elsewhere. Feed the result to
    :func:`categorical_log_prob_entropy`: illegal actions then have probability 0, the entropy is
    the entropy over the legal actions, and neither has NaN (its gradient into masked logits is 0)."""
    return torch.where(mask, logits, torch.full_like(logits, MASKED_LOGIT))


def masked_max_entropy(mask: torch.Tensor) -> torch.Tensor:
    """The largest entropy a categorical can have over the legal actions of each row of ``mask``
    (``[..., n]`` booleans): ``log(k)`` for ``k`` legal actions (the uniform policy over them);
    0 for a row with one legal action."""
    return torch.log(mask.sum(-1).to(torch.float32).clamp(min=1.0))


def bernoulli_log_prob_entropy(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(log-prob of ``actions`` in {0, 1}, entropy) of independent Bernoullis with
    ``P(1) = sigmoid(logits)``, each summed over the last axis. Through ``logsigmoid`` of both
    signs, so that large logits give no ``log(0)``."""
    log_p1 = torch.nn.functional.logsigmoid(logits)
    log_p0 = torch.nn.functional.logsigmoid(-logits)
    a = actions.to(logits.dtype)
    logp = (a * log_p1 + (1.0 - a) * log_p0).sum(-1)
    entropy = -(log_p1.exp() * log_p1 + log_p0.exp() * log_p0).sum(-1)
    return logp, entropy
