"""Any agent's spaces in the multi-agent trainer: space groups, packed observations, env actions.

The fast path (``MultiAgentMLP`` and the numpy rollout) covers flat Box observations with all
Discrete or all 1-D Box actions, as before. Every other env goes through the single-agent side's
space modules (:mod:`ppobr.spaces`), per agent:

* **space groups**: agents whose observation *and* action spaces are equal form a group, and with
  ``share_parameters`` the group shares one network, which sees a one-hot agent id as one more
  observation entry (``agent_id``, one-hot encoded like any Discrete). Agents whose spaces differ
  never share a network: one network per group. Without ``share_parameters`` every agent is a
  group of its own (no id).
* **stored observations**: each agent's observation, with its id and its ``obs["action_mask"]``,
  is packed into one flat array by its group's :class:`~ppobr.spaces.encoders.ObsLayout`
  (:class:`PackedParallelEnv` does it on each env copy), so the vectoriser, its replay on resume
  and the checkpoints see one ``[E, A, max_size]`` array (uint8 when every group's packing is
  uint8: images stay bytes) padded per agent, as for flat Box envs;
* **actions**: one float32 vector per agent (the distribution's stored action: an index, the
  MultiDiscrete entries, the Dict/Tuple factors' columns) that :class:`PackedParallelEnv` turns
  back into the env's action (:class:`~ppobr.spaces.distributions.ActionDistribution`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.conversions import aec_to_parallel_wrapper
from pettingzoo.utils.env import ParallelEnv

from ppobr.errors import UnsupportedSpaceError
from ppobr.marl.vecenv import lean_aec_step
from ppobr.spaces import SpacePlan, space_plan
from ppobr.spaces.encoders import image_layout, parse_obs_keys
from ppobr.spaces.masks import NoLegalActionError, categorical_blocks

__all__ = ["ID_KEY", "SpaceGroup", "flat_spaces", "space_groups", "PackedParallelEnv", "PackedFactory", "spaces_spec",
           "check_group_masks", "state_space", "is_image_group"]

ID_KEY = "agent_id"
"""The observation entry a shared network reads its agent's index in the group from."""


def flat_spaces(env: Any) -> bool:
    """Whether every agent has a rank-1 Box observation and the actions are all Discrete (from 0)
    or all 1-D Box: the spaces of the fast path (:mod:`ppobr.marl.networks`)."""
    kinds = set()
    for a in env.possible_agents:
        osp, asp = env.observation_space(a), env.action_space(a)
        if not (type(osp) is spaces.Box and len(osp.shape) == 1):
            return False
        if type(asp) is spaces.Discrete and int(asp.start) == 0:  # other starts: the distribution shifts them
            kinds.add("discrete")
        elif type(asp) is spaces.Box and len(asp.shape) == 1:
            kinds.add("box")
        else:
            return False
    return len(kinds) == 1


def _input_space(space: spaces.Space, n: int) -> spaces.Space:
    """What a group's network reads: the agent's observation, with its id when ``n`` agents share."""
    if n == 1:
        return space
    if isinstance(space, spaces.Dict):
        if ID_KEY in space.spaces:
            raise UnsupportedSpaceError(f"the observation has an entry {ID_KEY!r}, the name the agent id of a "
                                        "shared network takes; rename it, or train with --no-share-parameters")
        return spaces.Dict({**space.spaces, ID_KEY: spaces.Discrete(n)})
    return spaces.Dict({"obs": space, ID_KEY: spaces.Discrete(n)})


def _input_keys(space: spaces.Space, n: int, obs_keys: str | None) -> tuple[str, ...] | None:
    keys = parse_obs_keys(obs_keys)
    if keys is None or n == 1:
        return keys
    if isinstance(space, spaces.Dict):
        return (*keys, ID_KEY)
    return (*(f"obs.{k}" for k in keys), ID_KEY)


@dataclass(frozen=True, eq=False)
class SpaceGroup:
    """Agents with equal spaces (one network when parameters are shared)."""

    index: int
    agents: tuple[str, ...]
    columns: tuple[int, ...]
    """The agents' positions in ``possible_agents``."""
    observation_space: spaces.Space
    action_space: spaces.Space
    plan: SpacePlan
    """The layout of what the network reads (with ``agent_id`` when the group shares) and the
    action distribution."""
    agent_id: bool = True

    @property
    def with_id(self) -> bool:
        return self.agent_id and len(self.agents) > 1

    @property
    def size(self) -> int:
        """Numbers in one agent's stored observation."""
        return math.prod(self.plan.layout.store_shape)

    @property
    def act_width(self) -> int:
        return self.plan.actions.act_width

    def pack(self, obs: Any, k: int) -> np.ndarray:
        """The ``k``-th agent of the group's raw observation as its flat stored array."""
        if self.with_id:
            obs = {**obs, ID_KEY: k} if isinstance(self.observation_space, spaces.Dict) else {"obs": obs, ID_KEY: k}
        return np.asarray(self.plan.layout.pack(obs)).reshape(-1)

    def env_action(self, vec: np.ndarray) -> Any:
        """One stored action (a float32 vector of :attr:`act_width`) as the env's action."""
        dist = self.plan.actions
        if dist.composite:
            return dist.env_action(vec)
        stored = vec[0] if dist.store_shape == () else vec
        if dist.store_dtype == np.int64:
            stored = np.rint(stored).astype(np.int64)
        out = dist.env_actions(np.asarray(stored)[None])[0]
        return int(out) if dist.store_shape == () else out

    def describe(self) -> list[str]:
        share = f"shared by {len(self.agents)} agents (one-hot {ID_KEY} input)" if self.with_id else \
            f"shared by {len(self.agents)} agents" if len(self.agents) > 1 else "its own"
        lines = [f"group {self.index}: {', '.join(self.agents)} - one network, {share}"]
        return lines + [f"  {s}" for s in self.plan.describe() if not s.startswith(f"observation: {ID_KEY}:")]


def space_groups(env: Any, share: bool, obs_keys: str | None = None, agent_id: bool = True) -> list[SpaceGroup]:
    """The agents of ``env`` in groups of equal spaces (each agent its own without ``share``);
    ``agent_id``: a shared group's network reads the agent's id (not for a user's ``policy=``
    module, which reads its own observation space as the protocol says); a space or key the
    trainer cannot take fails here, in one line naming the agent."""
    found: list[list[int]] = []
    agents = list(env.possible_agents)
    for i, a in enumerate(agents):
        osp, asp = env.observation_space(a), env.action_space(a)
        for members in found:
            b = agents[members[0]]
            if share and env.observation_space(b) == osp and env.action_space(b) == asp:
                members.append(i)
                break
        else:
            found.append([i])
    groups = []
    for g, cols in enumerate(found):
        a = agents[cols[0]]
        osp, asp = env.observation_space(a), env.action_space(a)
        n = len(cols) if agent_id else 1
        try:
            plan = space_plan(_input_space(osp, n), asp, _input_keys(osp, n, obs_keys))
        except (UnsupportedSpaceError, ValueError) as exc:
            raise type(exc)(f"agent {a!r}: {exc}") from None
        groups.append(SpaceGroup(g, tuple(agents[c] for c in cols), tuple(cols), osp, asp, plan, agent_id))
    return groups


def state_space(env: Any, state_dim: int | None) -> spaces.Box | None:
    """The space of ``env.state()`` (its ``state_space`` where it has one, else a flat Box)."""
    if state_dim is None:
        return None
    try:
        sp = getattr(env, "state_space", None)
    except (NotImplementedError, AttributeError):
        sp = None
    if isinstance(sp, spaces.Box) and math.prod(sp.shape) == state_dim:
        return sp
    return spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)


def spaces_spec(env: Any, groups: list[SpaceGroup], state_dim: int | None):
    """The :class:`~ppobr.marl.envs.EnvSpec` of the packed env: stored sizes, action widths
    (unbounded: the distribution clips Box factors itself), the storage dtype."""
    from ppobr.marl.envs import EnvSpec

    agents = tuple(env.possible_agents)
    sizes, widths = [0] * len(agents), [0] * len(agents)
    for g in groups:
        for c in g.columns:
            sizes[c], widths[c] = g.size, g.act_width
    uint8 = all(g.plan.layout.store_dtype == np.uint8 for g in groups)
    return EnvSpec(agents=agents, obs_dims=tuple(sizes), discrete=False, action_dims=tuple(widths),
                   action_low=tuple((-math.inf,) * w for w in widths),
                   action_high=tuple((math.inf,) * w for w in widths),
                   state_dim=state_dim, obs_dtype="uint8" if uint8 else "float32")


def check_group_masks(groups: list[SpaceGroup], obs: np.ndarray, alive: np.ndarray, agents: tuple[str, ...],
                      first_copy: int = 0) -> None:
    """Raise :class:`NoLegalActionError` naming the agent and copy if an alive agent's mask in
    ``obs [E, A, D]`` allows no action (for some entry of a MultiDiscrete)."""
    for g in groups:
        layout = g.plan.layout
        if layout.mask_from is None:
            continue
        blocks = categorical_blocks(g.action_space)
        for c in g.columns:
            masks = layout.masks(obs[:, c, : g.size])  # [E, mask_width]
            start = 0
            for j, n in enumerate(blocks):
                empty = alive[:, c] & ~masks[:, start:start + n].any(-1)
                if empty.any():
                    e = int(np.flatnonzero(empty)[0]) + first_copy
                    what = f" for sub-action {j}" if len(blocks) > 1 else ""
                    raise NoLegalActionError(
                        f"the action mask of agent {agents[c]!r} (env copy {e}) allows no action{what}; an env must "
                        "leave each live agent at least one legal action (or end that agent)")
                start += n


class PackedParallelEnv(ParallelEnv):
    """A Parallel env whose agents observe their packed arrays and act with stored action
    vectors (see the module docstring); everything else (agents, ``state()``) is the env's."""

    def __init__(self, env: Any, groups: list[SpaceGroup], lean_aec_step: bool = True) -> None:
        self.env = env
        self.groups = groups
        self.lean = lean_aec_step
        self.possible_agents = list(env.possible_agents)
        self.metadata = getattr(env, "metadata", {})
        self._of = {a: (g, k) for g in groups for k, a in enumerate(g.agents)}
        self._obs_spaces = {}
        for g in groups:
            dtype = g.plan.layout.store_dtype
            box = spaces.Box(0, 255, (g.size,), np.uint8) if dtype == np.uint8 else \
                spaces.Box(-np.inf, np.inf, (g.size,), np.float32)
            self._obs_spaces.update({a: box for a in g.agents})
        self._act_spaces = {a: spaces.Box(-np.inf, np.inf, (g.act_width,), np.float32)
                            for g in groups for a in g.agents}

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    @agents.setter
    def agents(self, value: list[str]) -> None:
        self.env.agents = value

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    def _pack(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        out = {}
        for a, o in obs.items():
            g, k = self._of[a]
            out[a] = g.pack(o, k)
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._pack(obs), infos

    def step(self, actions: dict[str, Any]):
        env_actions = {}
        for a, v in actions.items():
            g, _ = self._of[a]
            env_actions[a] = g.env_action(np.asarray(v))
        if self.lean and type(self.env) is aec_to_parallel_wrapper:
            obs, rew, te, tr, infos = lean_aec_step(self.env, env_actions)
        else:
            obs, rew, te, tr, infos = self.env.step(env_actions)
        return self._pack(obs), rew, te, tr, infos

    def state(self) -> np.ndarray:
        return self.env.state()

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def is_image_group(g: SpaceGroup) -> bool:
    """Whether the group's network has a CNN (an image entry)."""
    return g.plan.layout.has_image or image_layout(g.observation_space) is not None



class PackedFactory:
    """A picklable factory of :class:`PackedParallelEnv` copies (async workers build their own)."""

    def __init__(self, make_env: Any, groups: list[SpaceGroup], lean_aec_step: bool = True) -> None:
        self.make_env, self.groups, self.lean = make_env, groups, lean_aec_step

    def __call__(self) -> PackedParallelEnv:
        return PackedParallelEnv(self.make_env(), self.groups, self.lean)
