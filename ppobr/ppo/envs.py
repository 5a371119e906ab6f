"""Building Gymnasium environments: id checks, family detection, the Atari wrapper stack."""

from __future__ import annotations

import difflib
import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ppobr.errors import UnsupportedSpaceError
from ppobr.spaces import SpacePlan, space_plan

__all__ = ["UnknownEnvError", "UnsupportedSpaceError", "check_env_id", "env_family", "make_env",
           "check_spaces", "is_atari"]


class UnknownEnvError(ValueError):
    """The env id is not registered with Gymnasium."""


def is_atari(env_id: str) -> bool:
    return env_id.startswith("ALE/") or "NoFrameskip" in env_id


def _register_ale() -> None:
    try:
        import ale_py
    except ImportError:
        raise ImportError(
            "Atari envs need ale-py: pip install -e '.[atari]' (it ships the ROMs)"
        ) from None
    gym.register_envs(ale_py)


def check_env_id(env_id: str) -> gym.envs.registration.EnvSpec:
    """Return the env's spec, or raise :class:`UnknownEnvError` with close names."""
    if is_atari(env_id):
        _register_ale()
    try:
        return gym.spec(env_id)
    except gym.error.Error:
        pass
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise UnknownEnvError(f"unknown Gymnasium env {env_id!r}{hint}")


def env_family(env_id: str, action_space: spaces.Space | None = None) -> str:
    """classic / box2d / mujoco / atari, from the env's entry point and action space."""
    if is_atari(env_id):
        return "atari"
    spec = check_env_id(env_id)
    entry = spec.entry_point if isinstance(spec.entry_point, str) else getattr(
        spec.entry_point, "__module__", "")
    continuous = isinstance(action_space, spaces.Box)
    if "mujoco" in entry:
        return "mujoco"
    if "box2d" in entry:
        return "mujoco" if continuous else "box2d"
    return "mujoco" if continuous else "classic"


def check_spaces(obs_space: spaces.Space, act_space: spaces.Space, env_id: str, obs_keys: str | None = None,
                 env: Any = None) -> SpacePlan:
    """What the trainer builds from the env's spaces (:func:`ppobr.spaces.space_plan`; ``env``:
    the probe, to find an ``action_masks()`` method), or one line naming what cannot be built."""
    try:
        return space_plan(obs_space, act_space, obs_keys, env)
    except UnsupportedSpaceError as exc:
        raise UnsupportedSpaceError(f"{env_id}: {exc}") from None


class FireOnReset(gym.Wrapper):
    """Press FIRE, then action 2, after reset, for games that wait for it (Breakout, Pong...):
    the sequence of the classic fire-reset wrapper that CleanRL's Atari figures were made with."""

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        for action in (1, 2):
            obs, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        return obs, info


class LifeLossTerminal(gym.Wrapper):
    """End the episode on a lost life for learning, but only reset the game when it is over."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.lives = 0
        self.game_over = True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        lives = self.env.unwrapped.ale.lives()
        if 0 < lives < self.lives:
            terminated = True
        self.lives = lives
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs: Any):
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
        else:
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        self.lives = self.env.unwrapped.ale.lives()
        return obs, info


def _atari_env(env_id: str, env_kwargs: dict[str, Any], render_mode: str | None,
               sticky_actions: bool = False) -> gym.Env:
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation, TransformReward

    # AtariPreprocessing does the frame skipping; sticky actions (ALE v5's default 0.25) only
    # when asked, as in the CleanRL setting the Pong reference numbers come from
    kwargs = {"frameskip": 1, "repeat_action_probability": 0.25 if sticky_actions else 0.0, **env_kwargs}
    env = gym.make(env_id, render_mode=render_mode, **kwargs)
    env = gym.wrappers.RecordEpisodeStatistics(env)  # innermost: real game returns
    env = AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84,
                             terminal_on_life_loss=False, grayscale_obs=True, scale_obs=False)
    env = LifeLossTerminal(env)
    if "FIRE" in env.unwrapped.get_action_meanings():
        env = FireOnReset(env)
    env = TransformReward(env, lambda r: float(np.sign(r)))
    env = FrameStackObservation(env, 4)
    return env


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None,
             render_mode: str | None = None, sticky_actions: bool = False) -> gym.Env:
    """One env with episode statistics recorded on the raw (unclipped, unscaled) reward."""
    env_kwargs = dict(env_kwargs or {})
    check_env_id(env_id)
    if is_atari(env_id):
        return _atari_env(env_id, env_kwargs, render_mode, sticky_actions)
    try:
        extra = {} if render_mode is None else {"render_mode": render_mode}
        env = gym.make(env_id, **extra, **env_kwargs)
    except TypeError as exc:
        raise ValueError(f"{env_id}: bad env_kwargs {env_kwargs} ({exc})") from None
    return gym.wrappers.RecordEpisodeStatistics(env)


def env_factory(env_id: str, env_kwargs: dict[str, Any] | None = None,
                render_mode: str | None = None, sticky_actions: bool = False) -> Callable[[], gym.Env]:
    # a partial, not a lambda: it pickles, so async workers can start with spawn too
    return functools.partial(make_env, env_id, env_kwargs, render_mode, sticky_actions)
