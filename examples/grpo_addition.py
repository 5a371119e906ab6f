"""TRL GRPO with PPO-BR driving GRPO's clip range, end to end on CPU in about a minute.

    python examples/grpo_addition.py                 # GRPO + PPO-BR (scalar threshold)
    python examples/grpo_addition.py --token-level   # one threshold per completion token
    python examples/grpo_addition.py --schedule 0.2  # plain GRPO, for comparison

Two-digit addition with graded credit (``"07+38="`` -> ``"045"``, reward: the fraction of the
three answer digits right; ``ppobr_trl.toy``), the same task and reward function as
examples/trl_ppo_addition.py. A 2-layer GPT-2 built locally is warmed up on 600 supervised
steps, then trained with GRPO. Printed before and after: the held-out score (mean reward of 4
sampled completions at temperature 1, the quantity RL maximises, on 200 prompts never trained
on) and greedy exact accuracy on the same prompts. ``num_iterations=2`` reuses each generation
batch twice, so the ratio leaves 1 and the clip range matters (with one iteration GRPO is
on-policy and clipping never acts: GRPOBRTrainer warns).
"""

from __future__ import annotations

import argparse
import tempfile

import torch
import transformers
from trl import GRPOConfig

from ppobr.schedules import parse_schedule
from ppobr_trl import GRPOBRTrainer, grpo_reward
from ppobr_trl.toy import char_tokenizer, prompt_dataset, score, sum_reward, tiny_gpt2, warm_up


def held_out(model, tok) -> tuple[float, float]:
    return (score(model, tok, task="add2", temperature=1.0, samples=4),
            score(model, tok, task="add2", exact=True))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--schedule", default="ppobr", help='e.g. "ppobr", "ppobr:window=5", "0.2"')
    p.add_argument("--token-level", action="store_true")
    p.add_argument("--steps", type=int, default=600, help="optimizer steps (2 per generation batch)")
    p.add_argument("--warmup-steps", type=int, default=600)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report-to", default="none", metavar="TOOL",
                   help="transformers' report_to: none, wandb (pip install 'ppobr[track]'), tensorboard, all")
    args = p.parse_args()
    torch.set_num_threads(1)  # a tiny model: more threads only contend
    transformers.logging.set_verbosity_error()

    tok = char_tokenizer()
    # fixed-width answers: end-of-sequence is never sampled, every completion is 3 tokens
    policy = tiny_gpt2(tok, seed=args.seed, suppress_eos=True)
    warm_up(policy, tok, steps=args.warmup_steps, seed=args.seed, task="add2")
    before = held_out(policy, tok)
    train = prompt_dataset(tok, 512, seed=args.seed + 1, task="add2").remove_columns(["input_ids"])
    with tempfile.TemporaryDirectory() as out:
        config = GRPOConfig(
            output_dir=out, per_device_train_batch_size=16, num_generations=4,
            max_completion_length=3, num_iterations=2, max_steps=args.steps, learning_rate=3e-4,
            temperature=1.0, beta=0.0, report_to=args.report_to, logging_steps=10, save_strategy="no",
            bf16=False, seed=args.seed, disable_tqdm=True,
            # TRL's GRPO keeps dropout by default: then even the unchanged policy's ratio is not 1
            # and the clip acts on noise (TRL's PPO always disables it)
            disable_dropout=True)
        trainer = GRPOBRTrainer(
            model=policy, reward_funcs=[grpo_reward(sum_reward)], args=config,
            train_dataset=train, processing_class=tok,
            epsilon=parse_schedule(args.schedule), token_level=args.token_level)
        trainer.remove_callback(transformers.PrinterCallback)  # no per-step dicts: the summary is below
        trainer.train()
    after = held_out(trainer.model, tok)
    logs = trainer.state.log_history
    key = "epsilon_mean" if args.token_level else "epsilon"
    eps = [h[key] for h in logs if key in h]
    print(f"schedule {trainer.schedule!r}, token level: {args.token_level}")
    print(f"threshold ({key}) over training: first {eps[0]:.3f}, min {min(eps):.3f}, "
          f"max {max(eps):.3f}, last {eps[-1]:.3f}")
    print(f"held-out score (sampled, T=1, 200 fresh prompts x 4): before {before[0]:.3f}, after {after[0]:.3f}")
    print(f"greedy exact accuracy on the same prompts:            before {before[1]:.3f}, after {after[1]:.3f}")


if __name__ == "__main__":
    main()
