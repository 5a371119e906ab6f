"""Stable-Baselines3 PPO with PPO-BR's adaptive clip range: the whole change is one callback.

    python examples/sb3_cartpole.py                    # CartPole-v1, 50k steps (~1-2 min)
    python examples/sb3_cartpole.py --env Hopper-v5 --steps 100000

Prints the last-100-episode mean return and the thresholds the callback installed. The
threshold is also in SB3's logger as ``train/epsilon`` (shown with ``verbose=1``).
"""

from __future__ import annotations

import argparse
import statistics

import torch
from stable_baselines3 import PPO

from ppobr import PPOBRSchedule
from ppobr_sb3 import PPOBRCallback


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)

    # --- the few lines a user writes -------------------------------------------------------
    model = PPO("MlpPolicy", args.env, seed=args.seed, device="cpu")
    callback = PPOBRCallback(PPOBRSchedule(eps0=0.2, lambda1=0.5, lambda2=0.3, window=10))
    model.learn(args.steps, callback=callback)
    # ----------------------------------------------------------------------------------------

    returns = [ep["r"] for ep in model.ep_info_buffer]
    eps = callback.history
    print(f"{args.env}, {args.steps} steps, seed {args.seed}: last-100-episode mean return "
          f"{statistics.fmean(returns):.1f}")
    print(f"clip range per PPO update: first {eps[1]:.3f}, min {min(eps[1:]):.3f}, "
          f"max {max(eps[1:]):.3f}, last {eps[-1]:.3f} ({len(eps) - 1} updates)")


if __name__ == "__main__":
    main()
