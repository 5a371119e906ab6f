"""The recurrent policy of ``--policy lstm``: the space's encoder, one LSTM, then the actor's
and the critic's linear heads (the layout of CleanRL's ``ppo_atari_lstm``: one LSTM state that
both heads read, which is also sb3-contrib ``RecurrentPPO``'s ``shared_lstm=True``).

What makes PPO with memory correct, and where it lives:

* the state resets at episode starts: every step takes ``starts [B]`` (1 where the env copy's
  episode began with this observation) and zeroes the state of those copies before the LSTM
  reads the observation, in the rollout and again in the update;
* the update replays whole env sequences: :meth:`evaluate_sequences` takes ``[B, T, ...]``
  (env copies, then time, as the trainer lays the batch out for a recurrent policy), the
  rollout's *initial* state of each copy and the starts, and unrolls the LSTM over T; a
  minibatch is a set of env copies, never a slice of time;
* the state is ``[2, B, H]`` (h and c), a tensor the trainer carries between rollouts and puts
  in checkpoints, so a resumed run continues from the same state.

Everything else (the distribution, masks, log-std, max entropy) is :class:`SpacePolicy`'s.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ppobr.spaces.distributions import ActionDistribution
from ppobr.spaces.encoders import ObservationEncoder, ObsLayout
from ppobr.spaces.policy import SpacePolicy, init_linear

__all__ = ["RecurrentActorCritic"]


class RecurrentActorCritic(SpacePolicy):
    """Encoder -> LSTM(``hidden``) -> actor head and critic head (see the module docstring)."""

    recurrent = True

    def __init__(self, layout: ObsLayout, dist: ActionDistribution, hidden: int = 128) -> None:
        super().__init__(layout, dist)
        if not (isinstance(hidden, int) and hidden >= 1):
            raise ValueError(f"lstm_hidden={hidden!r} is invalid: use an integer >= 1")
        self.hidden = hidden
        self.encoder = ObservationEncoder(layout)
        # a flat input passes one tanh layer first, as CleanRL's trunk does before its LSTM
        self.trunk = nn.Sequential(init_linear(self.encoder.out_dim, hidden, math.sqrt(2)), nn.Tanh())
        self.lstm = nn.LSTM(hidden, hidden)
        for name, p in self.lstm.named_parameters():
            if "bias" in name:
                nn.init.zeros_(p)
            else:
                nn.init.orthogonal_(p, 1.0)
        self.actor = init_linear(hidden, dist.head_size, 0.01)
        self.critic = init_linear(hidden, 1, 1.0)

    def initial_state(self, n: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """The state of ``n`` env copies before their first step: zeros ``[2, n, H]``."""
        return torch.zeros(2, n, self.hidden, device=device)

    def _unroll(self, obs: torch.Tensor, starts: torch.Tensor, state: torch.Tensor):
        """``obs [T, B, *stored]``, ``starts [T, B]``, ``state [2, B, H]`` -> (features
        ``[T, B, H]``, mask ``[T, B, ...]`` or None, the state after the last step)."""
        T, B = obs.shape[:2]
        parts, mask = self.layout.unpack(obs.reshape(T * B, *obs.shape[2:]))
        x = self.trunk(self.encoder(parts)).reshape(T, B, self.hidden)
        h, c = state[0].unsqueeze(0), state[1].unsqueeze(0)
        keep = (1.0 - starts.to(x.dtype)).unsqueeze(-1)  # [T, B, 1]
        out = []
        for t in range(T):
            h, c = h * keep[t], c * keep[t]  # a new episode starts from a zero state
            y, (h, c) = self.lstm(x[t:t + 1], (h, c))
            out.append(y[0])
        if mask is not None:
            mask = mask.reshape(T, B, *mask.shape[1:])
        return torch.stack(out), mask, torch.stack([h[0], c[0]])

    def heads(self, obs: torch.Tensor):
        raise TypeError("a recurrent policy needs its state: use act_value_recurrent / evaluate_sequences")

    def act_value_recurrent(self, obs: torch.Tensor, state: torch.Tensor, starts: torch.Tensor,
                            deterministic: bool = False):
        """One rollout step of ``B`` env copies: (actions, log-probs, values, entropies, the new state)."""
        f, mask, state = self._unroll(obs.unsqueeze(0), starts.unsqueeze(0), state)
        f = f[0]
        mask = None if mask is None else mask[0]
        head, value = self.actor(f), self.critic(f).squeeze(-1)
        actions = self.dist.sample(head, self.logstd, mask, deterministic)
        logp, entropy = self.dist.log_prob_entropy(head, self.logstd, actions, mask)
        return actions, logp, value, entropy, state

    def value_recurrent(self, obs: torch.Tensor, state: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """The critic's value of one more observation per copy, from ``state`` (no step kept)."""
        f, _, _ = self._unroll(obs.unsqueeze(0), starts.unsqueeze(0), state)
        return self.critic(f[0]).squeeze(-1)

    def value_step(self, obs: torch.Tensor, state: torch.Tensor, starts: torch.Tensor):
        """The critic's value of one step of ``B`` copies and the state after it (a critic-only
        network: the multi-agent trainer's recurrent critic)."""
        f, _, state = self._unroll(obs.unsqueeze(0), starts.unsqueeze(0), state)
        return self.critic(f[0]).squeeze(-1), state

    def value_sequences(self, obs: torch.Tensor, starts: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The critic's values ``[B, T]`` of whole sequences (the arguments of :meth:`evaluate_sequences`)."""
        f, _, _ = self._unroll(obs.transpose(0, 1), starts.transpose(0, 1), state.transpose(0, 1))
        return self.critic(f).squeeze(-1).transpose(0, 1)

    def evaluate_sequences(self, obs: torch.Tensor, actions: torch.Tensor, starts: torch.Tensor,
                           state: torch.Tensor):
        """The update's forward: ``obs [B, T, ...]``, ``actions [B, T, ...]``, ``starts [B, T]``
        and each copy's state at the rollout's start ``state [B, 2, H]`` -> (log-probs,
        entropies, values), each ``[B, T]``."""
        f, mask, _ = self._unroll(obs.transpose(0, 1), starts.transpose(0, 1), state.transpose(0, 1))
        f = f.transpose(0, 1)  # [B, T, H]
        if mask is not None:
            mask = mask.transpose(0, 1)
        head, value = self.actor(f), self.critic(f).squeeze(-1)
        logp, entropy = self.dist.log_prob_entropy(head, self.logstd, actions, mask)
        return logp, entropy, value
