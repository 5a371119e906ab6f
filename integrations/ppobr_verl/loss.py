"""The ``ppobr`` policy loss for verl: the clipped surrogate with thresholds from PPO-BR.

verl calls a registered policy loss as ``fn(old_log_prob, log_prob, advantages, response_mask,
loss_agg_mode, config, rollout_is_weights) -> (loss, metrics)`` inside each actor worker. The
thresholds of the step are not in those arguments (``config`` is verl's frozen ``ActorConfig``),
so they are installed in the worker process with :func:`install` (from
:meth:`ppobr_verl.PPOBRHook.thresholds`) and read here. With thresholds equal to the config's
clip ratios this is verl's ``vanilla`` loss (tested against ``compute_policy_loss_vanilla``:
same loss, gradient and metrics). The math is ppobr's (:mod:`ppobr.functional`); the
aggregation and masked means are verl's own, so every ``loss_agg_mode`` means what it means in
verl.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import verl.utils.torch_functional as verl_F
from verl.trainer.ppo.core_algos import agg_loss, register_policy_loss

from ppobr.functional import clip_bounds, clipped_objective, dual_clipped_objective, upper_threshold

__all__ = ["LOSS_NAME", "Thresholds", "install", "installed", "compute_policy_loss_ppobr"]

LOSS_NAME = "ppobr"
"""The name the loss is registered under (``policy_loss.loss_mode``)."""


@dataclass(frozen=True)
class Thresholds:
    """What the next update clips with: ``low`` / ``high`` (the upper one; None: ``low``), and,
    for a per-token rule, ``token_rule``: a schedule with ``elementwise_from_logp`` (e.g.
    ``TokenProbabilitySchedule``) that gives every token its bounds from the old policy's
    probability of it (then ``low`` / ``high`` are its scalar state, for the logs)."""

    low: float
    high: float | None = None
    token_rule: Any = None

    def bounds(self, old_log_prob: torch.Tensor, mask: torch.Tensor) -> tuple[Any, Any]:
        """The ratio's bounds for this batch: numbers, or ``[batch, response]`` tensors."""
        if self.token_rule is not None:
            low, high = self.token_rule.elementwise_from_logp(old_log_prob.detach(), mask)
            return clip_bounds(low, high)
        return clip_bounds(self.low, self.high)


_INSTALLED: Thresholds | None = None


def install(thresholds: Thresholds | dict[str, Any]) -> Thresholds:
    """Set this process's thresholds for the next updates (a :class:`Thresholds`, or the dict
    :meth:`ppobr_verl.PPOBRHook.thresholds` gives: ``{"low", "high"}``)."""
    global _INSTALLED
    if isinstance(thresholds, dict):
        thresholds = Thresholds(low=float(thresholds["low"]),
                                high=None if thresholds.get("high") is None else float(thresholds["high"]))
    for name in ("low", "high"):
        value = getattr(thresholds, name)
        if value is not None and not (isinstance(value, (int, float)) and 0 < value < 1e3):
            raise ValueError(f"threshold {name}={value!r}: a clip threshold must be a finite number > 0")
    _INSTALLED = thresholds
    return thresholds


def installed() -> Thresholds | None:
    """The thresholds this process clips with (None before the first :func:`install`)."""
    return _INSTALLED


@register_policy_loss(LOSS_NAME)  # type: ignore[arg-type]
def compute_policy_loss_ppobr(old_log_prob: torch.Tensor, log_prob: torch.Tensor, advantages: torch.Tensor,
                              response_mask: torch.Tensor, loss_agg_mode: str = "token-mean", config: Any = None,
                              rollout_is_weights: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, Any]]:
    """PPO's clipped surrogate with dual-clip's floor ``clip_ratio_c`` (as verl's ``vanilla``),
    the bounds from the installed :class:`Thresholds`."""
    if config is None:
        raise ValueError("the ppobr policy loss needs verl's actor config (for clip_ratio_c and the aggregation)")
    thresholds = _INSTALLED
    if thresholds is None:
        raise RuntimeError("no PPO-BR thresholds installed in this process: call ppobr_verl.install(...) with "
                           "PPOBRHook.thresholds() before the actor update")
    c = float(config.get("clip_ratio_c", 3.0))
    mask = response_mask.bool()
    # verl clamps the log-ratio for stability before exponentiating; so does this loss
    log_ratio = torch.clamp(log_prob - old_log_prob, min=-20.0, max=20.0)
    ratio = torch.exp(log_ratio)
    lo, hi = thresholds.bounds(old_log_prob, mask)
    objective, floor = dual_clipped_objective(ratio, advantages, lo, hi, c)
    pg_losses = -objective
    if rollout_is_weights is not None:
        pg_losses = pg_losses * rollout_is_weights
    pg_loss = agg_loss(loss_mat=pg_losses, loss_mask=response_mask, loss_agg_mode=loss_agg_mode,
                       **config.global_batch_info)
    with torch.no_grad():
        unclipped = ratio * advantages
        clipped = clipped_objective(ratio, advantages, lo, hi) < unclipped  # the clip is the active term
        low_side = clipped & (advantages < 0)
        metrics = {
            "actor/pg_clipfrac": verl_F.masked_mean(clipped.float(), response_mask).item(),
            "actor/ppo_kl": verl_F.masked_mean(-log_ratio, response_mask).item(),
            "actor/pg_clipfrac_lower": verl_F.masked_mean(floor.float(), response_mask).item(),
            "actor/ppobr_clip_fraction_low": verl_F.masked_mean(low_side.float(), response_mask).item(),
            "actor/ppobr_clip_fraction_high": verl_F.masked_mean((clipped & ~low_side).float(), response_mask).item(),
            "actor/ppobr_epsilon_low": float(thresholds.low),
            "actor/ppobr_epsilon_high": float(upper_threshold(thresholds.low, thresholds.high)),
        }
    return pg_loss, metrics
