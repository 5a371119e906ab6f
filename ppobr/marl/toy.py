"""A tiny, exactly known Parallel env for tests and examples (``--env ppobr.marl.toy``).

Each agent sees a one-hot cue of ``n_actions[i]`` classes (zero-padded to ``obs_dims[i]``)
and earns 1 for choosing the cued class, 0 otherwise; cues are redrawn every step from the env's
``np_random``. Agents with more classes are harder, so agents are in different learning phases
at the same time — which is what per-agent thresholds are for. Optional knobs make the
awkward cases the trainer must handle: an agent that dies at a given step (``die_at``), Dict
observations (``dict_obs``), and the bad inputs it must reject (agent names that change across
resets, a Text entry with no encoder: ``text_key``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

__all__ = ["CueEnv", "parallel_env"]


class CueEnv(ParallelEnv):
    metadata = {"name": "cue_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, n_actions: tuple[int, ...] | list[int] = (2, 5),
                 obs_dims: tuple[int, ...] | list[int] | None = None,
                 max_cycles: int = 10, die_at: dict[str, int] | None = None,
                 rename_on_reset: bool = False, dict_obs: bool = False, has_state: bool = True,
                 render_mode: str | None = None, text_key: bool = False) -> None:
        self.n_actions = [int(n) for n in n_actions]
        self.obs_dims = [int(d) for d in (obs_dims or self.n_actions)]
        if any(d < n for d, n in zip(self.obs_dims, self.n_actions)):
            raise ValueError("each obs_dims[i] must be >= n_actions[i]")
        self.max_cycles = int(max_cycles)
        self.die_at = dict(die_at or {})
        self.rename_on_reset = rename_on_reset
        self.dict_obs = dict_obs or text_key
        self.text_key = text_key
        self.has_state = has_state
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(len(self.n_actions))]
        self._resets = 0
        self._np_random = np.random.default_rng()
        self.agents: list[str] = []
        # parallel_api_test wants the same space object on every call
        self._obs_spaces: dict[str, spaces.Space] = {}
        self._act_spaces: dict[str, spaces.Space] = {}

    def observation_space(self, agent: str) -> spaces.Space:
        if agent not in self._obs_spaces:
            i = int(agent.split("_")[-1]) % len(self.n_actions)
            box = spaces.Box(0.0, 1.0, (self.obs_dims[i],), np.float32)
            extra = {"mission": spaces.Text(8)} if self.text_key else {}
            self._obs_spaces[agent] = spaces.Dict({"cue": box, **extra}) if self.dict_obs else box
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        if agent not in self._act_spaces:
            i = int(agent.split("_")[-1]) % len(self.n_actions)
            self._act_spaces[agent] = spaces.Discrete(self.n_actions[i])
        return self._act_spaces[agent]

    def _observe(self) -> dict[str, Any]:
        out = {}
        for a in self.agents:
            i = int(a.split("_")[-1]) % len(self.n_actions)
            o = np.zeros(self.obs_dims[i], np.float32)
            o[self._cue[i]] = 1.0
            out[a] = ({"cue": o, "mission": "cue"} if self.text_key else {"cue": o}) if self.dict_obs else o
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        self._resets += 1
        if self.rename_on_reset and seed is not None and seed % 2 == 1:
            # a misbehaving env: other agent names after some resets (the trainer must refuse it)
            self.possible_agents = [f"player_{i}" for i in range(len(self.n_actions))]
        self.agents = list(self.possible_agents)
        self._t = 0
        self._cue = [int(self._np_random.integers(n)) for n in self.n_actions]
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        self._t += 1
        rewards, term, trunc = {}, {}, {}
        for a in self.agents:
            i = int(a.split("_")[-1]) % len(self.n_actions)
            rewards[a] = float(int(actions[a]) == self._cue[i])
            term[a] = self.die_at.get(a) == self._t
            trunc[a] = self._t >= self.max_cycles and not term[a]
        self._cue = [int(self._np_random.integers(n)) for n in self.n_actions]
        obs = self._observe()
        infos = {a: {} for a in self.agents}
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rewards, term, trunc, infos

    def state(self) -> np.ndarray:
        if not self.has_state:
            raise NotImplementedError("this CueEnv was built with has_state=False")
        st = np.zeros(sum(self.n_actions), np.float32)
        off = 0
        for i, n in enumerate(self.n_actions):
            st[off + self._cue[i]] = 1.0
            off += n
        return st

    def close(self) -> None:
        pass


def parallel_env(**kwargs: Any) -> CueEnv:
    return CueEnv(**kwargs)
