"""Actor-critics built from the spaces, and the protocol of a user's own policy module.

* :class:`SpacesActorCritic`: the observation encoder (:mod:`ppobr.spaces.encoders`; its CNN,
  if any, shared by actor and critic), then separate actor and critic MLPs (``net_arch`` pi /
  vf, ``activation`` tanh or relu), the actor's head the distribution's parameters
  (:mod:`ppobr.spaces.distributions`).
* :class:`ModulePolicy`: a user's module, behind the same interface. The protocol: a factory
  ``policy(observation_space, action_space) -> torch.nn.Module`` whose module maps a batch of
  observations to ``(head, value)``:

  - input: ``{key: tensor [B, *leaf shape]}`` for a Dict or Tuple observation (the keys of
    :class:`~ppobr.spaces.encoders.ObsLayout`: ``"image"``, ``"0"``, ``"goal.pos"``; only the
    ``obs_keys`` chosen; never the action mask), else the tensor ``[B, *shape]`` itself; in
    storage dtypes (float32 Box, uint8 images unscaled, int64 Discrete / MultiDiscrete values);
    :func:`~ppobr.spaces.encoders.build_encoder` encodes them the built-in way if wanted;
  - output: ``head [B, head_size(action_space)]`` (logits of the categorical and Bernoulli
    factors, means of the Box ones, in the action space's order) and ``value [B]`` (or
    ``[B, 1]``). ppobr adds the Box factors' state-independent log-std, the masks and every
    log-prob and entropy.

Both train through autograd (:class:`ppobr.learners.EagerLearner`); the hand-written gradient
is the built-in MLP's on flat Box observations (:mod:`ppobr.ppo.networks`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from ppobr.spaces.distributions import ActionDistribution
from ppobr.spaces.encoders import ObservationEncoder, ObsLayout
from ppobr.spaces.tree import is_composite

__all__ = ["ACTIVATIONS", "mlp", "init_linear", "SpacePolicy", "SpacesActorCritic", "ModulePolicy", "PolicyFactory",
           "PolicyProtocolError", "head_size"]

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}
PolicyFactory = Callable[[spaces.Space, spaces.Space], nn.Module]


class PolicyProtocolError(ValueError):
    """A ``policy=`` factory, or its module, does not follow the protocol."""


def head_size(action_space: spaces.Space) -> int:
    """The width of the head a policy module outputs for ``action_space``."""
    return ActionDistribution(action_space).head_size


def init_linear(inp: int, out: int, gain: float) -> nn.Linear:
    """A Linear layer with orthogonal weights (``gain``) and zero biases."""
    lin = nn.Linear(inp, out)
    nn.init.orthogonal_(lin.weight, gain)
    nn.init.zeros_(lin.bias)
    return lin


def mlp(inp: int, hidden: tuple[int, ...], out: int, out_gain: float, activation: str = "tanh") -> nn.Sequential:
    """Linear layers with ``activation`` between them; orthogonal init, gains sqrt(2) on hidden
    layers and ``out_gain`` on the last (0.01 a policy head, 1 a value head), zero biases."""
    act = ACTIVATIONS[activation]
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [init_linear(inp, h, math.sqrt(2)), act()]
        inp = h
    layers.append(init_linear(inp, out, out_gain))
    return nn.Sequential(*layers)


class SpacePolicy(nn.Module):
    """What every space-built policy answers, from ``heads(obs) -> (head, value, mask)``:
    ``evaluate``, ``value``, ``act``, ``act_value`` (the rollout step) and ``max_entropy``.
    ``obs`` is a batch of *stored* observations (:meth:`ObsLayout.unpack` reads them)."""

    def __init__(self, layout: ObsLayout, dist: ActionDistribution) -> None:
        super().__init__()
        self.layout, self.dist = layout, dist
        self.logstd = nn.Parameter(torch.zeros(dist.gaussian_dims)) if dist.gaussian_dims else None

    def heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        raise NotImplementedError

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.heads(obs)[1]

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log-prob, entropy, value) of ``actions`` under the current policy."""
        head, value, mask = self.heads(obs)
        logp, entropy = self.dist.log_prob_entropy(head, self.logstd, actions, mask)
        return logp, entropy, value

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        head, _, mask = self.heads(obs)
        return self.dist.sample(head, self.logstd, mask, deterministic)

    def act_value(self, obs: torch.Tensor):
        """(actions, log-probs, values, entropies) for the rollout."""
        head, value, mask = self.heads(obs)
        actions = self.dist.sample(head, self.logstd, mask)
        logp, entropy = self.dist.log_prob_entropy(head, self.logstd, actions, mask)
        return actions, logp, value, entropy

    def max_entropy(self, obs: torch.Tensor) -> float | torch.Tensor | None:
        """The policy's largest possible entropy in these states (per state with a mask)."""
        return self.dist.max_entropy(self.layout.unpack(obs)[1])


class SpacesActorCritic(SpacePolicy):
    """The built-in network of any space (see the module docstring)."""

    def __init__(self, layout: ObsLayout, dist: ActionDistribution, pi: tuple[int, ...] = (64, 64),
                 vf: tuple[int, ...] = (64, 64), activation: str = "tanh") -> None:
        super().__init__(layout, dist)
        self.encoder = ObservationEncoder(layout)
        self.actor = mlp(self.encoder.out_dim, tuple(pi), dist.head_size, 0.01, activation)
        self.critic = mlp(self.encoder.out_dim, tuple(vf), 1, 1.0, activation)

    def heads(self, obs: torch.Tensor):
        parts, mask = self.layout.unpack(obs)
        f = self.encoder(parts)
        return self.actor(f), self.critic(f).squeeze(-1), mask

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.encoder(self.layout.unpack(obs)[0])).squeeze(-1)


def _example(layout: ObsLayout) -> torch.Tensor:
    """One stored observation drawn from the space (every action legal), for the dry run."""
    parts = [np.asarray(leaf.space.sample()).astype(np.float64).reshape(-1) for leaf in layout.leaves]
    if not layout.packed:
        return torch.as_tensor(np.asarray(layout.leaves[0].space.sample()).astype(layout.store_dtype))[None]
    parts.append(np.ones(layout.mask_width))
    return torch.as_tensor(np.concatenate(parts).astype(layout.store_dtype))[None]


class ModulePolicy(SpacePolicy):
    """A user's module (the protocol in the module docstring) as a :class:`SpacePolicy`."""

    def __init__(self, module: Any, layout: ObsLayout, dist: ActionDistribution, name: str = "policy") -> None:
        if not isinstance(module, nn.Module):
            raise PolicyProtocolError(f"{name} must return a torch.nn.Module; it returned a {type(module).__name__}")
        super().__init__(layout, dist)
        self.module = module
        self.name = name
        self._dict_input = is_composite(layout.space)
        with torch.no_grad():
            self.heads(_example(layout))  # a module that breaks the protocol fails here, not mid-run

    def heads(self, obs: torch.Tensor):
        parts, mask = self.layout.unpack(obs)
        x = parts if self._dict_input else parts[self.layout.leaves[0].key]
        out = self.module(x)
        if not (isinstance(out, (tuple, list)) and len(out) == 2 and all(isinstance(t, torch.Tensor) for t in out)):
            raise PolicyProtocolError(f"{self.name}'s module must return (head, value) tensors; it returned "
                                      f"{type(out).__name__}")
        head, value = out
        batch = obs.shape[: obs.ndim - len(self.layout.store_shape)]
        if value.shape == (*batch, 1):
            value = value.squeeze(-1)
        if tuple(head.shape) != (*batch, self.dist.head_size) or tuple(value.shape) != tuple(batch):
            raise PolicyProtocolError(
                f"{self.name}'s module returned head {tuple(head.shape)} and value {tuple(value.shape)} for a batch of "
                f"{tuple(batch)}; the protocol is head {(*batch, self.dist.head_size)} "
                f"(ppobr.spaces.head_size(action_space)) and value {tuple(batch)}")
        return head, value, mask
