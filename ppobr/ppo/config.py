"""Configuration of the single-agent trainer: one dataclass, per-family presets.

Fields left at ``None`` are filled from the preset of the env's family (CleanRL's defaults):
``classic`` (classic control), ``box2d`` (discrete Box2D, e.g. LunarLander), ``mujoco``
(continuous control, also used for continuous Box2D), ``atari``. Everything is overridable.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = ["PPOConfig", "PRESETS", "FAMILIES"]

FAMILIES = ("classic", "box2d", "mujoco", "atari")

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
    # CleanRL ppo_atari.py
    "atari": dict(total_timesteps=10_000_000, num_envs=8, num_steps=128, learning_rate=2.5e-4,
                  update_epochs=4, num_minibatches=4, clip_coef=0.1, ent_coef=0.01,
                  gamma=0.99, gae_lambda=0.95, normalize_obs=False, normalize_reward=False,
                  clip_vloss=True),
}


@dataclass
class PPOConfig:
    """PPO / PPO-BR on a Gymnasium environment."""

    env: str = "CartPole-v1"
    """Gymnasium env id (ALE ids like ALE/Pong-v5 need the atari extra)."""
    schedule: str = "ppobr"
    """Clip-threshold schedule: ppobr|constant|entropy|reward|anneal, optionally with
    parameters (ppobr:lambda1=0.7,contraction=progress), a number for a constant, or kl for
    the KL-PPO baseline (adaptive KL penalty, no clipping)."""
    total_timesteps: int | None = None
    """Environment steps to train for (preset: 500k classic, 1M box2d/mujoco, 10M atari)."""
    seed: int = 1
    """Seed of torch, numpy and the environments."""
    run_dir: str | None = None
    """Where config.json, metrics.jsonl, TensorBoard events and checkpoints go
    (default runs/<env>__<schedule>__<seed>__<time>)."""
    resume: bool = False
    """Continue the run in --run-dir from its last checkpoint (same config required)."""
    preset: Literal["auto", "classic", "box2d", "mujoco", "atari"] = "auto"
    """Which family defaults to use; auto picks from the env."""
    env_kwargs: str = "{}"
    """JSON object of keyword arguments for gymnasium.make, e.g. '{"continuous": true}'."""

    num_envs: int | None = None
    """Parallel env copies (stepped in one process)."""
    num_steps: int | None = None
    """Steps per env copy per PPO iteration (rollout length)."""
    learning_rate: float | None = None
    """Adam learning rate."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over training."""
    gamma: float | None = None
    """Discount factor."""
    gae_lambda: float | None = None
    """GAE lambda."""
    num_minibatches: int | None = None
    """Minibatches per epoch."""
    update_epochs: int | None = None
    """Epochs over each rollout."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    clip_coef: float | None = None
    """Base clip threshold eps0 (also the value-clipping range)."""
    clip_vloss: bool | None = None
    """Clip the value loss around the rollout's values (preset: on, except box2d)."""
    ent_coef: float | None = None
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    target_kl: float | None = None
    """Stop an iteration's epochs early when approx KL exceeds this (None: never)."""
    kl_target: float = 0.01
    """KL-PPO only: the target KL of the adaptive penalty."""
    kl_beta: float = 1.0
    """KL-PPO only: initial penalty coefficient."""
    normalize_obs: bool | None = None
    """Running mean/std observation normalisation (preset: on for mujoco)."""
    normalize_reward: bool | None = None
    """Scale rewards by the std of the discounted return (preset: on for mujoco)."""
    obs_clip: float = 10.0
    """Clip normalised observations to [-obs_clip, obs_clip]."""
    reward_clip: float = 10.0
    """Clip scaled rewards to [-reward_clip, reward_clip]."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of the MLP actor and critic (separate networks)."""
    checkpoint_every: int = 10
    """Write checkpoints/latest.pt every this many iterations (and at the end)."""
    tensorboard: bool = True
    """Write TensorBoard event files into the run directory."""
    progress: bool = True
    """Show a progress bar."""
    torch_threads: int = 1
    """torch intra-op threads (1 is fastest for small networks)."""
    kind: str = field(default="ppo", repr=False)
    """(internal) run kind stored in config.json."""

    # ---- resolution -------------------------------------------------------------------
    def resolved(self, family: str) -> PPOConfig:
        """A copy with every None filled from ``family``'s preset, validated."""
        if family not in PRESETS:
            raise ValueError(f"preset={family!r} is unknown; choose one of {FAMILIES}")
        preset = PRESETS[family]
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key, val in preset.items():
            if values[key] is None:
                values[key] = val
        values["preset"] = family
        if values["run_dir"] is None:
            if values["resume"]:
                raise ValueError("--resume needs --run-dir (the run directory to continue)")
            # CleanRL-style unique name, so running the same command twice never collides
            sched = values["schedule"].split(":")[0].replace("/", "_")
            stamp = time.strftime("%Y%m%d-%H%M%S")
            values["run_dir"] = f"runs/{values['env'].replace('/', '_')}__{sched}__{values['seed']}__{stamp}"
        out = PPOConfig(**values)
        out.validate()
        return out

    def validate(self) -> None:
        def need(cond: bool, name: str, allowed: str) -> None:
            if not cond:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: it must be {allowed}")

        for name in ("total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs",
                     "checkpoint_every", "torch_threads"):
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "an integer >= 1")
        for name in ("learning_rate", "clip_coef", "obs_clip", "reward_clip", "kl_target", "kl_beta",
                     "max_grad_norm"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, name, "a finite number > 0")
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            need(0.0 <= v <= 1.0, name, "in [0, 1]")
        for name in ("ent_coef", "vf_coef"):
            v = getattr(self, name)
            need(math.isfinite(v) and v >= 0, name, "a finite number >= 0")
        if self.target_kl is not None:
            need(math.isfinite(self.target_kl) and self.target_kl > 0, "target_kl", "None or > 0")
        need(len(self.hidden_sizes) >= 1 and all(h >= 1 for h in self.hidden_sizes),
             "hidden_sizes", "one or more positive layer widths")
        batch = self.num_envs * self.num_steps
        if batch % self.num_minibatches != 0:
            raise ValueError(
                f"inconsistent batch settings: num_envs * num_steps = {self.num_envs} * "
                f"{self.num_steps} = {batch} is not divisible by num_minibatches="
                f"{self.num_minibatches}; change one so the minibatches are equal"
            )
        if batch // self.num_minibatches < 2:
            raise ValueError(
                f"inconsistent batch settings: minibatch size {batch // self.num_minibatches} "
                "is below 2 (advantage normalisation needs at least 2 samples); use fewer minibatches"
            )
        if self.total_timesteps < batch:
            raise ValueError(
                f"total_timesteps={self.total_timesteps} is smaller than one rollout "
                f"(num_envs * num_steps = {batch}); raise it or shorten the rollout"
            )
        self.env_kwargs_dict()  # raises on bad JSON

    def env_kwargs_dict(self) -> dict[str, Any]:
        try:
            kw = json.loads(self.env_kwargs)
        except json.JSONDecodeError as exc:
            raise ValueError(f"env_kwargs={self.env_kwargs!r} is not valid JSON ({exc.msg})") from None
        if not isinstance(kw, dict):
            raise ValueError(f"env_kwargs={self.env_kwargs!r} must be a JSON object")
        return kw

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps  # type: ignore[operator]

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches  # type: ignore[operator]

    @property
    def num_iterations(self) -> int:
        return self.total_timesteps // self.batch_size  # type: ignore[operator]

    @property
    def uses_kl_penalty(self) -> bool:
        return self.schedule.strip().lower() in ("kl", "klppo", "kl-ppo")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PPOConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")
        d = dict(d)
        if "hidden_sizes" in d:
            d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)
