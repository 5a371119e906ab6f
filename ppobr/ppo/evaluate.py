"""Loading a trained policy, ``predict``, and evaluation episodes."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ppobr.checkpoint import CheckpointError, load_checkpoint, upgrade_checkpoint
from ppobr.devices import resolve_device
from ppobr.families import EnvFamily
from ppobr.normalize import ObsNormalizer
from ppobr.policy_folder import is_policy_folder, read_policy_folder
from ppobr.ppo.config import PPOConfig
from ppobr.ppo.envs import EnvSource, check_spaces, env_family, env_family_of, env_source
from ppobr.ppo.networks import build_network, load_policy_factory
from ppobr.spaces import SpacePlan

__all__ = ["Policy", "load_policy", "evaluate_run"]


class Policy:
    """A trained actor: ``predict(obs)`` maps raw env observations to env actions."""

    def __init__(self, net: torch.nn.Module, config: PPOConfig, obs_space: spaces.Box,
                 action_space: spaces.Space, obs_norm: ObsNormalizer | None,
                 env_source: EnvSource | None = None, plan: SpacePlan | None = None,
                 family: EnvFamily | None = None) -> None:
        self.net = net.eval()
        self.plan = plan
        """What the spaces built (:class:`ppobr.spaces.SpacePlan`); None: a flat Box observation."""
        self.config = config
        self.env_source = env_source
        """What builds the run's env (its name, or the factory it was trained with)."""
        self.family = family
        """The env's family (:class:`ppobr.families.EnvFamily`); None: stored as the spaces say."""
        self.observation_space = obs_space
        self.action_space = action_space
        self.obs_norm = obs_norm
        self._state: torch.Tensor | None = None
        """A recurrent policy's state (``--policy lstm``) between calls of :meth:`predict`."""

    def reset(self) -> None:
        """Forget a recurrent policy's state: call it when an episode starts (a new ``reset()``
        of the env). Nothing to forget for the other networks."""
        self._state = None

    def _act(self, x: torch.Tensor, deterministic: bool) -> torch.Tensor:
        if not getattr(self.net, "recurrent", False):
            return self.net.act(x, deterministic)
        n = x.shape[0]
        starts = torch.zeros(n, device=x.device)
        if self._state is None or self._state.shape[1] != n:  # a new episode: a zero state
            self._state, starts = self.net.initial_state(n, x.device), torch.ones(n, device=x.device)
        actions, _, _, _, self._state = self.net.act_value_recurrent(x, self._state, starts, deterministic)
        return actions

    def predict(self, obs: Any, deterministic: bool = True, action_masks: Any = None,
                episode_start: bool = False) -> Any:
        """Action(s) for one observation or a batch; Box actions are clipped to the bounds. An
        env whose mask comes from its ``action_masks()`` method passes it as ``action_masks``.
        A recurrent policy keeps its state from call to call: ``episode_start=True`` (or
        :meth:`reset`) starts it afresh for an observation that begins an episode."""
        if episode_start:
            self.reset()
        raw = self.family is not None and self.family.obs_dtype is not None  # stored as they come (Atari frames)
        if self.plan is not None and not self.plan.builtin_mlp and not raw:
            return self._predict_stored(obs, deterministic, action_masks)
        obs = np.asarray(obs)
        single = obs.shape == self.observation_space.shape
        batch = obs[None] if single else obs
        if self.obs_norm is not None:
            batch = self.obs_norm(batch)
        elif not raw:
            batch = batch.astype(np.float32)
        dev = next(self.net.parameters()).device
        with torch.no_grad():
            act = self._act(torch.from_numpy(np.ascontiguousarray(batch)).to(dev), deterministic).cpu().numpy()
        if isinstance(self.action_space, spaces.Box):
            act = np.clip(act, self.action_space.low, self.action_space.high)
        return act[0] if single else act

    def _predict_stored(self, obs: Any, deterministic: bool, action_masks: Any) -> Any:
        """``predict`` for any other space: a raw observation (a dict, a tuple, an index) is
        packed as the training envs' wrapper packs it, and gets the env's own action; an
        already packed one (the wrapped env of :func:`evaluate_policy`) gets the stored action."""
        layout, dist = self.plan.layout, self.plan.actions
        packed = isinstance(obs, np.ndarray) and layout.packed and obs.shape[-1:] == layout.store_shape
        if packed or not layout.packed:
            arr = np.asarray(obs)
            single = arr.shape == layout.store_shape
            batch = arr[None] if single else arr
        else:
            single, batch = True, layout.pack(obs, action_masks)[None]
        batch = np.array(batch, layout.store_dtype, copy=True)
        if self.obs_norm is not None:
            flat = batch.reshape(len(batch), -1)
            cols = layout.continuous_columns
            flat[:, cols] = self.obs_norm(flat[:, cols])
        dev = next(self.net.parameters()).device
        with torch.no_grad():
            act = self._act(torch.from_numpy(batch).to(dev), deterministic).cpu().numpy()
        if dist.composite and packed:  # the wrapped env takes the stored action
            return act[0] if single else act
        if dist.composite:
            return dist.env_action(act[0]) if single else [dist.env_action(a) for a in act]
        act = dist.env_actions(act)
        return act[0] if single else act


def _checkpoint_path(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p / "checkpoints" / "latest.pt" if p.is_dir() else p


def load_policy(path: str | os.PathLike[str], device: str = "auto",
                env_fn: Callable[[], Any] | None = None,
                policy: Callable[..., torch.nn.Module] | None = None) -> Policy:
    """Load the policy from a run directory, a checkpoint file or a folder ``ppobr export`` wrote
    (weights as safetensors, no run directory needed), onto ``device`` (a checkpoint
    holds CPU tensors, so any device works; ``auto``: the CPU, fastest one step at a time).
    The env is rebuilt from what config.json recorded (a name with its module, or the
    factory's path); ``env_fn``: the factory a run without an importable one was trained with;
    ``policy``: the same for a ``policy=`` network factory (docs/spaces.md)."""
    if is_policy_folder(path):  # every file checked against the folder's manifest
        ckpt_path = Path(path)
        config, model, obs_norm = read_policy_folder(path)
        ckpt = {"config": config, "model": model, "extra": {"obs_norm": obs_norm}}
    else:
        ckpt_path = _checkpoint_path(path)
        ckpt = upgrade_checkpoint(load_checkpoint(ckpt_path))
        if ckpt.get("kind") != "ppo":
            raise CheckpointError(f"{ckpt_path} is not a single-agent ppobr checkpoint")
    cfg = PPOConfig.from_dict(ckpt["config"])
    source, env = env_source(cfg.env, env_fn or cfg.env_fn, cfg.env_kwargs_dict(), cfg.sticky_actions)
    obs_space, act_space = env.observation_space, env.action_space
    try:
        plan = check_spaces(obs_space, act_space, cfg.env, cfg.obs_keys, env)
        family = env_family(source.env) if source.fn is None else env_family_of(env)
    finally:
        env.close()
    pi, vf = cfg.arch()
    factory = policy or (load_policy_factory(cfg.policy) if ":" in cfg.policy else None)
    net = build_network(plan, network=family.network, pi=pi, vf=vf, activation=cfg.activation, policy=factory,
                        policy_name=cfg.policy, lstm_hidden=cfg.lstm_hidden)
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{ckpt_path}: network weights do not fit ({str(exc).splitlines()[0]})") from None
    obs_norm = None
    if ckpt["extra"].get("obs_norm"):
        obs_norm = ObsNormalizer(obs_space.shape if plan.layout.is_flat else (len(plan.layout.continuous_columns),),
                                 cfg.obs_clip)
        obs_norm.load_state_dict(ckpt["extra"]["obs_norm"])
    return Policy(net.to(resolve_device(device, wants_accelerator=False)), cfg, obs_space, act_space, obs_norm,
                  source, plan, family)


def evaluate_policy(policy: Policy, episodes: int, seed: int, deterministic: bool = True,
                    video: str | None = None) -> list[float]:
    cfg = policy.config
    source = policy.env_source or EnvSource(cfg.env, None, None, cfg.env_kwargs_dict(), cfg.sticky_actions)
    env = source.factory(render_mode="rgb_array" if video else None)()
    if policy.plan is not None and policy.plan.layout.packed:
        env = policy.plan.wrap(env)  # packed observations with their masks, as in training
    if video:
        from gymnasium.wrappers import RecordVideo

        env = RecordVideo(env, video, episode_trigger=lambda _: True, disable_logger=True)
    returns = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            policy.reset()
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
                 deterministic: bool = True, device: str = "auto",
                 env_fn: Callable[[], Any] | None = None) -> dict[str, Any]:
    """``ppobr evaluate`` of a single-agent run (``env_fn``: see :func:`load_policy`)."""
    policy = load_policy(run_dir, device, env_fn)
    returns = evaluate_policy(policy, episodes, seed, deterministic, video)
    return {
        "env": policy.config.env,
        "episodes": episodes,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": returns,
        "deterministic": deterministic,
    }
