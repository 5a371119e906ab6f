"""PPOBRTrainer's configuration on any TRL: the fields TRL 1.12's ``PPOConfig`` had.

TRL 1.13 deleted ``PPOConfig`` with its PPO. :class:`PPOBRConfig` carries the same field names,
meanings and defaults, so a script written for TRL 1.12 keeps its configuration: on TRL 1.12
``PPOBRTrainer`` takes either class, beyond it this one. It is ours (a ``TrainingArguments``
dataclass), checked at construction with errors that name the field to change.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from transformers import TrainingArguments

__all__ = ["PPOBRConfig", "PPO_FIELDS"]


@dataclass
class PPOBRConfig(TrainingArguments):
    """``TrainingArguments`` plus PPO's: rollout, advantage and loss settings.

    Defaults are TRL 1.12 ``PPOConfig``'s (``learning_rate`` 3e-6, ``logging_steps`` 10, ``bf16``
    unless ``fp16``). The batch sizes under "derived" are filled in by the trainer.
    """

    # --- overridden TrainingArguments defaults (as TRL's trainers set them)
    learning_rate: float = field(default=3e-6, metadata={"help": "AdamW's initial learning rate."})
    """AdamW's initial learning rate."""
    logging_steps: float = field(default=10, metadata={"help": "Log every this many PPO iterations."})
    """Log every this many PPO iterations (a float < 1: that share of all iterations)."""
    bf16: bool | None = field(default=None, metadata={"help": "bfloat16 mixed precision; None: unless fp16."})
    """bfloat16 mixed precision; None means True unless ``fp16`` is set (TRL's default)."""

    # --- data and rollout
    dataset_num_proc: int | None = None
    """Processes for dataset preprocessing (kept for TRL scripts; the trainer does not use it)."""
    num_mini_batches: int = 1
    """Minibatches each PPO epoch splits the rollout into (one optimizer step each)."""
    total_episodes: int | None = None
    """Prompts to train on in all; None: ``num_train_epochs`` passes over the dataset."""
    local_rollout_forward_batch_size: int = 64
    """Queries per generation / scoring forward during the rollout."""
    num_sample_generations: int = 10
    """How many times over training to print sample completions of the eval set (0: never)."""
    response_length: int = 53
    """Tokens generated per response."""
    stop_token: Literal["eos"] | None = None
    """``"eos"``: a response ends at the tokenizer's EOS (later tokens become padding)."""
    stop_token_id: int | None = None
    """The token id a response ends at (instead of ``stop_token``)."""
    temperature: float = 0.7
    """Sampling temperature (the log-probs are of the tempered distribution)."""
    missing_eos_penalty: float | None = None
    """Subtracted from the score of a response without the stop token."""
    sft_model_path: str = "EleutherAI/pythia-160m"
    """Kept for TRL scripts (the trainer takes models, not paths)."""
    reward_model_path: str = "EleutherAI/pythia-160m"
    """Kept for TRL scripts (the trainer takes models, not paths)."""
    model_adapter_name: str | None = None
    """PEFT: the adapter to train (None: the default one)."""
    ref_adapter_name: str | None = None
    """PEFT: an adapter that is the reference policy (None: the base model, adapters disabled)."""

    # --- PPO
    num_ppo_epochs: int = 4
    """Passes over each rollout."""
    whiten_rewards: bool = False
    """Whiten the token rewards (mean kept) before GAE."""
    kl_coef: float = 0.05
    """Per-token KL penalty to the reference policy, added to the rewards."""
    kl_estimator: Literal["k1", "k3"] = "k1"
    """The KL estimator of the penalty: ``k1`` (log-ratio) or ``k3`` (``(r - 1) - log r``)."""
    cliprange: float = 0.2
    """The policy clip threshold (PPOBRTrainer: the default of its ``epsilon``)."""
    vf_coef: float = 0.1
    """Weight of the value loss."""
    cliprange_value: float = 0.2
    """The value clip around the rollout's values."""
    gamma: float = 1.0
    """Discount over tokens."""
    lam: float = 0.95
    """GAE's lambda."""
    ds3_gather_for_generation: bool = True
    """DeepSpeed ZeRO-3: gather the weights for generation (faster, more memory)."""

    # --- derived (set by the trainer)
    world_size: int | None = None
    num_total_batches: int | None = None
    micro_batch_size: int | None = None
    local_batch_size: int | None = None
    batch_size: int | None = None
    local_mini_batch_size: int | None = None
    mini_batch_size: int | None = None

    def __post_init__(self) -> None:
        self.bf16 = not self.fp16 if self.bf16 is None else self.bf16
        if self.kl_estimator not in ("k1", "k3"):
            raise ValueError(f"kl_estimator={self.kl_estimator!r}; use 'k1' (log-ratio) or 'k3' ((r - 1) - log r)")
        if self.stop_token not in (None, "eos"):
            raise ValueError(f"stop_token={self.stop_token!r}; use 'eos', or stop_token_id=<int>")
        if self.stop_token is not None and self.stop_token_id is not None:
            raise ValueError("set stop_token or stop_token_id, not both")
        for name in ("num_mini_batches", "num_ppo_epochs", "response_length", "local_rollout_forward_batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}; it must be >= 1")
        if not self.temperature > 0:
            raise ValueError(f"temperature={self.temperature!r}; it must be > 0")
        super().__post_init__()


PPO_FIELDS = tuple(f for f in PPOBRConfig.__dataclass_fields__ if f not in TrainingArguments.__dataclass_fields__)
"""The fields PPOBRConfig adds to ``TrainingArguments`` (TRL 1.12 ``PPOConfig``'s own)."""
