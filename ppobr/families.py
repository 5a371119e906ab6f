"""Env families as objects: one :class:`EnvFamily` per family, in :data:`ENV_FAMILIES`.

A family says how the single-agent trainer treats every env it recognises, as data:

* ``matches(env_id, entry)``: which envs are its own, from the bare id and the module of the
  env's entry point (``None`` before the id is looked up: a family that must act then, as
  ALE's registration does, is recognised by its id alone);
* ``preset`` / ``continuous_preset``: the :data:`ppobr.presets.PRESETS` row a run of it starts
  from, for Discrete and for Box actions;
* ``register``: what makes its ids known to Gymnasium (ALE registers its envs on import);
* ``make``: its preprocessing: one env, wrapped, with episode statistics on the raw reward;
* ``obs_dtype``: how the rollout stores its observations (``None``: as the spaces layout says,
  :class:`ppobr.spaces.ObsLayout`; a dtype: as they come, unnormalised: Atari's uint8 frames);
* ``network``: the network builder, by name (``ppobr.ppo.networks.NETWORKS``): ``spaces`` builds
  from the spaces (the tanh MLP of a flat Box, else :class:`ppobr.spaces.SpacesActorCritic`),
  ``nature_cnn`` is the Nature DQN CNN;
* ``accelerator``: ``--device auto`` picks CUDA / MPS for every run of the family (the CNN's),
  not only for image observations;
* ``populations``: whether its runs can be members of one stacked population;
* ``envpool``: what ``--vector-env envpool`` does to give the same preprocessing.

The first family in :data:`ENV_FAMILIES` that matches is the env's: Atari (by id), MuJoCo,
Box2D and classic (by the Gymnasium module of the entry point), then the generic family of
every other env (minigrid, popgym, gymnasium-robotics, a factory's), whose network follows its
spaces. A new family is one :class:`EnvFamily` here and one row in ``ppobr.presets.PRESETS``
(docs/architecture.md, "How to add an env family").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ppobr.presets import PRESETS

__all__ = ["EnvFamily", "EnvpoolGames", "ENV_FAMILIES", "find_family", "family_named", "make_plain",
           "make_atari", "FireOnReset", "LifeLossTerminal"]


def make_plain(env_id: str, env_kwargs: dict[str, Any], render_mode: str | None = None,
               sticky_actions: bool = False) -> gym.Env:
    """``gym.make`` with episode statistics: the preprocessing of every family but Atari."""
    extra = {} if render_mode is None else {"render_mode": render_mode}
    return gym.wrappers.RecordEpisodeStatistics(gym.make(env_id, **extra, **env_kwargs))


# ---------------------------------------------------------------------------- Atari's preprocessing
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


def make_atari(env_id: str, env_kwargs: dict[str, Any], render_mode: str | None = None,
               sticky_actions: bool = False) -> gym.Env:
    """One ALE game, preprocessed as in CleanRL's ppo_atari.py: noop reset 30, frame skip 4 with
    max-pool, 84x84 gray, a lost life ends the learning episode, FIRE on reset, rewards clipped
    to their sign, 4 stacked frames; episode statistics innermost, on the raw game."""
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


def register_ale() -> None:
    try:
        import ale_py
    except ImportError:
        raise ImportError(
            "Atari envs need ale-py: pip install -e '.[atari]' (it ships the ROMs)"
        ) from None
    gym.register_envs(ale_py)


def is_ale_id(env_id: str, entry: str | None = None) -> bool:
    return env_id.startswith("ALE/") or "NoFrameskip" in env_id


# ---------------------------------------------------------------------------- the family object
@dataclass(frozen=True)
class EnvpoolGames:
    """How ``--vector-env envpool`` gives a family's preprocessing: the options of envpool's own
    preprocessing, and the game rules ppobr applies on top (envpool's own versions of them
    restart the whole game after a lost life)."""

    task_registry: str
    """The envpool registry module that holds the family's tasks ("atari"); our id of a task is
    ``id_prefix + task`` (ALE/Pong-v5 is envpool's Pong-v5)."""
    id_prefix: str
    options: dict[str, Any]
    """envpool.make options (sticky actions are added from the run)."""
    frame_skip: int
    """Env frames per step: the episode lengths count frames, as the Gymnasium wrappers do."""
    max_episode_steps: int


@dataclass(frozen=True)
class EnvFamily:
    """One env family: which envs it holds and everything the trainer does differently for them
    (the fields are described in the module docstring)."""

    name: str
    about: str
    matches: Callable[[str, str | None], bool]
    preset: str
    continuous_preset: str = "mujoco"
    register: Callable[[], None] | None = None
    make: Callable[..., gym.Env] = make_plain
    obs_dtype: type | None = None
    network: str = "spaces"
    accelerator: bool = False
    populations: bool = True
    envpool: EnvpoolGames | None = field(default=None)

    def __post_init__(self) -> None:
        for row in (self.preset, self.continuous_preset):
            if row not in PRESETS:
                raise ValueError(f"env family {self.name!r}: preset {row!r} is no row of ppobr.presets.PRESETS "
                                 f"({', '.join(PRESETS)}); add the row")

    def preset_for(self, action_space: spaces.Space | None) -> str:
        """The preset row of an env of this family with ``action_space``."""
        return self.continuous_preset if isinstance(action_space, spaces.Box) else self.preset

    def wants_accelerator(self, has_image: bool) -> bool:
        """``--device auto``'s choice: an accelerator for the family's CNN, or for any image."""
        return self.accelerator or has_image


def _entry_has(word: str) -> Callable[[str, str | None], bool]:
    def matches(env_id: str, entry: str | None) -> bool:
        return word in (entry or "")
    matches.__qualname__ = f"entry has {word!r}"
    return matches


def _any_env(env_id: str, entry: str | None) -> bool:
    return True


ATARI = EnvFamily(
    "atari", "ALE games (ALE/<Game>-v5, <Game>NoFrameskip-v4): CleanRL's Atari preprocessing, uint8 frames, "
    "the Nature CNN, an accelerator where there is one",
    is_ale_id, preset="atari", continuous_preset="atari", register=register_ale, make=make_atari,
    obs_dtype=np.uint8, network="nature_cnn", accelerator=True, populations=False,
    envpool=EnvpoolGames("atari", "ALE/", dict(
        episodic_life=False, use_fire_reset=False, reward_clip=False, noop_max=30, frame_skip=4, stack_num=4,
        img_height=84, img_width=84, gray_scale=True), frame_skip=4,
        max_episode_steps=27_000))  # ALE v5's 108,000 frames per game, at frame skip 4
MUJOCO = EnvFamily("mujoco", "Gymnasium's MuJoCo envs (Hopper, HalfCheetah...): the mujoco preset",
                   _entry_has("mujoco"), preset="mujoco")
BOX2D = EnvFamily("box2d", "Gymnasium's Box2D envs: box2d preset for Discrete actions (LunarLander), mujoco "
                  "for Box actions (BipedalWalker, CarRacing, whose image the spaces' CNN encodes)",
                  _entry_has("box2d"), preset="box2d")
CLASSIC = EnvFamily("classic", "Gymnasium's classic control and toy text (CartPole, Pendulum, FrozenLake): "
                    "classic preset, mujoco for Box actions; the tanh MLP on a flat Box",
                    _entry_has("gymnasium.envs."), preset="classic")
GENERIC = EnvFamily("generic", "every other env (minigrid, popgym, gymnasium-robotics, a factory's): the "
                    "network built from its spaces (Dict, Tuple, Discrete, images: ppobr.spaces), classic or "
                    "mujoco preset by action space", _any_env, preset="classic")

ENV_FAMILIES: tuple[EnvFamily, ...] = (ATARI, MUJOCO, BOX2D, CLASSIC, GENERIC)
"""In matching order: the first that matches is the env's; the last matches every env."""


def find_family(env_id: str, entry: str | None = None) -> EnvFamily:
    """The family of the env ``env_id`` (a bare id) whose entry point is in module ``entry``
    (None: not looked up yet; only families known by their id then match)."""
    return next(f for f in ENV_FAMILIES if f.matches(env_id, entry))


def family_named(name: str) -> EnvFamily:
    for f in ENV_FAMILIES:
        if f.name == name:
            return f
    raise ValueError(f"unknown env family {name!r}; choose one of {', '.join(f.name for f in ENV_FAMILIES)}")
