"""What every PPO iteration shares, whatever the batch layout.

Both trainers (``ppobr.ppo`` for Gymnasium, ``ppobr.marl`` for PettingZoo) own only their rollout
collection and their batch layout; everything else lives here once:

* :class:`Objective` — the policy loss: the clipped surrogate (``clip``, PPO / PPO-BR) or the
  adaptive KL penalty (``kl``, KL-PPO), from a small registry (:data:`OBJECTIVES`);
* :func:`update_epochs` — epochs x minibatches: advantage normalisation, loss composition, the
  divergence guard, the global grad-norm clip and the ``target_kl`` stop;
* :func:`explained_variance`;
* :class:`BaseTrainer` — the signals -> threshold step (checked and timed), the run loop with
  its checkpoint cadence, one checkpoint schema with exact resume, and extending a finished run.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from ppobr.checkpoint import (
    CheckpointError,
    load_checkpoint,
    numpy_rng_from_json,
    numpy_rng_to_json,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from ppobr.errors import TrainingDivergedError
from ppobr.losses import AdaptiveKLPenalty, SurrogateOutput, clipped_surrogate, masked_mean, value_loss
from ppobr.runlog import MetricsLogger, RunDir
from ppobr.schedules import EpsilonSchedule, TrainingSignals, checked_update, schedule_diagnostics

__all__ = [
    "Objective", "ClipObjective", "KLPenaltyObjective", "OBJECTIVES", "make_objective",
    "LossSettings", "update_epochs", "update_members", "MemberUpdate", "normalize_advantages", "clip_grad_norm", "explained_variance",
    "BaseTrainer", "CHECKPOINT_FORMAT", "extend_if_asked", "upgrade_checkpoint",
]

CHECKPOINT_FORMAT = 2
"""Version of the checkpoint schema written by :meth:`BaseTrainer.state_payload`."""


# ---------------------------------------------------------------------------- objectives
class Objective:
    """The policy-gradient term of the PPO loss, and what it does after an update."""

    name: ClassVar[str] = ""
    uses_epsilon: ClassVar[bool] = True
    """False: the clip threshold plays no part (KL-PPO); trainers log epsilon as null."""

    def loss(self, new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
             epsilon: float | torch.Tensor, mask: torch.Tensor | None) -> SurrogateOutput:
        raise NotImplementedError

    def coefficient(self, epsilon: float | torch.Tensor) -> float | torch.Tensor:
        """What :meth:`member_loss` takes per member: the clip threshold here (a number, or a
        tensor that broadcasts against one member's samples, e.g. one threshold per agent)."""
        return epsilon

    def member_loss(self, new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
                    coef: torch.Tensor, mask: torch.Tensor | None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The loss of each member of ``[K, mb, ...]`` tensors, ``coef [K, 1, ...]``:
        (loss [K], clip fraction [K], approx KL [K])."""
        raise NotImplementedError

    analytic_grad = False
    """Whether :meth:`member_grad` is implemented (the fused update path of stacked MLPs)."""

    def member_grad(self, new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
                    coef: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`member_loss` without a mask and without autograd, with its gradient:
        (loss [K], d loss / d new_logp [K, mb], clip fraction [K], approx KL [K])."""
        raise NotImplementedError

    @property
    def needs_kl_after_update(self) -> bool:
        return False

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

    def loss(self, new_logp, old_logp, adv, epsilon, mask):
        return clipped_surrogate(new_logp, old_logp, adv, epsilon, mask=mask)

    def member_loss(self, new_logp, old_logp, adv, coef, mask):
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        lo, hi = 1.0 - coef, 1.0 + coef
        objective = torch.minimum(ratio * adv, torch.minimum(torch.maximum(ratio, lo), hi) * adv)
        with torch.no_grad():
            clip_frac = _member_mean(((ratio < lo) | (ratio > hi)).to(ratio.dtype), mask)
            approx_kl = _member_mean((ratio - 1.0) - log_ratio, mask)
        return -_member_mean(objective, mask), clip_frac, approx_kl

    analytic_grad = True

    def member_grad(self, new_logp, old_logp, adv, coef):
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        lo, hi = 1.0 - coef, 1.0 + coef
        unclipped = ratio * adv
        objective = torch.minimum(unclipped, torch.minimum(torch.maximum(ratio, lo), hi) * adv)
        n = new_logp.shape[1]
        # d min(r A, clip(r) A) / d log r = r A where the unclipped term is the one taken (inside
        # the range both terms are equal, and so are their gradients), 0 where the clip binds
        g = torch.where(unclipped <= objective, unclipped, 0.0) * (-1.0 / n)
        clip_frac = ((ratio < lo) | (ratio > hi)).to(ratio.dtype).mean(1)
        approx_kl = ((ratio - 1.0) - log_ratio).mean(1)
        return -objective.mean(1), g, clip_frac, approx_kl


class KLPenaltyObjective(Objective):
    """KL-PPO: no clipping, an adaptive KL penalty (the PPO paper's section 4 rule)."""

    name = "kl"
    uses_epsilon = False

    def __init__(self, kl_target: float = 0.01, kl_beta: float = 1.0) -> None:
        self.penalty = AdaptiveKLPenalty(kl_target, kl_beta)

    def loss(self, new_logp, old_logp, adv, epsilon, mask):
        return self.penalty.loss(new_logp, old_logp, adv, mask=mask)

    def coefficient(self, epsilon: float) -> float:
        return self.penalty.beta

    def member_loss(self, new_logp, old_logp, adv, coef, mask):
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        kl = (ratio - 1.0) - log_ratio
        loss = -_member_mean(ratio * adv - coef * kl, mask)
        with torch.no_grad():
            approx_kl = _member_mean(kl, mask)
        return loss, torch.zeros_like(approx_kl), approx_kl

    analytic_grad = True

    def member_grad(self, new_logp, old_logp, adv, coef):
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        kl = (ratio - 1.0) - log_ratio
        n = new_logp.shape[1]
        # d (r A - beta kl) / d log r = r A - beta (r - 1)
        g = (ratio * adv - coef * (ratio - 1.0)) * (-1.0 / n)
        approx_kl = kl.mean(1)
        return -(ratio * adv - coef * kl).mean(1), g, torch.zeros_like(approx_kl), approx_kl

    @property
    def needs_kl_after_update(self) -> bool:
        return True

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


OBJECTIVES: dict[str, type[Objective]] = {"clip": ClipObjective, "kl": KLPenaltyObjective}


def make_objective(name: str, *, kl_target: float = 0.01, kl_beta: float = 1.0) -> Objective:
    if name not in OBJECTIVES:
        raise ValueError(f"objective={name!r} is invalid: choose one of {sorted(OBJECTIVES)}")
    if name == "kl":
        return KLPenaltyObjective(kl_target, kl_beta)
    return OBJECTIVES[name]()


# ---------------------------------------------------------------------------- the update
def normalize_advantages(adv: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """(adv - mean) / (std + 1e-8) over the minibatch (over the ``mask``-ed samples if given);
    std with Bessel's correction, as ``torch.std`` and CleanRL."""
    if mask is None:
        return (adv - adv.mean()) / (adv.std() + 1e-8)
    m = mask.to(adv.dtype)
    n = m.sum()
    mean = (adv * m).sum() / n.clamp(min=1)
    var = (((adv - mean) ** 2) * m).sum() / (n - 1).clamp(min=1)
    return (adv - mean) / (var.sqrt() + 1e-8)


def clip_grad_norm(params: Sequence[torch.Tensor], max_norm: float) -> None:
    """Global grad-norm clip as ``torch.nn.utils.clip_grad_norm_``, in four fused ops (it is a
    noticeable share of a minibatch step on these small networks)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, (max_norm / (total + 1e-6)).clamp(max=1.0))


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


Forward = Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
"""minibatch -> (new log-probs, entropies, new values), each shaped like the minibatch's ``logp``."""

_STATS = ("policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction")


def _member_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over each member's elements (every axis after the first of ``[K, mb, ...]``), over
    the masked ones if given."""
    if mask is None:
        return x.flatten(1).mean(1)
    m = mask.to(x.dtype)
    return (x * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp(min=1.0)


def _normalize_members(adv: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """:func:`normalize_advantages` for each member of ``[K, mb, ...]`` on its own."""
    dims = tuple(range(1, adv.dim()))
    if mask is None:
        return (adv - adv.mean(dims, keepdim=True)) / (adv.std(dims, keepdim=True) + 1e-8)
    m = mask.to(adv.dtype)
    n = m.sum(dims, keepdim=True)
    mean = (adv * m).sum(dims, keepdim=True) / n.clamp(min=1)
    var = (((adv - mean) ** 2) * m).sum(dims, keepdim=True) / (n - 1).clamp(min=1)
    return (adv - mean) / (var.sqrt() + 1e-8)


class _Learner(Protocol):
    K: int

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
    entry over the epochs (the clipped objective only)."""


def update_members(
    batch: dict[str, torch.Tensor],
    learner: _Learner,
    *,
    objective: Objective,
    coef: torch.Tensor,
    settings: LossSettings,
    permutations: Sequence[Callable[[int], torch.Tensor]],
    active: torch.Tensor | None = None,
) -> list[MemberUpdate]:
    """PPO's epochs x minibatches over one rollout of each of K members, as one batched update.

    ``batch`` holds tensors ``[K, n, ...]`` (member axis first, then samples): ``logp``, ``adv``,
    ``ret``, ``value`` (the rollout's values, for value clipping), optional ``mask`` (which
    samples count; a member's minibatch without any is skipped for that member), optional
    ``value_mask`` (which samples the value loss counts, when it differs from ``mask``) and
    whatever ``learner.forward`` reads. ``coef [K, ...]`` is each member's clip threshold (or
    KL-PPO beta; trailing axes broadcast against one sample, e.g. one threshold per agent). Each epoch, member k draws ``permutations[k](n)`` and walks it in contiguous
    minibatches. Everything is per member: advantage normalisation, the loss, the grad-norm
    clip, the ``target_kl`` stop (a member that stops skips its remaining minibatches) and the
    finiteness check (a member whose loss stops being finite is reported and not stepped
    again). ``active [K]`` says which members train at all.
    """
    K = learner.K
    n = batch["logp"].shape[1]
    mb = settings.minibatch_size
    live = torch.ones(K, dtype=torch.bool) if active is None else active.clone()
    results: list[MemberUpdate | None] = [None] * K
    coef = coef.to(batch["logp"].dtype).unsqueeze(1)  # [K, 1, ...] broadcasts over samples
    has_mask = "mask" in batch
    rows = torch.arange(K).unsqueeze(1)
    # running sums (elementwise adds round the same for every K; a reduction over a stacked
    # axis would not)
    total = torch.zeros(len(_STATS), K)
    count = torch.zeros(K)
    per_entry = batch["logp"].dim() > 2 and objective.uses_epsilon
    total_per = torch.zeros(K, *batch["logp"].shape[2:]) if per_entry else None
    count_per = torch.zeros_like(total_per) if per_entry else None
    live_all = bool(live.all())
    # stacked MLPs with an objective that knows its own gradient skip autograd altogether
    fused = (hasattr(learner, "loss_and_grad") and objective.analytic_grad and not has_mask
             and not per_entry and "value_mask" not in batch)
    for _epoch in range(settings.update_epochs):
        if not bool(live.any()):
            break
        perm = torch.stack([permutations[k](n) for k in range(K)])
        # shuffle once per epoch, then every minibatch is a cheap contiguous slice
        shuffled = {k: t[rows, perm] for k, t in batch.items()}
        epoch_kl = torch.zeros(K)
        epoch_steps = torch.zeros(K)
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
            adv = part["adv"]
            if settings.norm_adv:
                adv = _normalize_members(adv, mask)
            if fused:
                (loss, pg, v_loss, ent, approx_kl, clip_frac), grad = learner.loss_and_grad(
                    part, adv, coef, objective, settings)
            else:
                new_logp, entropy, new_value = learner.forward(part)
                pg, clip_frac, approx_kl = objective.member_loss(new_logp, part["logp"], adv, coef, mask)
                v_mask = part.get("value_mask", mask)
                d = new_value - part["ret"]
                err = d * d  # not ** 2: its backward builds scalar tensors, a few ops more per step
                if settings.value_clip is not None:
                    old = part["value"]
                    dc = old + (new_value - old).clamp(-settings.value_clip, settings.value_clip) - part["ret"]
                    err = torch.maximum(err, dc * dc)
                v_loss = 0.5 * _member_mean(err, v_mask)
                ent = _member_mean(entropy, mask)
                loss = pg - settings.ent_coef * ent + settings.vf_coef * v_loss
            total_loss = (loss if all_step else torch.where(step, loss, 0.0)).sum()
            if not bool(torch.isfinite(total_loss)):  # one check for all members; then who
                finite = torch.isfinite(loss)
                for k in torch.nonzero(step & ~finite).flatten().tolist():
                    results[k] = MemberUpdate({}, (float(loss[k].detach()), float(pg[k].detach()),
                                                   float(v_loss[k].detach())))
                live = live & finite
                live_all = bool(live.all())
                step, all_step = step & finite, False
                if not bool(step.any()):
                    continue
                total_loss = torch.where(step, loss, 0.0).sum()
            if fused:
                learner.set_grad(grad)  # rows of members that do not step are never read
            else:
                learner.zero_grad()
                total_loss.backward()
            learner.clip_and_step(step, settings.max_grad_norm, all_step)
            terms = torch.stack([pg.detach(), v_loss.detach(), ent.detach(), approx_kl, clip_frac])
            if all_step:
                total += terms
                count += 1.0
                epoch_kl += approx_kl
                epoch_steps += 1.0
                w = None
            else:
                w = step.to(loss.dtype)
                total += terms * w
                count += w
                epoch_kl += approx_kl * w
                epoch_steps += w
            if per_entry:
                with torch.no_grad():
                    ratio = (new_logp.detach() - part["logp"]).exp()
                    outside = ((ratio < 1.0 - coef) | (ratio > 1.0 + coef)).to(ratio.dtype)
                    m = (torch.ones_like(outside) if mask is None else mask.to(outside.dtype))
                    if w is not None:
                        m = m * w.view(K, *([1] * (m.dim() - 1)))
                    total_per += (outside * m).sum(1)
                    count_per += m.sum(1)
        if settings.target_kl is not None:
            mean_kl = epoch_kl / epoch_steps.clamp(min=1)
            live = live & ~((epoch_steps > 0) & (mean_kl > settings.target_kl))
            live_all = bool(live.all())
    means = (total / count.clamp(min=1)).tolist()
    counts = count.tolist()
    per = (total_per / count_per.clamp(min=1)).reshape(K, -1).tolist() if per_entry else None
    out = []
    for k in range(K):
        if results[k] is not None:
            out.append(results[k])
        else:
            out.append(MemberUpdate({name: means[i][k] if counts[k] else None for i, name in enumerate(_STATS)},
                                    clip_fraction_per=per[k] if per is not None and counts[k] else None))
    return out


def update_epochs(
    batch: dict[str, torch.Tensor],
    forward: Forward,
    *,
    objective: Objective,
    epsilon: float | torch.Tensor,
    optimizer: torch.optim.Optimizer,
    settings: LossSettings,
    permutation: Callable[[int], torch.Tensor],
    on_nonfinite: Callable[[float, float, float], TrainingDivergedError],
) -> dict[str, float]:
    """:func:`update_members` for one ordinary network and its ``torch.optim`` optimizer.

    ``batch`` holds tensors with the sample axis first (no member axis); ``forward`` maps a
    minibatch to (new log-probs, entropies, new values). ``on_nonfinite(loss, policy, value)``
    builds the error raised when the loss stops being finite.
    """
    from ppobr.stacked import EagerLearner

    learner = EagerLearner(forward, optimizer)
    coef = torch.as_tensor(objective.coefficient(epsilon), dtype=torch.float32).unsqueeze(0)
    (res,) = update_members({k: t.unsqueeze(0) for k, t in batch.items()}, learner, objective=objective,
                            coef=coef, settings=settings, permutations=[permutation])
    if res.nonfinite is not None:
        raise on_nonfinite(*res.nonfinite)
    if res.clip_fraction_per is not None:
        return {**res.stats, "clip_fraction_per": res.clip_fraction_per}
    return res.stats


def batch_kl(new_logp: torch.Tensor, old_logp: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The k3 estimate of KL(old || new) over a batch (KL-PPO's penalty update)."""
    log_ratio = new_logp - old_logp
    return float(masked_mean((log_ratio.exp() - 1) - log_ratio, mask))


# ---------------------------------------------------------------------------- the trainer base
class BaseTrainer:
    """The run loop, the threshold step, checkpoints and resume, shared by both trainers.

    A subclass sets, in ``__init__``: ``cfg``, ``run`` (a :class:`RunDir`, or None for a run
    without files), ``model``, ``optimizer``, ``objective``, ``schedules`` (one per threshold),
    ``np_rng`` (its numpy Generator), then calls :meth:`_init_counters`; and implements
    :meth:`iteration_step`, :meth:`_extra_state` / :meth:`_load_extra_state` (what only it has:
    normalisers, env replay state) and :meth:`close`.
    """

    kind: ClassVar[str] = ""
    cfg: Any
    run: RunDir | None
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    objective: Objective
    schedules: list[EpsilonSchedule]
    np_rng: np.random.Generator

    def _init_counters(self) -> None:
        self.iteration = 0
        self.global_step = 0
        self.total_episodes = 0
        self.elapsed = 0.0  # wall seconds of earlier sessions of this run (resume)
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.last_diag: dict[str, float | None] = {}

    # ---- one iteration: implemented by each trainer -----------------------------------
    def iteration_step(self) -> dict[str, Any]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    # ---- pieces every iteration uses ------------------------------------------------
    def anneal_learning_rate(self) -> None:
        """Linear decay to 0 over the budget (re-anchored to the new budget when a run is
        extended, as SB3's ``learn(..., reset_num_timesteps=False)``)."""
        if self.cfg.anneal_lr:
            lr = self.cfg.learning_rate * (1.0 - self.iteration / self.cfg.num_iterations)
            for g in self.optimizer.param_groups:
                g["lr"] = lr

    def step_schedules(self, signals: Sequence[TrainingSignals | None]) -> float:
        """Update each schedule from its signals (None: it keeps its threshold this iteration),
        each through :func:`checked_update`; return the seconds the rule took (timed inside the
        run, so its share of an iteration is immune to what else the machine is doing)."""
        t0 = time.perf_counter()
        if self.objective.uses_epsilon:
            for sched, sig in zip(self.schedules, signals, strict=True):
                if sig is not None:
                    checked_update(sched, sig)
        return time.perf_counter() - t0

    def schedule_metrics(self, names: Sequence[str] | None = None) -> dict[str, float]:
        """``epsilon_<key>`` (one schedule) or ``epsilon_<key>/<agent>`` of every schedule's
        diagnostics (PPO-BR: phi and rho), to see why a threshold moved."""
        if not self.objective.uses_epsilon:
            return {}
        row: dict[str, float] = {}
        for i, sched in enumerate(self.schedules):
            suffix = f"/{names[i]}" if names else ""
            for k, v in schedule_diagnostics(sched).items():
                row[f"epsilon_{k}{suffix}"] = float(v)
        return row

    def diverged(self, what: str) -> TrainingDivergedError:
        """The error for a run that stopped being finite, saying what is kept."""
        ckpt = self.run.latest_checkpoint if self.run is not None else None
        if ckpt is not None and ckpt.is_file():
            kept = f"the last good checkpoint {ckpt} is kept"
        elif ckpt is not None:
            kept = (f"no checkpoint had been written yet (the first comes after iteration "
                    f"{self.cfg.checkpoint_every}), so there is nothing to resume from")
        else:
            kept = "this run writes no checkpoints (no run directory)"
        return TrainingDivergedError(f"{what} at iteration {self.iteration + 1}; training stopped, {kept}")

    def loss_diverged(self, loss: float, pg: float, v: float) -> TrainingDivergedError:
        return self.diverged(f"the loss became {loss} (policy {pg}, value {v})")

    # ---- the loop --------------------------------------------------------------------
    def iterate(self) -> dict[str, Any]:
        """One PPO iteration (the name the multi-agent trainer used)."""
        return self.iteration_step()

    def train(self, until_step: int | None = None, max_iterations: int | None = None) -> list[dict[str, Any]]:
        """Train to ``total_timesteps``; or stop early, in whole iterations, once ``until_step``
        env steps are done or ``max_iterations`` more iterations have run. A checkpoint is
        written every ``checkpoint_every`` iterations and where training stops, so a later
        ``--resume`` continues exactly. Returns the metrics rows."""
        stop = self.stop_iteration(max_iterations)
        logger = self.open_logger()
        rows = []
        try:
            while not self.done(stop, until_step):
                row = self.iteration_step()
                rows.append(row)
                self.record(logger, row, stop, until_step)
        finally:
            if logger is not None:
                logger.close()
        return rows

    def stop_iteration(self, max_iterations: int | None = None) -> int:
        """The iteration this call of :meth:`train` stops at."""
        stop = self.cfg.num_iterations
        if max_iterations is not None:
            stop = min(stop, self.iteration + max_iterations)
        return stop

    def done(self, stop: int, until_step: int | None = None) -> bool:
        return self.iteration >= stop or (until_step is not None and self.global_step >= until_step)

    def open_logger(self) -> MetricsLogger | None:
        """The run's metrics.jsonl / TensorBoard writer (None for a run without a directory)."""
        cfg = self.cfg
        if self.run is None:
            return None
        return MetricsLogger(self.run, total_steps=cfg.num_iterations * cfg.batch_size,
                             resume_iteration=self.iteration if (cfg.resume or self.iteration) else None,
                             resume_step=self.global_step, tensorboard=cfg.tensorboard,
                             progress=cfg.progress)

    def record(self, logger: MetricsLogger | None, row: dict[str, Any], stop: int,
               until_step: int | None = None) -> None:
        """Log one iteration's row; checkpoint on the ``checkpoint_every`` cadence and where
        training stops."""
        if logger is None:
            return
        logger.log(row)
        early = until_step is not None and self.global_step >= until_step
        if (self.iteration % self.cfg.checkpoint_every == 0 or early or self.iteration == stop
                or self.iteration == self.cfg.num_iterations):
            logger.sync()
            self.save()

    # ---- checkpoints: one schema --------------------------------------------------------
    def config_record(self) -> dict[str, Any]:
        return self.cfg.to_dict()

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        pass

    def state_payload(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "format": CHECKPOINT_FORMAT,
            "config": self.config_record(),
            "counters": {"iteration": self.iteration, "global_step": self.global_step,
                         "episodes": self.total_episodes, "time_s": self.elapsed},
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedules": [s.state_dict() for s in self.schedules],
            "objective": self.objective.state_dict(),
            "recent_returns": list(self.recent_returns),
            "last_diag": dict(self.last_diag),
            "rng": rng_state(),
            "np_rng": numpy_rng_to_json(self.np_rng),
            "extra": self._extra_state(),
        }

    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        """Write a checkpoint (default ``RUN_DIR/checkpoints/latest.pt``), atomically."""
        if path is None:
            if self.run is None:
                raise ValueError("this run has no run directory: pass a path to save()")
            path = self.run.latest_checkpoint
        return save_checkpoint(path, self.state_payload())

    schedules_from_config = True
    """Whether :attr:`schedules` were built from the config's ``schedule`` (not handed in)."""

    def _keep_trained_schedule_params(self, states: list[dict[str, Any]], path: Any) -> None:
        """A run resumes with the schedule it was trained with. When a default of the schedule
        changed since the run was written (PPO-BR's tau went from 0.05 to 0.2) and ``--schedule``
        did not set that parameter, the checkpoint's parameters win, with one warning; a
        parameter the user set that differs stays an error (in ``load_state_dict``)."""
        if not self.schedules_from_config:
            return
        from ppobr.schedules import schedule_from_state

        for i, (sched, state) in enumerate(zip(self.schedules, states)):
            changed = _differing_defaults(self.cfg, sched, state)
            if not changed:
                continue
            self.schedules[i] = schedule_from_state(state)
            if i == 0:
                import warnings

                warnings.warn(
                    f"{path} was trained with schedule parameters "
                    + ", ".join(f"{k}={state['params'][k]!r}" for k in changed)
                    + " (today's defaults: " + ", ".join(f"{k}={sched.params()[k]!r}" for k in changed)
                    + "); the run resumes with the parameters it was trained with",
                    RuntimeWarning, stacklevel=3)

    def load_for_resume(self, path: str | os.PathLike[str]) -> None:
        """Restore everything :meth:`state_payload` wrote, into the live objects (so a
        user's own schedule objects resume too)."""
        ck = upgrade_checkpoint(load_checkpoint(path))
        if ck.get("kind") != self.kind:
            raise CheckpointError(f"{path} is a {ck.get('kind')!r} checkpoint, not a {self.kind!r} one")
        if len(ck["schedules"]) != len(self.schedules):
            raise CheckpointError(f"{path} has {len(ck['schedules'])} schedule(s); this run has "
                                  f"{len(self.schedules)}")
        self._keep_trained_schedule_params(ck["schedules"], path)
        try:
            self.model.load_state_dict(ck["model"])
            self.optimizer.load_state_dict(ck["optimizer"])
            for sched, state in zip(self.schedules, ck["schedules"]):
                sched.load_state_dict(state)
            if self.objective.state_dict() is not None:
                self.objective.load_state_dict(ck["objective"])
            c = ck["counters"]
            self.iteration, self.global_step = int(c["iteration"]), int(c["global_step"])
            self.total_episodes, self.elapsed = int(c["episodes"]), float(c["time_s"])
            self.recent_returns = deque((float(x) for x in ck["recent_returns"]), maxlen=100)
            self.last_diag = dict(ck["last_diag"])
            self.np_rng = numpy_rng_from_json(ck["np_rng"])
            self._load_extra_state(ck["extra"])
            set_rng_state(ck["rng"])  # last: replaying the envs must not disturb it
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            if isinstance(exc, CheckpointError):
                raise
            raise CheckpointError(
                f"{path} does not match this run ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def _differing_defaults(cfg: Any, sched: Any, state: dict[str, Any]) -> list[str] | None:
    """The parameters in which a schedule built from ``cfg`` differs from the checkpoint's
    ``state`` only because a default changed (none of them set by ``--schedule``), or None when
    the difference is the user's (or the types differ): then the usual mismatch error stands."""
    params = getattr(sched, "params", None)
    if not callable(params) or not isinstance(state, dict) or state.get("type") != getattr(sched, "name", None):
        return None
    saved, now = state.get("params"), params()
    if not isinstance(saved, dict) or saved.keys() != now.keys() or saved == now:
        return None
    try:
        explicit = set(cfg.schedule_spec().params)
    except (AttributeError, ValueError):
        return None
    changed = [k for k in now if saved[k] != now[k]]
    return None if any(k in explicit for k in changed) else changed


def extend_if_asked(run: RunDir, cfg: Any) -> Any:
    """``--resume`` with a larger ``--total-timesteps``: the same run, extended.

    The learning-rate annealing is re-anchored to the new budget (lr = lr0 * (1 - iteration /
    new iterations), as SB3's ``learn(..., reset_num_timesteps=False)``), and so is the
    schedules' progress signal; ``config.json`` records each extension under ``extensions``.
    A smaller budget, or any other change, stays refused.
    """
    saved = run.read_config()
    old_total = saved.get("total_timesteps")
    if not isinstance(old_total, int) or cfg.total_timesteps == old_total:
        return replace(cfg, extensions=list(saved.get("extensions", [])))
    if cfg.total_timesteps < old_total:
        raise ValueError(f"cannot resume {run.path} with total_timesteps={cfg.total_timesteps}: "
                         f"the run's budget is {old_total}; a resumption may only raise it")
    return replace(cfg, extensions=[*saved.get("extensions", []),
                                    {"from_total_timesteps": old_total, "to_total_timesteps": cfg.total_timesteps}])


def upgrade_checkpoint(ck: dict[str, Any]) -> dict[str, Any]:
    """Read a checkpoint written before the shared core (format 1) into today's schema."""
    import json

    if ck.get("format") == CHECKPOINT_FORMAT:
        return ck
    if ck.get("format") is not None:
        raise CheckpointError(f"checkpoint format {ck.get('format')} is newer than this ppobr "
                              f"({CHECKPOINT_FORMAT}); upgrade ppobr to load it")
    try:
        if ck.get("kind") == "ppo":
            loads = (lambda x: None if x is None else json.loads(x))
            envs = ck["envs"]
            return {
                "kind": "ppo", "format": CHECKPOINT_FORMAT, "config": json.loads(ck["config"]),
                "counters": dict(ck["counters"]), "model": ck["net"], "optimizer": ck["optimizer"],
                "schedules": [json.loads(ck["schedule"])], "objective": loads(ck.get("kl_penalty")),
                "recent_returns": ck["recent_returns"], "last_diag": json.loads(ck["last_diag"]),
                "rng": ck["rng"], "np_rng": ck["action_rng"],
                "extra": {"obs_norm": loads(ck.get("obs_norm")), "reward_scaler": loads(ck.get("reward_scaler")),
                          "envs": envs},
            }
        if ck.get("kind") == "marl":
            return {
                "kind": "marl", "format": CHECKPOINT_FORMAT, "config": ck["config"],
                "counters": {"iteration": ck["iteration"], "global_step": ck["global_step"],
                             "episodes": 0, "time_s": ck["elapsed"]},
                "model": ck["model"], "optimizer": ck["optimizer"], "schedules": ck["schedules"],
                "objective": None, "recent_returns": ck["recent_returns"], "last_diag": ck["last_diag"],
                "rng": ck["rng"], "np_rng": ck["np_rng"],
                "extra": {"value_norm": ck["value_norm"], "envs": ck["envs"]},
            }
    except KeyError as exc:
        raise CheckpointError(f"the checkpoint lacks {exc}; it is not a ppobr checkpoint") from None
    raise CheckpointError(f"unknown checkpoint kind {ck.get('kind')!r}")

