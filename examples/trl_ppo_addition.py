"""RLHF PPO with PPO-BR's adaptive clipping, end to end on CPU in about a minute and a half.

    python examples/trl_ppo_addition.py                 # scalar PPO-BR threshold
    python examples/trl_ppo_addition.py --token-level   # one threshold per response token
    python examples/trl_ppo_addition.py --schedule 0.2  # plain PPO, for comparison

Runs on any supported TRL (``pip install 'ppobr[trl]'`` or ``'ppobr[trl-ppo]'``): on TRL 1.12
PPOBRTrainer subclasses TRL's PPOTrainer, beyond it (TRL removed PPO in 1.13) it stands on
transformers + accelerate; the configuration is the same ``PPOBRConfig`` either way.
Two-digit addition with graded credit (``"07+38="`` -> ``"045"``, reward: the fraction of the
three answer digits right; ``ppobr_trl.toy``). A character tokenizer and a 2-layer GPT-2 are
built locally, warmed up (600 supervised steps), then fine-tuned with PPO against the reward
function. Printed before and after: the held-out score (mean reward of 4 sampled completions at
temperature 1, the quantity RL maximises, on 200 prompts never trained on) and greedy exact
accuracy on the same prompts, and the thresholds used.
"""

from __future__ import annotations

import argparse
import copy
import tempfile

import torch
import transformers

from ppobr.schedules import parse_schedule
from ppobr_trl import PPOBRConfig, PPOBRTrainer, RewardFunctionModel
from ppobr_trl.toy import char_tokenizer, prompt_dataset, score, sum_reward, tiny_gpt2, tiny_value_model, warm_up


def held_out(model, tok) -> tuple[float, float]:
    return (score(model, tok, task="add2", temperature=1.0, samples=4),
            score(model, tok, task="add2", exact=True))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--schedule", default="ppobr", help='e.g. "ppobr", "ppobr:lambda1=0.7", "0.2"')
    p.add_argument("--token-level", action="store_true")
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--warmup-steps", type=int, default=600)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report-to", default="none", metavar="TOOL",
                   help="transformers' report_to: none, wandb (pip install 'ppobr[track]'), tensorboard, all")
    args = p.parse_args()
    torch.set_num_threads(1)  # a tiny model: more threads only contend
    transformers.logging.set_verbosity_error()

    tok = char_tokenizer()
    # fixed-width answers: end-of-sequence is never sampled, every response is 3 tokens
    policy = tiny_gpt2(tok, seed=args.seed, suppress_eos=True)
    warm_up(policy, tok, steps=args.warmup_steps, seed=args.seed, task="add2")
    before = held_out(policy, tok)
    train = prompt_dataset(tok, 256, seed=args.seed + 1, task="add2").remove_columns(["prompt"])
    batch = 16
    with tempfile.TemporaryDirectory() as out:
        config = PPOBRConfig(
            output_dir=out, per_device_train_batch_size=batch, num_mini_batches=2,
            num_ppo_epochs=4, total_episodes=batch * args.iterations, response_length=3,
            stop_token=None, temperature=1.0, learning_rate=3e-4, kl_coef=0.02, report_to=args.report_to,
            num_sample_generations=0, save_strategy="no", logging_steps=10, bf16=False,
            seed=args.seed, disable_tqdm=True)
        trainer = PPOBRTrainer(
            args=config, processing_class=tok, model=policy, ref_model=copy.deepcopy(policy),
            reward_model=RewardFunctionModel(sum_reward, tok, prompts=train["input_ids"]),
            value_model=tiny_value_model(policy), train_dataset=train,
            epsilon=parse_schedule(args.schedule), token_level=args.token_level)
        trainer.remove_callback(transformers.PrinterCallback)  # no per-step dicts: the summary is below
        trainer.train()
    after = held_out(trainer.accelerator.unwrap_model(trainer.model).policy, tok)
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
