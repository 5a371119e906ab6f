"""The RLHF benchmark task: RL against a learned reward model, proxy vs gold over training.

    python -m benchmarks.lm_task --task rlhf --method ppobr-ppo --iterations 150 --seed 1 --run-dir DIR

The pipeline of ``examples/rlhf_pipeline.py`` (``ppobr_trl.rlhf_toy``): a tiny GPT-2 warmed up
with TRL's SFTTrainer on two-digit addition, a reward model trained with TRL's RewardTrainer on
preference pairs ranked by the hidden gold rule (fraction of answer digits right), then RL
against the reward model. The SFT policy and the reward model do not depend on the run's seed
(every method and seed starts from the same pair, as in the other LM tasks); they are built once
and cached under ``$PPOBR_RLHF_CACHE`` (default: a ``ppobr-rlhf-cache`` folder in the temp dir),
keyed by their settings and the torch / transformers / TRL versions.

The methods and their settings are lm_task's (PPO: 16 responses per iteration, 4 epochs x 2
minibatches, KL coefficient 0.02; GRPO: 4 groups of 4, 2 passes, beta 0, no dropout);
temperature 1.0 for both. Every ``probe_every`` iterations :class:`ppobr_trl.rlhf_toy.RLHFProbe`
samples 4 answers to each of 64 fixed held-out prompts and records ``proxy`` (the reward
model's mean score), ``gold`` (the gold rule's) and ``kl_ref`` (the sampled-sequence KL to the
SFT policy) on that iteration's metrics row. ``episode_return_mean`` is the proxy reward of the
training batch, as the reward model scored it for the trainer.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import random
import tempfile
import time
from pathlib import Path
from typing import Any

SFT_STEPS = 1000
RM_PAIRS = 16000
RM_EPOCHS = 3
RM_LR = 5e-4
HELD_OUT_PAIRS = 500
PROBE_PROMPTS = 64
FINAL_PROMPTS = 200
METHODS = ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "grpo-ppobr", "grpo-ppobr-token", "grpo-wide",
           "grpo-token-prob")
GRPO_CLIP = {"grpo-wide": {"epsilon": 0.276}}
"""GRPO's clip where a method sets its own constant (PPO-BR's starting threshold, the control)."""


def _versions() -> dict[str, str]:
    import torch
    import transformers
    import trl

    return {"torch": torch.__version__, "transformers": transformers.__version__, "trl": trl.__version__}


def build_pipeline(tok: Any, cache: str | os.PathLike[str] | None = None) -> tuple[Any, Any, dict[str, Any]]:
    """(the SFT policy, the trained reward model, their numbers), from the cache when present."""
    import torch

    from ppobr_trl.rlhf_toy import (
        pairwise_accuracy,
        preference_pairs,
        reward_model_from,
        sft_warm_up,
        train_reward_model,
    )
    from ppobr_trl.toy import tiny_gpt2

    settings = {"sft_steps": SFT_STEPS, "rm_pairs": RM_PAIRS, "rm_epochs": RM_EPOCHS, "rm_lr": RM_LR,
                **_versions()}
    key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    root = Path(cache or os.environ.get("PPOBR_RLHF_CACHE") or Path(tempfile.gettempdir()) / "ppobr-rlhf-cache")
    where = root / key
    if (where / "info.json").is_file():
        policy = tiny_gpt2(tok, seed=0, suppress_eos=True)
        reward = reward_model_from(policy)
        policy.load_state_dict(torch.load(where / "policy.pt", weights_only=True))
        reward.load_state_dict(torch.load(where / "reward.pt", weights_only=True))
        info = json.loads((where / "info.json").read_text())
        return policy.eval(), reward.eval(), {**info, "cached": True}
    t0 = time.time()
    policy, sft_loss = sft_warm_up(tok, steps=SFT_STEPS, seed=0)
    reward, rm_loss = train_reward_model(reward_model_from(policy), tok, preference_pairs(RM_PAIRS, seed=1),
                                         epochs=RM_EPOCHS, lr=RM_LR, seed=0)
    acc = pairwise_accuracy(reward, tok, preference_pairs(HELD_OUT_PAIRS, seed=2))
    info = {"settings": settings, "sft_loss": sft_loss, "rm_loss": rm_loss, "rm_accuracy": acc,
            "build_s": time.time() - t0}
    tmp = root / f".{key}.{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    torch.save(policy.state_dict(), tmp / "policy.pt")
    torch.save(reward.state_dict(), tmp / "reward.pt")
    (tmp / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    try:
        tmp.rename(where)  # atomic; a parallel run that got there first wins, both are identical
    except OSError:
        pass
    return policy.eval(), reward.eval(), {**info, "cached": False}


def run(method: str, iterations: int, seed: int, run_dir: str, probe_every: int = 10,
        learning_rate: float = 3e-4, kl_coef: float = 0.02) -> dict[str, Any]:
    """One RLHF run of ``iterations`` generation batches of 16 completions."""
    if method not in METHODS:
        raise ValueError(f"--method={method!r} is not run on the rlhf task; choose one of {METHODS}")
    if iterations < 1 or probe_every < 1:
        raise ValueError(f"--iterations={iterations} and probe_every={probe_every} must be >= 1")
    import numpy as np
    import torch
    import transformers

    from benchmarks.lm_common import BATCH, method_schedule, optimizer_steps, rows_from_logs
    from ppobr_trl.rlhf_toy import RLHFProbe, evaluate
    from ppobr_trl.toy import char_tokenizer, prompt_dataset, sum_prompts, tiny_value_model

    torch.set_num_threads(1)
    transformers.logging.set_verbosity_error()
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    grpo = method.startswith("grpo")
    grpo_epochs = 2
    (out / "config.json").write_text(json.dumps({
        "kind": "lm", "task": "rlhf", "method": method, "iterations": iterations, "seed": seed,
        "batch": BATCH, "temperature": 1.0, "probe_every": probe_every, "grpo_epochs": grpo_epochs,
        "sft_steps": SFT_STEPS, "rm_pairs": RM_PAIRS, "rm_epochs": RM_EPOCHS,
        "learning_rate": learning_rate, "kl_coef": kl_coef}, indent=2) + "\n")
    tok = char_tokenizer()
    policy, reward_model, info = build_pipeline(tok)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    final_prompts = [p for p, _ in sum_prompts(FINAL_PROMPTS, seed=12345)]
    before = evaluate(policy, reward_model, tok, final_prompts)
    probe = RLHFProbe(policy, reward_model, tok, [p for p, _ in sum_prompts(PROBE_PROMPTS, seed=777)],
                      every=probe_every * (grpo_epochs if grpo else 1))
    schedule, token = method_schedule(method)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        if grpo:
            from trl import GRPOConfig

            from ppobr_trl import GRPOBRTrainer

            ds = prompt_dataset(tok, 256, seed=seed, task="add2").remove_columns(["input_ids"])
            cfg = GRPOConfig(output_dir=tmp, per_device_train_batch_size=BATCH, num_generations=4,
                             max_completion_length=3, num_iterations=grpo_epochs,
                             max_steps=grpo_epochs * iterations, report_to="none", logging_steps=1,
                             bf16=False, disable_tqdm=True, learning_rate=learning_rate, seed=seed, beta=0.0,
                             save_strategy="no", disable_dropout=True, temperature=1.0,
                             **GRPO_CLIP.get(method, {}))
            trainer = GRPOBRTrainer(model=policy, reward_funcs=[reward_model], args=cfg,
                                    reward_processing_classes=[tok], train_dataset=ds,
                                    processing_class=tok, epsilon=schedule, token_level=token,
                                    callbacks=[probe])
        else:
            from trl.experimental.ppo import PPOConfig

            from ppobr_trl import PPOBRTrainer

            train = prompt_dataset(tok, 256, seed=seed, task="add2").remove_columns(["prompt"])
            cfg = PPOConfig(output_dir=tmp, per_device_train_batch_size=BATCH, num_mini_batches=2,
                            num_ppo_epochs=4, total_episodes=BATCH * iterations, response_length=3,
                            stop_token=None, learning_rate=learning_rate, kl_coef=kl_coef, report_to="none",
                            num_sample_generations=0, save_strategy="no", logging_steps=1, bf16=False,
                            seed=seed, disable_tqdm=True, temperature=1.0)
            trainer = PPOBRTrainer(args=cfg, processing_class=tok, model=policy,
                                   ref_model=copy.deepcopy(policy), reward_model=reward_model,
                                   reward_processing_class=tok, value_model=tiny_value_model(policy),
                                   train_dataset=train, epsilon=schedule, token_level=token,
                                   callbacks=[probe])
        trainer.train()
        wall = time.time() - t0
        model = trainer.accelerator.unwrap_model(trainer.model)
        model = model if grpo else model.policy
        after = evaluate(model, reward_model, tok, final_prompts, reference=probe.reference)
    rows = rows_from_logs(trainer.state.log_history, grpo, t0)
    by_iteration = {h["step"] // (grpo_epochs if grpo else 1): h for h in probe.history}
    own = float(getattr(trainer, "ppobr_seconds", 0.0))
    first = by_iteration.get(0)
    for r in rows:
        r["time_s"] = wall * r["iteration"] / max(1, len(rows))
        r["steps_per_second"] = BATCH * len(rows) / wall
        r["schedule_time_s"] = own / max(1, len(rows))
        h = by_iteration.get(r["iteration"])
        for k in ("proxy", "gold", "kl_ref"):
            r[f"eval_{k}"] = None if h is None else h[k]
    if first is not None and rows:  # the probe before any update, on the first row's line
        rows[0]["eval_initial"] = {k: first[k] for k in ("proxy", "gold", "kl_ref")}
    with open(out / "metrics.jsonl", "w") as fh:
        for r in rows:
            fh.write(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                 for k, v in r.items()}) + "\n")
    if grpo:  # the clip fraction of every optimizer step, on- and off-policy apart
        with open(out / "optimizer_steps.jsonl", "w") as fh:
            for r in optimizer_steps(trainer.state.log_history):
                fh.write(json.dumps(r) + "\n")
    result = {"method": method, "seed": seed, "task": "rlhf", "rm_accuracy": info["rm_accuracy"],
              "proxy_before": before["proxy"], "gold_before": before["gold"],
              "proxy_after": after["proxy"], "gold_after": after["gold"], "kl_ref_after": after["kl_ref"],
              "probes": probe.history, "wall_s": wall, "ppobr_seconds": own, "iterations": len(rows),
              "pipeline_cached": info["cached"]}
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
