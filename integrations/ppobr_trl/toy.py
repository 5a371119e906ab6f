"""Tiny, fully local language-model tasks for tests, examples and benchmarks.

No hub access is needed: the tokenizer is character-level and built here, the model is a
2-layer GPT-2 built from a config, and the data is generated. Two tasks:

* ``"add1"``: one-digit addition mod 10 (``"3+4="`` -> ``"7"`` then end-of-sequence), reward
  :func:`addition_reward` (1 for the right digit alone, else 0);
* ``"add2"``: two-digit addition with a three-digit answer (``"07+38="`` -> ``"045"``), reward
  :func:`sum_reward`, graded: the fraction of the three answer digits that are right, so a
  group of completions almost always has a reward spread. The units digit is the one-digit
  task; the tens digit needs the carry, which a small model learns late.

:func:`warm_up` runs a short supervised phase so RL starts from a policy that answers right
some of the time. ``pad_vocab`` widens the tokenizer's vocabulary with unused tokens, for
checks that need a realistic vocabulary size (32k+) on a tiny model.
"""

from __future__ import annotations

import random
from typing import Any

import torch

__all__ = ["char_tokenizer", "tiny_gpt2", "tiny_value_model", "addition_prompts",
           "addition_reward", "sum_prompts", "sum_reward", "warm_up", "prompt_dataset", "accuracy",
           "score", "TASKS", "tiny_llama", "chat_char_tokenizer", "save_chat_llama"]

TASKS = ("add1", "add2")

CHARS = "0123456789+= "
PAD, EOS, BOS = "<pad>", "<eos>", "<bos>"


def char_tokenizer(pad_vocab: int = 0) -> Any:
    """A character-level ``PreTrainedTokenizerFast`` (pad, eos, bos + digits, '+', '=', ' ').

    ``pad_vocab > 0`` adds that many unused tokens (``<u0>``, ``<u1>``, ...), so a model built on
    it has a realistic vocabulary (and a realistic ``log V``) while the task stays the same.
    """
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    if pad_vocab < 0:
        raise ValueError(f"pad_vocab={pad_vocab} must be >= 0")
    vocab = {PAD: 0, EOS: 1, BOS: 2, **{c: i + 3 for i, c in enumerate(CHARS)}}
    vocab.update({f"<u{i}>": len(CHARS) + 3 + i for i in range(pad_vocab)})
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token=PAD))
    core.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    core.decoder = decoders.Fuse()
    tok = PreTrainedTokenizerFast(tokenizer_object=core, pad_token=PAD, eos_token=EOS,
                                  bos_token=BOS, unk_token=PAD)
    tok.padding_side = "left"  # generation needs the prompt flush against the response
    return tok


def chat_char_tokenizer() -> Any:
    """A character-level tokenizer over printable ASCII with a chat template, for code that
    formats prompts as chat messages (``ppobr_trl.chat_arith``, verl's RL dataset)."""
    import string

    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {t: i for i, t in enumerate([PAD, EOS, BOS, *sorted(set(string.printable))])}
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token=PAD))
    core.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    core.decoder = decoders.Fuse()
    tok = PreTrainedTokenizerFast(tokenizer_object=core, pad_token=PAD, eos_token=EOS,
                                  bos_token=BOS, unk_token=PAD)
    tok.chat_template = ("{% for m in messages %}{{ m['role'] }}: {{ m['content'] }}\n{% endfor %}"
                         "{% if add_generation_prompt %}assistant: {% endif %}")
    return tok


def tiny_llama(tokenizer: Any, seed: int = 0) -> Any:
    """A 2-layer, 32-wide Llama built from a config over ``tokenizer``'s vocabulary."""
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(seed)
    cfg = LlamaConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                      num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=64,
                      pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id,
                      bos_token_id=tokenizer.bos_token_id, tie_word_embeddings=True)
    return LlamaForCausalLM(cfg)


def save_chat_llama(folder: Any, seed: int = 0) -> Any:
    """:func:`tiny_llama` on :func:`chat_char_tokenizer`, saved as a Hugging Face folder (a
    stand-in for a local instruct checkpoint); returns the folder."""
    tok = chat_char_tokenizer()
    tiny_llama(tok, seed).save_pretrained(folder)
    tok.save_pretrained(folder)
    return folder


def _config(tokenizer: Any, n_layer: int, n_embd: int) -> Any:
    from transformers import GPT2Config

    return GPT2Config(vocab_size=len(tokenizer), n_positions=32, n_layer=n_layer, n_embd=n_embd,
                      n_head=2, pad_token_id=tokenizer.pad_token_id,
                      eos_token_id=tokenizer.eos_token_id, bos_token_id=tokenizer.bos_token_id,
                      num_labels=1)


def tiny_gpt2(tokenizer: Any, seed: int = 0, n_layer: int = 2, n_embd: int = 64,
              suppress_eos: bool = False) -> Any:
    """A freshly initialised ``GPT2LMHeadModel`` (2 layers, 64 wide by default).

    ``suppress_eos``: never sample end-of-sequence either, so that every completion has exactly
    the maximum length (the fixed-width ``add2`` answers need no stop token, and every method
    then generates the same number of tokens).
    """
    from transformers import GenerationConfig, GPT2LMHeadModel

    torch.manual_seed(seed)
    model = GPT2LMHeadModel(_config(tokenizer, n_layer, n_embd))
    # Never sample <pad>: TRL's PPO treats a generated pad as the end of the response, so a
    # response that starts with one is masked out entirely — an unpenalised "free" action that
    # a policy punished for wrong answers drifts towards. (Transformers merges these defaults
    # into the GenerationConfig TRL passes to generate.)
    model.generation_config = GenerationConfig(pad_token_id=tokenizer.pad_token_id,
                                               eos_token_id=tokenizer.eos_token_id,
                                               bos_token_id=tokenizer.bos_token_id,
                                               suppress_tokens=[tokenizer.pad_token_id] + (
                                                   [tokenizer.eos_token_id] if suppress_eos else []))
    return model


def tiny_value_model(policy: Any, seed: int = 0) -> Any:
    """A ``GPT2ForSequenceClassification`` critic whose backbone starts as a copy of ``policy``'s."""
    from transformers import GPT2ForSequenceClassification

    torch.manual_seed(seed)
    value = GPT2ForSequenceClassification(policy.config)
    value.transformer.load_state_dict(policy.transformer.state_dict())
    return value


def addition_prompts(n: int, seed: int = 0) -> list[tuple[str, str]]:
    """``n`` (prompt, answer) pairs of one-digit addition mod 10."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        a, b = rng.randrange(10), rng.randrange(10)
        out.append((f"{a}+{b}=", str((a + b) % 10)))
    return out


def addition_reward(prompts: list[str], completions: list[str]) -> list[float]:
    """1.0 when the completion is exactly the right digit (mod 10), else 0.0."""
    rewards = []
    for p, c in zip(prompts, completions):
        a, b = int(p[0]), int(p[2])
        rewards.append(1.0 if c.strip() == str((a + b) % 10) else 0.0)
    return rewards


def sum_prompts(n: int, seed: int = 0) -> list[tuple[str, str]]:
    """``n`` (prompt, answer) pairs of two-digit addition: ``"07+38="`` -> ``"045"``."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        a, b = rng.randrange(100), rng.randrange(100)
        out.append((f"{a:02d}+{b:02d}=", f"{a + b:03d}"))
    return out


def sum_reward(prompts: list[str], completions: list[str]) -> list[float]:
    """Graded credit for ``add2``: the fraction of the three answer digits in place (0, 1/3, 2/3, 1)."""
    rewards = []
    for p, c in zip(prompts, completions):
        target = f"{int(p[0:2]) + int(p[3:5]):03d}"
        got = c.replace(" ", "")[:3]
        rewards.append(sum(1 for x, y in zip(got, target) if x == y) / 3.0)
    return rewards


def _pairs(task: str, n: int, seed: int) -> list[tuple[str, str]]:
    if task not in TASKS:
        raise ValueError(f"task={task!r}; choose one of {TASKS}")
    return addition_prompts(n, seed) if task == "add1" else sum_prompts(n, seed)


def _reward(task: str) -> Any:
    return addition_reward if task == "add1" else sum_reward


def warm_up(model: Any, tokenizer: Any, steps: int = 500, batch_size: int = 64, lr: float = 1e-3,
            seed: int = 0, label_noise: float = 0.0, task: str = "add1") -> float:
    """Supervised warm-up on generated ``a+b=c<eos>`` lines; returns the final loss.

    Modular addition has a loss plateau: the 2-layer, 64-wide GPT-2 stays at chance for about
    400 steps of batch 64 at lr 1e-3, then climbs. Greedy accuracy on :func:`accuracy`'s 200
    prompts (torch 2.13, CPU; seed 0): 0.125 at 400 steps, 0.54 at 500, 0.80 at 600, 0.86 at 700,
    0.91 at 750, 0.97 at 800 and 1.0 at 900. The default 500 stops on the climb, so RL starts from
    a policy that is right about half the time (sampled at temperature 1, about a quarter).
    ``label_noise`` replaces that fraction of answers by a random digit (``add1`` only).
    ``task="add2"`` trains on ``"07+38=045"`` lines (no end-of-sequence: the answer has a
    fixed width); see ``benchmarks/lm_task.py`` for its warm-up curve.
    """
    rng = random.Random(seed)
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    model.train()
    loss = torch.tensor(float("nan"))
    _pairs(task, 0, 0)
    prompt_len = 4 if task == "add1" else 6
    stop = [tokenizer.eos_token_id] if task == "add1" else []
    for _ in range(steps):
        texts = []
        for p, ans in _pairs(task, batch_size, seed=rng.randrange(1 << 30)):
            if task == "add1" and rng.random() < label_noise:
                ans = str(rng.randrange(10))
            texts.append(p + ans)
        enc = tokenizer(texts, add_special_tokens=False)
        ids = torch.tensor([x + stop for x in enc["input_ids"]])
        labels = ids.clone()
        labels[:, :prompt_len] = -100  # learn the answer (and the stop), not the random prompt
        loss = model(input_ids=ids, labels=labels).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return float(loss.detach())


def prompt_dataset(tokenizer: Any, n: int = 64, seed: int = 0, task: str = "add1") -> Any:
    """A ``datasets.Dataset`` of tokenised prompts (``input_ids``) plus ``prompt`` text for GRPO."""
    from datasets import Dataset

    pairs = _pairs(task, n, seed)
    prompts = [p for p, _ in pairs]
    ids = tokenizer(prompts, add_special_tokens=False)["input_ids"]
    return Dataset.from_dict({"input_ids": ids, "prompt": prompts})


@torch.no_grad()
def score(model: Any, tokenizer: Any, n: int = 200, seed: int = 12345, task: str = "add1",
          exact: bool = False, temperature: float | None = None, samples: int = 1) -> float:
    """The task's mean reward on ``n`` fresh prompts (seed 12345 is never a training seed here),
    or (``exact``) the fraction answered exactly right.

    Greedy decoding by default; with ``temperature``, ``samples`` sampled completions per prompt
    (what RL optimises), drawn from a generator of their own so the caller's RNG is untouched.
    """
    pairs = _pairs(task, n, seed)
    ids = torch.tensor(tokenizer([p for p, _ in pairs], add_special_tokens=False)["input_ids"])
    was_training = model.training
    model.eval()
    sampling: dict[str, Any] = {"do_sample": False}
    if temperature is not None:
        if not temperature > 0 or samples < 1:
            raise ValueError(f"temperature={temperature} must be > 0 and samples={samples} >= 1")
        ids = ids.repeat_interleave(samples, dim=0)
        sampling = {"do_sample": True, "temperature": temperature, "top_k": 0, "top_p": 1.0}
    rng = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        out = model.generate(input_ids=ids, attention_mask=torch.ones_like(ids), max_new_tokens=3,
                             pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id,
                             **sampling)
    finally:
        torch.random.set_rng_state(rng)
        model.train(was_training)
    completions = tokenizer.batch_decode(out[:, ids.shape[1]:], skip_special_tokens=True)
    prompts = [p for p, _ in pairs for _ in range(samples if temperature is not None else 1)]
    rewards = _reward(task)(prompts, completions)
    return sum(1.0 for r in rewards if r == 1.0) / len(rewards) if exact else sum(rewards) / len(rewards)


def accuracy(model: Any, tokenizer: Any, n: int = 200, seed: int = 12345, task: str = "add1") -> float:
    """Greedy-decoding accuracy (exactly right answers) of ``model`` on ``n`` fresh prompts."""
    return score(model, tokenizer, n, seed, task, exact=True)
