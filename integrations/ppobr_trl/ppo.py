"""RLHF PPO with a critic and PPO-BR's adaptive clipping threshold, scalar or per token, on
every TRL line.

:class:`PPOBRLoop` is the iteration, written once. It stands on one of two bases:

* TRL 1.12.x (``trl.experimental.ppo`` present): ``PPOBRTrainer`` is ``PPOBRLoop`` over TRL's
  ``PPOTrainer`` (its models, optimizer, accelerator, dataloader, callbacks and logging);
* TRL 1.13 and later (TRL deleted its PPO): ``PPOBRTrainer`` is :class:`StandalonePPOBRTrainer`,
  ``PPOBRLoop`` over :class:`ppobr_trl.ppo_base.PPOBase` (the same set-up on transformers and
  accelerate). It exists on TRL 1.12 too, where the tests run it against TRL's PPO.

Both take the same constructor and :class:`ppobr_trl.PPOBRConfig` (TRL 1.12's ``PPOConfig``
fields; on 1.12 TRL's own class is accepted as well) and log the same keys.

Why the loop is ours: TRL's ``PPOTrainer.train`` was one long function that read
``args.cliprange`` inside its minibatch loop and had no hook between the rollout and the update
epochs, which is where Algorithm 1 updates epsilon. So the iteration is written here, from
:mod:`ppobr_trl._ppo_parts` (generation, forwards, scores) and ppobr's formulas:

1. **rollout** — sample responses, score them, and keep the per-token entropy of the sampling
   distribution, computed from the logits generation already produced (no extra forward);
2. **advantages** — KL-shaped token rewards and GAE, as TRL computes them;
3. **threshold** — ``schedule.update`` with the rollout's mean per-token entropy (normalised
   by the first rollout's mean token entropy, or by ``log(vocab)``: ``entropy_normaliser``)
   and its scores as the "episode returns"; in token mode, additionally one threshold per
   response token from that token's entropy (``PPOBRSchedule.elementwise``);
4. **epochs** — TRL's minibatch / micro-batch loop with :func:`ppobr.losses.clipped_surrogate`
   under the response mask, so epsilon may be a scalar or a ``[batch, response]`` tensor.

With a constant schedule the result equals TRL's own ``train`` (the tests check parameters
and the logged metrics after training against the parent, same seed). Metrics TRL also logs
(``objective/*``, ``policy/*``, ``loss/*``, ``val/*``) are defined as TRL defines them (so
``policy/entropy_avg`` and ``val/ratio`` average over every response position, padding
included); PPO-BR's own are ``epsilon`` (scalar mode) or ``epsilon_mean|min|max`` (token mode)
``rollout_entropy`` (mean entropy of the sampling distribution over real response tokens,
the schedule's input), ``rollout_tokens`` (real response tokens generated this iteration),
and ``clip_fraction/on_policy`` / ``clip_fraction/off_policy``
(``policy/clipfrac_avg`` split: the iteration's first optimizer step, where the ratio is 1,
and every later one, where the clip can act). Which bound clipped: ``clip_fraction_low/...`` and
``clip_fraction_high/...`` (and, with ``dual_clip_c``, ``dual_clip_fraction/...``: where
dual-clip's floor is the objective), split the same way; ``clip_steps.steps`` keeps them for
every optimizer step (``ppobr_trl._common.clip_sides``). TRL's reporting integrations
(TensorBoard, W&B) prefix training logs with ``train/``, so dashboards show ``train/epsilon``.

Reproducible: TRL's PPO draws each epoch's minibatch order from numpy's global generator and
never seeds it, so one seed gave a different run in every process; the constructor seeds numpy
with the process's seed (``args.seed``, as TRL seeds torch). Checkpoints hold what TRL's hold
(policy, optimizer, LR schedule, the torch / numpy / python RNG states) plus the schedule
(``ppobr_schedule.json``), the critic and the data order; a run resumed with
``train(resume_from_checkpoint=...)`` equals the uninterrupted one (tested).
"""

from __future__ import annotations

import inspect
import math
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

# What TRL still maintains (GRPO uses both); the rest of an iteration's pieces are ours
# (ppobr_trl._ppo_parts), since TRL 1.13 deleted its PPO's.
from transformers import GenerationConfig
from trl.models.utils import unwrap_model_for_generation
from trl.trainer.utils import selective_log_softmax

from ppobr.functional import clip_bounds, dual_clipped_objective, value_clip_binds
from ppobr.gae import compute_gae
from ppobr.losses import clipped_surrogate, masked_mean, value_loss
from ppobr.schedules import (
    ElementwiseSchedule,
    EpsilonSchedule,
    TrainingSignals,
    as_schedule,
    thresholds,
)
from ppobr_trl._common import (
    CLIP_SIDES,
    SCHEDULE_FILE,
    ClipSteps,
    TokenEntropyNormaliser,
    check_dual_clip,
    clip_sides,
    one_writer_update,
    restore_schedule,
    save_schedule_with_checkpoint,
    token_entropy,
)
from ppobr_trl._compat import trl_ppo
from ppobr_trl._ppo_parts import (
    INVALID_LOGPROB,
    first_true_indices,
    forward_policy_and_value,
    generate_with_logits,
    masked_whiten,
    score_sequences,
    truncate_after_stop,
)
from ppobr_trl.ppo_base import PPOBase
from ppobr_trl.ppo_config import PPOBRConfig
from ppobr_trl.reward_model import check_reward_tokenizer

TRL_PPO = trl_ppo()
"""``(PPOTrainer, PPOConfig)`` from TRL 1.12.x, or None on a TRL without them."""
CONFIGS: tuple[type, ...] = (PPOBRConfig,) + ((TRL_PPO[1],) if TRL_PPO else ())
"""The configuration classes PPOBRTrainer takes."""

__all__ = ["PPOBRTrainer", "StandalonePPOBRTrainer", "PPOBRLoop", "PPOBRConfig", "SCHEDULE_FILE",
           "VALUE_MODEL_FILE", "DATA_ORDER_FILE", "token_entropy",
           "restore_schedule"]

VALUE_MODEL_FILE = "ppobr_value_model.pt"
"""TRL's PPO checkpoints hold only the policy; the critic is saved next to it for resume."""
DATA_ORDER_FILE = "ppobr_data_order.pt"
"""The torch RNG state the current pass over the prompts was shuffled from, and how far it got."""


@dataclass
class _Rollout:
    """One PPO iteration's samples; response tensors are ``[batch, response_length]``."""

    query_responses: torch.Tensor
    responses: torch.Tensor
    context_length: int
    logprobs: torch.Tensor
    ref_logprobs: torch.Tensor
    values: torch.Tensor
    scores: torch.Tensor
    entropy: torch.Tensor
    padding_mask: torch.Tensor
    padding_mask_p1: torch.Tensor
    sequence_lengths: torch.Tensor
    vocab_size: int


class PPOBRLoop:
    """RLHF PPO whose clip range follows an ``EpsilonSchedule``: the iteration, over a base that
    sets up the models, optimizer and data (TRL 1.12's ``PPOTrainer``, or ``PPOBase``).

    Takes the base's arguments (``args``, ``processing_class``, ``model``, ``ref_model``,
    ``reward_model``, ``train_dataset``, ``value_model``, ...) plus:

    Args:
        epsilon: the threshold schedule (e.g. ``PPOBRSchedule()``); a float means a constant
            threshold; ``None`` means ``args.cliprange`` held constant (plain TRL PPO).
        token_level: one threshold per response token from that token's entropy (needs a
            ``PPOBRSchedule`` or a subclass: anything with ``elementwise``), or, with
            ``TokenProbabilitySchedule`` (``elementwise_from_logp``), a lower and an upper
            bound per token from the rollout policy's probability of it.
        entropy_normaliser: ``"initial"`` (phi relative to the first rollout's mean token
            entropy) or ``"log_vocab"`` (phi = H / log V); see ``TokenEntropyNormaliser``.
        dual_clip_c: dual-clip PPO's floor (Ye et al. 2020; a number > 1, verl's default is 3):
            on a negative advantage the objective is at least ``c * A``. None: PPO's clip alone.
        reward_processing_class: the tokenizer a learned (``PreTrainedModel``) reward model was
            trained with; it must equal the policy's, since TRL's PPO feeds the reward model the
            policy's token ids (``ppobr_trl.reward_model.check_reward_tokenizer``). Without it,
            the reward model's vocabulary size is checked against the policy's.
    """

    def __init__(self, *args: Any, epsilon: float | EpsilonSchedule | None = None,
                 token_level: bool = False, entropy_normaliser: str = "initial",
                 dual_clip_c: float | None = None, reward_processing_class: Any = None,
                 **kwargs: Any) -> None:
        config = kwargs.get("args", args[0] if args else None)
        if not isinstance(config, CONFIGS):
            raise TypeError(f"args must be a ppobr_trl.PPOBRConfig (or, on TRL 1.12, TRL's PPOConfig), "
                            f"got {type(config).__name__}")
        self.schedule: EpsilonSchedule = as_schedule(config.cliprange if epsilon is None else epsilon)
        if not isinstance(token_level, bool):
            raise TypeError(f"token_level must be a bool, got {type(token_level).__name__}")
        if token_level and not isinstance(self.schedule, ElementwiseSchedule):
            raise TypeError(
                f"token_level=True needs a schedule with elementwise() (the ElementwiseSchedule "
                f"protocol, e.g. PPOBRSchedule); got {type(self.schedule).__name__}. Use "
                "token_level=False for other schedules."
            )
        base_init = super().__init__  # the base's: TRL 1.12's PPOTrainer or PPOBase, same arguments
        given = inspect.signature(base_init).bind_partial(*args, **kwargs).arguments
        check_reward_tokenizer(given.get("reward_model"), given.get("processing_class"),
                               given.get("model"), reward_processing_class)
        self.token_level = token_level
        self.dual_clip_c = check_dual_clip(dual_clip_c)
        self.normaliser = TokenEntropyNormaliser(entropy_normaliser)
        self.clip_steps = ClipSteps()
        """The clip fractions (low, high, dual-clip's floor) at every optimizer step."""
        self.ppobr_iteration = 0
        self.ppobr_seconds = 0.0
        """Wall time spent in PPO-BR's own work (entropy signal, schedule, thresholds)."""
        self._epoch_rng: torch.Tensor | None = None
        self._epoch_offset = 0
        base_init(*args, **kwargs)
        # TRL's PPO seeds torch (``args.seed`` per process) but draws each epoch's minibatch
        # order from numpy's global generator, which it never seeds: the same seed then gave a
        # different run in every process (issue 28). Seed numpy as TRL seeds torch.
        np.random.seed(int(self.local_seed) % 2**32)

    # ------------------------------------------------------------------------------ training
    def train(self, resume_from_checkpoint: str | None = None) -> None:  # noqa: C901
        args = self.args
        accelerator = self.accelerator
        device = accelerator.device
        self._generation_kwargs = {"max_new_tokens": args.response_length,
                                   "temperature": args.temperature + 1e-7,
                                   "top_k": 0.0, "top_p": 1.0, "do_sample": True}
        generation_config = GenerationConfig(**self._generation_kwargs)

        def batches():
            while True:
                # Each pass over the prompts is shuffled from the global torch RNG: remember the
                # state it starts from, so that a resumed run can replay the same order.
                self._epoch_rng = torch.random.get_rng_state()
                self._epoch_offset = 0
                for batch in self.dataloader:
                    self._epoch_offset += 1
                    yield batch

        batch_stream = batches()
        accelerator.print("===training policy (PPO-BR)===")
        self._start_time = time.time()
        self.model.train()
        self._init_state()
        first = 1
        if resume_from_checkpoint is not None:
            first = self._resume(resume_from_checkpoint) + 1
            order = os.path.join(resume_from_checkpoint, DATA_ORDER_FILE)
            if os.path.isfile(order):
                saved = torch.load(order, weights_only=True)
                if int(saved["offset"]) > 0:  # mid-pass: re-shuffle as then, skip what was used
                    torch.random.set_rng_state(saved["epoch_rng"])
                    for _ in range(int(saved["offset"])):
                        next(batch_stream)
            # then every generator exactly where the interrupted run left it
            self._load_rng_state(resume_from_checkpoint)
        self.control = self.callback_handler.on_train_begin(args, self.state, self.control)
        if self.is_deepspeed_enabled:  # as TRL's train() does, for Trainer code that reads them
            self.deepspeed = self.model
            self.model_wrapped = self.model

        for update in range(first, args.num_total_batches + 1):
            self.state.episode += args.batch_size
            queries = next(batch_stream)["input_ids"].to(device)
            rollout = self._rollout(queries, generation_config)
            advantages, returns, kl, non_score = self._advantages(rollout)
            t0 = time.perf_counter()
            epsilon = self._next_threshold(rollout, update)
            self.ppobr_seconds += time.perf_counter() - t0
            stats = self._ppo_epochs(rollout, advantages, returns, epsilon)
            self._log_iteration(rollout, stats, epsilon, kl, non_score)
            self.ppobr_iteration += 1

            self.lr_scheduler.step()
            self.control = self.callback_handler.on_step_end(args, self.state, self.control)
            if self.control.should_save:
                self._save_checkpoint(self.model, trial=None)
                self.control = self.callback_handler.on_save(args, self.state, self.control)
            if args.num_sample_generations > 0 and (update - 1) % self.sample_generations_freq == 0:
                self.generate_completions(sampling=True)

        self.control = self.callback_handler.on_train_end(args, self.state, self.control)
        if self.control.should_save:
            self._save_checkpoint(self.model, trial=None)
            self.control = self.callback_handler.on_save(args, self.state, self.control)

    def _init_state(self) -> None:
        """Trainer-state bookkeeping as the parent sets it up (steps, logging/save cadence)."""
        args, state = self.args, self.state
        state.global_step = 0
        state.episode = 0
        state.max_steps = args.num_total_batches
        state.num_train_epochs = args.total_episodes / self.train_dataset_len
        for name in ("logging_steps", "eval_steps", "save_steps"):
            value = getattr(args, name)
            if value is not None:
                setattr(state, name, math.ceil(state.max_steps * value) if value < 1 else value)

    # ------------------------------------------------------------------------------ 1. rollout
    @torch.no_grad()
    def _rollout(self, queries: torch.Tensor, generation_config: GenerationConfig) -> _Rollout:
        args, model, pad_id = self.args, self.model, self.processing_class.pad_token_id
        context_length = queries.shape[1]
        with unwrap_model_for_generation(
            model, self.accelerator, gather_deepspeed3_params=args.ds3_gather_for_generation,
            generation_kwargs=self._generation_kwargs,
        ) as unwrapped:
            query_responses, gen_logits = generate_with_logits(
                unwrapped.policy, queries, args.local_rollout_forward_batch_size, pad_id,
                generation_config)

        parts: dict[str, list[torch.Tensor]] = {k: [] for k in
                                                ("resp", "post", "lp", "ref", "val", "score", "ent", "len")}
        step = args.local_rollout_forward_batch_size
        critic = self.accelerator.unwrap_model(model).value_model
        for i in range(0, queries.shape[0], step):
            query, query_response = queries[i:i + step], query_responses[i:i + step]
            response = query_response[:, context_length:]
            logits = gen_logits[i:i + step]
            parts["lp"].append(selective_log_softmax(logits, response))
            # PPO-BR's entropy signal: the sampling distribution's entropy at each response
            # token, from the logits generation already returned (temperature applied).
            t0 = time.perf_counter()
            parts["ent"].append(token_entropy(logits))
            self.ppobr_seconds += time.perf_counter() - t0
            ref_model = self.ref_model
            if ref_model is None:
                with self.null_ref_context():
                    ref_out = forward_policy_and_value(model.policy, query_response, pad_id)
            else:
                ref_out = forward_policy_and_value(ref_model, query_response, pad_id)
            ref_logits = ref_out.logits[:, context_length - 1:-1] / (args.temperature + 1e-7)
            parts["ref"].append(selective_log_softmax(ref_logits, response))

            post = response
            if self.stop_token_id is not None:
                post = truncate_after_stop(self.stop_token_id, pad_id, response)
            full_value, _, _ = score_sequences(critic, query_response, pad_id, context_length)
            _, score, _ = score_sequences(self.reward_model, torch.cat((query, post), 1), pad_id,
                                     context_length)
            parts["resp"].append(response)
            parts["post"].append(post)
            parts["val"].append(full_value[:, context_length - 1:-1].squeeze(-1))
            parts["score"].append(score)
            parts["len"].append(first_true_indices(post == pad_id) - 1)
        cat = {k: torch.cat(v, 0) for k, v in parts.items()}
        responses, post, scores = cat["resp"], cat["post"], cat["score"]
        if args.missing_eos_penalty is not None:
            has_eos = torch.any(post == self.processing_class.eos_token_id, dim=-1)
            scores[~has_eos] -= args.missing_eos_penalty

        # Tokens after a response's end are padding; the value of the token just after the
        # end is still kept (TRL's "p1" mask), as it bootstraps the last real step.
        idx = torch.arange(responses.shape[1], device=responses.device).repeat(responses.shape[0], 1)
        seq_len = cat["len"]
        padding_mask = idx > seq_len.unsqueeze(1)
        padding_mask_p1 = idx > (seq_len + 1).unsqueeze(1)
        return _Rollout(
            query_responses=query_responses, responses=responses, context_length=context_length,
            logprobs=cat["lp"].masked_fill(padding_mask, INVALID_LOGPROB),
            ref_logprobs=cat["ref"].masked_fill(padding_mask, INVALID_LOGPROB),
            values=cat["val"].masked_fill(padding_mask_p1, 0), scores=scores,
            entropy=cat["ent"], padding_mask=padding_mask, padding_mask_p1=padding_mask_p1,
            sequence_lengths=seq_len, vocab_size=int(gen_logits.shape[-1]))

    # ------------------------------------------------------------------------------ 2. advantages
    @torch.no_grad()
    def _advantages(self, r: _Rollout) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        args = self.args
        log_ratio_ref = r.ref_logprobs - r.logprobs
        kl = -log_ratio_ref if args.kl_estimator == "k1" else log_ratio_ref.exp() - 1 - log_ratio_ref
        non_score = -args.kl_coef * kl
        rewards = non_score.clone()
        rows = torch.arange(rewards.size(0), device=rewards.device)
        # The score lands on the token after the response's last one when there is room
        # (the EOS position), else on the last token — TRL's convention.
        end = torch.where(r.sequence_lengths + 1 < rewards.size(1), r.sequence_lengths + 1,
                          r.sequence_lengths)
        rewards[rows, end] += r.scores
        if args.whiten_rewards:
            rewards = masked_whiten(rewards, mask=~r.padding_mask_p1, shift_mean=False)
            rewards = rewards.masked_fill(r.padding_mask_p1, 0)
        # Token steps are time; the response never "truncates": the sequence ends after the
        # last position, so that step is terminal (no bootstrap), as in TRL.
        values_t = r.values.T
        next_values = torch.cat([values_t[1:], torch.zeros_like(values_t[:1])], 0)
        terminal = torch.zeros_like(values_t, dtype=torch.bool)
        terminal[-1] = True
        adv_t, ret_t = compute_gae(rewards.T, values_t, next_values, terminal,
                                   torch.zeros_like(terminal), args.gamma, args.lam)
        advantages = masked_whiten(adv_t.T, ~r.padding_mask).masked_fill(r.padding_mask, 0)
        return advantages, ret_t.T, kl, non_score

    # ------------------------------------------------------------------------------ 3. threshold
    @torch.no_grad()
    def _next_threshold(self, r: _Rollout, update: int) -> tuple[Any, Any]:
        """Algorithm 1's step: update the schedule from this rollout, before the epochs. Returns
        the (lower, upper) thresholds, each a float or a per-token tensor; upper None: symmetric."""
        valid = (~r.padding_mask).to(r.entropy.dtype)
        local = torch.stack([(r.entropy * valid).sum(), valid.sum()])
        total = self.accelerator.reduce(local, reduction="sum") if self.accelerator.num_processes > 1 else local
        mean_entropy = float(total[0] / total[1].clamp(min=1.0))
        scores = self.accelerator.gather_for_metrics(r.scores).float().cpu().tolist()
        max_entropy = self.normaliser.scale(mean_entropy, r.vocab_size)
        signals = TrainingSignals(
            iteration=self.ppobr_iteration,
            progress=min(1.0, (update - 1) / max(1, self.args.num_total_batches)),
            entropy=mean_entropy, max_entropy=max_entropy, episode_returns=tuple(scores))
        eps = one_writer_update(self, signals)
        self._last_entropy = mean_entropy
        high = thresholds(self.schedule)[1]
        if not self.token_level:
            return eps, high
        if hasattr(self.schedule, "elementwise_from_logp"):  # bounds from the old token probabilities
            return self.schedule.elementwise_from_logp(r.logprobs, ~r.padding_mask)
        assert isinstance(self.schedule, ElementwiseSchedule)
        low = self.schedule.elementwise(r.entropy, max_entropy=max_entropy)
        return low, None if high is None else self.schedule.elementwise_high(r.entropy, max_entropy=max_entropy)

    # ------------------------------------------------------------------------------ 4. epochs
    def _ppo_epochs(self, r: _Rollout, advantages: torch.Tensor, returns: torch.Tensor,
                    epsilon: tuple[Any, Any]) -> dict[str, torch.Tensor]:
        args, accelerator, model = self.args, self.accelerator, self.model
        shape = (args.num_ppo_epochs, args.num_mini_batches, args.gradient_accumulation_steps)
        stats = {k: torch.zeros(shape, device=accelerator.device) for k in
                 ("approxkl", "pg_clipfrac", "pg_loss", "vf_loss", "vf_clipfrac", "entropy", "ratio",
                  *CLIP_SIDES)}
        for epoch in range(args.num_ppo_epochs):
            order = np.random.permutation(args.local_batch_size)
            for mb, mb_start in enumerate(range(0, args.local_batch_size, args.local_mini_batch_size)):
                mini = order[mb_start:mb_start + args.local_mini_batch_size]
                for ga, mu_start in enumerate(range(0, args.local_mini_batch_size,
                                                    args.per_device_train_batch_size)):
                    idx = mini[mu_start:mu_start + args.per_device_train_batch_size]
                    with accelerator.accumulate(model):
                        loss, terms = self._micro_batch_loss(r, advantages, returns, epsilon, idx)
                        accelerator.backward(loss)
                        self.optimizer.step()
                        self.optimizer.zero_grad()
                    for name, value in terms.items():
                        stats[name][epoch, mb, ga] = value
        return stats

    def _micro_batch_loss(self, r: _Rollout, advantages: torch.Tensor, returns: torch.Tensor,
                          epsilon: tuple[Any, Any], idx: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """PPO's loss on the rollout rows ``idx``: the clipped surrogate under the response mask
        (with ``dual_clip_c``, dual-clip's) plus ``vf_coef`` times the clipped value loss; and the
        micro-batch's diagnostics, detached."""
        args, ctx = self.args, r.context_length
        pad_id = self.processing_class.pad_token_id
        out, vpred_all = forward_policy_and_value(self.model, r.query_responses[idx], pad_id)
        logits = out.logits[:, ctx - 1:-1] / (args.temperature + 1e-7)
        resp_mask = ~r.padding_mask[idx]
        new_lp = selective_log_softmax(logits, r.responses[idx])
        new_lp = new_lp.masked_fill(r.padding_mask[idx], INVALID_LOGPROB)
        vpred = vpred_all[:, ctx - 1:-1].squeeze(-1).masked_fill(r.padding_mask_p1[idx], 0)
        eps, eps_high = (e[idx] if isinstance(e, torch.Tensor) else e for e in epsilon)
        adv, old_lp = advantages[idx], r.logprobs[idx]
        pg = clipped_surrogate(new_lp, old_lp, adv, eps, epsilon_high=eps_high, mask=resp_mask)
        lo, hi = clip_bounds(eps, eps_high)
        pg_loss = pg.loss
        if self.dual_clip_c is not None:
            pg_loss = -masked_mean(dual_clipped_objective((new_lp - old_lp).exp(), adv, lo, hi, self.dual_clip_c)[0],
                                   resp_mask)
        v_mask = ~r.padding_mask_p1[idx]
        vf = value_loss(vpred, returns[idx], old_values=r.values[idx], clip=args.cliprange_value, mask=v_mask)
        loss = pg_loss + args.vf_coef * vf
        with torch.no_grad():
            ratio = (new_lp - old_lp).exp()
            # TRL's clip fraction: tokens where the clipped term is the active one.
            active = -adv * torch.minimum(torch.maximum(ratio, torch.as_tensor(lo)),
                                          torch.as_tensor(hi)) > -adv * ratio
            v_clipped = value_clip_binds(vpred, returns[idx], r.values[idx], args.cliprange_value)
            terms = {"approxkl": 0.5 * ((new_lp - old_lp) ** 2).mean(),
                     "pg_clipfrac": masked_mean(active.float(), resp_mask),
                     "pg_loss": pg_loss.detach(), "vf_loss": vf.detach(),
                     "vf_clipfrac": masked_mean(v_clipped.float(), v_mask),
                     # TRL's definitions: every response position, padding included (the ratio
                     # there is exactly 1, both log-probs being INVALID_LOGPROB)
                     "entropy": token_entropy(logits).mean(), "ratio": ratio.mean()}
            for name, side in zip(CLIP_SIDES, clip_sides(ratio, adv, lo, hi, self.dual_clip_c)):
                terms[name] = masked_mean(side.float(), resp_mask)
        return loss, terms

    # ------------------------------------------------------------------------------ logging
    @torch.no_grad()
    def _log_iteration(self, r: _Rollout, stats: dict[str, torch.Tensor],
                       epsilon: tuple[Any, Any], kl: torch.Tensor, non_score: torch.Tensor) -> None:
        acc = self.accelerator

        def avg(x: torch.Tensor) -> float:
            return acc.gather_for_metrics(x).mean().item()

        valid = ~r.padding_mask
        shape_ga = stats["pg_clipfrac"].shape[-1]
        m: dict[str, float] = {
            "eps": int(self.state.episode / (time.time() - self._start_time)),
            "objective/kl": avg(kl.sum(1).mean()),
            "objective/entropy": avg(((-r.logprobs) * valid.float()).sum(1).mean()),
            "objective/non_score_reward": avg(non_score.sum(1).mean()),
            "objective/rlhf_reward": avg(non_score.sum(1).mean() + r.scores.mean()),
            "objective/scores": avg(r.scores.mean()),
            "policy/approxkl_avg": avg(stats["approxkl"]),
            "policy/clipfrac_avg": avg(stats["pg_clipfrac"]),
            # TRL's average split by where it was measured: the first minibatch of the first
            # epoch runs on the rollout policy's parameters (ratio 1: nothing can clip), every
            # later one after an update (where the clip acts)
            "clip_fraction/on_policy": avg(stats["pg_clipfrac"][0, 0]),
            "clip_fraction/off_policy": (avg(stats["pg_clipfrac"].reshape(-1, shape_ga)[1:])
                                         if stats["pg_clipfrac"][..., 0].numel() > 1 else math.nan),
            "loss/policy_avg": avg(stats["pg_loss"]),
            "loss/value_avg": avg(stats["vf_loss"]),
            "val/clipfrac_avg": avg(stats["vf_clipfrac"]),
            "policy/entropy_avg": avg(stats["entropy"]),
            "val/ratio": avg(stats["ratio"]),
            "val/ratio_var": acc.gather_for_metrics(stats["ratio"]).var().item(),
            "val/num_eos_tokens": (r.responses == self.processing_class.eos_token_id).sum().item(),
            "lr": self.lr_scheduler.get_last_lr()[0],
            "episode": self.state.episode,
            "rollout_entropy": self._last_entropy,
            "rollout_tokens": float(acc.gather_for_metrics(valid.sum()).sum().item()),
        }
        m.update(self._clip_sides_by_step(stats))
        for name, eps in zip(("epsilon", "epsilon_high"), epsilon):
            if isinstance(eps, torch.Tensor):
                e = eps[valid] if bool(valid.any()) else eps.reshape(-1)
                m.update({f"{name}_{k}": float(getattr(e, k)()) for k in ("mean", "min", "max")})
            elif eps is not None:
                m[name] = float(eps)
        self.state.epoch = self.state.episode / self.train_dataset_len
        self.state.global_step += 1
        self.log(m)

    def _clip_sides_by_step(self, stats: dict[str, torch.Tensor]) -> dict[str, float]:
        """File this iteration's optimizer steps in :attr:`clip_steps`; return the logged
        ``clip_fraction_low|high/on_policy|off_policy`` (and ``dual_clip_fraction/...`` with
        dual-clip): the first step (ratio 1) apart from every later one."""
        names = ("pg_clipfrac", *CLIP_SIDES)
        epochs, minis, accum = stats["pg_clipfrac"].shape
        # [processes * epochs, minibatches, micro] -> one mean per optimizer step, [epochs, minibatches]
        per_step = {k: self.accelerator.gather_for_metrics(stats[k]).reshape(-1, epochs, minis, accum)
                    .mean(dim=(0, 3)).cpu() for k in names}
        for e in range(epochs):
            for mb in range(minis):
                self.clip_steps.add(self.ppobr_iteration, (e, mb), e == 0 and mb == 0,
                                    {("clip_fraction" if k == "pg_clipfrac" else k): float(per_step[k][e, mb])
                                     for k in names})
        out: dict[str, float] = {}
        for k in CLIP_SIDES:
            if k == "dual_clip_fraction" and self.dual_clip_c is None:
                continue
            flat = per_step[k].reshape(-1)
            out[f"{k}/on_policy"] = float(flat[0])
            out[f"{k}/off_policy"] = float(flat[1:].mean()) if flat.numel() > 1 else math.nan
        return out

    # ------------------------------------------------------------------------------ checkpoints
    def _save_checkpoint(self, model: Any, trial: Any) -> None:
        super()._save_checkpoint(model, trial)
        folder = save_schedule_with_checkpoint(self, trial, episode=self.state.episode)
        if folder is None:
            return
        if self._epoch_rng is not None:
            torch.save({"epoch_rng": self._epoch_rng, "offset": self._epoch_offset},
                       os.path.join(folder, DATA_ORDER_FILE))
        critic = self.accelerator.unwrap_model(self.model).value_model
        torch.save(critic.state_dict(), os.path.join(folder, VALUE_MODEL_FILE))

    def _resume(self, checkpoint: str) -> int:
        """Restore schedule, counters, policy, critic, optimizer and LR schedule; return the step."""
        saved = restore_schedule(self, checkpoint)
        trainer_state = type(self.state).load_from_json(os.path.join(checkpoint, "trainer_state.json"))
        self.state.global_step = trainer_state.global_step
        self.state.episode = int(saved["episode"])
        self.state.log_history = trainer_state.log_history
        unwrapped = self.accelerator.unwrap_model(self.model)
        self._load_policy_weights(unwrapped.policy, checkpoint)
        unwrapped.value_model.load_state_dict(
            torch.load(os.path.join(checkpoint, VALUE_MODEL_FILE), weights_only=True))
        # transformers' own loader relies on Trainer attributes TRL's PPO never sets; the two
        # files are plain state dicts, so load them directly (data only: weights_only=True).
        for obj, name in ((self.optimizer, "optimizer.pt"), (self.lr_scheduler, "scheduler.pt")):
            file = os.path.join(checkpoint, name)
            if os.path.isfile(file):
                obj.load_state_dict(torch.load(file, map_location="cpu", weights_only=True))
        return self.state.global_step

    @staticmethod
    def _load_policy_weights(policy: torch.nn.Module, checkpoint: str) -> None:
        st = os.path.join(checkpoint, "model.safetensors")
        if os.path.isfile(st):
            from safetensors.torch import load_file

            state = load_file(st)
        else:
            state = torch.load(os.path.join(checkpoint, "pytorch_model.bin"), weights_only=True)
        missing, unexpected = policy.load_state_dict(state, strict=False)
        # Tied embeddings are stored once; anything else missing means a different model.
        missing = [k for k in missing if not k.endswith("lm_head.weight")]
        if missing or unexpected:
            raise ValueError(f"checkpoint {checkpoint} does not match the policy: missing "
                             f"{missing[:5]}, unexpected {unexpected[:5]}")


class StandalonePPOBRTrainer(PPOBRLoop, PPOBase):
    """PPOBRTrainer on transformers and accelerate (:class:`ppobr_trl.ppo_base.PPOBase`), needing
    no PPO from TRL: ``ppobr_trl.PPOBRTrainer`` on TRL 1.13 and later, and on TRL 1.12 the same
    loop that the tests hold against TRL's own ``PPOTrainer``."""


if TRL_PPO is not None:
    class PPOBRTrainer(PPOBRLoop, TRL_PPO[0]):  # type: ignore[misc,valid-type]
        """TRL 1.12's ``trl.experimental.ppo.PPOTrainer`` with PPO-BR's loop (:class:`PPOBRLoop`)."""
else:
    PPOBRTrainer = StandalonePPOBRTrainer  # type: ignore[misc]
