"""Envs of the generic-spaces suite that no package ships: importing this module registers them
(``ppobr train --env benchmarks.generic_envs:MaskedChoice-v0``).

``MaskedChoice-v0``: the observation is a target in ``Discrete(n)``; the reward is +1 for the
action equal to the target, 0 for another legal action and -1 for an illegal one. Each step
``n_illegal`` actions other than the target are illegal, drawn from the env's own seeded RNG,
and ``action_masks()`` (sb3-contrib's convention, as ``MaskablePPO`` reads it) says which.
Episodes last ``ep_length`` steps, so a return is at most ``ep_length``.

An agent that read the mask since the last step and still takes an illegal action raises
:class:`IllegalActionError` (``strict``, the default): a masked run that finishes took no
illegal action. An agent that never reads it gets the -1 and goes on. ``mask=False`` hides the
mask (the env then has no ``action_masks()``): the same task for an unmasked agent.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["MaskedChoiceEnv", "IllegalActionError"]


class IllegalActionError(RuntimeError):
    """A strict MaskedChoice env was given an action its mask forbade."""


class MaskedChoiceEnv(gym.Env):
    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, n: int = 10, n_illegal: int = 6, ep_length: int = 20, strict: bool = True,
                 mask: bool = True) -> None:
        if not 0 <= n_illegal < n:
            raise ValueError(f"n_illegal={n_illegal} must be in [0, n) with n={n}: the target stays legal")
        self.n, self.n_illegal, self.ep_length, self.strict = n, n_illegal, ep_length, strict
        self.observation_space = spaces.Discrete(n)
        self.action_space = spaces.Discrete(n)
        self._t = 0
        self._target = 0
        self._legal = np.ones(n, dtype=bool)
        self._mask_read = False
        if not mask:
            self.action_masks = None  # no callable action_masks(): the agent sees no mask

    def _draw(self) -> None:
        self._target = int(self.np_random.integers(self.n))
        others = np.array([a for a in range(self.n) if a != self._target])
        self._legal = np.ones(self.n, dtype=bool)
        self._legal[self.np_random.choice(others, self.n_illegal, replace=False)] = False
        self._mask_read = False

    def action_masks(self) -> np.ndarray:
        self._mask_read = True
        return self._legal.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._draw()
        return self._target, {}

    def step(self, action):
        a = int(action)
        if not self._legal[a]:
            if self.strict and self._mask_read:
                raise IllegalActionError(f"action {a} is illegal here (legal: {np.flatnonzero(self._legal).tolist()})")
            reward = -1.0
        else:
            reward = 1.0 if a == self._target else 0.0
        self._t += 1
        self._draw()
        return self._target, reward, False, self._t >= self.ep_length, {}


if "MaskedChoice-v0" not in gym.registry:
    gym.register("MaskedChoice-v0", entry_point=MaskedChoiceEnv)
