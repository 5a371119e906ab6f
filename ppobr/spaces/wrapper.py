"""The env as the trainer sees it: one flat array per observation, one flat vector per action.

:class:`SpacesWrapper` sits outermost on each env copy when the spaces need it
(:attr:`ppobr.spaces.SpacePlan.wrapped`): it packs each observation (its chosen leaves, then the
action mask from ``obs["action_mask"]`` or ``env.action_masks()``) into one flat array
(:meth:`ppobr.spaces.encoders.ObsLayout.pack`), and turns the flat float32 action of a Dict or
Tuple action space back into the env's dict or tuple (:meth:`ActionDistribution.env_action`).
What lies between, the vector envs (sync, async shared memory), their replay of an episode on
resume, and the checkpoints, then only ever sees flat numeric arrays, as for a Box env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ppobr.spaces.distributions import ActionDistribution
from ppobr.spaces.encoders import ObsLayout
from ppobr.spaces.masks import env_masks

__all__ = ["SpacesWrapper"]


class SpacesWrapper(gym.Wrapper):
    """Packs observations (and masks) and unpacks Dict/Tuple actions, as the module says."""

    def __init__(self, env: gym.Env, layout: ObsLayout, actions: ActionDistribution) -> None:
        super().__init__(env)
        self.layout, self.actions = layout, actions
        if layout.packed:
            dtype = layout.store_dtype
            hi = 255 if dtype == np.uint8 else np.inf
            self.observation_space = spaces.Box(0 if dtype == np.uint8 else -np.inf, hi, layout.store_shape, dtype)
        if actions.composite:
            self.action_space = spaces.Box(-np.inf, np.inf, (actions.act_width,), np.float32)

    def _pack(self, obs: Any) -> np.ndarray:
        mask = env_masks(self.env) if self.layout.mask_from == "env" else None
        return self.layout.pack(obs, mask)

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        return self._pack(obs), info

    def step(self, action: Any):
        if self.actions.composite:
            action = self.actions.env_action(action)
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._pack(obs), reward, terminated, truncated, info
