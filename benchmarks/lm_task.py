"""The language-model benchmark tasks: addition with a programmatic reward.

    python -m benchmarks.lm_task --method ppobr-ppo --iterations 60 --seed 1 --run-dir DIR
    python -m benchmarks.lm_task --task add2 --method dapo --iterations 300 --run-dir DIR

Tasks (``ppobr_trl.toy``): ``add1``, one-digit addition mod 10, reward 1 or 0 (lm-arith,
lm-arith-cold); ``add2``, two-digit addition with a three-digit answer and graded credit (the
fraction of answer digits right), every completion exactly three tokens (end-of-sequence is
never sampled), so every method generates the same number of tokens (lm-add2).

Methods: ``trl-ppo`` (TRL's PPOTrainer, constant clip), ``ppobr-ppo`` / ``ppobr-ppo-token``
(PPOBRTrainer, scalar / per-token PPO-BR), ``grpo`` (TRL's GRPOTrainer at its default loss,
``dapo``, symmetric clip 0.2), ``dapo`` (DAPO's clip-higher, ``epsilon = 0.2``,
``epsilon_high = 0.28``), ``gspo`` (sequence-level ratio, ``loss_type = "grpo"``, ``epsilon =
3e-4``, ``epsilon_high = 4e-4``), ``grpo-ppobr`` / ``grpo-ppobr-token`` (GRPOBRTrainer, scalar /
per-token PPO-BR on the ``grpo`` setting), ``grpo-wide`` (a constant clip at 0.276, PPO-BR's
starting threshold), ``grpo-token-prob`` / ``ppo-token-prob`` (the per-token rule from the old
token probability, ``TokenProbabilitySchedule``). ``--task pretrained`` runs
benchmarks/lm_pretrained.py (SmolLM2-135M-Instruct). Every method starts from the same warmed-up tiny
GPT-2 and is fed the same reward function. PPO and GRPO see the same number of completions per
iteration (16), and GRPO runs 2 passes per batch so its clip is active (GRPO with beta = 0,
TRL's default: no reference model; PPO keeps its KL penalty of 0.02).

Writes an ordinary run directory: ``config.json`` (kind ``lm``) and ``metrics.jsonl`` with one
row per iteration (``episode_return_mean`` is the mean reward of the iteration's completions,
``global_step`` the number of completions so far), plus the final greedy accuracy in
``result.json``. The clip fraction of an iteration is the mean over all its optimizer steps
(``clip_fraction``, TRL PPO's definition), and apart: ``clip_fraction_on_policy`` (the first
step, on the parameters that generated the batch: ratio 1, nothing can clip) and
``clip_fraction_off_policy`` (the later steps, where the clip can act). GRPO-family runs also
write ``optimizer_steps.jsonl``, one row per optimizer step. (Until issue 28, GRPO's
``clip_fraction`` was read from the batch's first step only, so it was 0 by construction.)
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import random
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.lm_common import BATCH, method_schedule, optimizer_steps, rows_from_logs

__all__ = ["run", "main", "method_schedule", "optimizer_steps", "METHODS", "GRPO_FAMILY", "GRPO_SETTINGS"]

METHODS = ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "dapo", "gspo", "grpo-ppobr",
           "grpo-ppobr-token", "grpo-wide", "grpo-token-prob", "ppo-token-prob")
GRPO_FAMILY = ("grpo", "dapo", "gspo", "grpo-ppobr", "grpo-ppobr-token", "grpo-wide", "grpo-token-prob")
NORMALISERS = ("initial", "log_vocab")
# The published settings of each GRPO-family variant (TRL's GRPOConfig fields).
GRPO_SETTINGS: dict[str, dict[str, Any]] = {
    "grpo": {},
    "dapo": {"epsilon": 0.2, "epsilon_high": 0.28},
    "gspo": {"importance_sampling_level": "sequence", "loss_type": "grpo", "epsilon": 3e-4,
             "epsilon_high": 4e-4},
    "grpo-ppobr": {},
    "grpo-ppobr-token": {},
    # a constant clip at PPO-BR's starting threshold, eps0 (1 + lambda1) = 0.276: the control
    # for "PPO-BR only widens the clip" (its threshold stays within 0.2-0.276)
    "grpo-wide": {"epsilon": 0.276},
    "grpo-token-prob": {},
}


def run(method: str, iterations: int, seed: int, run_dir: str, warmup_steps: int = 900,
        temperature: float | None = None, grpo_epochs: int = 2, grpo_minibatches: int = 1,
        task: str = "add1", disable_dropout: bool = False, pad_vocab: int = 0,
        entropy_normaliser: str = "initial") -> dict[str, Any]:
    """One run of ``iterations`` batches of 16 completions.

    ``disable_dropout``: GRPO without dropout, as TRL's PPO always runs (GRPO's default keeps
    it, and then the ratio of the unchanged policy already differs from 1).
    ``pad_vocab`` widens the vocabulary with unused tokens (a realistic ``log V`` on the tiny
    model); ``entropy_normaliser`` is PPO-BR's token normaliser (``ppobr_trl.TokenEntropyNormaliser``).
    ``temperature=None`` keeps each trainer's default (TRL: 0.7 PPO, 1.0 GRPO). GRPO passes
    ``grpo_epochs`` times over each batch in ``grpo_minibatches`` minibatches (PPO here: 4 x 2).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if task not in ("add1", "add2"):
        raise ValueError(f"--task={task!r}; choose add1 or add2")
    if pad_vocab < 0:
        raise ValueError(f"--pad-vocab={pad_vocab} must be >= 0")
    if entropy_normaliser not in NORMALISERS:
        raise ValueError(f"--entropy-normaliser={entropy_normaliser!r}; choose one of {NORMALISERS}")
    if iterations < 1:
        raise ValueError(f"--iterations={iterations} must be >= 1")
    if warmup_steps < 0:
        raise ValueError(f"--warmup-steps={warmup_steps} must be >= 0")
    for name, v in (("--grpo-epochs", grpo_epochs), ("--grpo-minibatches", grpo_minibatches)):
        if v < 1:
            raise ValueError(f"{name}={v} must be >= 1")
    if BATCH % grpo_minibatches or (BATCH // grpo_minibatches) % 4:
        raise ValueError(f"--grpo-minibatches={grpo_minibatches} must split {BATCH} completions into "
                         "minibatches of whole groups of 4")
    if temperature is not None and not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"--temperature={temperature} must be a positive number")
    import numpy as np
    import torch
    import transformers

    from ppobr_trl import RewardFunctionModel, grpo_reward
    from ppobr_trl.toy import (
        addition_reward,
        char_tokenizer,
        prompt_dataset,
        score,
        sum_reward,
        tiny_gpt2,
        tiny_value_model,
        warm_up,
    )

    torch.set_num_threads(1)
    transformers.logging.set_verbosity_error()
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"kind": "lm", "method": method, "iterations": iterations,
                                                 "seed": seed, "batch": BATCH, "warmup_steps": warmup_steps,
                                                 "temperature": temperature, "task": task,
                                                 "grpo_epochs": grpo_epochs, "grpo_minibatches": grpo_minibatches,
                                                 "disable_dropout": disable_dropout, "pad_vocab": pad_vocab,
                                                 "entropy_normaliser": entropy_normaliser}, indent=2) + "\n")
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    tok = char_tokenizer(pad_vocab=pad_vocab)
    reward = addition_reward if task == "add1" else sum_reward
    # the same start for every method and seed; add2's answers have a fixed width, no stop token
    policy = tiny_gpt2(tok, seed=0, suppress_eos=task == "add2")
    # add1: 900 (the lm-arith task) already answers every prompt right greedily; 500
    # (lm-arith-cold) stops on the climb out of the modular-addition plateau, right about half
    # the time. add2: see the lm-add2 task in benchmarks/suites.py
    warm_up(policy, tok, steps=warmup_steps, seed=0, task=task)
    before = score(policy, tok, task=task, exact=True)
    before_score = score(policy, tok, task=task)
    grpo = method in GRPO_FAMILY
    schedule, token = method_schedule(method)
    sampling = {} if temperature is None else {"temperature": temperature}
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        if grpo:
            from trl import GRPOConfig

            from ppobr_trl import GRPOBRTrainer

            ds = prompt_dataset(tok, 256, seed=seed, task=task).remove_columns(["input_ids"])
            cfg = GRPOConfig(output_dir=tmp, per_device_train_batch_size=BATCH // grpo_minibatches,
                             steps_per_generation=grpo_minibatches, num_generations=4,
                             max_completion_length=3, num_iterations=grpo_epochs,
                             max_steps=grpo_epochs * grpo_minibatches * iterations,
                             report_to="none", logging_steps=1, bf16=False, disable_tqdm=True,
                             learning_rate=3e-4, seed=seed, beta=0.0, save_strategy="no",
                             disable_dropout=disable_dropout,
                             **sampling, **GRPO_SETTINGS[method])
            trainer = GRPOBRTrainer(model=policy, reward_funcs=[grpo_reward(reward)], args=cfg,
                                    train_dataset=ds, processing_class=tok, epsilon=schedule,
                                    token_level=token, entropy_normaliser=entropy_normaliser)
        else:
            from trl.experimental.ppo import PPOConfig

            from ppobr_trl import PPOBRTrainer

            train = prompt_dataset(tok, 256, seed=seed, task=task).remove_columns(["prompt"])
            cfg = PPOConfig(output_dir=tmp, per_device_train_batch_size=BATCH, num_mini_batches=2,
                            num_ppo_epochs=4, total_episodes=BATCH * iterations, response_length=3,
                            stop_token="eos" if task == "add1" else None, learning_rate=3e-4,
                            kl_coef=0.02, report_to="none",
                            num_sample_generations=0, save_strategy="no", logging_steps=1, bf16=False,
                            seed=seed, disable_tqdm=True, **sampling)
            trainer = PPOBRTrainer(args=cfg, processing_class=tok, model=policy,
                                   ref_model=copy.deepcopy(policy),
                                   reward_model=RewardFunctionModel(reward, tok, prompts=train["input_ids"]),
                                   value_model=tiny_value_model(policy), train_dataset=train,
                                   epsilon=schedule, token_level=token,
                                   entropy_normaliser=entropy_normaliser)
        trainer.train()
        wall = time.time() - t0
        model = trainer.accelerator.unwrap_model(trainer.model)
        after = score(model if grpo else model.policy, tok, task=task, exact=True)
        after_score = score(model if grpo else model.policy, tok, task=task)
    logs = trainer.state.log_history
    rows = rows_from_logs(logs, grpo, t0)
    # GRPO logs every optimizer step, but only a generation step carries the batch's reward:
    # rows without a reward were dropped above, so one row = one generation batch, as for PPO
    # PPO-BR's own work (schedule updates, per-token thresholds), timed inside the trainer; TRL
    # logs no per-step wall time, so both are spread evenly over the rows and only sums are exact
    own = float(getattr(trainer, "ppobr_seconds", 0.0))
    for r in rows:
        r["time_s"] = wall * r["iteration"] / max(1, len(rows))
        r["steps_per_second"] = BATCH * len(rows) / wall
        r["schedule_time_s"] = own / max(1, len(rows))
    with open(out / "metrics.jsonl", "w") as fh:
        for r in rows:
            fh.write(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                 for k, v in r.items()}) + "\n")
    if grpo:
        with open(out / "optimizer_steps.jsonl", "w") as fh:
            for r in optimizer_steps(logs):
                fh.write(json.dumps(r) + "\n")
    result = {"method": method, "seed": seed, "task": task, "accuracy_before": before,
              "accuracy_after": after, "greedy_score_before": before_score, "greedy_score_after": after_score,
              "wall_s": wall, "ppobr_seconds": own, "iterations": len(rows)}
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.lm_task", description=__doc__.splitlines()[0])
    p.add_argument("--method", required=True, choices=METHODS)
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--run-dir", required=True)
    p.add_argument("--warmup-steps", type=int, default=900,
                   help="supervised warm-up steps before RL (greedy accuracy 1.0 at 900, 0.54 at 500)")
    p.add_argument("--temperature", type=float, default=None,
                   help="sampling temperature for both families (default: TRL's, 0.7 PPO / 1.0 GRPO)")
    p.add_argument("--grpo-epochs", type=int, default=2, help="GRPO's num_iterations over each batch")
    p.add_argument("--grpo-minibatches", type=int, default=1,
                   help="GRPO optimizer steps per pass over a batch (steps_per_generation)")
    p.add_argument("--task", default="add1", choices=("add1", "add2", "rlhf", "pretrained"),
                   help="add1: one-digit addition mod 10; add2: two-digit addition, graded credit; "
                        "rlhf: add2 against a learned reward model (benchmarks/rlhf_task.py); "
                        "pretrained: chat arithmetic on SmolLM2-135M-Instruct (benchmarks/lm_pretrained.py)")
    p.add_argument("--probe-every", type=int, default=10,
                   help="rlhf only: iterations between proxy / gold / KL probes")
    p.add_argument("--learning-rate", type=float, default=None,
                   help="rlhf only: both families' learning rate (default 3e-4, as the other tasks)")
    p.add_argument("--kl-coef", type=float, default=None,
                   help="rlhf only: PPO's KL coefficient (default 0.02, as the other tasks)")
    p.add_argument("--disable-dropout", action="store_true",
                   help="GRPO without dropout (TRL's PPO always disables it)")
    p.add_argument("--pad-vocab", type=int, default=0,
                   help="add this many unused tokens to the vocabulary (e.g. 32000 for a realistic log V)")
    p.add_argument("--entropy-normaliser", default="initial", choices=NORMALISERS,
                   help="PPO-BR's token-entropy normaliser: the first rollout's mean entropy, or log V")
    args = p.parse_args(argv)
    if args.task == "pretrained":
        from benchmarks.lm_pretrained import run as run_pretrained

        print(json.dumps(run_pretrained(args.method, args.iterations, args.seed, args.run_dir)))
        return 0
    if args.task == "rlhf":
        from benchmarks.rlhf_task import run as run_rlhf

        lr = 3e-4 if args.learning_rate is None else args.learning_rate
        kl = 0.02 if args.kl_coef is None else args.kl_coef
        print(json.dumps(run_rlhf(args.method, args.iterations, args.seed, args.run_dir,
                                  args.probe_every, learning_rate=lr, kl_coef=kl)))
        return 0
    if args.learning_rate is not None or args.kl_coef is not None:
        p.error("--learning-rate and --kl-coef are for --task rlhf only (the add tasks fix 3e-4 / 0.02)")
    print(json.dumps(run(args.method, args.iterations, args.seed, args.run_dir, args.warmup_steps,
                         args.temperature, args.grpo_epochs, args.grpo_minibatches, args.task,
                         args.disable_dropout, args.pad_vocab, args.entropy_normaliser)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
