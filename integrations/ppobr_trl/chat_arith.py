"""A chat-formatted arithmetic task for a small pretrained instruct model, generated in code.

Prompts are chat messages, ``[{"role": "user", "content": "What is 23 + 48? Answer with the
number only."}]``; the answer is checked by a program. Two rewards, kept apart:

* :func:`correct_reward` — 1 if the number the completion gives is the sum, else 0. The number
  is read tolerantly (:func:`extract_answer`): a 135M instruct model answers "71", "71.",
  "23 + 48 = 71" or "The answer is 71", and all of them say 71;
* :func:`format_reward` — 1 if the completion is the number alone (what the prompt asks), else
  0: a separate signal, so that the correctness metric never rewards style.

The metric is held-out exact accuracy (:func:`evaluate`): the fraction of prompts never trained
on that are answered right, greedy and sampled. Train and held-out problems are disjoint by
construction (:func:`problems`: a pair ``(a, b)`` is held out iff ``(7 a + 3 b) % 5 == 0``, a
rule on the numbers, not on Python's string hash, so it is the same in every process).

Both reward functions take ``(prompts, completions)`` as text, so one function feeds GRPO
(through :func:`ppobr_trl.grpo_reward`) and PPO (through :class:`ppobr_trl.RewardFunctionModel`,
whose prompts are the chat template's text: the operands are read from the prompt either way).
"""

from __future__ import annotations

import random
import re
from collections.abc import Sequence
from typing import Any

import torch

__all__ = ["QUESTION", "problems", "question", "messages", "extract_answer", "operands",
           "correct_reward", "format_reward", "answer_form", "grpo_dataset", "ppo_dataset", "evaluate",
           "held_out_accuracy"]

QUESTION = "What is {a} + {b}? Answer with the number only."
_OPERANDS = re.compile(r"What is (-?\d+) \+ (-?\d+)\?")
_NUMBER = re.compile(r"-?\d[\d,]*")
_ALONE = re.compile(r"\s*-?\d+\.?\s*")
_EQUATION = re.compile(r"\s*-?\d+\s*\+\s*-?\d+\s*=\s*-?[\d,]+\.?\s*")
FORMS = ("number", "equation", "other")


def problems(n: int, seed: int, split: str = "train", low: int = 10, high: int = 99) -> list[tuple[int, int]]:
    """``n`` distinct pairs ``(a, b)`` with ``low <= a, b <= high``, from ``split``'s half.

    ``split="held_out"`` draws from the pairs with ``(7 a + 3 b) % 5 == 0`` (a fifth of them),
    ``"train"`` from the rest, so no held-out problem is ever trained on (as ``a + b`` or as
    ``b + a``: the rule is not symmetric, so a held-out pair's mirror may be a training one; the
    model sees a different prompt, which is the generalisation asked for).
    """
    if split not in ("train", "held_out"):
        raise ValueError(f"split={split!r}; choose 'train' or 'held_out'")
    pool = [(a, b) for a in range(low, high + 1) for b in range(low, high + 1)
            if ((7 * a + 3 * b) % 5 == 0) == (split == "held_out")]
    if n > len(pool):
        raise ValueError(f"n={n} but the {split} split of [{low}, {high}]^2 has {len(pool)} pairs")
    return random.Random(seed).sample(pool, n)


def question(a: int, b: int) -> str:
    return QUESTION.format(a=a, b=b)


def messages(a: int, b: int) -> list[dict[str, str]]:
    """The conversational prompt (TRL's conversational dataset format)."""
    return [{"role": "user", "content": question(a, b)}]


def operands(prompt: str) -> tuple[int, int]:
    """``(a, b)`` read from a prompt's text (a bare question or a whole chat template)."""
    found = _OPERANDS.findall(prompt)
    if not found:
        raise ValueError(f"no 'What is a + b?' question in prompt {prompt[-120:]!r}")
    a, b = found[-1]
    return int(a), int(b)


def extract_answer(completion: str) -> int | None:
    """The number a completion gives as its answer, or None.

    After the last ``=`` if there is one ("23 + 48 = 71" -> 71), else after the last "is"
    ("The answer is 71." -> 71), else the last number in the text ("71." -> 71). Thousands
    separators are dropped ("1,024" -> 1024).
    """
    text = completion.strip()
    for marker in ("=", " is "):
        cut = text.rfind(marker)
        if cut >= 0:
            found = _NUMBER.search(text, cut + len(marker))
            if found:
                return _to_int(found.group())
    numbers = _NUMBER.findall(text)
    return _to_int(numbers[-1]) if numbers else None


def _to_int(s: str) -> int | None:
    s = s.replace(",", "")
    try:
        return int(s)
    except ValueError:
        return None


def correct_reward(prompts: list[str], completions: list[str]) -> list[float]:
    """1.0 where the completion's answer (:func:`extract_answer`) is the sum, else 0.0."""
    out = []
    for p, c in zip(prompts, completions, strict=True):
        a, b = operands(p)
        out.append(1.0 if extract_answer(c) == a + b else 0.0)
    return out


def format_reward(prompts: list[str], completions: list[str]) -> list[float]:
    """1.0 where the completion is a number alone (optionally with a full stop), else 0.0."""
    return [1.0 if _ALONE.fullmatch(c) else 0.0 for c in completions]


def answer_form(completion: str) -> str:
    """What a completion looks like: ``"number"`` (the number alone, what :func:`format_reward`
    pays for), ``"equation"`` ("23 + 48 = 71", the sum restated), or ``"other"`` (a sentence, an
    explanation, a cut-off text)."""
    if _ALONE.fullmatch(completion):
        return "number"
    return "equation" if _EQUATION.fullmatch(completion) else "other"


def grpo_dataset(pairs: Sequence[tuple[int, int]]) -> Any:
    """A conversational ``datasets.Dataset`` (column ``prompt``: a message list) for GRPO."""
    from datasets import Dataset

    return Dataset.from_dict({"prompt": [messages(a, b) for a, b in pairs]})


def chat_ids(tokenizer: Any, pairs: Sequence[tuple[int, int]]) -> list[list[int]]:
    """The chat template's token ids for each pair, ending where the assistant's turn starts."""
    out = []
    for a, b in pairs:
        ids = tokenizer.apply_chat_template(messages(a, b), add_generation_prompt=True, tokenize=True)
        if isinstance(ids, dict) or hasattr(ids, "keys"):
            ids = ids["input_ids"]
        out.append(list(ids))
    return out


def ppo_dataset(tokenizer: Any, pairs: Sequence[tuple[int, int]]) -> Any:
    """A ``datasets.Dataset`` of chat-template token ids (column ``input_ids``) for TRL's PPO."""
    from datasets import Dataset

    return Dataset.from_dict({"input_ids": chat_ids(tokenizer, pairs)})


@torch.no_grad()
def evaluate(model: Any, tokenizer: Any, pairs: Sequence[tuple[int, int]], max_new_tokens: int = 16,
             temperature: float | None = None, samples: int = 1, seed: int = 12345,
             batch_size: int = 32, answers: int = 0) -> dict[str, Any]:
    """Exact accuracy (the :func:`correct_reward` mean), format rate and the share of each
    :func:`answer_form` (``forms``) on ``pairs``; with ``answers``, the first that many
    completions as text too (``answers``).

    Greedy decoding by default; with ``temperature``, ``samples`` completions per prompt drawn
    from a generator of their own (seed ``seed``), so the caller's RNG is untouched.
    """
    if temperature is not None and not (temperature > 0 and samples >= 1):
        raise ValueError(f"temperature={temperature} must be > 0 and samples={samples} >= 1")
    reps = samples if temperature is not None else 1
    prompts = chat_ids(tokenizer, pairs)
    texts = [question(a, b) for a, b in pairs]
    pad = tokenizer.pad_token_id
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    sampling: dict[str, Any] = {"do_sample": False}
    if temperature is not None:
        sampling = {"do_sample": True, "temperature": temperature, "top_k": 0, "top_p": 1.0}
    rng = torch.random.get_rng_state()
    torch.manual_seed(seed)
    completions: list[str] = []
    try:
        flat = [p for p in prompts for _ in range(reps)]
        for i in range(0, len(flat), batch_size):
            chunk = flat[i:i + batch_size]
            width = max(len(p) for p in chunk)
            ids = torch.tensor([[pad] * (width - len(p)) + p for p in chunk], device=device)
            mask = torch.tensor([[0] * (width - len(p)) + [1] * len(p) for p in chunk], device=device)
            out = model.generate(input_ids=ids, attention_mask=mask, max_new_tokens=max_new_tokens,
                                 pad_token_id=pad, eos_token_id=tokenizer.eos_token_id, **sampling)
            completions += tokenizer.batch_decode(out[:, width:], skip_special_tokens=True)
    finally:
        torch.random.set_rng_state(rng)
        model.train(was_training)
    flat_texts = [t for t in texts for _ in range(reps)]
    correct = correct_reward(flat_texts, completions)
    fmt = format_reward(flat_texts, completions)
    forms = [answer_form(c) for c in completions]
    out: dict[str, Any] = {"exact": sum(correct) / len(correct), "format": sum(fmt) / len(fmt),
                           "n": float(len(correct)), "forms": {f: forms.count(f) / len(forms) for f in FORMS}}
    if answers:
        out["answers"] = completions[:answers]
    return out


def held_out_accuracy(model: Any, tokenizer: Any, pairs: Sequence[tuple[int, int]], max_new_tokens: int,
                      temperature: float, seed: int) -> tuple[dict[str, float], dict[str, float]]:
    """The examples' metric on held-out ``pairs``: (greedy, sampled with two answers a prompt)."""
    greedy = evaluate(model, tokenizer, pairs, max_new_tokens=max_new_tokens)
    sampled = evaluate(model, tokenizer, pairs, max_new_tokens=max_new_tokens, temperature=temperature,
                       samples=2, seed=seed + 12345)
    return greedy, sampled
