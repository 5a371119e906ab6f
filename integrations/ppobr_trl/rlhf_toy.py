"""A tiny, fully local RLHF pipeline on two-digit addition, built from TRL's own trainers.

Nothing is downloaded: the tokenizer, policy and reward model are built from configs
(``ppobr_trl.toy``) and every data set is generated. The pieces, in pipeline order:

1. :func:`sft_warm_up` — supervised warm-up of the tiny GPT-2 with ``trl.SFTTrainer`` on
   prompt-completion lines (``"07+38="`` -> ``"045"``; loss on the completion only).
2. :func:`preference_pairs` — synthetic preference pairs from the hidden **gold** rule
   :func:`gold_score` (the fraction of the three answer digits right, ``toy.sum_reward``): two
   candidate answers per prompt, each the right answer with every digit independently replaced
   by a wrong one with probability ``corrupt``; the one with the higher gold score is chosen
   (ties are redrawn). The gold rule is cheap to score, so the policy's true quality is known
   exactly at any point of RL.
3. :func:`reward_model_from` + :func:`train_reward_model` — a ``GPT2ForSequenceClassification``
   (one logit) whose backbone starts as the SFT policy's, as RLHF reward models usually do,
   trained on the pairs with ``trl.RewardTrainer``; :func:`pairwise_accuracy` on held-out pairs.
4. RL against the learned reward (the **proxy**): ``PPOBRTrainer`` takes the reward model as
   its ``reward_model``, ``GRPOBRTrainer`` as one of its ``reward_funcs`` (TRL re-tokenises
   text for it with ``reward_processing_classes``). :class:`RLHFProbe` is a callback that
   samples from the policy on fixed held-out prompts every few steps and records the proxy,
   the gold score and the KL to the SFT reference, the three curves of reward over-optimisation.
"""

from __future__ import annotations

import copy
import random
import tempfile
from typing import Any

import torch

from ppobr_trl.toy import sum_prompts, sum_reward, tiny_gpt2, tiny_value_model

__all__ = ["gold_score", "preference_pairs", "sft_warm_up", "reward_model_from",
           "train_reward_model", "pairwise_accuracy", "reward_scores", "sample_completions",
           "evaluate", "RLHFProbe"]

ANSWER_LEN = 3


def gold_score(prompts: list[str], completions: list[str]) -> list[float]:
    """The hidden gold rule: the fraction of the three answer digits right (``toy.sum_reward``)."""
    return sum_reward(prompts, completions)


def _corrupt(answer: str, p: float, rng: random.Random) -> str:
    return "".join(str((int(d) + rng.randrange(1, 10)) % 10) if rng.random() < p else d for d in answer)


def preference_pairs(n: int, seed: int = 0, corrupt: float = 0.5, policy: Any = None,
                     tokenizer: Any = None, samples: int = 4) -> list[dict[str, str]]:
    """``n`` preference pairs ``{"prompt", "chosen", "rejected"}`` ranked by :func:`gold_score`.

    With ``policy`` (and its ``tokenizer``), the candidates are the policy's own answers, as in
    RLHF where labellers rank samples of the SFT model: ``samples`` answers per prompt at
    temperature 1, and two with different gold scores drawn at random (a prompt whose answers
    all score alike is skipped). Without it, each candidate is the right answer with every digit
    independently replaced by a wrong one with probability ``corrupt`` (ties redrawn).
    """
    rng = random.Random(seed)
    out: list[dict[str, str]] = []
    if policy is not None:
        if tokenizer is None:
            raise ValueError("preference_pairs(policy=...) needs the policy's tokenizer=")
        if samples < 2:
            raise ValueError(f"samples={samples} must be >= 2 to form a pair")
        while len(out) < n:
            prompts = [p for p, _ in sum_prompts(max(64, n - len(out)), seed=rng.randrange(1 << 30))]
            answers, _ = sample_completions(policy, tokenizer, prompts, samples, seed=rng.randrange(1 << 30))
            for i, prompt in enumerate(prompts):
                group = answers[i * samples:(i + 1) * samples]
                gold = gold_score([prompt] * samples, group)
                pairs = [(a, b) for a in range(samples) for b in range(a + 1, samples) if gold[a] != gold[b]]
                if not pairs or len(out) == n:
                    continue
                a, b = rng.choice(pairs)
                a, b = (a, b) if gold[a] > gold[b] else (b, a)
                out.append({"prompt": prompt, "chosen": group[a], "rejected": group[b]})
        return out
    if not 0.0 < corrupt < 1.0:
        raise ValueError(f"corrupt={corrupt} must be in (0, 1): both candidates need a chance to differ")
    for prompt, answer in sum_prompts(n, seed=rng.randrange(1 << 30)):
        while True:
            a, b = _corrupt(answer, corrupt, rng), _corrupt(answer, corrupt, rng)
            ga, gb = gold_score([prompt, prompt], [a, b])
            if ga != gb:
                break
        chosen, rejected = (a, b) if ga > gb else (b, a)
        out.append({"prompt": prompt, "chosen": chosen, "rejected": rejected})
    return out


def _quiet_args(**kw: Any) -> dict[str, Any]:
    return dict(report_to="none", save_strategy="no", bf16=False, disable_tqdm=True,
                logging_steps=10_000, **kw)


def _fresh(model: Any) -> Any:
    """A new instance of ``model``'s class from its config, with its weights and generation config.

    TRL's trainers may patch the trained instance itself (SFTTrainer binds a chunked-loss
    ``forward`` to it), and a ``copy.deepcopy`` of it then still runs the original's forward: a
    reference model copied from it would silently be the policy. A fresh instance carries none
    of that.
    """
    out = type(model)(model.config)
    out.load_state_dict(model.state_dict())
    if getattr(model, "generation_config", None) is not None:
        out.generation_config = copy.deepcopy(model.generation_config)
    return out.eval()


def sft_warm_up(tokenizer: Any, steps: int = 1000, batch_size: int = 64, lr: float = 1e-3,
                seed: int = 0) -> tuple[Any, float]:
    """A tiny GPT-2 (``toy.tiny_gpt2``, end-of-sequence never sampled) warmed up with
    ``trl.SFTTrainer`` on ``steps * batch_size`` generated lines; returns (model, mean training
    loss). Completion-only loss, as the prompts are random."""
    from datasets import Dataset
    from trl import SFTConfig, SFTTrainer

    model = tiny_gpt2(tokenizer, seed=seed, suppress_eos=True)
    pairs = sum_prompts(steps * batch_size, seed=seed)
    ds = Dataset.from_dict({"prompt": [p for p, _ in pairs], "completion": [a for _, a in pairs]})
    with tempfile.TemporaryDirectory() as out:
        cfg = SFTConfig(output_dir=out, per_device_train_batch_size=batch_size, max_steps=steps,
                        learning_rate=lr, lr_scheduler_type="constant", warmup_steps=0,
                        weight_decay=0.01, seed=seed, max_length=32, completion_only_loss=True,
                        dataset_num_proc=None, **_quiet_args())
        trainer = SFTTrainer(model=model, args=cfg, train_dataset=ds, processing_class=tokenizer)
        result = trainer.train()
    return _fresh(model), float(result.training_loss)


def reward_model_from(policy: Any, seed: int = 0) -> Any:
    """A one-logit ``GPT2ForSequenceClassification`` whose backbone is a copy of ``policy``'s."""
    return tiny_value_model(policy, seed=seed)


def train_reward_model(model: Any, tokenizer: Any, pairs: list[dict[str, str]], epochs: int = 3,
                       batch_size: int = 32, lr: float = 5e-4, seed: int = 0) -> tuple[Any, float]:
    """Train ``model`` on ``pairs`` with ``trl.RewardTrainer``; returns (a fresh copy of the
    trained model, the mean training loss).

    The pairs go in pre-tokenised (``chosen_ids`` / ``rejected_ids``, TRL's processed form) as
    ``prompt + answer`` with no end-of-sequence token: RewardTrainer would append one to raw
    text, but PPO reads the score at the last answer token and GRPO scores ``prompt +
    completion`` text, neither with an EOS, and the reward model must be trained on what it
    will be asked to score.
    """
    from datasets import Dataset
    from trl import RewardConfig, RewardTrainer

    def ids(key: str) -> list[list[int]]:
        return tokenizer([p["prompt"] + p[key] for p in pairs], add_special_tokens=False)["input_ids"]

    ds = Dataset.from_dict({"chosen_ids": ids("chosen"), "rejected_ids": ids("rejected")})
    with tempfile.TemporaryDirectory() as out:
        cfg = RewardConfig(output_dir=out, per_device_train_batch_size=batch_size,
                           num_train_epochs=epochs, learning_rate=lr, seed=seed, max_length=32,
                           dataset_num_proc=None, **_quiet_args())
        trainer = RewardTrainer(model=model, args=cfg, train_dataset=ds, processing_class=tokenizer)
        result = trainer.train()
    return _fresh(model), float(result.training_loss)


@torch.no_grad()
def reward_scores(model: Any, tokenizer: Any, prompts: list[str], completions: list[str],
                  batch_size: int = 256) -> list[float]:
    """The reward model's scalar score of each ``prompt + completion`` text."""
    was_training = model.training
    model.eval()
    out: list[float] = []
    try:
        for i in range(0, len(prompts), batch_size):
            texts = [p + c for p, c in zip(prompts[i:i + batch_size], completions[i:i + batch_size])]
            enc = tokenizer(texts, return_tensors="pt", padding=True, add_special_tokens=False)
            out.extend(model(**enc).logits[:, 0].float().tolist())
    finally:
        model.train(was_training)
    return out


def pairwise_accuracy(model: Any, tokenizer: Any, pairs: list[dict[str, str]]) -> float:
    """The fraction of ``pairs`` whose chosen answer the reward model scores above the rejected."""
    prompts = [p["prompt"] for p in pairs]
    chosen = reward_scores(model, tokenizer, prompts, [p["chosen"] for p in pairs])
    rejected = reward_scores(model, tokenizer, prompts, [p["rejected"] for p in pairs])
    return sum(1.0 for c, r in zip(chosen, rejected) if c > r) / len(pairs)


@torch.no_grad()
def sample_completions(policy: Any, tokenizer: Any, prompts: list[str], samples: int = 1,
                       temperature: float = 1.0, seed: int = 12345) -> tuple[list[str], torch.Tensor]:
    """``samples`` sampled answers per prompt (three tokens, from a private RNG stream) and the
    ``prompt + answer`` ids."""
    ids = torch.tensor(tokenizer(prompts, add_special_tokens=False)["input_ids"])
    ids = ids.repeat_interleave(samples, dim=0)
    was_training = policy.training
    policy.eval()
    rng = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        out = policy.generate(input_ids=ids, attention_mask=torch.ones_like(ids),
                              max_new_tokens=ANSWER_LEN, min_new_tokens=ANSWER_LEN, do_sample=True,
                              temperature=temperature, top_k=0, top_p=1.0,
                              pad_token_id=tokenizer.pad_token_id)
    finally:
        torch.random.set_rng_state(rng)
        policy.train(was_training)
    return tokenizer.batch_decode(out[:, ids.shape[1]:], skip_special_tokens=True), out


@torch.no_grad()
def _sequence_kl(policy: Any, reference: Any, seqs: torch.Tensor, prompt_len: int) -> float:
    """Mean over sequences of sum_t log pi(y_t) - log pi_ref(y_t) on the sampled answers: the
    Monte-Carlo estimate of KL(pi || pi_ref) per completion (TRL PPO's ``objective/kl``)."""
    def logps(m: Any) -> torch.Tensor:
        was = m.training
        m.eval()
        try:
            logits = m(input_ids=seqs).logits[:, prompt_len - 1:-1].float()
        finally:
            m.train(was)
        return torch.log_softmax(logits, -1).gather(-1, seqs[:, prompt_len:, None]).squeeze(-1)

    return float((logps(policy) - logps(reference)).sum(-1).mean())


def evaluate(policy: Any, reward_model: Any, tokenizer: Any, prompts: list[str], samples: int = 4,
             reference: Any = None, seed: int = 12345) -> dict[str, float]:
    """Proxy (reward model) and gold score of sampled answers on ``prompts``, plus the KL to
    ``reference`` when one is given."""
    completions, seqs = sample_completions(policy, tokenizer, prompts, samples, seed=seed)
    rep = [p for p in prompts for _ in range(samples)]
    proxy = reward_scores(reward_model, tokenizer, rep, completions)
    gold = gold_score(rep, completions)
    out = {"proxy": sum(proxy) / len(proxy), "gold": sum(gold) / len(gold)}
    if reference is not None:
        prompt_len = len(tokenizer(prompts[0], add_special_tokens=False)["input_ids"])
        out["kl_ref"] = _sequence_kl(policy, reference, seqs, prompt_len)
    return out


def _callback_base() -> type:
    from transformers import TrainerCallback

    return TrainerCallback


class RLHFProbe(_callback_base()):  # type: ignore[misc]
    """Every ``every`` optimizer steps (and at the end), :func:`evaluate` the policy on fixed
    held-out prompts; rows ``{"step", "proxy", "gold", "kl_ref"}`` accumulate in ``history``.

    Works for both trainers: PPO's callback ``model`` is TRL's policy-and-value wrapper (its
    ``.policy`` is evaluated), GRPO's is the policy itself. The reference is a frozen copy of
    the policy taken at construction (the SFT model).
    """

    def __init__(self, policy: Any, reward_model: Any, tokenizer: Any, prompts: list[str],
                 every: int = 10, samples: int = 4) -> None:
        if every < 1:
            raise ValueError(f"every={every} must be >= 1")
        self.reference = copy.deepcopy(policy).eval()
        self.reward_model, self.tokenizer, self.prompts = reward_model, tokenizer, prompts
        self.every, self.samples = every, samples
        self.history: list[dict[str, float]] = []

    def _probe(self, state: Any, model: Any) -> None:
        if model is None or (self.history and self.history[-1]["step"] == state.global_step):
            return
        policy = getattr(model, "policy", model)
        row = evaluate(policy, self.reward_model, self.tokenizer, self.prompts, self.samples,
                       reference=self.reference)
        self.history.append({"step": state.global_step, **row})

    def on_train_begin(self, args: Any, state: Any, control: Any, model: Any = None, **_: Any) -> None:
        self._probe(state, model)

    def on_step_end(self, args: Any, state: Any, control: Any, model: Any = None, **_: Any) -> None:
        if state.global_step % self.every == 0:
            self._probe(state, model)

    def on_train_end(self, args: Any, state: Any, control: Any, model: Any = None, **_: Any) -> None:
        self._probe(state, model)
