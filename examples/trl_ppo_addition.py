"""TRL PPO with PPO-BR's adaptive clipping, end to end on CPU in about a minute.

    python examples/trl_ppo_addition.py                 # scalar PPO-BR threshold
    python examples/trl_ppo_addition.py --token-level   # one threshold per response token
    python examples/trl_ppo_addition.py --schedule 0.2  # plain PPO, for comparison

A character tokenizer and a 2-layer GPT-2 are built locally, warmed up (500 supervised steps) on generated "a+b=c"
lines, then fine-tuned with PPO against a programmatic reward (1 for the
right digit mod 10). Prints greedy accuracy before and after, and the thresholds used.
"""

from __future__ import annotations

import argparse
import copy
import tempfile

import torch
import transformers
from trl.experimental.ppo import PPOConfig

from ppobr.schedules import parse_schedule
from ppobr_trl import PPOBRTrainer, RewardFunctionModel
from ppobr_trl.toy import (accuracy, addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2,
                           tiny_value_model, warm_up)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--schedule", default="ppobr", help='e.g. "ppobr", "ppobr:lambda1=0.7", "0.2"')
    p.add_argument("--token-level", action="store_true")
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--warmup-steps", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(2)
    transformers.logging.set_verbosity_error()

    tok = char_tokenizer()
    policy = tiny_gpt2(tok, seed=args.seed)
    warm_up(policy, tok, steps=args.warmup_steps, seed=args.seed)
    before = accuracy(policy, tok)
    train = prompt_dataset(tok, 256, seed=args.seed).remove_columns(["prompt"])
    batch = 16
    with tempfile.TemporaryDirectory() as out:
        config = PPOConfig(
            output_dir=out, per_device_train_batch_size=batch, num_mini_batches=2,
            num_ppo_epochs=4, total_episodes=batch * args.iterations, response_length=3,
            stop_token="eos", learning_rate=3e-4, kl_coef=0.02, report_to="none",
            num_sample_generations=0, save_strategy="no", logging_steps=10, bf16=False,
            seed=args.seed, disable_tqdm=True)
        trainer = PPOBRTrainer(
            args=config, processing_class=tok, model=policy, ref_model=copy.deepcopy(policy),
            reward_model=RewardFunctionModel(addition_reward, tok, prompts=train["input_ids"]),
            value_model=tiny_value_model(policy), train_dataset=train,
            epsilon=parse_schedule(args.schedule), token_level=args.token_level)
        trainer.train()
    after = accuracy(trainer.accelerator.unwrap_model(trainer.model).policy, tok)
    logs = trainer.state.log_history
    key = "epsilon_mean" if args.token_level else "epsilon"
    eps = [h[key] for h in logs if key in h]
    print(f"schedule {trainer.schedule!r}, token level: {args.token_level}")
    print(f"threshold ({key}) over training: first {eps[0]:.3f}, min {min(eps):.3f}, "
          f"max {max(eps):.3f}, last {eps[-1]:.3f}")
    scores = [h["objective/scores"] for h in logs if "objective/scores" in h]
    print(f"mean rollout score: first 10 iterations {sum(scores[:10]) / 10:.2f}, "
          f"last 10 {sum(scores[-10:]) / 10:.2f}")
    print(f"greedy accuracy on 200 fresh prompts: before {before:.2f}, after {after:.2f}")


if __name__ == "__main__":
    main()
