"""PPO's objectives as pure functions that return their terms and diagnostics.

* :func:`clipped_surrogate` — the clipped policy objective with a scalar, per-sample or
  per-token threshold (anything that broadcasts against the ratio), optionally asymmetric
  (``epsilon_high``), with a mask for padding or dead agents.
* :func:`value_loss` — 0.5 * squared error, optionally clipped around the old prediction.
* :class:`AdaptiveKLPenalty` — the KL-penalised objective of the PPO paper (section 4):
  ``L = ratio * A - beta * KL``, with beta doubled when KL > 1.5 target and halved when
  KL < target / 1.5. Used by the KL-PPO baseline (no clipping).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from ppobr.functional import (
    clip_bounds,
    clip_outside,
    clipped_objective,
    kl_estimate,
    kl_penalty_objective,
    masked_mean,
    upper_threshold,
    value_error,
)

__all__ = [
    "SurrogateOutput",
    "clipped_surrogate",
    "value_loss",
    "masked_mean",
    "AdaptiveKLPenalty",
    "kl_penalty_surrogate",
]

Epsilon = float | torch.Tensor


@dataclass
class SurrogateOutput:
    """The policy loss and what PPO practitioners watch next to it."""

    loss: torch.Tensor
    """Scalar to minimise (the negated clipped objective)."""
    clip_fraction: torch.Tensor
    """Fraction of (unmasked) samples whose ratio left [1 - eps_low, 1 + eps_high]."""
    approx_kl: torch.Tensor
    """Estimate of KL(old || new): mean of (ratio - 1) - log(ratio)."""
    ratio_mean: torch.Tensor
    ratio_min: torch.Tensor
    ratio_max: torch.Tensor

    def diagnostics(self) -> dict[str, float]:
        return {
            "clip_fraction": float(self.clip_fraction),
            "approx_kl": float(self.approx_kl),
            "ratio_mean": float(self.ratio_mean),
            "ratio_min": float(self.ratio_min),
            "ratio_max": float(self.ratio_max),
        }


def _ratio_stats(ratio: torch.Tensor, log_ratio: torch.Tensor, mask: torch.Tensor | None):
    with torch.no_grad():
        approx_kl = masked_mean(kl_estimate(ratio, log_ratio), mask)
        if mask is None:
            valid = ratio
        else:
            valid = ratio[mask.bool()] if mask.any() else ratio.new_ones(1)
        return approx_kl, masked_mean(ratio, mask), valid.min(), valid.max()


def _check_epsilon(name: str, eps: Epsilon) -> None:
    if isinstance(eps, torch.Tensor):
        if not bool(torch.isfinite(eps).all()) or bool((eps < 0).any()):
            raise ValueError(f"{name} must be finite and >= 0 everywhere")
    elif not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"{name}={eps!r} must be a finite number >= 0")


def clipped_surrogate(
    new_logprob: torch.Tensor,
    old_logprob: torch.Tensor,
    advantages: torch.Tensor,
    epsilon: Epsilon,
    *,
    epsilon_high: Epsilon | None = None,
    mask: torch.Tensor | None = None,
) -> SurrogateOutput:
    """PPO's clipped surrogate: ``-E[min(r A, clip(r, 1 - eps_low, 1 + eps_high) A)]``.

    ``epsilon`` is the lower (and, without ``epsilon_high``, the upper) threshold: a float, or
    a tensor that broadcasts against the ratio (per sample, per token). ``mask`` selects the
    elements that count (response tokens, alive agents).
    """
    _check_epsilon("epsilon", epsilon)
    _check_epsilon("epsilon_high", upper_threshold(epsilon, epsilon_high))
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    lo, hi = clip_bounds(epsilon, epsilon_high)
    loss = -masked_mean(clipped_objective(ratio, advantages, lo, hi), mask)
    with torch.no_grad():
        clip_fraction = masked_mean(clip_outside(ratio, lo, hi), mask)
    approx_kl, rmean, rmin, rmax = _ratio_stats(ratio, log_ratio, mask)
    return SurrogateOutput(loss, clip_fraction, approx_kl, rmean, rmin, rmax)


def value_loss(
    values: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor | None = None,
    clip: float | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """``0.5 * E[(V - R)^2]``; with ``clip``, the pessimistic max of the clipped and unclipped
    errors, the clip taken around ``old_values`` (as in the PPO reference implementations)."""
    err = value_error(values, returns, old_values, clip)
    return 0.5 * masked_mean(err, mask)


def kl_penalty_surrogate(
    new_logprob: torch.Tensor,
    old_logprob: torch.Tensor,
    advantages: torch.Tensor,
    beta: float,
    *,
    mask: torch.Tensor | None = None,
) -> SurrogateOutput:
    """The PPO paper's KL-penalised objective, ``-E[r A - beta * KL]``, with no clipping.

    The per-sample KL is the non-negative estimator ``(r - 1) - log r`` of KL(old || new).
    ``clip_fraction`` is reported as 0 (nothing is clipped).
    """
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    loss = -masked_mean(kl_penalty_objective(ratio, log_ratio, advantages, beta)[0], mask)
    approx_kl, rmean, rmin, rmax = _ratio_stats(ratio, log_ratio, mask)
    return SurrogateOutput(loss, torch.zeros(()), approx_kl, rmean, rmin, rmax)


class AdaptiveKLPenalty:
    """Beta of the KL-PPO baseline, adapted once per iteration from the measured mean KL."""

    def __init__(self, target_kl: float = 0.01, beta: float = 1.0) -> None:
        if not (math.isfinite(target_kl) and target_kl > 0):
            raise ValueError(f"target_kl={target_kl!r} must be a finite number > 0")
        if not (math.isfinite(beta) and beta > 0):
            raise ValueError(f"beta={beta!r} must be a finite number > 0")
        self.target_kl = float(target_kl)
        self.beta = float(beta)

    def loss(self, new_logprob, old_logprob, advantages, *, mask=None) -> SurrogateOutput:
        return kl_penalty_surrogate(new_logprob, old_logprob, advantages, self.beta, mask=mask)

    def update(self, kl: float) -> float:
        """The PPO paper's rule: beta x2 if KL > 1.5 target, beta / 2 if KL < target / 1.5."""
        if not math.isfinite(kl):
            raise ValueError(f"KL {kl!r} is not finite; cannot adapt the KL penalty")
        if kl > 1.5 * self.target_kl:
            self.beta *= 2.0
        elif kl < self.target_kl / 1.5:
            self.beta /= 2.0
        return self.beta

    def state_dict(self) -> dict[str, Any]:
        return {"target_kl": self.target_kl, "beta": self.beta}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.target_kl = float(state["target_kl"])
        self.beta = float(state["beta"])
