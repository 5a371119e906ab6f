"""Checks for a learned reward model (a ``PreTrainedModel`` sequence classifier) in RL.

TRL's PPO feeds the reward model the *policy's* token ids (``get_reward`` on ``query +
response``): a reward model trained with another tokenizer would read different symbols and
return confident nonsense, with no error anywhere. :func:`check_reward_tokenizer` refuses that
at construction. GRPO is different: TRL decodes completions to text and re-tokenises them with
``reward_processing_classes``, so there a reward model with its own tokenizer is fine, as long as
that tokenizer is given (:func:`check_grpo_reward_models`): without one TRL would try to load it
from the hub under the model's ``name_or_path``, which a model built from a config does not have.
"""

from __future__ import annotations

from typing import Any

__all__ = ["RewardTokenizerMismatch", "check_reward_tokenizer", "check_grpo_reward_models"]


class RewardTokenizerMismatch(ValueError):
    """The reward model reads a different vocabulary from the policy's token ids."""


def _is_pretrained(model: Any) -> bool:
    try:
        from transformers import PreTrainedModel
    except ImportError:  # pragma: no cover - transformers is a dependency of every TRL
        return False
    return isinstance(model, PreTrainedModel)


def _same_vocab(a: Any, b: Any) -> bool:
    return a is b or (a.get_vocab() == b.get_vocab() and a.pad_token_id == b.pad_token_id)


def check_reward_tokenizer(reward_model: Any, policy_tokenizer: Any, policy: Any = None,
                           reward_tokenizer: Any = None) -> None:
    """Refuse a PPO reward model that cannot read the policy's token ids.

    Only ``PreTrainedModel`` reward models are checked (a ``RewardFunctionModel`` decodes with
    the policy's own tokenizer). With ``reward_tokenizer`` (the tokenizer the reward model was
    trained with), its vocabulary and pad id must equal the policy tokenizer's; without it, the
    reward model's embedding table must have the policy's vocabulary size (a weaker check: it
    catches a different tokenizer family, not a permutation of the same size).
    """
    if not _is_pretrained(reward_model):
        return
    fix = ("TRL's PPO scores the policy's token ids directly, so the reward model must share the "
           "policy's tokenizer: train it with the policy's tokenizer, or use GRPOBRTrainer, which "
           "re-tokenises completions as text for a reward model with its own tokenizer "
           "(reward_processing_classes=[its tokenizer])")
    if reward_tokenizer is not None:
        if not _same_vocab(reward_tokenizer, policy_tokenizer):
            raise RewardTokenizerMismatch(
                f"reward_processing_class ({type(reward_tokenizer).__name__}, "
                f"{len(reward_tokenizer)} tokens) differs from the policy's processing_class "
                f"({type(policy_tokenizer).__name__}, {len(policy_tokenizer)} tokens). {fix}")
        return
    rm_vocab = reward_model.get_input_embeddings().num_embeddings
    want = len(policy_tokenizer)
    if policy is not None and hasattr(policy, "get_input_embeddings"):
        want = policy.get_input_embeddings().num_embeddings  # may be padded past the tokenizer
    if rm_vocab != want:
        raise RewardTokenizerMismatch(
            f"the reward model's embedding table has {rm_vocab} rows but the policy's vocabulary "
            f"has {want} tokens, so the reward model was not trained with the policy's tokenizer. "
            f"{fix}")


def check_grpo_reward_models(reward_funcs: Any, reward_processing_classes: Any) -> None:
    """A ``PreTrainedModel`` among GRPO's ``reward_funcs`` needs its tokenizer given explicitly
    when it was built from a config (no ``name_or_path`` for TRL to load one from)."""
    funcs = reward_funcs if isinstance(reward_funcs, list) else [reward_funcs]
    if reward_processing_classes is None:
        classes: list[Any] = [None] * len(funcs)
    elif isinstance(reward_processing_classes, list):
        classes = reward_processing_classes
    else:
        classes = [reward_processing_classes]
    if len(classes) != len(funcs):
        return  # TRL's own check names this mismatch
    for i, (fn, cls) in enumerate(zip(funcs, classes)):
        if _is_pretrained(fn) and cls is None and not getattr(fn, "name_or_path", ""):
            raise ValueError(
                f"reward_funcs[{i}] is a {type(fn).__name__} built from a config (no name_or_path), "
                "so TRL cannot load its tokenizer; pass reward_processing_classes=[...] with the "
                "tokenizer it was trained with at that position")
