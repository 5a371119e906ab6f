"""The policy term of the PPO loss, as a small registry of objectives.

* :class:`ClipObjective` (``clip``) — PPO's clipped surrogate; its threshold comes from the
  schedule (PPO, PPO-BR and every other threshold rule).
* :class:`DualClipObjective` (``dual-clip``) — the clipped surrogate bounded below by ``c * A``
  for negative advantages (Ye et al. 2020);
* :class:`KLPenaltyObjective` (``kl``) — KL-PPO: no clipping, the PPO paper's adaptive KL
  penalty (section 4), stepped once per iteration from the batch KL after the epochs.

An objective is written once, as :meth:`Objective.terms` (elementwise, from the reference math
of :mod:`ppobr.functional`, with the derivative the functions give beside it). The update engine
reduces it in :meth:`Objective.member_loss` and differentiates that with autograd; the fast
update (:mod:`ppobr.fast`) reduces the same terms and takes their derivative, for the built-in
objectives only (a subclass may change the loss): every other objective takes autograd without
more code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from ppobr.checkpoint import CheckpointError
from ppobr.functional import (
    clip_bounds,
    clip_outside,
    clipped_objective,
    dual_clipped_objective,
    kl_estimate,
    kl_penalty_objective,
    masked_mean,
    member_mean,
)
from ppobr.losses import AdaptiveKLPenalty
from ppobr.schedules import split_spec

__all__ = ["Objective", "ClipObjective", "DualClipObjective", "KLPenaltyObjective", "OBJECTIVES", "ObjectiveSpec",
           "make_objective", "batch_kl"]

Terms = tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, tuple[torch.Tensor, ...]]


class Objective:
    """The policy-gradient term of the PPO loss, and what it does after an update.

    An objective is :meth:`terms`, elementwise; :meth:`member_loss` (what the autograd update
    calls) and the fast update (:mod:`ppobr.fast`) both reduce it, so neither re-types it."""

    name: ClassVar[str] = ""
    uses_epsilon: ClassVar[bool] = True
    """False: the clip threshold plays no part (KL-PPO); trainers log epsilon as null."""
    needs_kl_after_update: ClassVar[bool] = False
    """True: :meth:`after_update` wants the batch KL once the epochs are done (KL-PPO)."""
    extra_stats: ClassVar[tuple[str, ...]] = ()
    """The names of the further diagnostics :meth:`member_loss` returns, one ``[K]`` tensor each
    after the approx KL (dual-clip: ``dual_clip_fraction``); trainers log them as metrics."""
    params: ClassVar[dict[str, tuple[float, str]]] = {}
    """The parameters a spec may set (``--objective name:key=value``): the constructor's keyword
    -> (default, what it is). The constructor validates them."""

    def coefficient(self, epsilon: float | torch.Tensor) -> float | torch.Tensor:
        """What :meth:`member_loss` takes per member: the clip threshold here (a number, or a
        tensor that broadcasts against one member's samples, e.g. one threshold per agent)."""
        return epsilon

    def terms(self, ratio: torch.Tensor, log_ratio: torch.Tensor, adv: torch.Tensor, coef: torch.Tensor,
              coef_high: torch.Tensor | None = None, *, grad: bool = False) -> Terms:
        """The objective elementwise: ``(objective to maximise, d objective / d log r`` (with
        ``grad``; else None), ``1 where the clip binds`` (None: the objective does not clip),
        ``one elementwise tensor per name in`` :attr:`extra_stats` ``)``. ``coef`` is
        :meth:`coefficient`'s value, ``coef_high`` an asymmetric clip's upper threshold (None:
        ``coef``). An objective that gives no derivative takes the autograd update."""
        raise NotImplementedError

    def member_loss(self, new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
                    coef: torch.Tensor, mask: torch.Tensor | None, coef_high: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, ...]:
        """The loss of each member of ``[K, mb, ...]`` tensors, ``coef [K, 1, ...]`` (and, for an
        asymmetric clip, the upper threshold ``coef_high`` of the same shape; None: ``coef``):
        (loss [K], clip fraction [K], approx KL [K]), then one ``[K]`` tensor per name in
        :attr:`extra_stats`."""
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        obj, _, outside, extras = self.terms(ratio, log_ratio, adv, coef, coef_high)
        with torch.no_grad():
            approx_kl = member_mean(kl_estimate(ratio, log_ratio), mask)
            clip_frac = torch.zeros_like(approx_kl) if outside is None else member_mean(outside, mask)
            stats = tuple(member_mean(e.to(ratio.dtype), mask) for e in extras)
        return (-member_mean(obj, mask), clip_frac, approx_kl, *stats)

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

    def terms(self, ratio, log_ratio, adv, coef, coef_high=None, *, grad=False):
        lo, hi = clip_bounds(coef, coef_high)
        out = clipped_objective(ratio, adv, lo, hi, grad=grad)
        obj, g = out if grad else (out, None)
        return obj, g, clip_outside(ratio, lo, hi), ()


class DualClipObjective(ClipObjective):
    """Dual-clip PPO (Ye et al. 2020): for negative advantages the objective is bounded below by
    ``c * A``, so a sample whose ratio has grown far past the clip cannot push the loss without
    bound. ``c = 3`` is verl's default (``clip_ratio_c``). Composes with any schedule."""

    name = "dual-clip"
    extra_stats = ("dual_clip_fraction",)
    """The share of samples the floor bounds (a ratio above ``c`` on a negative advantage)."""
    params = {"c": (3.0, "the floor c * A on negative advantages: a number > 1 (3 is verl's default)")}

    def __init__(self, c: float = 3.0) -> None:
        if isinstance(c, bool) or not (isinstance(c, (int, float)) and math.isfinite(c) and c > 1):
            raise ValueError(f"c={c!r} is invalid: use a finite number > 1 (3 is verl's default)")
        self.c = float(c)

    def terms(self, ratio, log_ratio, adv, coef, coef_high=None, *, grad=False):
        lo, hi = clip_bounds(coef, coef_high)
        out = dual_clipped_objective(ratio, adv, lo, hi, self.c, grad=grad)
        obj, g, floor = out if grad else (out[0], None, out[1])
        return obj, g, clip_outside(ratio, lo, hi), (floor,)


class KLPenaltyObjective(Objective):
    """KL-PPO: no clipping, an adaptive KL penalty (the PPO paper's section 4 rule)."""

    name = "kl"
    uses_epsilon = False
    needs_kl_after_update = True
    params = {"target": (0.01, "the KL the penalty steers to: a number > 0"),
              "beta": (1.0, "the penalty coefficient it starts from: a number > 0")}

    def __init__(self, target: float = 0.01, beta: float = 1.0) -> None:
        for key, v in (("target", target), ("beta", beta)):
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{key}={v!r} is invalid: use a finite number > 0")
        self.penalty = AdaptiveKLPenalty(target, beta)

    def coefficient(self, epsilon: float | torch.Tensor) -> float:
        return self.penalty.beta

    def terms(self, ratio, log_ratio, adv, coef, coef_high=None, *, grad=False):
        out = kl_penalty_objective(ratio, log_ratio, adv, coef, grad=grad)
        obj, g = (out[0], out[1]) if grad else (out[0], None)
        return obj, g, None, ()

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


@dataclass(frozen=True)
class ObjectiveSpec:
    """An ``--objective`` string, parsed and checked against the registry: ``"clip"``,
    ``"dual-clip:c=3"``, ``"kl:target=0.01,beta=1"``. Names, parameters and their checks come
    from :data:`OBJECTIVES` (each class's ``params`` and constructor)."""

    name: str
    params: dict[str, float] = field(default_factory=dict)

    @classmethod
    def parse(cls, spec: str) -> ObjectiveSpec:
        if not isinstance(spec, str) or not spec.strip():
            raise ValueError(f"objective {spec!r} is empty; choose one of {sorted(OBJECTIVES)}")
        name, params = split_spec(spec, "objective")
        known = OBJECTIVES.get(name)
        if known is None:
            raise ValueError(f"unknown objective {name!r}; choose one of {sorted(OBJECTIVES)}")
        unknown = sorted(set(params) - set(known.params))
        if unknown:
            takes = ", ".join(f"{k} ({d})" for k, (_, d) in known.params.items()) or "no parameters"
            raise ValueError(f"objective {name!r} has no parameter {', '.join(unknown)}; it takes {takes}")
        out = cls(name, params)
        out.build()  # the class's own checks: a bad value fails here, not mid-run
        return out

    def canonical(self) -> str:
        """The spec as config.json records it: the name, then the parameters that differ from
        their defaults, sorted (``dual-clip:c=3`` reads back as ``dual-clip``)."""
        defaults = OBJECTIVES[self.name].params
        kept = sorted((k, v) for k, v in self.params.items() if float(v) != defaults[k][0])
        return self.name + (":" + ",".join(f"{k}={v!r}" for k, v in kept) if kept else "")

    @property
    def uses_epsilon(self) -> bool:
        return OBJECTIVES[self.name].uses_epsilon

    def build(self) -> Objective:
        return OBJECTIVES[self.name](**self.params)


def make_objective(spec: str | ObjectiveSpec) -> Objective:
    """The objective an ``--objective`` spec names (:class:`ObjectiveSpec`)."""
    return (spec if isinstance(spec, ObjectiveSpec) else ObjectiveSpec.parse(spec)).build()


def batch_kl(new_logp: torch.Tensor, old_logp: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The k3 estimate of KL(old || new) over a batch (KL-PPO's penalty update)."""
    log_ratio = new_logp - old_logp
    return float(masked_mean(kl_estimate(log_ratio.exp(), log_ratio), mask))
