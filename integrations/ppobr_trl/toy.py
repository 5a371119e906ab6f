"""A tiny, fully local language-model task for tests, examples and benchmarks.

No hub access is needed: the tokenizer is character-level and built here, the model is a
2-layer GPT-2 built from a config, and the data is generated. The task is one-digit addition
mod 10 (``"3+4="`` -> ``"7"`` then end-of-sequence); :func:`warm_up` runs a short supervised
phase so RL starts from a policy that answers right some of the time, and
:func:`addition_reward` is the programmatic reward (1 for the right digit alone, else 0).
"""

from __future__ import annotations

import random
from typing import Any

import torch

__all__ = ["char_tokenizer", "tiny_gpt2", "tiny_value_model", "addition_prompts",
           "addition_reward", "warm_up", "prompt_dataset", "accuracy"]

CHARS = "0123456789+= "
PAD, EOS, BOS = "<pad>", "<eos>", "<bos>"


def char_tokenizer() -> Any:
    """A character-level ``PreTrainedTokenizerFast`` (pad, eos, bos + digits, '+', '=', ' ')."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {PAD: 0, EOS: 1, BOS: 2, **{c: i + 3 for i, c in enumerate(CHARS)}}
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token=PAD))
    core.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    core.decoder = decoders.Fuse()
    tok = PreTrainedTokenizerFast(tokenizer_object=core, pad_token=PAD, eos_token=EOS,
                                  bos_token=BOS, unk_token=PAD)
    tok.padding_side = "left"  # generation needs the prompt flush against the response
    return tok


def _config(tokenizer: Any, n_layer: int, n_embd: int) -> Any:
    from transformers import GPT2Config

    return GPT2Config(vocab_size=len(tokenizer), n_positions=32, n_layer=n_layer, n_embd=n_embd,
                      n_head=2, pad_token_id=tokenizer.pad_token_id,
                      eos_token_id=tokenizer.eos_token_id, bos_token_id=tokenizer.bos_token_id,
                      num_labels=1)


def tiny_gpt2(tokenizer: Any, seed: int = 0, n_layer: int = 2, n_embd: int = 64) -> Any:
    """A freshly initialised ``GPT2LMHeadModel`` (2 layers, 64 wide by default)."""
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
                                               suppress_tokens=[tokenizer.pad_token_id])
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


def warm_up(model: Any, tokenizer: Any, steps: int = 500, batch_size: int = 64, lr: float = 1e-3,
            seed: int = 0, label_noise: float = 0.0) -> float:
    """Supervised warm-up on generated ``a+b=c<eos>`` lines; returns the final loss.

    Modular addition has a loss plateau: the 2-layer, 64-wide GPT-2 stays at chance for about
    400 steps of batch 64 at lr 1e-3, then climbs. Greedy accuracy on :func:`accuracy`'s 200
    prompts (torch 2.13, CPU; seed 0): 0.125 at 400 steps, 0.54 at 500, 0.80 at 600, 0.86 at 700,
    0.91 at 750, 0.97 at 800 and 1.0 at 900. The default 500 stops on the climb, so RL starts from
    a policy that is right about half the time (sampled at temperature 1, about a quarter).
    ``label_noise`` replaces that fraction of answers by a random digit.
    """
    rng = random.Random(seed)
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    model.train()
    loss = torch.tensor(float("nan"))
    for _ in range(steps):
        texts = []
        for p, ans in addition_prompts(batch_size, seed=rng.randrange(1 << 30)):
            if rng.random() < label_noise:
                ans = str(rng.randrange(10))
            texts.append(p + ans)
        enc = tokenizer(texts, add_special_tokens=False)
        ids = torch.tensor([x + [tokenizer.eos_token_id] for x in enc["input_ids"]])
        labels = ids.clone()
        labels[:, :4] = -100  # learn the answer and the stop, not the random prompt digits
        loss = model(input_ids=ids, labels=labels).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return float(loss.detach())


def prompt_dataset(tokenizer: Any, n: int = 64, seed: int = 0) -> Any:
    """A ``datasets.Dataset`` of tokenised prompts (``input_ids``) plus ``prompt`` text for GRPO."""
    from datasets import Dataset

    pairs = addition_prompts(n, seed)
    prompts = [p for p, _ in pairs]
    ids = tokenizer(prompts, add_special_tokens=False)["input_ids"]
    return Dataset.from_dict({"input_ids": ids, "prompt": prompts})


@torch.no_grad()
def accuracy(model: Any, tokenizer: Any, n: int = 200, seed: int = 12345) -> float:
    """Greedy-decoding accuracy of ``model`` on ``n`` fresh addition prompts."""
    pairs = addition_prompts(n, seed)
    ids = torch.tensor(tokenizer([p for p, _ in pairs], add_special_tokens=False)["input_ids"])
    was_training = model.training
    model.eval()
    out = model.generate(input_ids=ids, attention_mask=torch.ones_like(ids), max_new_tokens=3,
                         do_sample=False, pad_token_id=tokenizer.pad_token_id,
                         eos_token_id=tokenizer.eos_token_id)
    model.train(was_training)
    completions = tokenizer.batch_decode(out[:, ids.shape[1]:], skip_special_tokens=True)
    return sum(addition_reward([p for p, _ in pairs], completions)) / n
