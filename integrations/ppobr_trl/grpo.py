"""TRL GRPO with PPO-BR's adaptive clipping threshold driving GRPO's low/high clip.

GRPO's "PPO iteration" is one generation batch: it is sampled and scored once, then reused for
``num_iterations`` passes (``steps_per_generation`` optimizer micro-steps each). The schedule is
updated once per generation batch, from

* the mean per-token entropy of the policy that generated it, over completion tokens, and
* the batch's rewards (GRPO's weighted sum over reward functions) as the "episode returns",

and sets ``epsilon_low`` to the schedule's threshold and ``epsilon_high`` to the same threshold
times the configured ratio ``epsilon_high / epsilon`` (1 unless you asked for DAPO's clip-higher),
so PPO-BR moves the trust region and the user's asymmetry is kept (DAPO's clip-higher,
``epsilon = 0.2, epsilon_high = 0.28``, stays 1 : 1.4 while PPO-BR scales both).

Loss types. The threshold drives the clamp of every loss type that has one: ``grpo``,
``bnpo``, ``dr_grpo``, ``dapo`` and ``luspo``, per token or, with
``importance_sampling_level="sequence"`` (GSPO), per sequence (scalar thresholds only: GSPO
has one ratio per sequence; give the schedule GSPO's scale, e.g. ``PPOBRSchedule(eps0=3e-4)``).
``cispo`` clips the detached importance weight at ``epsilon_high`` (an upper bound such as 5.0,
not a trust region) and ``sapo`` / ``vespo`` have no clip at all: construction refuses them
and says so. TRL's ``delta`` (two-sided clipping) composes with PPO-BR unchanged.

When the clip acts. If every batch is used on-policy (``num_iterations = 1`` and
``steps_per_generation * num_iterations`` dividing ``gradient_accumulation_steps``: TRL's own
defaults), the ratio is identically 1 and no clip ever binds; construction warns, in one line
saying what to change.

Where the entropy comes from, at no extra forward pass:

* off-policy: GRPO already runs the generating policy over the batch for
  ``old_per_token_logps``; that pass (and only that one: with ``beta != 0`` the reference
  model's pass comes after it, or alone when on-policy) is asked for entropies too, and they
  are kept with the batch (``ppobr_entropy``) so token-level thresholds come from the
  generating policy's entropy, fixed for the iteration;
* on-policy: GRPO skips that pass. The first loss forward after generation runs on the
  unchanged generating policy; the schedule is updated from its entropies (that micro-batch's
  share of the batch) right after the forward, before the clip is applied.

Normaliser: phi is the mean token entropy relative to the first generation batch's
(``entropy_normaliser="initial"``, the default) or to ``log V`` (``"log_vocab"``); see
:class:`ppobr_trl.TokenEntropyNormaliser`.

Token mode: ``epsilon_low``/``epsilon_high`` become ``[batch, completion]`` tensors for the
duration of each loss call (GRPO's clamp and clip-ratio metrics broadcast them); scalars
outside it. Metrics: ``epsilon`` (scalar) or ``epsilon_mean|min|max`` (token), reported as
``train/epsilon...`` by TRL's loggers; and TRL's ``clip_ratio/region_mean`` split by where it
was measured: ``clip_fraction/on_policy`` (optimizer steps taken before any update since the
batch was generated, where the ratio is 1 without dropout, so nothing can clip) and
``clip_fraction/off_policy`` (every later step: the only ones where the clip can act). TRL's
own ``clip_ratio/*`` average the two together over the logging window. Which bound clipped:
``clip_fraction_low/...`` and ``clip_fraction_high/...`` (TRL's ``clip_ratio/low_mean`` and
``high_mean``, filed the same way) and, when TRL's ``delta`` is set (dual-clip's ``c``),
``dual_clip_fraction/...``, the share where that floor is the objective; ``clip_steps.steps``
keeps them for every optimizer step (``ppobr_trl._common.clip_sides``). Schedule state lives in each checkpoint as
``ppobr_schedule.json`` and is restored by ``train(resume_from_checkpoint=...)``.
"""

from __future__ import annotations

import inspect
import math
import time
import warnings
from typing import Any

import torch

from ppobr.functional import clip_bounds, upper_threshold
from ppobr.schedules import (
    ElementwiseSchedule,
    EpsilonSchedule,
    TrainingSignals,
    as_schedule,
    thresholds,
)
from ppobr_trl._common import (  # noqa: F401  (SCHEDULE_FILE, token_entropy re-exported)
    CLIP_SIDES,
    SCHEDULE_FILE,
    ClipSteps,
    TokenEntropyNormaliser,
    check_threshold,
    clip_sides,
    one_writer_update,
    restore_schedule,
    save_schedule_with_checkpoint,
    token_entropy,
    write_schedule,
)
from ppobr_trl._compat import load_grpo
from ppobr_trl.reward_model import check_grpo_reward_models

GRPOTrainer, GRPOConfig = load_grpo()

__all__ = ["GRPOBRTrainer", "CLIPPED_LOSSES", "clip_never_acts"]

CLIPPED_LOSSES = ("grpo", "bnpo", "dr_grpo", "dapo", "luspo")
"""TRL loss types whose ratio is clamped to ``[1 - epsilon_low, 1 + epsilon_high]``."""
_NO_CLIP = {
    "cispo": "loss_type='cispo' clips the detached importance weight at epsilon_high (an upper "
             "bound such as 5.0, not a trust region), so there is no clip range for PPO-BR to drive",
    "sapo": "loss_type='sapo' replaces the clip by a soft gate, so there is no clip range for PPO-BR to drive",
    "vespo": "loss_type='vespo' weights sequences without a clip, so there is no clip range for PPO-BR to drive",
}


def clip_never_acts(config: Any) -> bool:
    """True when TRL computes no old log-probs, so the ratio is identically 1 (TRL's own rule)."""
    generate_every = int(config.steps_per_generation) * int(config.num_iterations)
    vllm_is = bool(getattr(config, "use_vllm", False)) and bool(
        getattr(config, "vllm_importance_sampling_correction", False))
    return int(config.gradient_accumulation_steps) % generate_every == 0 and not vllm_is


class GRPOBRTrainer(GRPOTrainer):  # type: ignore[misc,valid-type]
    """``trl.GRPOTrainer`` whose clip range follows an ``EpsilonSchedule``.

    Takes the parent's arguments plus:

    Args:
        epsilon: the threshold schedule; a float means constant; ``None`` means
            ``args.epsilon`` held constant (plain GRPO).
        token_level: one threshold per completion token (needs a ``PPOBRSchedule`` and
            ``importance_sampling_level="token"``), from the token's entropy; or, with a
            schedule that has ``elementwise_from_logp`` (``TokenProbabilitySchedule``), a
            lower and an upper bound per token from the generating policy's probability of it.
        entropy_normaliser: ``"initial"`` (phi relative to the first batch's mean token
            entropy) or ``"log_vocab"`` (phi = H / log V); see ``TokenEntropyNormaliser``.
    """

    def __init__(self, *args: Any, epsilon: float | EpsilonSchedule | None = None,
                 token_level: bool = False, entropy_normaliser: str = "initial",
                 **kwargs: Any) -> None:
        config = kwargs.get("args", args[1] if len(args) > 1 else None)
        if not isinstance(config, GRPOConfig):
            raise TypeError(f"args must be a trl.GRPOConfig, got {type(config).__name__}")
        if config.loss_type in _NO_CLIP:
            raise ValueError(f"{_NO_CLIP[config.loss_type]}; use trl.GRPOTrainer for it, or a "
                             f"loss_type with a clip: {CLIPPED_LOSSES}")
        if config.loss_type not in CLIPPED_LOSSES:
            raise ValueError(
                f"loss_type={config.loss_type!r} is not one GRPOBRTrainer knows to clamp the ratio "
                f"with epsilon; use one of {CLIPPED_LOSSES}")
        if getattr(config, "use_liger_kernel", False):
            raise ValueError("use_liger_kernel=True fixes the clip range inside the Liger loss at "
                             "construction; GRPOBRTrainer needs use_liger_kernel=False")
        if not isinstance(token_level, bool):
            raise TypeError(f"token_level must be a bool, got {type(token_level).__name__}")
        self.schedule: EpsilonSchedule = as_schedule(config.epsilon if epsilon is None else epsilon)
        if token_level:
            if not isinstance(self.schedule, ElementwiseSchedule):
                raise TypeError(f"token_level=True needs a schedule with elementwise() (the "
                                f"ElementwiseSchedule protocol, e.g. PPOBRSchedule); got "
                                f"{type(self.schedule).__name__}")
            if config.importance_sampling_level != "token":
                raise ValueError("token_level=True needs importance_sampling_level='token' (a "
                                 "sequence-level ratio has no per-token clip)")
        given = inspect.signature(GRPOTrainer.__init__).bind_partial(None, *args, **kwargs).arguments
        check_grpo_reward_models(given.get("reward_funcs"), given.get("reward_processing_classes"))
        self.token_level = token_level
        self.normaliser = TokenEntropyNormaliser(entropy_normaliser)
        if clip_never_acts(config):
            warnings.warn(
                f"GRPOBRTrainer: num_iterations={config.num_iterations}, steps_per_generation="
                f"{config.steps_per_generation}, gradient_accumulation_steps="
                f"{config.gradient_accumulation_steps} use every batch on-policy, so the ratio is 1 "
                "and the clip (PPO-BR's threshold) never acts; set num_iterations >= 2 or "
                "steps_per_generation * num_iterations > gradient_accumulation_steps",
                UserWarning, stacklevel=2)
        start = float(self.schedule.value)
        if not 0.1 <= start / float(config.epsilon) <= 10:
            # e.g. PPOBRSchedule() (eps0 0.2) on a GSPO config (epsilon 3e-4): almost surely a slip
            warnings.warn(
                f"GRPOBRTrainer: the schedule starts at clip {start:g} but args.epsilon is "
                f"{config.epsilon:g} (GSPO uses about 3e-4); give the schedule that scale, e.g. "
                f"PPOBRSchedule(eps0={config.epsilon:g})", UserWarning, stacklevel=2)
        high = upper_threshold(config.epsilon, config.epsilon_high)
        self._high_ratio = float(high) / float(config.epsilon)
        if thresholds(self.schedule)[1] is not None and config.epsilon_high not in (None, config.epsilon):
            raise ValueError(f"{type(self.schedule).__name__} sets the upper clip itself (value_high); leave "
                             f"args.epsilon_high unset (it is {config.epsilon_high})")
        self._asymmetric = self._high_ratio != 1.0 or thresholds(self.schedule)[1] is not None
        """DAPO's ratio or a schedule's own upper clip: the logs carry ``epsilon_high`` too."""
        self._from_logp = token_level and hasattr(self.schedule, "elementwise_from_logp")
        """token_level with a rule that reads the old policy's token probabilities (token-prob)."""
        self.ppobr_iteration = 0
        self.ppobr_seconds = 0.0
        """Wall time in PPO-BR's own work (schedule updates, per-token thresholds)."""
        self._collect_old_entropy = False
        self._entropy_scale = 0.0
        self._old_entropy: torch.Tensor | None = None
        self._pending_update = False
        self._rewards: torch.Tensor | None = None
        self.clip_steps = ClipSteps()
        """The clip fractions (low, high, dual-clip's floor) at every optimizer step."""
        self._loss_logps: torch.Tensor | None = None
        self._capture_loss_logps = False
        self._generated_at_step = -1
        """``state.global_step`` when the current batch was generated: a loss call at the same
        step runs on the generating policy's parameters (on-policy)."""
        super().__init__(*args, **kwargs)
        self._set_scalar(self.schedule.value)

    # ------------------------------------------------------------------------------ helpers
    def _set_scalar(self, eps: float) -> None:
        eps = check_threshold(eps)
        self.epsilon_low = eps
        high = thresholds(self.schedule)[1]  # an asymmetric schedule's own upper clip
        self.epsilon_high = eps * self._high_ratio if high is None else check_threshold(high)

    def _vocab_size(self) -> int:
        model = self.accelerator.unwrap_model(self.model)
        return int(model.config.get_text_config().vocab_size)

    def _update_schedule(self, entropy: torch.Tensor, mask: torch.Tensor) -> None:
        """One PPO-BR step from per-token entropies (under ``mask``) and the stored rewards."""
        t0 = time.perf_counter()
        m = mask.to(entropy.dtype)
        local = torch.stack([(entropy.detach() * m).sum(), m.sum()])
        total = self.accelerator.reduce(local, reduction="sum") if self.accelerator.num_processes > 1 else local
        rewards = self._rewards if self._rewards is not None else torch.zeros(0)
        rewards = rewards[~torch.isnan(rewards)]
        steps = max(1, int(self.state.max_steps or 1))
        mean_entropy = float(total[0] / total[1].clamp(min=1.0))
        self._entropy_scale = self.normaliser.scale(mean_entropy, self._vocab_size())
        signals = TrainingSignals(
            iteration=self.ppobr_iteration, progress=min(1.0, self.state.global_step / steps),
            entropy=mean_entropy, max_entropy=self._entropy_scale,
            episode_returns=tuple(rewards.float().cpu().tolist()))
        self._set_scalar(one_writer_update(self, signals))
        self.ppobr_iteration += 1
        self._pending_update = False
        self.ppobr_seconds += time.perf_counter() - t0

    # ------------------------------------------------------------------------------ hooks
    def _calculate_rewards(self, inputs: Any, prompts: Any, completions: Any,
                           completion_ids_list: Any) -> torch.Tensor:
        per_func = super()._calculate_rewards(inputs, prompts, completions, completion_ids_list)
        # GRPO's own aggregate (weighted sum over reward functions), for the reward signal.
        weights = self.reward_weights.to(per_func.device).unsqueeze(0)
        rewards = (per_func * weights).nansum(dim=1)
        rewards[torch.isnan(per_func).all(dim=1)] = torch.nan
        self._rewards = rewards.detach()
        return per_func

    def _generate_and_score_completions(self, inputs: Any) -> dict[str, Any]:
        training = self.model.training
        # Only an off-policy batch gets the generating policy's old-log-prob pass; on-policy the
        # first forward here is the reference model's (beta != 0), whose entropy is not the signal.
        self._collect_old_entropy = training and not clip_never_acts(self.args)
        self._old_entropy = None
        if training:
            self._generated_at_step = int(self.state.global_step)
        try:
            output = super()._generate_and_score_completions(inputs)
        finally:
            self._collect_old_entropy = False
        if not training:
            return output
        if self._old_entropy is not None and output.get("old_per_token_logps") is None:
            self._old_entropy = None  # TRL skipped the pass after all: what we saw was not it
        if self._old_entropy is not None:
            self._update_schedule(self._old_entropy, output["completion_mask"])
            if self.token_level:
                output["ppobr_entropy"] = self._old_entropy
        else:
            self._pending_update = True  # on-policy: update at the first loss forward
        self._old_entropy = None
        return output

    def _get_per_token_logps_and_entropies(self, model: Any, input_ids: torch.Tensor,
                                           attention_mask: torch.Tensor, logits_to_keep: int,
                                           batch_size: int | None = None,
                                           compute_entropy: bool = False,
                                           **kwargs: Any) -> tuple[Any, Any, Any]:
        if self._collect_old_entropy and model is self.model:
            # Off-policy, the first forward inside generation is the generating policy's, for
            # the old log-probs (the reference model's comes after): ask it for entropies too.
            self._collect_old_entropy = False
            logps, ent, aux = super()._get_per_token_logps_and_entropies(
                model, input_ids, attention_mask, logits_to_keep, batch_size,
                compute_entropy=True, **kwargs)
            self._old_entropy = ent.detach()
            return logps, (ent if compute_entropy else None), aux
        logps, ent, aux = super()._get_per_token_logps_and_entropies(
            model, input_ids, attention_mask, logits_to_keep, batch_size,
            compute_entropy=compute_entropy, **kwargs)
        if self._capture_loss_logps:  # the loss's own forward: keep its log-probs for clip_sides
            self._capture_loss_logps = False
            self._loss_logps = logps.detach()
        if compute_entropy and ent is not None and self.model.training:
            mask = attention_mask[:, -logits_to_keep:]
            if self._pending_update:
                self._update_schedule(ent, mask)
            if self.token_level and not self._from_logp and self._token_source is None:
                self._install_token_eps(ent.detach(), mask)
        return logps, ent, aux

    def _install_token_eps(self, entropy: torch.Tensor, mask: torch.Tensor) -> None:
        t0 = time.perf_counter()
        assert isinstance(self.schedule, ElementwiseSchedule)
        eps = self.schedule.elementwise(entropy.float(), max_entropy=self._entropy_scale)
        self.epsilon_low = eps
        self.epsilon_high = eps * self._high_ratio
        upper = {"epsilon_high": self.epsilon_high} if self._asymmetric else {}
        self._log_token_eps(mask, epsilon=eps, **upper)
        self.ppobr_seconds += time.perf_counter() - t0

    def _install_logp_eps(self, old_logp: torch.Tensor, mask: torch.Tensor) -> None:
        t0 = time.perf_counter()
        low, high = self.schedule.elementwise_from_logp(old_logp, mask)  # type: ignore[attr-defined]
        self.epsilon_low, self.epsilon_high = low, high
        self._log_token_eps(mask, epsilon=low, epsilon_high=high)
        self.ppobr_seconds += time.perf_counter() - t0

    def _log_token_eps(self, mask: torch.Tensor, **named: torch.Tensor) -> None:
        """``<name>_mean|min|max`` over the real tokens of each per-token threshold tensor, in one
        host transfer (this runs on every loss call); nothing for an all-padding micro-batch."""
        m = mask.to(next(iter(named.values())).dtype)
        n = m.sum().clamp(min=1.0)
        stats = torch.stack([s for t in named.values() for s in
                             ((t * m).sum() / n, t.masked_fill(m == 0, math.inf).min(),
                              t.masked_fill(m == 0, -math.inf).max())]).tolist()
        if not math.isfinite(stats[1]):
            return
        metrics = self._metrics["train"]
        for i, name in enumerate(named):
            for j, k in enumerate(("mean", "min", "max")):
                metrics[f"{name}_{k}"].append(stats[3 * i + j])

    _token_source: torch.Tensor | None = None

    def _compute_loss(self, model: Any, inputs: dict[str, Any]) -> torch.Tensor:
        training = self.model.training
        self._token_source = None
        if training and self._from_logp and inputs.get("old_per_token_logps") is not None:
            # Off-policy: bounds from the generating policy's token probabilities. On-policy the
            # ratio is 1 and no bound can act, so the scalars stay.
            self._install_logp_eps(inputs["old_per_token_logps"], inputs["completion_mask"])
        elif training and self.token_level and "ppobr_entropy" in inputs:
            # Off-policy: thresholds from the generating policy's entropy, fixed for the batch.
            self._token_source = inputs["ppobr_entropy"]
            self._install_token_eps(self._token_source, inputs["completion_mask"])
        region = self._metrics["train" if training else "eval"].get("clip_ratio/region_mean")
        seen = len(region) if region is not None else 0
        self._capture_loss_logps = training
        self._loss_logps = None
        try:
            loss = super()._compute_loss(model, inputs)
            # before the finally below: token mode's per-token bounds are still installed
            sides = self._clip_sides(inputs) if training and self._loss_logps is not None else None
        finally:
            self._capture_loss_logps = False
            self._loss_logps = None
            self._token_source = None
            if isinstance(self.epsilon_low, torch.Tensor):
                # Scalars outside the loss call (logging, saving, the next update).
                self._set_scalar(self.schedule.value)
        if training and not self.token_level:
            self._metrics["train"]["epsilon"].append(float(self.epsilon_low))
            if self._asymmetric:
                self._metrics["train"]["epsilon_high"].append(float(self.epsilon_high))
        region = self._metrics["train"].get("clip_ratio/region_mean") if training else None
        if region is not None and len(region) > seen:
            # The same number TRL just logged, filed by whether the clip could act on it.
            where = "on_policy" if int(self.state.global_step) == self._generated_at_step else "off_policy"
            self._metrics["train"][f"clip_fraction/{where}"].append(float(region[-1]))
            if sides is not None:
                for name, value in sides.items():
                    if name != "dual_clip_fraction" or self.args.delta is not None:
                        self._metrics["train"][f"{name}/{where}"].append(value)
                # one optimizer step per global_step (its micro-batches are averaged)
                # (the batch's schedule update has run by now: it is iteration ppobr_iteration - 1)
                self.clip_steps.add(max(0, self.ppobr_iteration - 1), int(self.state.global_step),
                                    where == "on_policy",
                                    {"clip_fraction": float(region[-1]), **sides})
        return loss

    def _clip_sides(self, inputs: dict[str, Any]) -> dict[str, float]:
        """The shares of :func:`ppobr_trl._common.clip_sides` for this loss call, from the loss's
        own log-probs, averaged as TRL averages ``clip_ratio/*`` (over completion tokens, or over
        sequences at ``importance_sampling_level="sequence"``; summed over processes first).
        TRL's ``delta`` is dual-clip's ``c``: ``min(min(r, delta) A, clip(r) A)`` equals dual-clip's
        objective whenever ``delta > 1 + epsilon_high``, so the floor's share is where it acts."""
        logps = self._loss_logps
        assert logps is not None
        old = inputs.get("old_per_token_logps")
        old = logps if old is None else old  # on-policy: TRL uses the loss's own log-probs (ratio 1)
        mask = inputs["completion_mask"]
        if "tool_mask" in inputs:
            mask = mask * inputs["tool_mask"]
        mask = mask.to(logps.dtype)
        log_ratio = logps - old
        if self.importance_sampling_level == "sequence":
            log_ratio = ((log_ratio * mask).sum(-1) / mask.sum(-1).clamp(min=1.0)).unsqueeze(-1)
        adv = inputs["advantages"]
        adv = adv.unsqueeze(1) if adv.dim() == 1 else adv
        masks = clip_sides(log_ratio.exp(), adv, *clip_bounds(self.epsilon_low, self.epsilon_high), self.args.delta)
        if log_ratio.shape[1] == 1:  # one ratio per sequence: the share of sequences
            sums = [m.float().sum() for m in masks] + [torch.tensor(float(log_ratio.shape[0]), device=logps.device)]
        else:
            sums = [(m.float() * mask).sum() for m in masks] + [mask.sum()]
        totals = torch.stack(sums)
        if self.accelerator.num_processes > 1:
            totals = self.accelerator.reduce(totals, reduction="sum")
        values = (totals[:-1] / totals[-1].clamp(min=1.0)).tolist()
        return dict(zip(CLIP_SIDES, values))

    # ------------------------------------------------------------------------------ checkpoints
    def _save_checkpoint(self, model: Any, trial: Any) -> None:
        super()._save_checkpoint(model, trial)
        save_schedule_with_checkpoint(self, trial, entropy_scale=self._entropy_scale)

    def _load_optimizer_and_scheduler(self, checkpoint: str | None) -> None:
        super()._load_optimizer_and_scheduler(checkpoint)
        if checkpoint is None:
            return
        saved = restore_schedule(self, checkpoint)
        self._entropy_scale = float(saved.get("entropy_scale", 0.0))
        self._set_scalar(self.schedule.value)
