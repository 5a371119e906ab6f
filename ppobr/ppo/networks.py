"""Actor-critic networks and their action distributions.

* :class:`MLPActorCritic` — separate actor and critic MLPs (tanh; relu trains off the fast path), orthogonal init, gains
  sqrt(2) / 0.01 (policy head) / 1 (value head), Adam-friendly; a categorical head for
  Discrete actions, a Gaussian with a state-independent log-std for Box actions.
* :class:`NatureCNNActorCritic` — the Nature DQN trunk shared by actor and critic (the Atari
  family's network, ``ppobr.families``).

Log-probabilities and entropies are the reference functions of :mod:`ppobr.functional`.

:class:`NumpyStackedPolicy` is a numpy copy of the current weights for the rollout: stepping a
few envs at a time, a numpy forward pass costs a fraction of torch's eager per-call overhead.
It is a fast path of the same computation, tested against the reference
(``tests/test_fused_update.py``).
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from ppobr.functional import (
    categorical_log_prob_entropy,
    gaussian_entropy,
    gaussian_log_prob,
    gaussian_log_prob_z,
    np_categorical_entropy,
    np_log_softmax,
)
from ppobr.runlog import RunDir
from ppobr.spaces import ModulePolicy, SpacePlan, SpacesActorCritic
from ppobr.spaces.policy import init_linear as _layer
from ppobr.spaces.policy import mlp

__all__ = ["MLPActorCritic", "NatureCNNActorCritic", "build_actor_critic", "NumpyStackedPolicy", "stackable",
           "load_policy_factory", "build_network", "NETWORKS", "policy_path",
           "recorded_policy"]


class _Heads:
    """Log-prob / entropy / sampling shared by both network kinds."""

    discrete: bool
    logstd: nn.Parameter | None

    def _dist_terms(self, head: torch.Tensor, actions: torch.Tensor):
        if self.discrete:
            return categorical_log_prob_entropy(head, actions)
        assert self.logstd is not None
        logstd = self.logstd.expand_as(head)
        return gaussian_log_prob(head, logstd, actions), gaussian_entropy(logstd)

    def _sample(self, head: torch.Tensor, deterministic: bool) -> torch.Tensor:
        if self.discrete:
            if deterministic:
                return head.argmax(-1)
            return torch.multinomial(torch.softmax(head, -1), 1).squeeze(-1)
        if deterministic:
            return head
        assert self.logstd is not None
        return head + torch.randn_like(head) * self.logstd.exp()


class MLPActorCritic(nn.Module, _Heads):
    """Separate actor (``hidden``) and critic (``critic_hidden``, default ``hidden``) MLPs on a
    flat Box observation, for Discrete or 1-D Box actions."""

    def __init__(self, obs_dim: int, action_space: spaces.Space, hidden: tuple[int, ...],
                 critic_hidden: tuple[int, ...] | None = None, activation: str = "tanh") -> None:
        super().__init__()
        self.discrete = isinstance(action_space, spaces.Discrete)
        n_out = int(action_space.n) if self.discrete else int(np.prod(action_space.shape))
        self.actor = mlp(obs_dim, tuple(hidden), n_out, 0.01, activation)
        self.critic = mlp(obs_dim, tuple(hidden if critic_hidden is None else critic_hidden), 1, 1.0, activation)
        self.logstd = None if self.discrete else nn.Parameter(torch.zeros(n_out))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log-prob, entropy, value) of ``actions`` under the current policy."""
        logp, ent = self._dist_terms(self.actor(obs), actions)
        return logp, ent, self.value(obs)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        head = self.actor(obs)
        if self.discrete:
            return self._dist_terms(head, head.argmax(-1))[1]
        return self._dist_terms(head, head)[1]

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self._sample(self.actor(obs), deterministic)

    def act_value(self, obs: torch.Tensor):
        """(actions, log-probs, values, entropies) through the modules themselves: the rollout of
        a network the stacked fast path does not cover (see :func:`stackable`)."""
        head = self.actor(obs)
        actions = self._sample(head, deterministic=False)
        logp, entropy = self._dist_terms(head, actions)
        return actions, logp, self.value(obs), entropy


class NumpyStackedPolicy:
    """Frozen numpy copies of K :class:`MLPActorCritic` of one shape, stepped together: one
    batched matmul per layer for every member (a population's rollout calls the policy once per
    env step for all its members). Member k samples with its own generator, so its actions are
    the same whatever K is; a single run is K = 1."""

    def __init__(self, nets: list[MLPActorCritic]) -> None:
        def stack(attr: str) -> list[tuple[np.ndarray, np.ndarray]]:
            layers = [[m for m in getattr(net, attr) if isinstance(m, nn.Linear)] for net in nets]
            return [(np.stack([ls[j].weight.detach().cpu().numpy().T for ls in layers]).astype(np.float64),
                     np.stack([ls[j].bias.detach().cpu().numpy()[None] for ls in layers]).astype(np.float64))
                    for j in range(len(layers[0]))]

        self.actor = stack("actor")
        self.critic = stack("critic")
        self.discrete = nets[0].discrete
        self.logstd = None if nets[0].logstd is None else \
            np.stack([net.logstd.detach().cpu().numpy() for net in nets]).astype(np.float64)

    @staticmethod
    def _forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
        for w, b in layers[:-1]:
            x = np.tanh(np.matmul(x, w) + b)
        w, b = layers[-1]
        if w.shape[-1] == 1:  # the value head: elementwise, so every K rounds the same
            return (x * w[:, None, :, 0]).sum(-1, keepdims=True) + b
        return np.matmul(x, w) + b

    def value(self, obs: np.ndarray) -> np.ndarray:
        """``obs [K, N, D]`` -> values ``[K, N]``."""
        return self._forward(self.critic, obs)[..., 0]

    def step(self, obs: np.ndarray, rngs: list[np.random.Generator]):
        """``obs [K, N, D]`` -> per member (actions, log-probs, values, entropies)."""
        head = self._forward(self.actor, obs)
        values = self.value(obs)
        out = []
        for k, rng in enumerate(rngs):
            h = head[k]
            if self.discrete:
                logp_all = np_log_softmax(h)
                g = -np.log(-np.log(rng.random(h.shape)))  # Gumbel-max sampling
                actions = np.argmax(logp_all + g, axis=-1)
                logp = np.take_along_axis(logp_all, actions[:, None], -1)[:, 0]
                entropy = np_categorical_entropy(logp_all)
            else:
                logstd = self.logstd[k]
                noise = rng.standard_normal(h.shape)
                actions = h + noise * np.exp(logstd)
                logp = gaussian_log_prob_z(noise, logstd)
                entropy = np.full(h.shape[0], gaussian_entropy(logstd))
            out.append((actions, logp, values[k], entropy))
        return out


class NatureCNNActorCritic(nn.Module, _Heads):
    """Nature DQN CNN on 4x84x84 uint8 frames, shared by a categorical actor and the critic."""

    def __init__(self, action_space: spaces.Space, in_channels: int = 4) -> None:
        super().__init__()
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError("the Nature CNN needs a Discrete action space")
        self.discrete = True
        self.logstd = None
        g = math.sqrt(2)
        self.trunk = nn.Sequential(
            self._conv(in_channels, 32, 8, 4, g), nn.ReLU(),
            self._conv(32, 64, 4, 2, g), nn.ReLU(),
            self._conv(64, 64, 3, 1, g), nn.ReLU(),
            nn.Flatten(), _layer(64 * 7 * 7, 512, g), nn.ReLU(),
        )
        self.actor = _layer(512, int(action_space.n), 0.01)
        self.critic = _layer(512, 1, 1.0)
        # NHWC: oneDNN's CPU convolutions take about 1.1x less CPU time for a 256-frame
        # minibatch's forward + backward than in the default NCHW layout (same values to
        # float rounding)
        self.trunk.to(memory_format=torch.channels_last)

    @staticmethod
    def _conv(i: int, o: int, k: int, s: int, gain: float) -> nn.Conv2d:
        c = nn.Conv2d(i, o, k, s)
        nn.init.orthogonal_(c.weight, gain)
        nn.init.zeros_(c.bias)
        return c

    def _features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.trunk((obs.float() / 255.0).contiguous(memory_format=torch.channels_last))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self._features(obs)).squeeze(-1)

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        f = self._features(obs)
        logp, ent = self._dist_terms(self.actor(f), actions)
        return logp, ent, self.critic(f).squeeze(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        head = self.actor(self._features(obs))
        return self._dist_terms(head, head.argmax(-1))[1]

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self._sample(self.actor(self._features(obs)), deterministic)

    def act_value(self, obs: torch.Tensor):
        """(actions, log-probs, values, entropies) in one trunk pass, for the rollout."""
        f = self._features(obs)
        head = self.actor(f)
        actions = torch.multinomial(torch.log_softmax(head, -1).exp(), 1).squeeze(-1)
        logp, entropy = self._dist_terms(head, actions)
        return actions, logp, self.critic(f).squeeze(-1), entropy


def stackable(net: nn.Module) -> bool:
    """Whether ``net`` is the tanh MLP actor-critic that the stacked learner, its fast update and
    the numpy rollout policy compute: exactly :class:`MLPActorCritic` with Linear and Tanh layers.
    Any other network (a subclass with ReLU or LayerNorm, say) trains through its own modules
    and autograd instead."""
    return type(net) is MLPActorCritic and all(
        isinstance(m, (nn.Linear, nn.Tanh)) for seq in (net.actor, net.critic) for m in seq)


def build_actor_critic(obs_space: spaces.Box, action_space: spaces.Space, *, hidden: tuple[int, ...],
                       critic_hidden: tuple[int, ...] | None = None, activation: str = "tanh") -> nn.Module:
    """The built-in network of a flat Box observation (:class:`MLPActorCritic`; its tanh form
    takes the fast path). Every other space builds :class:`ppobr.spaces.SpacesActorCritic`, and
    an env family may name its own network (:data:`NETWORKS`)."""
    if len(obs_space.shape) != 1:
        raise ValueError(
            f"MLP policies need flat observations, got shape {obs_space.shape}; "
            "use --policy auto (a CNN for images) or flatten the observation"
        )
    return MLPActorCritic(int(obs_space.shape[0]), action_space, hidden, critic_hidden, activation)


def _from_spaces(plan: SpacePlan, *, pi: tuple[int, ...], vf: tuple[int, ...], activation: str,
                 builtin: Callable[..., nn.Module] | None) -> nn.Module:
    """The network the spaces call for: the built-in MLP (``builtin``, :func:`build_actor_critic`
    by default; its tanh form is what the fast update covers) for a flat Box observation with
    Discrete or 1-D Box actions, else :class:`ppobr.spaces.SpacesActorCritic`."""
    if plan.builtin_mlp:
        extra = {} if pi == vf and activation == "tanh" else {"critic_hidden": vf, "activation": activation}
        return (builtin or build_actor_critic)(plan.observation_space, plan.action_space, hidden=pi, **extra)
    return SpacesActorCritic(plan.layout, plan.actions, pi, vf, activation)


def _nature_cnn(plan: SpacePlan, **_: Any) -> nn.Module:
    """The Nature DQN CNN on stacked frames (channels first), whatever the MLP settings."""
    return NatureCNNActorCritic(plan.action_space, in_channels=plan.observation_space.shape[0])


NETWORKS: dict[str, Callable[..., nn.Module]] = {"spaces": _from_spaces, "nature_cnn": _nature_cnn}
"""The network builders an env family names (``EnvFamily.network``): ``builder(plan, *, pi, vf,
activation, builtin) -> nn.Module``."""


def build_network(plan: SpacePlan, *, network: str = "spaces", pi: tuple[int, ...], vf: tuple[int, ...],
                  activation: str = "tanh", policy: Callable[..., nn.Module] | None = None, policy_name: str = "policy",
                  builtin: Callable[..., nn.Module] | None = None, lstm_hidden: int = 128) -> nn.Module:
    """A run's network: the user's ``policy`` factory's module (:class:`ppobr.spaces.ModulePolicy`);
    else the LSTM of ``--policy lstm``; else the env family's ``network`` (:data:`NETWORKS`:
    ``spaces`` builds from the spaces, the tanh MLP of a flat Box being the fast path's)."""
    if policy is not None:
        return ModulePolicy(policy(plan.observation_space, plan.action_space), plan.layout, plan.actions, policy_name)
    if policy_name == "lstm":
        from ppobr.spaces.recurrent import RecurrentActorCritic

        return RecurrentActorCritic(plan.layout, plan.actions, lstm_hidden)
    has_image = plan.layout.has_image
    if policy_name == "cnn" and not has_image:
        raise ValueError("policy='cnn' needs an image observation (a uint8 HxWxC or CxHxW Box); this env has "
                         "none: use --policy auto or mlp")
    if policy_name == "mlp" and has_image:
        raise ValueError("policy='mlp' was asked for, but the observation holds an image, which auto encodes "
                         "with a CNN: use --policy auto (or cnn)")
    try:
        build = NETWORKS[network]
    except KeyError:
        raise ValueError(f"network={network!r} is unknown; choose one of {', '.join(NETWORKS)}") from None
    return build(plan, pi=pi, vf=vf, activation=activation, builtin=builtin)


def policy_path(factory: Callable[..., nn.Module]) -> str:
    """The ``module:name`` path config.json records for a ``policy=`` factory."""
    return f"{getattr(factory, '__module__', '?')}:{getattr(factory, '__qualname__', type(factory).__qualname__)}"


def recorded_policy(config: Any) -> Any:
    """``config`` with the network its run was trained with: on ``resume`` with ``policy`` left
    at auto, the ``policy`` the run's config.json recorded (a factory's path, say)."""
    if not (config.resume and config.run_dir and config.policy == "auto"):
        return config
    run = RunDir(config.run_dir)
    saved = run.read_config().get("policy", "auto") if run.config_path.is_file() else "auto"
    return dataclasses.replace(config, policy=saved)


def load_policy_factory(path: str) -> Callable[..., nn.Module]:
    """The ``policy=`` factory a ``module:function`` path names (``--policy mypkg.nets:make``)."""
    module, sep, name = path.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"policy={path!r} is invalid: give auto, or module:function naming a factory "
                         "(observation_space, action_space) -> torch.nn.Module")
    again = "; from Python, pass the factory itself again (policy=...)"
    try:
        obj: Any = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"policy={path!r}: cannot import {module!r} ({exc}){again}") from None
    for part in name.split("."):
        obj = getattr(obj, part, None)
    if not callable(obj):
        raise ValueError(f"policy={path!r}: {module} has no function {name}{again}")
    return obj


def network_kind(net: nn.Module) -> str:
    if isinstance(net, NatureCNNActorCritic):
        return "cnn"
    return "mlp" if isinstance(net, MLPActorCritic) else type(net).__name__


def describe(net: nn.Module) -> dict[str, Any]:
    return {"kind": network_kind(net), "parameters": sum(p.numel() for p in net.parameters())}
