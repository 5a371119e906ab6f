"""The pieces of an RLHF PPO iteration over tokens, on transformers and torch alone.

PPOBRTrainer's loop (:mod:`ppobr_trl.ppo`) is built from these on every TRL line: TRL 1.12's
``trl.experimental.ppo`` has its own versions, and TRL 1.13 deleted them. They are written here
from the conventions TRL's PPO followed (so that a constant threshold on TRL 1.12 still
reproduces TRL's own run bit for bit, which ``tests/test_trl_ppo.py`` checks), not copied:

* a batch is ``query_responses`` ``[B, context + response]``; padding is the tokenizer's pad id,
  and a model sees ``input_ids`` with pad replaced by 0, ``attention_mask = ids != pad`` and
  ``position_ids`` counting real tokens only (queries are left-padded);
* the policy's and critic's outputs for response token ``t`` sit at position ``context + t - 1``;
* a response ends at its first stop token; everything after it is pad (:func:`truncate_after_stop`),
  and a sequence model's score is read at the last real token (:func:`score_sequences`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from transformers import GenerationConfig, TrainerState

__all__ = ["INVALID_LOGPROB", "PolicyAndValue", "PPOState", "first_true_indices", "truncate_after_stop",
           "model_inputs", "forward_policy_and_value", "score_sequences", "generate_with_logits",
           "masked_whiten"]

INVALID_LOGPROB = 1.0
"""The log-prob written at padding positions, old and new alike (their ratio is then exactly 1)."""


@dataclass
class PPOState(TrainerState):
    """``transformers.TrainerState`` with the number of prompts (episodes) used so far."""

    episode: int = 0


class PolicyAndValue(torch.nn.Module):
    """The policy and the critic as one module, so that one optimizer, one ``accelerator.prepare``
    and one checkpoint hold both. ``forward`` returns ``(policy output, values [B, L, 1])``."""

    def __init__(self, policy: torch.nn.Module, value_model: torch.nn.Module) -> None:
        super().__init__()
        self.policy = policy
        self.value_model = value_model
        # a sequence-classification model: its backbone gives hidden states, ``score`` maps them
        self.critic_backbone = getattr(value_model, value_model.base_model_prefix)
        self.is_gradient_checkpointing = bool(getattr(policy, "is_activation_checkpointing", None)
                                              or getattr(policy, "is_gradient_checkpointing", False))

    def forward(self, **kwargs: Any) -> tuple[Any, torch.Tensor]:
        hidden = self.critic_backbone(**kwargs).hidden_states[-1]
        return self.policy(**kwargs), self.value_model.score(hidden)

    # Checkpointing is the policy's. transformers 5.23 renamed gradient_* to activation_*, and
    # TRL's unwrap_model_for_generation reads whichever name the installed transformers uses.
    @property
    def is_activation_checkpointing(self) -> bool:
        return self.is_gradient_checkpointing

    def gradient_checkpointing_enable(self, *args: Any, **kwargs: Any) -> None:
        p = self.policy
        (getattr(p, "activation_checkpointing_enable", None) or p.gradient_checkpointing_enable)(*args, **kwargs)
        self.is_gradient_checkpointing = True

    def gradient_checkpointing_disable(self) -> None:
        p = self.policy
        (getattr(p, "activation_checkpointing_disable", None) or p.gradient_checkpointing_disable)()
        self.is_gradient_checkpointing = False

    activation_checkpointing_enable = gradient_checkpointing_enable
    activation_checkpointing_disable = gradient_checkpointing_disable


def first_true_indices(bools: torch.Tensor) -> torch.Tensor:
    """Index of the first True along the last axis; the axis' length where there is none."""
    n = bools.size(-1)
    positions = torch.arange(n, dtype=torch.long, device=bools.device)
    return torch.where(bools, positions, torch.full_like(positions, n)).min(dim=-1).values


def truncate_after_stop(stop_token_id: int, pad_token_id: int, responses: torch.Tensor) -> torch.Tensor:
    """``responses`` with every token after the first ``stop_token_id`` replaced by pad (the stop
    token itself is kept)."""
    stop = first_true_indices(responses == stop_token_id).unsqueeze(-1)
    positions = torch.arange(responses.shape[-1], device=responses.device)
    return responses.masked_fill(positions > stop, pad_token_id)


def model_inputs(query_responses: torch.Tensor, pad_token_id: int) -> dict[str, torch.Tensor]:
    """What a model is given for a padded batch: pad as id 0 under the attention mask, and
    positions that count real tokens only (left padding does not shift them)."""
    attention_mask = query_responses != pad_token_id
    return {"input_ids": query_responses.masked_fill(~attention_mask, 0), "attention_mask": attention_mask,
            "position_ids": attention_mask.cumsum(1) - attention_mask.long()}


def forward_policy_and_value(model: torch.nn.Module, query_responses: torch.Tensor,
                             pad_token_id: int) -> Any:
    """One forward of ``model`` (a :class:`PolicyAndValue`, or a plain causal LM) over the batch."""
    return model(**model_inputs(query_responses, pad_token_id), return_dict=True, output_hidden_states=True)


def score_sequences(model: torch.nn.Module, query_responses: torch.Tensor, pad_token_id: int,
                    context_length: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A sequence model (``base_model_prefix`` backbone + ``score`` head: a reward model or the
    critic) over the batch: ``(per-position outputs [B, L, 1], the output at each sequence's last
    real token [B], that position [B])``. The last real token is the one before the response's
    first pad (the last position when the response has none)."""
    backbone = getattr(model, model.base_model_prefix)
    hidden = backbone(**model_inputs(query_responses, pad_token_id), return_dict=True,
                      output_hidden_states=True, use_cache=False).hidden_states[-1]
    outputs = model.score(hidden)
    last = first_true_indices(query_responses[:, context_length:] == pad_token_id) - 1 + context_length
    rows = torch.arange(outputs.size(0), device=outputs.device)
    return outputs, outputs[rows, last].squeeze(-1), last


@torch.no_grad()
def generate_with_logits(model: Any, queries: torch.Tensor, chunk: int, pad_token_id: int,
                         generation_config: GenerationConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample a response for every query, ``chunk`` queries per ``generate`` call: ``(queries and
    responses [B, context + T], the sampling logits [B, T, V])``. Chunks whose responses stop
    early are right-padded (pad id; logits 0) to the longest one."""
    context = queries.shape[1]
    sequences, logits = [], []
    for i in range(0, queries.shape[0], chunk):
        query = queries[i:i + chunk]
        attention_mask = query != pad_token_id
        out = model.generate(input_ids=query.masked_fill(~attention_mask, 0), attention_mask=attention_mask,
                             generation_config=generation_config, return_dict_in_generate=True,
                             output_scores=True)
        sequences.append(torch.cat((query, out.sequences[:, context:]), 1))
        logits.append(torch.stack(out.scores, 1))
    width = max(s.shape[1] for s in sequences)
    steps = max(g.shape[1] for g in logits)
    sequences = [torch.nn.functional.pad(s, (0, width - s.shape[1]), value=pad_token_id) for s in sequences]
    logits = [torch.nn.functional.pad(g, (0, 0, 0, steps - g.shape[1]), value=0.0) for g in logits]
    return torch.cat(sequences, 0), torch.cat(logits, 0)


def masked_whiten(values: torch.Tensor, mask: torch.Tensor, shift_mean: bool = True) -> torch.Tensor:
    """``(values - mean) / sqrt(var + 1e-8)`` over the elements under ``mask`` (the variance
    with Bessel's correction); ``shift_mean=False`` adds the mean back (rewards keep their
    sign). The batch must hold at least two masked elements."""
    m = mask.to(values.dtype)
    n = m.sum()
    if float(n) < 2:
        raise ValueError("whitening needs at least two unmasked values in the batch; raise "
                         "per_device_train_batch_size or gradient_accumulation_steps")
    mean = (values * m).sum() / n
    centred = values - mean
    var = (centred * centred * m).sum() / n * (n / (n - 1))
    whitened = centred * torch.rsqrt(var + 1e-8)
    return whitened + mean if not shift_mean else whitened
