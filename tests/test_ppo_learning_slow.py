"""Longer learning checks (minutes each): ``python -m pytest -m slow``."""

from __future__ import annotations

import pytest

from ppobr.ppo import PPOConfig, PPOTrainer

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("schedule", ["constant", "ppobr"])
def test_cartpole_500k_solves(tmp_path, schedule):
    t = PPOTrainer(PPOConfig(env="CartPole-v1", schedule=schedule, seed=1, total_timesteps=500_000,
                             run_dir=str(tmp_path / schedule), progress=False, tensorboard=False))
    rows = t.train()
    assert rows[-1]["episode_return_last100"] >= 475


@pytest.mark.parametrize("schedule", ["constant", "ppobr"])
def test_hopper_300k_learns_to_hop(tmp_path, schedule):
    t = PPOTrainer(PPOConfig(env="Hopper-v5", schedule=schedule, seed=1, total_timesteps=300_000,
                             run_dir=str(tmp_path / schedule), progress=False, tensorboard=False))
    rows = t.train()
    assert rows[-1]["episode_return_last100"] >= 800


def test_lunarlander_400k_improves(tmp_path):
    t = PPOTrainer(PPOConfig(env="LunarLander-v3", seed=1, total_timesteps=400_000,
                             run_dir=str(tmp_path / "ll"), progress=False, tensorboard=False))
    rows = t.train()
    first = next(r["episode_return_last100"] for r in rows if r["episode_return_last100"] is not None)
    assert rows[-1]["episode_return_last100"] > first + 100
