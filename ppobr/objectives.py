"""The policy term of the PPO loss, as a small registry of objectives.

* :class:`ClipObjective` (``clip``) — PPO's clipped surrogate; its threshold comes from the
  schedule (PPO, PPO-BR and every other threshold rule).
* :class:`DualClipObjective` (``dual-clip``) — the clipped surrogate bounded below by ``c * A``
  for negative advantages (Ye et al. 2020);
* :class:`KLPenaltyObjective` (``kl``) — KL-PPO: no clipping, the PPO paper's adaptive KL
  penalty (section 4), stepped once per iteration from the batch KL after the epochs.

An objective is written once, as :meth:`Objective.member_loss` over ``[K, mb, ...]`` tensors
(K population members, one for a single run), from the reference math of
:mod:`ppobr.functional`. The update engine differentiates it with autograd; the fast update
(:mod:`ppobr.fast`) adds a hand-written gradient for the built-in ones only, and every other
objective takes autograd without more code.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch

from ppobr.checkpoint import CheckpointError
from ppobr.functional import (
    clip_outside,
    clipped_objective,
    dual_clip_floor_binds,
    dual_clipped_objective,
    kl_estimate,
    masked_mean,
    member_mean,
)
from ppobr.losses import AdaptiveKLPenalty

__all__ = ["Objective", "ClipObjective", "DualClipObjective", "KLPenaltyObjective", "OBJECTIVES", "make_objective",
           "batch_kl"]


class Objective:
    """The policy-gradient term of the PPO loss, and what it does after an update."""

    name: ClassVar[str] = ""
    uses_epsilon: ClassVar[bool] = True
    """False: the clip threshold plays no part (KL-PPO); trainers log epsilon as null."""
    needs_kl_after_update: ClassVar[bool] = False
    """True: :meth:`after_update` wants the batch KL once the epochs are done (KL-PPO)."""
    extra_stats: ClassVar[tuple[str, ...]] = ()
    """The names of the further diagnostics :meth:`member_loss` returns, one ``[K]`` tensor each
    after the approx KL (dual-clip: ``dual_clip_fraction``); trainers log them as metrics."""

    def coefficient(self, epsilon: float | torch.Tensor) -> float | torch.Tensor:
        """What :meth:`member_loss` takes per member: the clip threshold here (a number, or a
        tensor that broadcasts against one member's samples, e.g. one threshold per agent)."""
        return epsilon

    def member_loss(self, new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
                    coef: torch.Tensor, mask: torch.Tensor | None, coef_high: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The loss of each member of ``[K, mb, ...]`` tensors, ``coef [K, 1, ...]`` (and, for an
        asymmetric clip, the upper threshold ``coef_high`` of the same shape; None: ``coef``):
        (loss [K], clip fraction [K], approx KL [K]), then one ``[K]`` tensor per name in
        :attr:`extra_stats`."""
        raise NotImplementedError

    def after_update(self, kl: float) -> dict[str, float]:
        """Called with the batch KL after the epochs when ``needs_kl_after_update``."""
        return {}

    def state_dict(self) -> dict[str, Any] | None:
        return None

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        pass


class ClipObjective(Objective):
    """PPO's clipped surrogate; the threshold comes from the schedule."""

    name = "clip"

    def surrogate(self, ratio: torch.Tensor, adv: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """The elementwise objective to maximise."""
        return clipped_objective(ratio, adv, lo, hi)

    def member_loss(self, new_logp, old_logp, adv, coef, mask, coef_high=None):
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        lo, hi = 1.0 - coef, 1.0 + (coef if coef_high is None else coef_high)
        objective = self.surrogate(ratio, adv, lo, hi)
        with torch.no_grad():
            clip_frac = member_mean(clip_outside(ratio, lo, hi), mask)
            approx_kl = member_mean(kl_estimate(ratio, log_ratio), mask)
        return -member_mean(objective, mask), clip_frac, approx_kl


class DualClipObjective(ClipObjective):
    """Dual-clip PPO (Ye et al. 2020): for negative advantages the objective is bounded below by
    ``c * A``, so a sample whose ratio has grown far past the clip cannot push the loss without
    bound. ``c = 3`` is verl's default (``clip_ratio_c``). Composes with any schedule."""

    name = "dual-clip"
    extra_stats = ("dual_clip_fraction",)
    """The share of samples the floor bounds (a ratio above ``c`` on a negative advantage)."""

    def __init__(self, c: float = 3.0) -> None:
        if not (isinstance(c, (int, float)) and c > 1):
            raise ValueError(f"dual_clip_c={c!r} is invalid: use a number > 1 (3 is verl's default)")
        self.c = float(c)

    def surrogate(self, ratio, adv, lo, hi):
        return dual_clipped_objective(ratio, adv, lo, hi, self.c)

    def member_loss(self, new_logp, old_logp, adv, coef, mask, coef_high=None):
        loss, clip_frac, approx_kl = super().member_loss(new_logp, old_logp, adv, coef, mask, coef_high)
        with torch.no_grad():
            ratio = (new_logp - old_logp).exp()
            lo, hi = 1.0 - coef, 1.0 + (coef if coef_high is None else coef_high)
            binds = dual_clip_floor_binds(clipped_objective(ratio, adv, lo, hi), adv, self.c)
            floor_frac = member_mean(binds.to(ratio.dtype), mask)
        return loss, clip_frac, approx_kl, floor_frac


class KLPenaltyObjective(Objective):
    """KL-PPO: no clipping, an adaptive KL penalty (the PPO paper's section 4 rule)."""

    name = "kl"
    uses_epsilon = False
    needs_kl_after_update = True

    def __init__(self, kl_target: float = 0.01, kl_beta: float = 1.0) -> None:
        self.penalty = AdaptiveKLPenalty(kl_target, kl_beta)

    def coefficient(self, epsilon: float | torch.Tensor) -> float:
        return self.penalty.beta

    def member_loss(self, new_logp, old_logp, adv, coef, mask, coef_high=None):
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        kl = kl_estimate(ratio, log_ratio)
        loss = -member_mean(ratio * adv - coef * kl, mask)
        with torch.no_grad():
            approx_kl = member_mean(kl, mask)
        return loss, torch.zeros_like(approx_kl), approx_kl

    def after_update(self, kl: float) -> dict[str, float]:
        self.penalty.update(kl)
        return {"kl_after_update": kl}

    @property
    def beta(self) -> float:
        return self.penalty.beta

    def state_dict(self) -> dict[str, Any]:
        return self.penalty.state_dict()

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        if state is None:
            raise CheckpointError("the checkpoint has no KL-penalty state, but this run uses --objective kl")
        self.penalty.load_state_dict(state)


OBJECTIVES: dict[str, type[Objective]] = {"clip": ClipObjective, "kl": KLPenaltyObjective,
                                          "dual-clip": DualClipObjective}


def make_objective(name: str, *, kl_target: float = 0.01, kl_beta: float = 1.0, dual_clip_c: float = 3.0) -> Objective:
    if name not in OBJECTIVES:
        raise ValueError(f"objective={name!r} is invalid: choose one of {sorted(OBJECTIVES)}")
    if name == "kl":
        return KLPenaltyObjective(kl_target, kl_beta)
    if name == "dual-clip":
        return DualClipObjective(dual_clip_c)
    return OBJECTIVES[name]()


def batch_kl(new_logp: torch.Tensor, old_logp: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The k3 estimate of KL(old || new) over a batch (KL-PPO's penalty update)."""
    log_ratio = new_logp - old_logp
    return float(masked_mean(kl_estimate(log_ratio.exp(), log_ratio), mask))
