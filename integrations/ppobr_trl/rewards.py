"""Python reward functions for TRL: one function feeds both PPO (as a "reward model") and GRPO.

TRL's PPO wants a reward *model*: something with ``base_model_prefix``, a backbone that returns
``hidden_states`` (or ``last_hidden_state``) and a ``score`` head, read at the last response token (``trl``'s
``get_reward``). :class:`RewardFunctionModel` is that shape around a plain function
``(prompts, completions) -> list[float]``: its backbone decodes the token ids, calls the
function, and emits the score at every position, and ``score`` is the identity, so whichever
position TRL reads holds the completion's reward. GRPO takes callables directly;
:meth:`RewardFunctionModel.as_grpo_reward` gives it the same function with the same checks.

The backbone only sees ``prompt + response`` token ids, not where the prompt ends, so it needs
the prompts: pass them (token ids or strings) and each sequence is split after the longest
known prompt it starts with. Every reward is checked: an exception, a wrong-length list, a
non-number or NaN/inf is an error that names the function, never a silent zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from types import SimpleNamespace
from typing import Any

import torch
from torch import nn

__all__ = ["RewardFunction", "RewardFunctionError", "RewardFunctionModel", "check_rewards",
           "call_reward_function", "grpo_reward"]

RewardFunction = Callable[[list[str], list[str]], Sequence[float]]


class RewardFunctionError(RuntimeError):
    """The user's reward function raised; the original exception is chained."""


def _name(fn: Callable[..., Any]) -> str:
    return getattr(fn, "__qualname__", None) or getattr(fn, "__name__", None) or type(fn).__name__


def check_rewards(rewards: Any, n: int, fn: Callable[..., Any]) -> list[float]:
    """Validate what a reward function returned: ``n`` finite real numbers."""
    name = _name(fn)
    if isinstance(rewards, torch.Tensor):
        rewards = rewards.detach().reshape(-1).tolist()
    try:
        values = list(rewards)
    except TypeError:
        raise TypeError(f"reward function {name} must return a list of {n} floats, got "
                        f"{type(rewards).__name__}") from None
    if len(values) != n:
        raise ValueError(f"reward function {name} returned {len(values)} rewards for {n} "
                         f"completions; it must return exactly one float per completion")
    out: list[float] = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float)) and not hasattr(v, "__float__"):
            raise TypeError(f"reward function {name} returned {v!r} (a {type(v).__name__}) for "
                            f"completion {i}; rewards must be real numbers")
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"reward function {name} returned {f} for completion {i}; rewards must "
                             "be finite (a NaN would silently poison the advantages)")
        out.append(f)
    return out


def call_reward_function(fn: RewardFunction, prompts: list[str], completions: list[str],
                         **kwargs: Any) -> list[float]:
    """Call ``fn`` and check its answer; its own exceptions surface as RewardFunctionError."""
    try:
        rewards = fn(prompts, completions, **kwargs)
    except Exception as exc:  # noqa: BLE001 - re-raised with context, never swallowed
        raise RewardFunctionError(
            f"reward function {_name(fn)} raised {type(exc).__name__} on a batch of "
            f"{len(completions)} completions: {exc}"
        ) from exc
    return check_rewards(rewards, len(completions), fn)


class _Backbone(nn.Module):
    """Decodes ``prompt + response`` ids, scores them, and returns the score at every position."""

    def __init__(self, owner: RewardFunctionModel) -> None:
        super().__init__()
        # A plain attribute, not a submodule: the owner holds the backbone, not the other way.
        object.__setattr__(self, "_owner", owner)

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                **_: Any) -> SimpleNamespace:
        owner: RewardFunctionModel = self._owner  # type: ignore[assignment]
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids, dtype=torch.bool)
        prompts, completions = owner.split(input_ids, attention_mask)
        rewards = call_reward_function(owner.reward_fn, prompts, completions)
        scores = torch.tensor(rewards, dtype=owner.dtype, device=input_ids.device)
        hidden = scores.view(-1, 1, 1).expand(input_ids.shape[0], input_ids.shape[1], 1)
        # TRL 1.12's get_reward reads hidden_states[-1], newer TRLs read last_hidden_state
        return SimpleNamespace(hidden_states=(hidden,), last_hidden_state=hidden)


class RewardFunctionModel(nn.Module):
    """A TRL-PPO-compatible reward "model" around ``reward_fn(prompts, completions)``.

    Args:
        reward_fn: ``(prompts: list[str], completions: list[str]) -> list[float]``.
        tokenizer: the policy's tokenizer (decodes ids; its ``pad_token_id`` marks padding).
        prompts: every prompt the trainer may show, as token-id lists or strings (the training
            dataset's ``input_ids`` column is fine). Used to find where each prompt ends.
        skip_special_tokens: passed to ``tokenizer.decode`` for the completion.
    """

    base_model_prefix = "backbone"

    def __init__(self, reward_fn: RewardFunction, tokenizer: Any,
                 prompts: Iterable[Sequence[int] | str], *, skip_special_tokens: bool = True) -> None:
        super().__init__()
        if not callable(reward_fn):
            raise TypeError(f"reward_fn must be callable (prompts, completions) -> list[float], "
                            f"got {type(reward_fn).__name__}")
        self.reward_fn = reward_fn
        self.tokenizer = tokenizer
        self.skip_special_tokens = skip_special_tokens
        self.pad_token_id = tokenizer.pad_token_id
        self._prompts: dict[tuple[int, ...], str] = {}
        for p in prompts:
            ids = tokenizer(p, add_special_tokens=False)["input_ids"] if isinstance(p, str) else list(p)
            key = tuple(int(t) for t in ids if int(t) != self.pad_token_id)
            self._prompts[key] = tokenizer.decode(list(key), skip_special_tokens=True)
        if not self._prompts:
            raise ValueError("RewardFunctionModel needs the prompts (token ids or strings) to tell "
                             "prompt from completion; pass e.g. prompts=train_dataset['input_ids']")
        self._lengths = sorted({len(k) for k in self._prompts}, reverse=True)
        self.backbone = _Backbone(self)
        self.score = nn.Identity()
        # A parameter-free module still needs a dtype/device for TRL's bookkeeping.
        self.register_buffer("_anchor", torch.zeros(()), persistent=False)
        self.config = SimpleNamespace(pad_token_id=self.pad_token_id)

    @property
    def dtype(self) -> torch.dtype:
        return self._anchor.dtype

    def split(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> tuple[list[str], list[str]]:
        """Decode each row into (prompt text, completion text)."""
        prompts, completions = [], []
        for row, keep in zip(input_ids.tolist(), attention_mask.bool().tolist()):
            ids = [t for t, k in zip(row, keep) if k and t != self.pad_token_id]
            for n in self._lengths:
                key = tuple(ids[:n])
                if len(key) == n and key in self._prompts:
                    prompts.append(self._prompts[key])
                    completions.append(self.tokenizer.decode(
                        ids[n:], skip_special_tokens=self.skip_special_tokens))
                    break
            else:
                raise ValueError(
                    "RewardFunctionModel got a sequence that starts with none of the prompts it "
                    f"was given ({self.tokenizer.decode(ids[:32])!r}...); pass every training "
                    "prompt in `prompts=`"
                )
        return prompts, completions

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                **kwargs: Any) -> torch.Tensor:
        """Scores as a ``[batch]`` tensor (for direct use; TRL goes through backbone + score)."""
        return self.backbone(input_ids, attention_mask).hidden_states[-1][:, -1, 0]

    def as_grpo_reward(self) -> Callable[..., list[float]]:
        """The same function as a GRPO reward function (``reward_funcs=[...]``), checked alike."""
        return grpo_reward(self.reward_fn)


def grpo_reward(fn: RewardFunction) -> Callable[..., list[float]]:
    """Wrap ``fn(prompts, completions)`` as a checked GRPO reward function."""
    if not callable(fn):
        raise TypeError(f"reward function must be callable, got {type(fn).__name__}")

    def reward(prompts: list[Any], completions: list[Any], **_: Any) -> list[float]:
        return call_reward_function(fn, [_as_text(p) for p in prompts],
                                    [_as_text(c) for c in completions])

    # GRPO names its reward metrics after the function.
    reward.__name__ = getattr(fn, "__name__", "reward")
    return reward


def _as_text(x: Any) -> str:
    """GRPO passes strings for plain datasets and message lists for conversational ones."""
    if isinstance(x, str):
        return x
    if isinstance(x, list) and x and isinstance(x[-1], dict) and "content" in x[-1]:
        return str(x[-1]["content"])
    raise TypeError(f"cannot turn a {type(x).__name__} prompt/completion into text for the reward "
                    "function; use a plain-text (non-conversational) dataset")
