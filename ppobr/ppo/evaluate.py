"""Loading a trained policy, ``predict``, and evaluation episodes."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ppobr.checkpoint import CheckpointError, load_checkpoint, upgrade_checkpoint
from ppobr.devices import resolve_device
from ppobr.normalize import ObsNormalizer
from ppobr.ppo.config import PPOConfig
from ppobr.ppo.envs import is_atari, make_env
from ppobr.ppo.networks import build_actor_critic

__all__ = ["Policy", "load_policy", "evaluate_run"]


class Policy:
    """A trained actor: ``predict(obs)`` maps raw env observations to env actions."""

    def __init__(self, net: torch.nn.Module, config: PPOConfig, obs_space: spaces.Box,
                 action_space: spaces.Space, obs_norm: ObsNormalizer | None) -> None:
        self.net = net.eval()
        self.config = config
        self.observation_space = obs_space
        self.action_space = action_space
        self.obs_norm = obs_norm

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Action(s) for one observation or a batch; Box actions are clipped to the bounds."""
        obs = np.asarray(obs)
        single = obs.shape == self.observation_space.shape
        batch = obs[None] if single else obs
        if self.obs_norm is not None:
            batch = self.obs_norm(batch)
        elif not is_atari(self.config.env):
            batch = batch.astype(np.float32)
        dev = next(self.net.parameters()).device
        with torch.no_grad():
            act = self.net.act(torch.from_numpy(np.ascontiguousarray(batch)).to(dev), deterministic).cpu().numpy()
        if isinstance(self.action_space, spaces.Box):
            act = np.clip(act, self.action_space.low, self.action_space.high)
        return act[0] if single else act


def _checkpoint_path(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p / "checkpoints" / "latest.pt" if p.is_dir() else p


def load_policy(path: str | os.PathLike[str], device: str = "auto") -> Policy:
    """Load the policy from a run directory or a checkpoint file, onto ``device`` (a checkpoint
    holds CPU tensors, so any device works; ``auto``: the CPU, fastest one step at a time)."""
    ckpt_path = _checkpoint_path(path)
    ckpt = upgrade_checkpoint(load_checkpoint(ckpt_path))
    if ckpt.get("kind") != "ppo":
        raise CheckpointError(f"{ckpt_path} is not a single-agent ppobr checkpoint")
    cfg = PPOConfig.from_dict(ckpt["config"])
    env = make_env(cfg.env, cfg.env_kwargs_dict(), sticky_actions=cfg.sticky_actions)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    net = build_actor_critic(obs_space, act_space, atari=is_atari(cfg.env), hidden=tuple(cfg.hidden_sizes))
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{ckpt_path}: network weights do not fit ({str(exc).splitlines()[0]})") from None
    obs_norm = None
    if ckpt["extra"].get("obs_norm"):
        obs_norm = ObsNormalizer(obs_space.shape, cfg.obs_clip)
        obs_norm.load_state_dict(ckpt["extra"]["obs_norm"])
    return Policy(net.to(resolve_device(device, wants_accelerator=False)), cfg, obs_space, act_space, obs_norm)


def evaluate_policy(policy: Policy, episodes: int, seed: int, deterministic: bool = True,
                    video: str | None = None) -> list[float]:
    cfg = policy.config
    env = make_env(cfg.env, cfg.env_kwargs_dict(), render_mode="rgb_array" if video else None,
                   sticky_actions=cfg.sticky_actions)
    if video:
        from gymnasium.wrappers import RecordVideo

        env = RecordVideo(env, video, episode_trigger=lambda _: True, disable_logger=True)
    returns = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            done, total = False, 0.0
            while not done:
                obs, r, term, trunc, info = env.step(policy.predict(obs, deterministic))
                total += float(r)
                done = term or trunc
                if done and "episode" in info:
                    total = float(info["episode"]["r"])  # raw game return (Atari: all lives)
            returns.append(total)
    finally:
        env.close()
    return returns


def evaluate_run(run_dir: str, episodes: int = 10, video: str | None = None, seed: int = 10_000,
                 deterministic: bool = True, device: str = "auto") -> dict[str, Any]:
    policy = load_policy(run_dir, device)
    returns = evaluate_policy(policy, episodes, seed, deterministic, video)
    return {
        "env": policy.config.env,
        "episodes": episodes,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": returns,
        "deterministic": deterministic,
    }
