"""TRL GRPO with PPO-BR driving GRPO's clip range, end to end on CPU in about a minute.

    python examples/grpo_addition.py                 # GRPO + PPO-BR (scalar threshold)
    python examples/grpo_addition.py --token-level   # one threshold per completion token
    python examples/grpo_addition.py --schedule 0.2  # plain GRPO, for comparison

Same toy task and reward function as examples/trl_ppo_addition.py (one digit addition mod 10;
the reward is a plain Python function shared with PPO through ppobr_trl.grpo_reward).
``num_iterations=2`` reuses each generation batch twice, so the ratio leaves 1 and the clip
range matters (with one iteration GRPO is on-policy and clipping never acts).
"""

from __future__ import annotations

import argparse
import tempfile

import torch
import transformers
from trl import GRPOConfig

from ppobr.schedules import parse_schedule
from ppobr_trl import GRPOBRTrainer, grpo_reward
from ppobr_trl.toy import accuracy, addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, warm_up


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--schedule", default="ppobr", help='e.g. "ppobr", "ppobr:window=5", "0.2"')
    p.add_argument("--token-level", action="store_true")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--warmup-steps", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(2)
    transformers.logging.set_verbosity_error()

    tok = char_tokenizer()
    policy = tiny_gpt2(tok, seed=args.seed)
    warm_up(policy, tok, steps=args.warmup_steps, seed=args.seed)
    before = accuracy(policy, tok)
    train = prompt_dataset(tok, 512, seed=args.seed).remove_columns(["input_ids"])
    with tempfile.TemporaryDirectory() as out:
        config = GRPOConfig(
            output_dir=out, per_device_train_batch_size=16, num_generations=8,
            max_completion_length=3, num_iterations=2, max_steps=args.steps, learning_rate=3e-4,
            beta=0.0, report_to="none", logging_steps=10, save_strategy="no", bf16=False,
            seed=args.seed, disable_tqdm=True)
        trainer = GRPOBRTrainer(
            model=policy, reward_funcs=[grpo_reward(addition_reward)], args=config,
            train_dataset=train, processing_class=tok,
            epsilon=parse_schedule(args.schedule), token_level=args.token_level)
        trainer.train()
    after = accuracy(trainer.model, tok)
    logs = trainer.state.log_history
    key = "epsilon_mean" if args.token_level else "epsilon"
    eps = [h[key] for h in logs if key in h]
    print(f"schedule {trainer.schedule!r}, token level: {args.token_level}")
    print(f"threshold ({key}) over training: first {eps[0]:.3f}, min {min(eps):.3f}, "
          f"max {max(eps):.3f}, last {eps[-1]:.3f}")
    rewards = [h["reward"] for h in logs if "reward" in h]
    print(f"mean reward: first logged {rewards[0]:.2f}, last logged {rewards[-1]:.2f}")
    print(f"greedy accuracy on 200 fresh prompts: before {before:.2f}, after {after:.2f}")


if __name__ == "__main__":
    main()
