"""RLHF end to end on CPU, no downloads: SFT -> preference pairs -> reward model -> PPO-BR (PPO, GRPO).

    python examples/rlhf_pipeline.py                  # scalar PPO-BR threshold in both trainers
    python examples/rlhf_pipeline.py --token-level    # one threshold per completion token
    python examples/rlhf_pipeline.py --schedule 0.2   # plain PPO / GRPO, for comparison

Needs TRL 1.12.x (``pip install 'ppobr[trl-ppo]'``) for the PPO half. Every model is built from a
config and every data set is generated (``ppobr_trl.rlhf_toy``):

1. a 2-layer GPT-2 warmed up with TRL's ``SFTTrainer`` on two-digit addition (``"07+38="`` ->
   ``"045"``);
2. synthetic preference pairs ranked by a hidden *gold* rule, the fraction of the three answer
   digits right (two corrupted answers per prompt; the one with more right digits is chosen);
3. a reward model (``GPT2ForSequenceClassification`` from the SFT model's backbone) trained on
   them with TRL's ``RewardTrainer``; its accuracy on held-out pairs is printed;
4. RL against the learned reward (the *proxy*): ``PPOBRTrainer`` with the reward model as its
   ``reward_model``, and ``GRPOBRTrainer`` with it among its ``reward_funcs``, each from the
   same SFT policy.

Before and after RL it prints the policy's proxy reward and gold score (4 sampled answers at
temperature 1 to each of 200 prompts never trained on) and the KL to the SFT policy. The learned
reward is imperfect, so optimising it hard lowers the gold score (see the lm-rlhf benchmark).
At the defaults here (learning rate 5e-5, PPO KL coefficient 0.1, short runs) both trainers
raise the proxy; over seeds 0-2 PPO's gold falls slightly (-0.018 +- 0.008) and GRPO's holds
(+0.000 +- 0.011): benchmarks/results/small-rlhf/pipeline/README.md.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time

import torch
import transformers
from trl import GRPOConfig
from trl.experimental.ppo import PPOConfig

from ppobr.schedules import parse_schedule
from ppobr_trl import GRPOBRTrainer, PPOBRTrainer
from ppobr_trl.rlhf_toy import (
    evaluate,
    pairwise_accuracy,
    preference_pairs,
    reward_model_from,
    sft_warm_up,
    train_reward_model,
)
from ppobr_trl.toy import char_tokenizer, prompt_dataset, sum_prompts, tiny_value_model


def show(name: str, row: dict[str, float]) -> str:
    return f"{name:<22} proxy {row['proxy']:+.3f}   gold {row['gold']:.3f}   KL to SFT {row.get('kl_ref', 0.0):.3f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--schedule", default="ppobr", help='e.g. "ppobr", "ppobr:lambda1=0.7", "0.2"')
    p.add_argument("--token-level", action="store_true")
    p.add_argument("--sft-steps", type=int, default=1000)
    p.add_argument("--pairs", type=int, default=16000, help="preference pairs for the reward model")
    p.add_argument("--ppo-iterations", type=int, default=100, help="PPO iterations of 16 responses")
    p.add_argument("--grpo-iterations", type=int, default=30, help="GRPO generation batches of 16")
    p.add_argument("--learning-rate", type=float, default=5e-5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report-to", default="none", metavar="TOOL",
                   help="transformers' report_to: none, wandb (pip install 'ppobr[track]'), tensorboard, all")
    args = p.parse_args()
    torch.set_num_threads(1)  # a tiny model: more threads only contend
    transformers.logging.set_verbosity_error()
    t0 = time.time()

    tok = char_tokenizer()
    sft, _ = sft_warm_up(tok, steps=args.sft_steps, seed=args.seed)
    reward_model, _ = train_reward_model(reward_model_from(sft), tok,
                                         preference_pairs(args.pairs, seed=args.seed + 1))
    accuracy = pairwise_accuracy(reward_model, tok, preference_pairs(500, seed=args.seed + 2))
    print(f"reward model: held-out pair accuracy {accuracy:.3f} (500 pairs never trained on)")
    held_out = [q for q, _ in sum_prompts(200, seed=12345)]
    print(show("SFT policy (before RL)", evaluate(sft, reward_model, tok, held_out, reference=sft)))
    rows: dict[str, dict[str, float]] = {}

    with tempfile.TemporaryDirectory() as out:
        train = prompt_dataset(tok, 256, seed=args.seed + 3, task="add2")
        policy = copy.deepcopy(sft)
        ppo = PPOBRTrainer(
            args=PPOConfig(output_dir=f"{out}/ppo", per_device_train_batch_size=16, num_mini_batches=2,
                           num_ppo_epochs=4, total_episodes=16 * args.ppo_iterations,
                           response_length=3, stop_token=None, temperature=1.0,
                           learning_rate=args.learning_rate, kl_coef=0.1, report_to=args.report_to,
                           num_sample_generations=0, save_strategy="no", bf16=False,
                           seed=args.seed, disable_tqdm=True),
            processing_class=tok, model=policy, ref_model=copy.deepcopy(sft),
            reward_model=reward_model, reward_processing_class=tok,
            value_model=tiny_value_model(sft), train_dataset=train.remove_columns(["prompt"]),
            epsilon=parse_schedule(args.schedule), token_level=args.token_level)
        ppo.remove_callback(transformers.PrinterCallback)
        ppo.train()
        rows["PPO + PPO-BR"] = evaluate(policy, reward_model, tok, held_out, reference=sft)

        policy = copy.deepcopy(sft)
        grpo = GRPOBRTrainer(
            model=policy, reward_funcs=[reward_model], reward_processing_classes=[tok],
            args=GRPOConfig(output_dir=f"{out}/grpo", per_device_train_batch_size=16,
                            num_generations=4, max_completion_length=3, num_iterations=2,
                            max_steps=2 * args.grpo_iterations, temperature=1.0, beta=0.0,
                            learning_rate=args.learning_rate, disable_dropout=True, report_to=args.report_to,
                            save_strategy="no", bf16=False, seed=args.seed, disable_tqdm=True),
            train_dataset=train.remove_columns(["input_ids"]), processing_class=tok,
            epsilon=parse_schedule(args.schedule), token_level=args.token_level)
        grpo.remove_callback(transformers.PrinterCallback)
        grpo.train()
        rows["GRPO + PPO-BR"] = evaluate(policy, reward_model, tok, held_out, reference=sft)

    for name, row in rows.items():
        print(show(f"{name} (after)", row))
    print(f"schedule {parse_schedule(args.schedule)!r}, token level: {args.token_level}; "
          f"{time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
