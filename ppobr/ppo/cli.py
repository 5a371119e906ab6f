"""``ppobr train``: the single-agent trainer's command line, generated from :class:`PPOConfig`."""

from __future__ import annotations

from collections.abc import Sequence

from ppobr.config import cli_config
from ppobr.ppo.config import PPOConfig


def train_main(argv: Sequence[str]) -> int:
    config = cli_config(PPOConfig, argv, prog="ppobr train",
                        description="Train PPO / PPO-BR on a Gymnasium environment.")
    from ppobr.ppo.trainer import PPOTrainer

    trainer = PPOTrainer(config)
    try:
        rows = trainer.train()
    finally:
        trainer.close()
    last = [r["episode_return_last100"] for r in rows if r.get("episode_return_last100") is not None]
    ret = f"{last[-1]:.1f}" if last else "n/a"
    print(f"done: {trainer.global_step} steps, mean return of the last 100 episodes {ret}; "
          f"run directory {trainer.run.path}")
    return 0
