"""Spaces are data: an observation space -> an encoder, an action space -> a distribution, an
action mask -> a mask, read once from the env and used by the trainer everywhere.

* :mod:`~ppobr.spaces.tree`: the leaves of Dict and Tuple spaces, in one order;
* :mod:`~ppobr.spaces.encoders`: the observation layout (which leaves, how stored, packing) and
  the encoders (flatten, one-hot, bits, a CNN sized to the image);
* :mod:`~ppobr.spaces.distributions`: the product distribution of an action space, its
  maximum entropy;
* :mod:`~ppobr.spaces.masks`: where an action mask comes from, its layout, no legal action;
* :mod:`~ppobr.spaces.wrapper`: the env wrapper that packs observations and masks and unpacks
  Dict/Tuple actions;
* :mod:`~ppobr.spaces.policy`: the built-in network of any space and a user module's protocol.

:func:`space_plan` reads an env's spaces into a :class:`SpacePlan`. ``docs/spaces.md`` is the how-to.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from gymnasium import spaces

from ppobr.errors import UnsupportedSpaceError
from ppobr.spaces.distributions import ActionDistribution, action_distribution
from ppobr.spaces.encoders import MASK_KEY, ObservationEncoder, ObsLayout, build_encoder, observation_layout
from ppobr.spaces.masks import NoLegalActionError, categorical_blocks, check_masks, mask_source
from ppobr.spaces.policy import ModulePolicy, PolicyFactory, PolicyProtocolError, SpacesActorCritic, head_size
from ppobr.spaces.wrapper import SpacesWrapper

__all__ = ["SpacePlan", "space_plan", "ObsLayout", "ActionDistribution", "ObservationEncoder", "build_encoder",
           "observation_layout", "action_distribution", "NoLegalActionError", "UnsupportedSpaceError",
           "SpacesActorCritic", "ModulePolicy", "PolicyFactory", "PolicyProtocolError", "head_size",
           "SpacesWrapper", "categorical_blocks", "check_masks"]


@dataclass(frozen=True, eq=False)
class SpacePlan:
    """What the trainer builds from an env's spaces: the observation layout, the action
    distribution, and whether the env copies need :class:`SpacesWrapper`."""

    observation_space: spaces.Space
    action_space: spaces.Space
    layout: ObsLayout
    actions: ActionDistribution

    @property
    def wrapped(self) -> bool:
        """Whether each env copy is wrapped (packed observations or masks, Dict/Tuple actions)."""
        return self.layout.packed or self.actions.composite

    @property
    def builtin_mlp(self) -> bool:
        """A flat Box observation and a Discrete or 1-D Box action, no mask: the spaces of the
        built-in MLP (:class:`ppobr.ppo.networks.MLPActorCritic`) and its fast update."""
        a = self.action_space
        return self.layout.is_flat and (type(a) is spaces.Discrete and int(a.start) == 0
                                        or type(a) is spaces.Box and len(a.shape) == 1)

    def wrap(self, env: gym.Env) -> gym.Env:
        return SpacesWrapper(env, self.layout, self.actions) if self.wrapped else env

    def check_masks(self, stored: Any) -> None:
        """Raise :class:`NoLegalActionError` if a stored observation's mask allows no action."""
        masks = self.layout.masks(stored)
        if masks is not None:
            check_masks(masks.reshape(-1, self.layout.mask_width), categorical_blocks(self.action_space))

    def describe(self) -> list[str]:
        """What the trainer builds, one line each (for ``ppobr check-env``)."""
        return ["observation: " + s for s in self.layout.describe()] + ["action: " + s for s in self.actions.describe()]


def space_plan(observation_space: spaces.Space, action_space: spaces.Space,
               obs_keys: str | Sequence[str] | None = None, env: Any = None) -> SpacePlan:
    """Read an env's spaces (``env``: to find an ``action_masks()`` method) into a
    :class:`SpacePlan`; bad spaces and keys fail here, in one line."""
    actions = action_distribution(action_space)
    source = mask_source(observation_space, env)
    if source is not None and actions.mask_width == 0:
        where = f"obs[{MASK_KEY!r}]" if source == "obs" else "action_masks()"
        raise UnsupportedSpaceError(f"the env gives an action mask ({where}), but its action space {action_space} "
                                    "has no Discrete or MultiDiscrete part to mask")
    if source == "obs":
        width = math.prod(observation_space[MASK_KEY].shape or (1,))
        if width != actions.mask_width:
            raise UnsupportedSpaceError(f"obs[{MASK_KEY!r}] has {width} entries; action space {action_space} needs "
                                        f"{actions.mask_width} (one per action of each categorical entry)")
    layout = observation_layout(observation_space, obs_keys, mask_from=source, mask_width=actions.mask_width)
    return SpacePlan(observation_space, action_space, layout, actions)
