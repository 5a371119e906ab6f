"""Env-family presets, as data: the one place a family's defaults and env-specific rules live.

A trainer fills every config field left at ``None`` from its family's row (CleanRL's defaults for
the single-agent families), then applies the rules of :data:`ENV_RULES` whose prefix matches the
env; the resolved config, with ``schedule_defaults``, is what ``config.json`` records. Adding a
family is one row here and one family object: an ``EnvFamily`` in ``ppobr.families`` for
single-agent envs (which envs, which row, its preprocessing and network), a ``MARLFamily`` in
``ppobr.marl.families`` for multi-agent ones (which env modules, which row).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["PRESETS", "FAMILIES", "MARL_PRESETS", "MARL_FAMILIES", "EnvRule", "ENV_RULES",
           "env_rules"]

PRESETS: dict[str, dict[str, Any]] = {
    # CleanRL ppo.py
    "classic": dict(total_timesteps=500_000, num_envs=4, num_steps=128, learning_rate=2.5e-4,
                    update_epochs=4, num_minibatches=4, clip_coef=0.2, ent_coef=0.01,
                    gamma=0.99, gae_lambda=0.95, normalize_obs=False, normalize_reward=False,
                    clip_vloss=True),
    # LunarLander-style discrete Box2D: longer horizon and bigger batches (rl-zoo's settings).
    # No value clipping: with unscaled returns of +-100, a value that may move only clip_coef
    # per iteration never catches up (explained variance stayed at 0 over 200k steps).
    "box2d": dict(total_timesteps=1_000_000, num_envs=8, num_steps=256, learning_rate=3e-4,
                  update_epochs=4, num_minibatches=8, clip_coef=0.2, ent_coef=0.01,
                  gamma=0.999, gae_lambda=0.98, normalize_obs=False, normalize_reward=False,
                  clip_vloss=False),
    # CleanRL ppo_continuous_action.py
    "mujoco": dict(total_timesteps=1_000_000, num_envs=1, num_steps=2048, learning_rate=3e-4,
                   update_epochs=10, num_minibatches=32, clip_coef=0.2, ent_coef=0.0,
                   gamma=0.99, gae_lambda=0.95, normalize_obs=True, normalize_reward=True,
                   clip_vloss=True),
    # CleanRL ppo_atari.py, the setting behind its Pong figure: no sticky actions
    # (repeat_action_probability 0; --sticky-actions gives ALE v5's 0.25)
    "atari": dict(total_timesteps=10_000_000, num_envs=8, num_steps=128, learning_rate=2.5e-4,
                  update_epochs=4, num_minibatches=4, clip_coef=0.1, ent_coef=0.01,
                  gamma=0.99, gae_lambda=0.95, normalize_obs=False, normalize_reward=False,
                  clip_vloss=True),
}
FAMILIES = tuple(PRESETS)


@dataclass(frozen=True)
class EnvRule:
    """Settings for the envs whose id starts with ``prefix``, on top of their family's preset."""

    prefix: str
    schedule_defaults: dict[str, Any] = field(default_factory=dict)
    """Parameters every registry schedule that takes them gets unless --schedule sets them."""
    why: str = ""


ENV_RULES: tuple[EnvRule, ...] = (
    EnvRule("LunarLander", {"lambda1": 0.7}, "the paper's Appendix A setting for LunarLander"),
)


def env_rules(env: str) -> list[EnvRule]:
    return [r for r in ENV_RULES if env.startswith(r.prefix)]


# the rows of the multi-agent families (ppobr.marl.families: one per package an env comes from).
# The shared settings are MAPPO-style (8 envs x 128 steps, lr 7e-4, 4 epochs x 4 minibatches,
# entropy 0.01); MPE's 25-step episodes use gamma 0.95, the setting of every committed
# simple_spread run. An MPE env's reset(seed) rebuilds its whole world from the seed, so an
# episode replays exactly without a new env instance per episode (which costs MPE ~1 ms, 13% of
# a simple_spread training step); other families keep the safe default (KAZ keeps its zombie
# spawn timer across resets).
_MARL_BASE = dict(num_envs=8, num_steps=128, learning_rate=7e-4, update_epochs=4,
                  num_minibatches=4, ent_coef=0.01, gamma=0.99, gae_lambda=0.95, clip_coef=0.2,
                  fresh_env_per_episode=True)
MARL_PRESETS: dict[str, dict[str, Any]] = {
    "mpe": {**_MARL_BASE, "gamma": 0.95, "fresh_env_per_episode": False},
    "sisl": dict(_MARL_BASE),
    "butterfly": dict(_MARL_BASE),
    "default": dict(_MARL_BASE),
}
MARL_FAMILIES = tuple(MARL_PRESETS)
