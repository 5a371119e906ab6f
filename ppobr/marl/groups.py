"""The networks of the multi-agent trainer's space path: one per space group, built from the
single-agent side's modules (:mod:`ppobr.spaces`), over the ``[..., A, size]`` agent axis.

Per group (:class:`~ppobr.marl.spaces.SpaceGroup`):

* ``--policy auto|mlp|cnn``: IPPO is one :class:`~ppobr.spaces.policy.SpacesActorCritic` (the
  encoder of the group's observation, a CNN for images, shared by separate actor and critic
  MLPs); MAPPO's actor is one, and its critic another on the global state (with the agent id
  when the group shares), of which only the value head is used.
* ``--policy lstm`` (MAPPO's recurrent variant): an actor and a critic
  :class:`~ppobr.spaces.recurrent.RecurrentActorCritic` each, so each agent carries two LSTM
  states (the actor's, the critic's). The state resets where ``starts`` says (an episode began,
  or the agent was not alive at the step before: its death ends its memory), and the update
  replays whole env sequences from the rollout's stored initial state.

The state of every agent is one tensor ``[E, A, 2 (actor, critic), 2 (h, c), H]``.
Stored observations are padded per agent to the largest size; each group reads its columns.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from ppobr.marl.spaces import ID_KEY, SpaceGroup
from ppobr.spaces.encoders import observation_layout
from ppobr.spaces.policy import ModulePolicy, SpacesActorCritic
from ppobr.spaces.recurrent import RecurrentActorCritic

__all__ = ["GroupedActorCritic"]


def _critic_layout(state: spaces.Box, n: int):
    """What a centralised critic reads: the state, with the agent id when ``n`` agents share it."""
    sp = state if n == 1 else spaces.Dict({"state": state, ID_KEY: spaces.Discrete(n)})
    return observation_layout(sp)


class GroupedActorCritic(nn.Module):
    """Every agent's actor and critic, one network (pair) per space group."""

    def __init__(self, groups: Sequence[SpaceGroup], num_agents: int, *, centralized: bool,
                 state_space: spaces.Box | None, hidden: int = 64, recurrent: bool = False,
                 lstm_hidden: int = 64, factory: Callable[..., nn.Module] | None = None) -> None:
        super().__init__()
        self.groups = list(groups)
        self.num_agents = num_agents
        self.centralized = centralized
        self.recurrent = recurrent
        self.lstm_hidden = lstm_hidden
        if centralized and state_space is None:
            raise ValueError("--algo mappo needs the env's global state (env.state()) on these spaces, and this env "
                             "has none; use --algo ippo")
        self.critic_layouts = [_critic_layout(state_space, len(g.agents)) if centralized else g.plan.layout
                               for g in self.groups]
        self.actors, self.critics = nn.ModuleList(), nn.ModuleList()
        for g, clay in zip(self.groups, self.critic_layouts):
            layout, dist = g.plan.layout, g.plan.actions
            if recurrent:
                self.actors.append(RecurrentActorCritic(layout, dist, lstm_hidden))
                self.critics.append(RecurrentActorCritic(clay, dist, lstm_hidden))
            elif factory is not None:  # a user's module for the group's spaces (docs/spaces.md's protocol)
                self.actors.append(ModulePolicy(factory(g.observation_space, g.action_space), layout, dist,
                                                name=f"policy (for {', '.join(g.agents)})"))
                if centralized:
                    self.critics.append(SpacesActorCritic(clay, dist, (hidden, hidden), (hidden, hidden)))
            else:
                self.actors.append(SpacesActorCritic(layout, dist, (hidden, hidden), (hidden, hidden)))
                if centralized:
                    self.critics.append(SpacesActorCritic(clay, dist, (hidden, hidden), (hidden, hidden)))
        order = [c for g in self.groups for c in g.columns]
        self.register_buffer("inverse", torch.as_tensor(np.argsort(order), dtype=torch.int64), persistent=False)
        self.max_width = max(g.act_width for g in self.groups)

    def _critic(self, i: int) -> nn.Module:
        return self.critics[i] if len(self.critics) else self.actors[i]

    def initial_state(self, num_envs: int) -> torch.Tensor:
        """Zeros ``[E, A, 2, 2, H]``: every agent's actor and critic LSTM state before its first step."""
        return torch.zeros(num_envs, self.num_agents, 2, 2, self.lstm_hidden)

    # ---------------------------------------------------------------- inputs, per group
    @staticmethod
    def _rows(x: torch.Tensor, g: SpaceGroup, lead: int) -> torch.Tensor:
        """``x [*lead, A, D]`` -> the group's stored observations ``[*lead, n, *store_shape]``."""
        part = x[(slice(None),) * lead + (list(g.columns), slice(0, g.size))]
        return part.reshape(*part.shape[:lead + 1], *g.plan.layout.store_shape)

    def _critic_rows(self, i: int, obs: torch.Tensor, state: torch.Tensor | None, lead: int) -> torch.Tensor:
        """What group ``i``'s critic reads, ``[*lead, n, *stored]``: its observations (IPPO) or
        the state packed with each agent's id (MAPPO)."""
        g = self.groups[i]
        if not self.centralized:
            return self._rows(obs, g, lead)
        assert state is not None, "a centralised critic needs the global state"
        n = len(g.agents)
        st = state.unsqueeze(lead).expand(*state.shape[:lead], n, state.shape[-1])
        if n == 1:
            return st.reshape(*st.shape[:lead + 1], *self.critic_layouts[i].store_shape)
        ids = torch.arange(n, dtype=st.dtype, device=st.device).expand(*st.shape[:-1]).unsqueeze(-1)
        parts = {ID_KEY: ids, "state": st}
        return torch.cat([parts[leaf.key] for leaf in self.critic_layouts[i].leaves], -1)

    def _actions(self, act: torch.Tensor, g: SpaceGroup, lead: int) -> torch.Tensor:
        """Stored action vectors ``[*lead, A, W]`` -> the group's actions in its distribution's form."""
        dist = g.plan.actions
        a = act[(slice(None),) * lead + (list(g.columns), slice(0, g.act_width))]
        if dist.store_shape == ():
            return a[..., 0].round().long()
        return a.round().long() if dist.store_dtype == np.int64 else a

    def _gather(self, parts: list[torch.Tensor]) -> torch.Tensor:
        """Per-group tensors ``[..., n_g]`` -> ``[..., A]`` in ``possible_agents`` order."""
        return torch.cat(parts, -1)[..., self.inverse]

    def _widen(self, a: torch.Tensor, g: SpaceGroup, lead: int) -> torch.Tensor:
        """A group's sampled actions as stored vectors ``[*lead, n, max_width]``."""
        a = a.to(torch.float32)
        a = a.reshape(*a.shape[:lead + 1], -1)
        return nn.functional.pad(a, (0, self.max_width - a.shape[-1]))

    # ---------------------------------------------------------------- the rollout
    @torch.no_grad()
    def step(self, obs: torch.Tensor, state: torch.Tensor | None, rstate: torch.Tensor | None = None,
             starts: torch.Tensor | None = None, deterministic: bool = False):
        """One step of ``E`` copies: ``obs [E, A, D]`` -> (actions ``[E, A, W]``, log-probs, entropies,
        values ``[E, A]``, the new recurrent state or None), on the host whatever the network's device."""
        obs, state, rstate, starts = self._to_device(obs, state, rstate, starts)
        E = obs.shape[0]
        logps, ents, values = [], [], []
        new = None if rstate is None else rstate.clone()
        out_actions = torch.zeros(E, self.num_agents, self.max_width, device=obs.device)
        for i, g in enumerate(self.groups):
            n, cols = len(g.agents), list(g.columns)
            x = self._rows(obs, g, 1).reshape(E * n, *g.plan.layout.store_shape)
            cx = self._critic_rows(i, obs, state, 1)
            cx = cx.reshape(E * n, *cx.shape[2:])
            if self.recurrent:
                rs = rstate[:, cols].reshape(E * n, 2, 2, -1)
                st = starts[:, cols].reshape(E * n).to(torch.float32)
                a, lp, _, ent, h_actor = self.actors[i].act_value_recurrent(
                    x, rs[:, 0].transpose(0, 1), st, deterministic)
                v, h_critic = self.critics[i].value_step(cx, rs[:, 1].transpose(0, 1), st)
                new[:, cols] = torch.stack([h_actor.transpose(0, 1), h_critic.transpose(0, 1)], 1).reshape(
                    E, n, 2, 2, -1)
            else:
                head, v, mask = self.actors[i].heads(x)
                dist = g.plan.actions
                a = dist.sample(head, self.actors[i].logstd, mask, deterministic)
                lp, ent = dist.log_prob_entropy(head, self.actors[i].logstd, a, mask)
                if self.centralized:
                    v = self.critics[i].value(cx)
            out_actions[:, cols] = self._widen(a.reshape(E, n, *a.shape[1:]), g, 1)
            logps.append(lp.reshape(E, n))
            ents.append(ent.reshape(E, n))
            values.append(v.reshape(E, n))
        return (out_actions.cpu(), self._gather(logps).cpu(), self._gather(ents).cpu(), self._gather(values).cpu(),
                None if new is None else new.cpu())

    def _to_device(self, *xs: torch.Tensor | None) -> list[torch.Tensor | None]:
        dev = self.inverse.device
        return [None if x is None else x.to(dev) for x in xs]

    @torch.no_grad()
    def value(self, obs: torch.Tensor, state: torch.Tensor | None, rstate: torch.Tensor | None = None,
              starts: torch.Tensor | None = None) -> torch.Tensor:
        """``[E, A]`` values of one more observation (the recurrent state is read, not kept), on the host."""
        obs, state, rstate, starts = self._to_device(obs, state, rstate, starts)
        E = obs.shape[0]
        values = []
        for i, g in enumerate(self.groups):
            n, cols = len(g.agents), list(g.columns)
            cx = self._critic_rows(i, obs, state, 1)
            cx = cx.reshape(E * n, *cx.shape[2:])
            if self.recurrent:
                rs = rstate[:, cols].reshape(E * n, 2, 2, -1)
                v, _ = self.critics[i].value_step(cx, rs[:, 1].transpose(0, 1),
                                                  starts[:, cols].reshape(E * n).to(torch.float32))
            else:
                v = self._critic(i).value(cx)
            values.append(v.reshape(E, n))
        return self._gather(values).cpu()

    # ---------------------------------------------------------------- the update
    def evaluate(self, mb: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log-probs, entropies, values) of a minibatch: ``[M, A]`` samples, or for the
        recurrent policy ``[M, T, A]`` whole sequences of ``M`` env copies."""
        if self.recurrent:
            return self._evaluate_sequences(mb)
        obs, act = mb["obs"], mb["act"]
        M = obs.shape[0]
        logps, ents, values = [], [], []
        for i, g in enumerate(self.groups):
            n = len(g.agents)
            x = self._rows(obs, g, 1).reshape(M * n, *g.plan.layout.store_shape)
            a = self._actions(act, g, 1)
            lp, ent, v = self.actors[i].evaluate(x, a.reshape(M * n, *a.shape[2:]))
            if self.centralized:
                cx = self._critic_rows(i, obs, mb.get("state"), 1)
                v = self.critics[i].value(cx.reshape(M * n, *cx.shape[2:]))
            logps.append(lp.reshape(M, n))
            ents.append(ent.reshape(M, n))
            values.append(v.reshape(M, n))
        return self._gather(logps), self._gather(ents), self._gather(values)

    def _evaluate_sequences(self, mb: dict[str, torch.Tensor]):
        obs, act, starts, rstate = mb["obs"], mb["act"], mb["start"], mb["rstate"]
        M, T = obs.shape[:2]
        logps, ents, values = [], [], []

        def seq(x: torch.Tensor, n: int) -> torch.Tensor:  # [M, T, n, ...] -> [M * n, T, ...]
            return x.transpose(1, 2).reshape(M * n, T, *x.shape[3:])

        def back(y: torch.Tensor, n: int) -> torch.Tensor:  # [M * n, T] -> [M, T, n]
            return y.reshape(M, n, T).transpose(1, 2)

        for i, g in enumerate(self.groups):
            n, cols = len(g.agents), list(g.columns)
            rs = rstate[:, cols].reshape(M * n, 2, 2, -1)
            st = seq(starts[:, :, cols], n)
            lp, ent, _ = self.actors[i].evaluate_sequences(seq(self._rows(obs, g, 2), n),
                                                           seq(self._actions(act, g, 2), n), st, rs[:, 0])
            v = self.critics[i].value_sequences(seq(self._critic_rows(i, obs, mb.get("state"), 2), n), st, rs[:, 1])
            logps.append(back(lp, n))
            ents.append(back(ent, n))
            values.append(back(v, n))
        return self._gather(logps), self._gather(ents), self._gather(values)

    # ---------------------------------------------------------------- PPO-BR's normaliser
    def max_entropies(self, obs: np.ndarray, alive: np.ndarray) -> list[tuple[float, int] | None]:
        """Per agent: (the sum over its alive states in ``obs [N, A, D]`` of its largest possible
        entropy, how many) — per state over its legal actions with a mask; None with a Box factor."""
        out: list[tuple[float, int] | None] = [None] * self.num_agents
        for g in self.groups:
            dist, layout = g.plan.actions, g.plan.layout
            for c in g.columns:
                live = alive[:, c]
                k = int(live.sum())
                if layout.mask_from is None:
                    m = dist.max_entropy()
                    out[c] = None if m is None else (float(m) * k, k)
                    continue
                masks = layout.masks(obs[live, c, : g.size])
                per = dist.max_entropy(torch.from_numpy(np.ascontiguousarray(masks)))
                out[c] = None if per is None else (float(per.sum()), k)
        return out
