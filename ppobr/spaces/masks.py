"""Action masks for Discrete and MultiDiscrete actions (and the categorical parts of Dict/Tuple
actions): where a mask comes from, its layout, and the one error of a state with no legal action.

Where it comes from (:func:`mask_source`), in this order:

* ``obs["action_mask"]`` in a Dict observation: the PettingZoo and TorchRL convention;
* an ``action_masks()`` method on the env (found through its wrappers): sb3-contrib's
  ``MaskablePPO`` convention.

Either way the mask travels *with the observation*: :class:`ppobr.spaces.wrapper.SpacesWrapper`
packs it behind the observation's leaves (:meth:`ppobr.spaces.encoders.ObsLayout.pack`), so the
vector envs, the rollout buffer, the minibatches of the update and the checkpoints carry it
without a field of their own, and the network reads it back from the stored observation.

Its layout is sb3-contrib's: one boolean per logit, concatenated over the categorical factors of
the action space in order (a Discrete(n) contributes n, a MultiDiscrete its ``sum(nvec)``, one
block per entry); Box and MultiBinary factors take no mask. :func:`categorical_blocks` gives the
block sizes.

What a mask does (:class:`ppobr.spaces.distributions.ActionDistribution`): illegal logits become
:data:`ppobr.functional.MASKED_LOGIT`, so an illegal action is never sampled and has probability
0 in the rollout and in the update alike, and the log-prob and entropy, computed by the same
reference function as unmasked, stay finite. Entropy and PPO-BR's phi are then measured against
the legal actions (see ``docs/spaces.md``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from ppobr.spaces.encoders import MASK_KEY
from ppobr.spaces.tree import leaves

__all__ = ["NoLegalActionError", "categorical_blocks", "check_masks", "mask_source", "env_masks"]


class NoLegalActionError(ValueError):
    """A state whose action mask allows no action (for some sub-action of a MultiDiscrete)."""


def categorical_blocks(action_space: spaces.Space) -> list[int]:
    """The sizes of the categorical entries, in order: one per Discrete, one per MultiDiscrete
    entry. A mask has ``sum(categorical_blocks(space))`` booleans (0: nothing can be masked)."""
    blocks: list[int] = []
    for _, leaf in leaves(action_space):
        if isinstance(leaf, spaces.Discrete):
            blocks.append(int(leaf.n))
        elif isinstance(leaf, spaces.MultiDiscrete):
            blocks += [int(n) for n in leaf.nvec.reshape(-1)]
    return blocks


def check_masks(masks: np.ndarray, blocks: list[int]) -> None:
    """Raise :class:`NoLegalActionError` if a row of ``masks [N, sum(blocks)]`` (booleans) has a
    block with no legal action."""
    start = 0
    for j, n in enumerate(blocks):
        empty = ~masks[:, start:start + n].any(-1)
        if empty.any():
            row = int(np.flatnonzero(empty)[0])
            what = f"sub-action {j} in env {row}" if len(blocks) > 1 else f"env {row}'s state"
            raise NoLegalActionError(f"the action mask of {what} allows no action; an env must leave at least "
                                     "one legal action in every state it asks for one (or end the episode)")
        start += n


def _method(env: Any) -> Any:
    """The env's ``action_masks`` method, looked up through its wrappers, or None."""
    get = getattr(env, "get_wrapper_attr", None)
    if get is not None:
        try:
            fn = get("action_masks")
        except AttributeError:
            fn = None
    else:
        fn = getattr(env, "action_masks", None)
    return fn if callable(fn) else None


def mask_source(observation_space: spaces.Space, env: Any = None) -> str | None:
    """``"obs"`` (a Dict observation with an ``action_mask`` entry), ``"env"`` (the env has an
    ``action_masks()`` method), or None: no mask."""
    if isinstance(observation_space, spaces.Dict) and MASK_KEY in observation_space.spaces:
        return "obs"
    if env is not None and _method(env) is not None:
        return "env"
    return None


def env_masks(env: Any) -> np.ndarray:
    """The env's ``action_masks()`` now (one state's mask)."""
    fn = _method(env)
    if fn is None:
        raise ValueError(f"{type(env).__name__} has no action_masks() method")
    return np.asarray(fn())
