"""Actors and critics over a fixed agent axis, shared (with an agent id) or one per agent.

Every tensor carries the agent axis second to last: ``[..., A, features]``. A shared network
sees the observation zero-padded to the largest agent's size plus a one-hot agent id, and its
outputs are padded the same way (invalid action logits are masked out, unused action
dimensions are left out of log-probabilities and entropies), so agents with different spaces
can share parameters. Separate networks see exactly their own agent's sizes.

The rollout steps the envs with :class:`NumpyActorCritic`, a frozen numpy copy of the networks
(as the single-agent trainer's ``NumpyStackedPolicy``): one step's forward on a handful of rows costs
torch's eager dispatch more than the maths, and numpy does it in a fraction of the time.

The action distributions are written out by hand instead of through ``torch.distributions``:
on the small batches of a rollout step its argument validation costs more than the maths.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ppobr.functional import (
    MASKED_LOGIT,
    categorical_log_prob_entropy,
    gaussian_entropy,
    gaussian_log_prob,
    gaussian_log_prob_z,
    np_categorical_entropy,
    np_log_softmax,
)
from ppobr.marl.envs import EnvSpec
from ppobr.normalize import RunningMeanStd

__all__ = ["MultiAgentMLP", "ActorCritic", "NumpyActorCritic", "ValueNorm"]



def _mlp(inp: int, out: int, hidden: int, out_gain: float) -> nn.Sequential:
    layers = [nn.Linear(inp, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
              nn.Linear(hidden, out)]
    for layer, gain in zip(layers[::2], (math.sqrt(2), math.sqrt(2), out_gain)):
        # orthogonal init with a small output gain: the PPO reference implementations' choice,
        # which starts the policy near-uniform and the value near zero
        nn.init.orthogonal_(layer.weight, gain)
        nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class MultiAgentMLP(nn.Module):
    """``[..., A, max(in_dims)] -> [..., A, max(out_dims)]``, shared or one MLP per agent."""

    def __init__(self, in_dims: Sequence[int], out_dims: Sequence[int], hidden: int,
                 share: bool, out_gain: float) -> None:
        super().__init__()
        self.in_dims, self.out_dims = tuple(in_dims), tuple(out_dims)
        self.num_agents = len(in_dims)
        self.share = share
        self.out_max = max(out_dims)
        if share:
            # the agent id lets one network still behave differently per agent
            id_dims = self.num_agents if self.num_agents > 1 else 0
            self.net = _mlp(max(in_dims) + id_dims, self.out_max, hidden, out_gain)
            self.register_buffer("agent_ids", torch.eye(self.num_agents)[:, :id_dims].clone())
        else:
            self.nets = nn.ModuleList(_mlp(i, o, hidden, out_gain) for i, o in zip(in_dims, out_dims))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.share:
            if self.agent_ids.shape[1]:
                ids = self.agent_ids.expand(*x.shape[:-2], *self.agent_ids.shape)
                x = torch.cat([x, ids], dim=-1)
            return self.net(x)
        outs = []
        for i, net in enumerate(self.nets):
            y = net(x[..., i, : self.in_dims[i]])
            if y.shape[-1] < self.out_max:
                y = nn.functional.pad(y, (0, self.out_max - y.shape[-1]))
            outs.append(y)
        return torch.stack(outs, dim=-2)


class ActorCritic(nn.Module):
    """The policy of every agent and its critic; see the module docstring for shapes."""

    def __init__(self, spec: EnvSpec, *, centralized: bool, share: bool, hidden: int = 64) -> None:
        super().__init__()
        self.spec = spec
        self.discrete = spec.discrete
        self.centralized = centralized
        A = spec.num_agents
        self.actor = MultiAgentMLP(spec.obs_dims, spec.action_dims, hidden, share, out_gain=0.01)
        critic_in = [spec.critic_state_dim] * A if centralized else list(spec.obs_dims)
        self.critic = MultiAgentMLP(critic_in, [1] * A, hidden, share, out_gain=1.0)
        valid = torch.zeros(A, spec.max_action_dim, dtype=torch.bool)
        for i, n in enumerate(spec.action_dims):
            valid[i, :n] = True
        self.register_buffer("action_valid", valid)
        self._all_valid = bool(valid.all())  # then no logit needs masking
        if not self.discrete:
            # state-independent log-std, one row per agent (also when the mean network is
            # shared): each agent's exploration, and so its entropy signal, can evolve apart
            self.log_std = nn.Parameter(torch.zeros(A, spec.max_action_dim))
            lo = torch.zeros(A, spec.max_action_dim)
            hi = torch.zeros(A, spec.max_action_dim)
            for i, n in enumerate(spec.action_dims):
                lo[i, :n] = torch.tensor(spec.action_low[i])
                hi[i, :n] = torch.tensor(spec.action_high[i])
            self.register_buffer("action_low", lo)
            self.register_buffer("action_high", hi)

    # ------------------------------------------------------------------ pieces
    def critic_input(self, obs: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        """[..., A, in]: the agent's own observation (IPPO) or the global state (MAPPO)."""
        if not self.centralized:
            return obs
        assert state is not None, "a centralised critic needs the global state"
        return state.unsqueeze(-2).expand(*state.shape[:-1], self.spec.num_agents, state.shape[-1])

    def value(self, critic_in: torch.Tensor) -> torch.Tensor:
        return self.critic(critic_in).squeeze(-1)

    def _logits(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.actor(obs)
        return out if self._all_valid else out.masked_fill(~self.action_valid, MASKED_LOGIT)

    def _log_prob_entropy(self, out: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete:
            return categorical_log_prob_entropy(out, actions)
        mask = self.action_valid.to(out.dtype)  # padding of agents with fewer action dims
        log_std = self.log_std.expand_as(out)
        return gaussian_log_prob(out, log_std, actions, mask), gaussian_entropy(log_std, mask)

    # ------------------------------------------------------------------ public
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample (or take the mode of) every agent's action: ``(action, log_prob, entropy)``."""
        if self.discrete:
            logits = self._logits(obs)
            if deterministic:
                action = logits.argmax(-1)
            else:
                probs = torch.softmax(logits, dim=-1)
                flat = probs.reshape(-1, probs.shape[-1])
                action = torch.multinomial(flat, 1).reshape(probs.shape[:-1])
            logp, ent = self._log_prob_entropy(logits, action)
            return action, logp, ent
        mean = self.actor(obs)
        if deterministic:
            action = mean
        else:
            action = mean + torch.exp(self.log_std) * torch.randn_like(mean)
        action = action * self.action_valid.to(mean.dtype)
        logp, ent = self._log_prob_entropy(mean, action)
        return action, logp, ent

    def evaluate_actions(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self._logits(obs) if self.discrete else self.actor(obs)
        return self._log_prob_entropy(out, actions)


Layers = list[tuple[np.ndarray, np.ndarray]]
"""``(weight, bias [A or 1, out])`` per layer, float32: ``weight`` is ``[in, out]`` for a network
shared by every agent and ``[A, in, out]`` for one network per agent."""


def _numpy_layers(mlp: MultiAgentMLP) -> Layers:
    """``mlp`` as numpy matrices: a shared network's one-hot agent id becomes a per-agent
    first-layer bias (the id's weight rows); separate networks are stacked, with zero rows for
    the input padding and zero columns for the output padding."""
    def lin(m: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
        return m.weight.detach().cpu().numpy().T.copy(), m.bias.detach().cpu().numpy().copy()

    if mlp.share:
        (w1, b1), (w2, b2), (w3, b3) = (lin(m) for m in mlp.net if isinstance(m, nn.Linear))
        d = max(mlp.in_dims)
        bias1 = b1 + w1[d:] if w1.shape[0] > d else b1[None]  # [A, H]: the id rows, one per agent
        return [(np.ascontiguousarray(w1[:d]), bias1), (w2, b2[None]), (w3, b3[None])]
    per = [[lin(m) for m in net if isinstance(m, nn.Linear)] for net in mlp.nets]
    layers: Layers = []
    for k in range(3):
        rows = max(p[k][0].shape[0] for p in per)
        cols = max(p[k][0].shape[1] for p in per)
        w = np.zeros((len(per), rows, cols), np.float32)
        b = np.zeros((len(per), cols), np.float32)
        for i, p in enumerate(per):
            wi, bi = p[k]
            w[i, : wi.shape[0], : wi.shape[1]] = wi
            b[i, : bi.shape[0]] = bi
        layers.append((w, b))
    return layers


class NumpyActorCritic:
    """A frozen numpy copy of an :class:`ActorCritic` for stepping the envs (rebuilt after
    every update). It samples from the same distributions with the caller's numpy generator:
    discrete actions by Gumbel-max, Gaussian ones as ``mean + std * noise``. Float32, as the
    torch networks compute."""

    def __init__(self, net: ActorCritic) -> None:
        self.spec = net.spec
        self.discrete = net.discrete
        self.centralized = net.centralized
        self.actor = _numpy_layers(net.actor)
        self.critic = _numpy_layers(net.critic)
        self.valid = net.action_valid.cpu().numpy().copy()  # [A, max_action_dim]
        self.all_valid = bool(self.valid.all())
        self.log_std = None if self.discrete else net.log_std.detach().cpu().numpy().copy()
        self._index: tuple[np.ndarray, np.ndarray] | None = None

    @staticmethod
    def _forward(layers: Layers, x: np.ndarray) -> np.ndarray:
        """``x``: [E, A or 1, in] -> [E, A, out]."""
        for k, (w, b) in enumerate(layers):
            if w.ndim == 2:  # one matrix for every agent: a single 2-D product, no transposes
                y = (x.reshape(-1, x.shape[-1]) @ w).reshape(*x.shape[:-1], w.shape[-1]) + b
            else:
                y = np.matmul(x.transpose(1, 0, 2), w).transpose(1, 0, 2) + b
            x = np.tanh(y) if k < len(layers) - 1 else y
        return x

    def value(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """[E, A] values (normalised units) of ``obs`` [E, A, obs] or, centralised, ``state`` [E, S]."""
        if self.centralized:
            assert state is not None, "a centralised critic needs the global state"
            v = self._forward(self.critic, state[:, None])[..., 0]
        else:
            v = self._forward(self.critic, obs)[..., 0]
        if v.shape[1] != self.spec.num_agents:  # one critic on one state: the same for every agent
            v = np.broadcast_to(v, (v.shape[0], self.spec.num_agents))
        return v

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample every agent's action for ``obs`` [E, A, obs]: ``(action, log_prob, entropy)``."""
        out = self._forward(self.actor, obs)
        if self.discrete:
            logits = out if self.all_valid else np.where(self.valid, out, np.float32(MASKED_LOGIT))
            logp_all = np_log_softmax(logits)
            # Gumbel-max: one uniform draw per logit, no loop over envs or agents
            gumbel = -np.log(-np.log(rng.random(logits.shape)))
            action = np.argmax(logp_all + gumbel, axis=-1)
            if self._index is None or self._index[0].shape != action.shape:
                self._index = np.indices(action.shape, sparse=True)
            logp = logp_all[(*self._index, action)]
            ent = np_categorical_entropy(logp_all)
            return action, logp, ent
        assert self.log_std is not None
        mask = self.valid.astype(np.float32)
        noise = rng.standard_normal(out.shape, np.float32)
        action = (out + np.exp(self.log_std) * noise) * mask
        z = (action - out) * np.exp(-self.log_std)
        logp = gaussian_log_prob_z(z, self.log_std, mask)
        ent = np.broadcast_to(gaussian_entropy(self.log_std, mask), logp.shape)
        return action, logp, ent


class ValueNorm:
    """Running mean/std of the returns each critic is trained on (MAPPO's value normalisation).

    A shared critic has one statistic for all agents; separate critics have one each, since
    agents' returns can live on different scales.
    """

    def __init__(self, num_agents: int, shared: bool, enabled: bool = True,
                 groups: list[int] | None = None) -> None:
        self.enabled = enabled
        # groups: the statistic of each agent (the space path's shared networks: one per space group)
        self.groups = list(groups) if groups is not None else [0] * num_agents if shared else list(range(num_agents))
        self.stats = [RunningMeanStd(()) for _ in range(max(self.groups) + 1)]

    def _mean_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        mean = torch.tensor([float(self.stats[g].mean) for g in self.groups], dtype=torch.float32)
        var = torch.tensor([float(self.stats[g].var) for g in self.groups], dtype=torch.float32)
        return mean, torch.sqrt(var + 1e-8)

    def update(self, returns: torch.Tensor, alive: torch.Tensor) -> None:
        """``returns``/``alive``: [..., A]; only alive entries count."""
        if not self.enabled:
            return
        ret, live = returns.double().numpy(), alive.numpy()
        for g, stat in enumerate(self.stats):
            cols = [i for i, gi in enumerate(self.groups) if gi == g]
            vals = ret[..., cols][live[..., cols]]
            if vals.size:
                stat.update(vals.reshape(-1))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
        mean, std = self._mean_std()
        return (x - mean) / std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
        mean, std = self._mean_std()
        return x * std + mean

    def state_dict(self) -> dict:
        return {"enabled": self.enabled, "groups": list(self.groups),
                "stats": [s.state_dict() for s in self.stats]}

    def load_state_dict(self, state: dict) -> None:
        for s, st in zip(self.stats, state["stats"]):
            s.load_state_dict(st)
