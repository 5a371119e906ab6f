"""PPO's epochs x minibatches over one rollout of K members, as one batched update.

Both trainers (``ppobr.ppo`` for Gymnasium, ``ppobr.marl`` for PettingZoo) hand their batch,
laid out ``[K, n, ...]`` (member axis first, then samples), to :func:`update_members`:
advantage normalisation, the loss (the objective's :meth:`~ppobr.objectives.Objective.member_loss`,
the value loss and the entropy bonus from :mod:`ppobr.functional`), the divergence guard, the
global grad-norm clip and the ``target_kl`` stop, all per member. The learner
(:mod:`ppobr.learners`) owns the parameters and the optimizer step; where it is a stacked MLP
and :mod:`ppobr.fast` covers the objective, the gradient is written out instead of taken by
autograd.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from ppobr import fast
from ppobr.errors import TrainingDivergedError
from ppobr.functional import clip_bounds, clip_outside, kl_estimate, member_mean, value_error
from ppobr.learners import EagerLearner
from ppobr.objectives import Objective

__all__ = ["LossSettings", "MemberUpdate", "update_members", "update_epochs", "normalize_advantages",
           "explained_variance", "autograd_terms"]


def normalize_advantages(adv: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """(adv - mean) / (std + 1e-8) over each member's minibatch (every axis after the first of
    ``[K, mb, ...]``; over the ``mask``-ed samples if given); std with Bessel's correction, as
    ``torch.std`` and CleanRL."""
    dims = tuple(range(1, adv.dim()))
    if mask is None:
        return (adv - adv.mean(dims, keepdim=True)) / (adv.std(dims, keepdim=True) + 1e-8)
    m = mask.to(adv.dtype)
    n = m.sum(dims, keepdim=True)
    mean = (adv * m).sum(dims, keepdim=True) / n.clamp(min=1)
    var = (((adv - mean) ** 2) * m).sum(dims, keepdim=True) / (n - 1).clamp(min=1)
    return (adv - mean) / (var.sqrt() + 1e-8)


def explained_variance(returns: torch.Tensor | np.ndarray, values: torch.Tensor | np.ndarray) -> float:
    """1 - Var(returns - values) / Var(returns); NaN when the returns do not vary."""
    if isinstance(returns, torch.Tensor):
        if returns.numel() < 2:
            return float("nan")
        var_y = float(returns.var())
        return float("nan") if not var_y > 0 else 1.0 - float((returns - values).var()) / var_y
    var_y = float(np.var(returns))
    return float("nan") if var_y == 0 else 1.0 - float(np.var(returns - values)) / var_y


@dataclass(frozen=True)
class LossSettings:
    """The loss and optimisation settings the epochs need (both configs have these fields)."""

    update_epochs: int
    minibatch_size: int
    norm_adv: bool
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    value_clip: float | None
    target_kl: float | None

    @classmethod
    def from_config(cls, cfg: Any, minibatch_size: int) -> LossSettings:
        return cls(update_epochs=cfg.update_epochs, minibatch_size=minibatch_size,
                   norm_adv=cfg.norm_adv, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                   max_grad_norm=cfg.max_grad_norm,
                   value_clip=cfg.clip_coef if cfg.clip_vloss else None, target_kl=cfg.target_kl)


class Learner(Protocol):
    """What :func:`update_members` steps (:mod:`ppobr.learners`)."""

    K: int
    fast: bool

    def forward(self, part: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...
    def zero_grad(self) -> None: ...
    def clip_and_step(self, active: torch.Tensor, max_norm: float, all_active: bool = False) -> None: ...


@dataclass
class MemberUpdate:
    """What the epochs did for one member: its mean loss terms, and why it stopped being
    finite (``(loss, policy, value)``) if it did."""

    stats: dict[str, float | None]
    nonfinite: tuple[float, float, float] | None = None
    clip_fraction_per: list[float] | None = None
    """With samples that have a trailing axis (one entry per agent): the clip fraction of each
    entry over the epochs (the clipped objectives only)."""
    approx_kl_per: list[float] | None = None
    """The same for the approximate KL (what a per-agent kl-target schedule steers by)."""


_STATS = ("policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction")


def autograd_terms(learner: Learner, part: dict[str, torch.Tensor], adv: torch.Tensor,
                   coef: torch.Tensor, objective: Objective, settings: LossSettings,
                   mask: torch.Tensor | None, coef_high: torch.Tensor | None = None):
    """One minibatch's loss terms through autograd and the reference math: (loss, policy loss,
    value loss, entropy, approx KL, clip fraction, then the objective's ``extra_stats``) per
    member, and the new log-probs."""
    new_logp, entropy, new_value = learner.forward(part)
    pg, clip_frac, approx_kl, *extras = objective.member_loss(new_logp, part["logp"], adv, coef, mask, coef_high)
    err = value_error(new_value, part["ret"], part.get("value"), settings.value_clip)
    v_loss = 0.5 * member_mean(err, part.get("value_mask", mask))
    ent = member_mean(entropy, mask)
    loss = pg - settings.ent_coef * ent + settings.vf_coef * v_loss
    return (loss, pg, v_loss, ent, approx_kl, clip_frac, *extras), new_logp


class _Tally:
    """Running sums of each member's loss terms over the minibatches it stepped in, its KL per
    epoch (for ``target_kl``), and, with a trailing sample axis, the clip fraction per entry.
    Elementwise adds round the same for every K; a reduction over a stacked axis would not."""

    def __init__(self, K: int, entries: tuple[int, ...] | None, device: torch.device,
                 names: tuple[str, ...] = _STATS) -> None:
        self.names = names  # _STATS, then the objective's extra_stats
        self.total = torch.zeros(len(names), K, device=device)
        self.count = torch.zeros(K, device=device)
        self.epoch_kl = torch.zeros(K, device=device)
        self.epoch_steps = torch.zeros(K, device=device)
        self.total_per = torch.zeros(K, *entries, device=device) if entries is not None else None
        self.count_per = torch.zeros_like(self.total_per) if entries is not None else None
        self.kl_per = torch.zeros_like(self.total_per) if entries is not None else None

    def add(self, terms: torch.Tensor, approx_kl: torch.Tensor, w: torch.Tensor | None) -> None:
        if w is None:  # every member stepped
            self.total += terms
            self.count += 1.0
            self.epoch_kl += approx_kl
            self.epoch_steps += 1.0
        else:
            self.total += terms * w
            self.count += w
            self.epoch_kl += approx_kl * w
            self.epoch_steps += w

    @torch.no_grad()
    def add_per_entry(self, new_logp: torch.Tensor, old_logp: torch.Tensor, coef: torch.Tensor,
                      coef_high: torch.Tensor | None, mask: torch.Tensor | None, w: torch.Tensor | None) -> None:
        log_ratio = new_logp.detach() - old_logp
        ratio = log_ratio.exp()
        outside = clip_outside(ratio, *clip_bounds(coef, coef_high))
        m = torch.ones_like(outside) if mask is None else mask.to(outside.dtype)
        if w is not None:
            m = m * w.view(-1, *([1] * (m.dim() - 1)))
        self.total_per += (outside * m).sum(1)
        self.kl_per += (kl_estimate(ratio, log_ratio) * m).sum(1)
        self.count_per += m.sum(1)

    def end_epoch(self, live: torch.Tensor, target_kl: float | None) -> torch.Tensor:
        """The members still live after an epoch: those past ``target_kl`` stop."""
        if target_kl is not None:
            mean_kl = self.epoch_kl / self.epoch_steps.clamp(min=1)
            live = live & ~((self.epoch_steps > 0) & (mean_kl > target_kl))
        self.epoch_kl = torch.zeros_like(self.epoch_kl)
        self.epoch_steps = torch.zeros_like(self.epoch_steps)
        return live

    def results(self, failed: list[MemberUpdate | None]) -> list[MemberUpdate]:
        K = self.count.shape[0]
        means = (self.total / self.count.clamp(min=1)).tolist()
        counts = self.count.tolist()
        per = kl = None
        if self.total_per is not None:
            n = self.count_per.clamp(min=1)
            per = (self.total_per / n).reshape(K, -1).tolist()
            kl = (self.kl_per / n).reshape(K, -1).tolist()
        return [failed[k] if failed[k] is not None else MemberUpdate(
            {name: means[i][k] if counts[k] else None for i, name in enumerate(self.names)},
            clip_fraction_per=per[k] if per is not None and counts[k] else None,
            approx_kl_per=kl[k] if kl is not None and counts[k] else None) for k in range(K)]


def update_members(
    batch: dict[str, torch.Tensor],
    learner: Learner,
    *,
    objective: Objective,
    coef: torch.Tensor,
    settings: LossSettings,
    permutations: Sequence[Callable[[int], torch.Tensor]],
    active: torch.Tensor | None = None,
    coef_high: torch.Tensor | None = None,
) -> list[MemberUpdate]:
    """PPO's epochs x minibatches over one rollout of each of K members, as one batched update.

    ``batch`` holds tensors ``[K, n, ...]`` (member axis first, then samples): ``logp``, ``adv``,
    ``ret``, ``value`` (the rollout's values, for value clipping), optional ``mask`` (which
    samples count; a member's minibatch without any is skipped for that member), optional
    ``value_mask`` (which samples the value loss counts, when it differs from ``mask``) and
    whatever ``learner.forward`` reads. ``coef [K, ...]`` is each member's clip threshold (or
    KL-PPO beta; trailing axes broadcast against one sample, e.g. one threshold per agent);
    ``coef_high`` (same shape) is the upper threshold of an asymmetric clip (None: symmetric).
    Each epoch, member k draws ``permutations[k](n)`` and walks it in contiguous minibatches.
    Everything is per member: advantage normalisation, the loss, the grad-norm clip, the
    ``target_kl`` stop (a member that stops skips its remaining minibatches) and the finiteness
    check (a member whose loss stops being finite is reported and not stepped again).
    ``active [K]`` says which members train at all.

    It is one loop over epochs and minibatches, longer than 80 lines because the per-member
    bookkeeping (who steps, who stopped, who diverged) is one state that every step reads and
    changes; split into functions it would travel through every call.
    """
    K = learner.K
    n = batch["logp"].shape[1]
    mb = settings.minibatch_size
    dev, dtype = batch["logp"].device, batch["logp"].dtype  # the learner's device: the batch's
    live = torch.ones(K, dtype=torch.bool, device=dev) if active is None else active.to(dev, copy=True)
    failed: list[MemberUpdate | None] = [None] * K
    coef = coef.to(dev, dtype).unsqueeze(1)  # [K, 1, ...] broadcasts over samples
    if coef_high is not None:
        coef_high = coef_high.to(dev, dtype).unsqueeze(1)
    has_mask = "mask" in batch
    rows = torch.arange(K, device=dev).unsqueeze(1)
    per_entry = batch["logp"].dim() > 2 and objective.uses_epsilon
    tally = _Tally(K, tuple(batch["logp"].shape[2:]) if per_entry else None, dev, _STATS + objective.extra_stats)
    live_all = bool(live.all())
    # stacked MLPs with an objective the fast update covers skip autograd altogether
    use_fast = (learner.fast and fast.covers(objective) and not has_mask and not per_entry
                and "value_mask" not in batch)
    for _epoch in range(settings.update_epochs):
        if not bool(live.any()):
            break
        perm = torch.stack([permutations[k](n) for k in range(K)]).to(dev)  # drawn on the CPU: same order anywhere
        # shuffle once per epoch, then every minibatch is a cheap contiguous slice
        shuffled = {k: t[rows, perm] for k, t in batch.items()}
        for start in range(0, n - mb + 1, mb):
            part = {k: t[:, start:start + mb] for k, t in shuffled.items()}
            mask = part["mask"] if has_mask else None
            if mask is None:
                step, all_step = live, live_all
            else:
                step = live & mask.flatten(1).any(1)
                all_step = bool(step.all())
                if not all_step and not bool(step.any()):
                    continue  # nobody alive in these samples: nothing to learn from
            adv = normalize_advantages(part["adv"], mask) if settings.norm_adv else part["adv"]
            if use_fast:
                terms, grad = learner.loss_and_grad(part, adv, coef, objective, settings, coef_high)
                new_logp = None
            else:
                terms, new_logp = autograd_terms(learner, part, adv, coef, objective, settings, mask, coef_high)
            loss, pg, v_loss, ent, approx_kl, clip_frac, *extras = terms
            total_loss = (loss if all_step else torch.where(step, loss, 0.0)).sum()
            if not bool(torch.isfinite(total_loss)):  # one check for all members; then who
                finite = torch.isfinite(loss)
                for k in torch.nonzero(step & ~finite).flatten().tolist():
                    failed[k] = MemberUpdate({}, (float(loss[k].detach()), float(pg[k].detach()),
                                                  float(v_loss[k].detach())))
                live = live & finite
                live_all = bool(live.all())
                step, all_step = step & finite, False
                if not bool(step.any()):
                    continue
                total_loss = torch.where(step, loss, 0.0).sum()
            if use_fast:
                learner.set_grad(grad)  # rows of members that do not step are never read
            else:
                learner.zero_grad()
                total_loss.backward()
            learner.clip_and_step(step, settings.max_grad_norm, all_step)
            w = None if all_step else step.to(loss.dtype)
            tally.add(torch.stack([pg.detach(), v_loss.detach(), ent.detach(), approx_kl, clip_frac, *extras]),
                      approx_kl, w)
            if per_entry:
                tally.add_per_entry(new_logp, part["logp"], coef, coef_high, mask, w)
        live = tally.end_epoch(live, settings.target_kl)
        live_all = bool(live.all())
    return tally.results(failed)


def update_epochs(
    batch: dict[str, torch.Tensor],
    forward: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    *,
    objective: Objective,
    epsilon: float | torch.Tensor,
    optimizer: torch.optim.Optimizer,
    settings: LossSettings,
    permutation: Callable[[int], torch.Tensor],
    on_nonfinite: Callable[[float, float, float], TrainingDivergedError],
    epsilon_high: float | torch.Tensor | None = None,
) -> dict[str, Any]:
    """:func:`update_members` for one ordinary network and its ``torch.optim`` optimizer.

    ``batch`` holds tensors with the sample axis first (no member axis); ``forward`` maps a
    minibatch to (new log-probs, entropies, new values). ``on_nonfinite(loss, policy, value)``
    builds the error raised when the loss stops being finite.
    """
    learner = EagerLearner(forward, optimizer)
    coef = torch.as_tensor(objective.coefficient(epsilon), dtype=torch.float32).unsqueeze(0)
    dev = batch["logp"].device
    high = None if epsilon_high is None else torch.as_tensor(epsilon_high, dtype=torch.float32).unsqueeze(0)
    (res,) = update_members({k: t.unsqueeze(0) for k, t in batch.items()}, learner, objective=objective,
                            coef=coef.to(dev), settings=settings, permutations=[permutation],
                            coef_high=None if high is None else high.to(dev))
    if res.nonfinite is not None:
        raise on_nonfinite(*res.nonfinite)
    if res.clip_fraction_per is not None:
        return {**res.stats, "clip_fraction_per": res.clip_fraction_per, "approx_kl_per": res.approx_kl_per}
    return res.stats
