"""Several copies of a PettingZoo Parallel env stepped in lock-step, with alive masks.

Why our own vectoriser rather than SuperSuit's: agents that die or leave mid-episode must drop
out of every loss and statistic from the step they leave, and ``black_death`` reports that one
step late and pads the gap with fake zero transitions. Here every array has a fixed agent axis
in ``possible_agents`` order, and ``alive[e, i]`` says whether agent ``i`` of copy ``e`` acts at
that observation; everything where it is False is excluded by the trainer's masks.

Conventions (same-step autoreset, as in the single-agent trainer):

* ``step`` returns, per copy, the reward / terminated / truncated of the transition it just took
  for every agent that acted, and the *next* observation. When a copy's episode ends (no agents
  left), it is reset within the same call: the returned observation starts the new episode, and
  ``final_obs`` / ``final_state`` hold the observation the ending step really reached, so the
  trainer can bootstrap truncated agents from it.
* Every reset gets a seed drawn from the vectoriser's own generator, and (by default) a new env
  instance, since some envs keep state across ``reset()``. An env copy's state is then fully
  given by (that seed, the actions taken since), which is how :meth:`snapshot` and
  :meth:`restore` resume a run exactly: replay the episode so far and verify the observation.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pettingzoo.utils.conversions import aec_to_parallel_wrapper

from ppobr.checkpoint import CheckpointError, numpy_rng_from_json, numpy_rng_to_json
from ppobr.marl.envs import EnvSpec

__all__ = ["MultiAgentVecEnv", "VecStep", "EpisodeRecord", "AgentNameError"]


def _lean_aec_step(par: Any, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
    """What PettingZoo's ``aec_to_parallel_wrapper.step`` returns, without its per-agent
    ``last()``, which computes every agent's observation a second time and is discarded.

    Most PettingZoo envs (MPE, SISL, Butterfly) are AEC envs behind that wrapper; this skips
    ~30% of their step cost. Same cycle, same reward accumulation, same handling of agents
    that are done; it assumes ``observe()`` has no side effects (tests check the three envs
    used here step for step against the wrapper). ``--no-lean-aec-step`` turns it off.
    """
    aec = par.aec_env
    rewards: defaultdict[str, float] = defaultdict(int)
    for agent in aec.agents:
        if agent != aec.agent_selection:
            raise ValueError(f"expected agent {aec.agent_selection!r} to act, got {agent!r}: the "
                             "parallel wrapper needs agents to act in a cycle")
        aec.step(actions[agent])
        for a in aec.agents:
            rewards[a] += aec.rewards[a]
    terminations = dict(aec.terminations)
    truncations = dict(aec.truncations)
    infos = dict(aec.infos)
    observations = {a: aec.observe(a) for a in aec.agents}
    while aec.agents and (aec.terminations[aec.agent_selection] or aec.truncations[aec.agent_selection]):
        aec.step(None)
    par.agents = aec.agents
    return observations, rewards, terminations, truncations, infos


class AgentNameError(ValueError):
    """The env reported an agent that is not in ``possible_agents``."""


@dataclass
class EpisodeRecord:
    """One finished episode of one env copy."""

    returns: dict[str, float]
    """Undiscounted return of every agent that took part."""
    length: int
    """Env steps."""

    @property
    def team_mean(self) -> float:
        return float(np.mean(list(self.returns.values())))


@dataclass
class VecStep:
    obs: np.ndarray
    """[E, A, max_obs_dim] float32, zeros where an agent is not alive."""
    alive: np.ndarray
    """[E, A] bool: the agent acts at ``obs``."""
    state: np.ndarray | None
    """[E, critic_state_dim] float32 global state (None unless the vectoriser makes states)."""
    reward: np.ndarray
    """[E, A] float32 reward of the step just taken (0 for agents that did not act)."""
    terminated: np.ndarray
    """[E, A] bool."""
    truncated: np.ndarray
    """[E, A] bool."""
    final_obs: np.ndarray
    """[E, A, max_obs_dim]: the observation a truncated agent really reached."""
    final_state: np.ndarray | None
    """[E, critic_state_dim]: the global state the ending step reached (copies that reset)."""
    episodes: list[EpisodeRecord] = field(default_factory=list)
    reset_mask: np.ndarray | None = None
    """[E] bool: the copy's episode ended at this step and it was reset."""


class MultiAgentVecEnv:
    """``num_envs`` copies of a Parallel env; see the module docstring for the conventions."""

    def __init__(self, make_env: Callable[[], Any], num_envs: int, spec: EnvSpec, seed: int,
                 with_state: bool = False, fresh_env_per_episode: bool = True,
                 lean_aec_step: bool = True) -> None:
        self.make_env = make_env
        self.lean_aec_step = lean_aec_step
        self.fresh_env_per_episode = fresh_env_per_episode
        self.spec = spec
        self.num_envs = int(num_envs)
        self.with_state = with_state
        self.envs = [make_env() for _ in range(self.num_envs)]
        self.rng = np.random.default_rng(seed)
        self.index = {a: i for i, a in enumerate(spec.agents)}
        A, D = spec.num_agents, spec.max_obs_dim
        E = self.num_envs
        self._obs = np.zeros((E, A, D), np.float32)
        self._alive = np.zeros((E, A), bool)
        self._state = np.zeros((E, spec.critic_state_dim), np.float32) if with_state else None
        # per copy: the reset seed of the current episode, its actions so far, its running stats
        self._seeds = [0] * E
        self._history: list[list[np.ndarray]] = [[] for _ in range(E)]
        self._ep_return = np.zeros((E, A), np.float64)
        self._ep_present = np.zeros((E, A), bool)
        self._ep_len = np.zeros(E, np.int64)
        if spec.discrete:
            self._act_dtype = np.int64
        else:
            self._low = [np.asarray(lo, np.float32) for lo in spec.action_low]
            self._high = [np.asarray(hi, np.float32) for hi in spec.action_high]
            self._act_dtype = np.float32

    # ---------------------------------------------------------------- reading env output
    def _index_of(self, agent: str, where: str) -> int:
        try:
            return self.index[agent]
        except KeyError:
            raise AgentNameError(
                f"the env reported agent {agent!r} in {where}, but possible_agents is "
                f"{list(self.spec.agents)}; agent names must not change across resets or "
                "episodes: list every agent the env can ever have in possible_agents"
            ) from None

    def _write_obs(self, e: int, obs: dict[str, Any], alive_names: list[str],
                   out: np.ndarray) -> None:
        out[e] = 0.0
        for a in alive_names:
            i = self._index_of(a, "agents")
            if a not in obs:
                raise ValueError(f"agent {a!r} is in env.agents but got no observation")
            out[e, i, : self.spec.obs_dims[i]] = np.asarray(obs[a], np.float32).reshape(-1)

    def _global_state(self, e: int, obs_row: np.ndarray) -> np.ndarray:
        if self.spec.state_dim is not None:
            return np.asarray(self.envs[e].state(), np.float32).reshape(-1)
        # no state(): the observations of all agents side by side (zeros for absent agents)
        return np.concatenate([obs_row[i, :d] for i, d in enumerate(self.spec.obs_dims)])

    def _reset_copy(self, e: int, rebuild: bool = True) -> None:
        seed = int(self.rng.integers(0, 2**31 - 1))
        self._seeds[e] = seed
        self._history[e] = []
        if rebuild and self.fresh_env_per_episode:
            # some envs keep state across reset() (KAZ's zombie spawn timer): a new instance
            # per episode makes the copy a function of (seed, actions) alone, so it replays
            self.envs[e].close()
            self.envs[e] = self.make_env()
        obs, _ = self.envs[e].reset(seed=seed)
        agents = list(self.envs[e].agents)
        for a in agents:
            self._index_of(a, "agents after reset")
        if tuple(self.envs[e].possible_agents) != self.spec.agents:
            raise AgentNameError(
                f"possible_agents changed from {list(self.spec.agents)} to "
                f"{list(self.envs[e].possible_agents)} after a reset; the trainer needs a fixed set"
            )
        if not agents:
            raise ValueError("the env has no agents right after reset()")
        self._write_obs(e, obs, agents, self._obs)
        self._alive[e] = False
        self._alive[e, [self.index[a] for a in agents]] = True
        if self._state is not None:
            self._state[e] = self._global_state(e, self._obs[e])
        self._ep_return[e] = 0.0
        self._ep_present[e] = self._alive[e]
        self._ep_len[e] = 0

    def reset(self) -> VecStep:
        for e in range(self.num_envs):
            self._reset_copy(e, rebuild=False)  # the instances are new already
        E, A = self._alive.shape
        zeros = np.zeros((E, A), np.float32)
        return VecStep(self._obs.copy(), self._alive.copy(),
                       None if self._state is None else self._state.copy(),
                       zeros, zeros.astype(bool), zeros.astype(bool), np.zeros_like(self._obs),
                       None if self._state is None else np.zeros_like(self._state))

    # ---------------------------------------------------------------- stepping
    def _action_dict(self, e: int, actions: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
        """The env's action dict for copy ``e``, and the exact actions sent (for replay)."""
        sent = np.zeros_like(actions[e], dtype=self._act_dtype)
        out: dict[str, Any] = {}
        for a in self.envs[e].agents:
            i = self.index[a]
            if self.spec.discrete:
                act = int(actions[e, i])
                sent[i] = act
            else:
                d = self.spec.action_dims[i]
                act = np.clip(actions[e, i, :d].astype(np.float32), self._low[i], self._high[i])
                sent[i, :d] = act
            out[a] = act
        return out, sent

    def step(self, actions: np.ndarray) -> VecStep:
        """``actions``: [E, A] ints (discrete) or [E, A, max_action_dim] floats; entries of
        agents that are not alive are ignored."""
        E, A = self._alive.shape
        reward = np.zeros((E, A), np.float32)
        term = np.zeros((E, A), bool)
        trunc = np.zeros((E, A), bool)
        final_obs = np.zeros_like(self._obs)
        final_state = None if self._state is None else np.zeros_like(self._state)
        episodes: list[EpisodeRecord] = []
        was_reset = np.zeros(E, bool)
        for e in range(E):
            env = self.envs[e]
            acted = list(env.agents)
            act_dict, sent = self._action_dict(e, actions)
            self._history[e].append(sent)
            obs, rew, te, tr, _ = self._step_env(env, act_dict)
            self._ep_len[e] += 1
            for a in acted:
                i = self.index[a]
                r = float(rew.get(a, 0.0))
                reward[e, i] = r
                self._ep_return[e, i] += r
                term[e, i] = bool(te.get(a, False))
                trunc[e, i] = bool(tr.get(a, False)) and not term[e, i]
            for name in list(rew) + list(te) + list(tr):
                self._index_of(name, "step() output")
            now = list(env.agents)
            for a in now:
                self._index_of(a, "agents after step()")
            still = set(now)
            for a in acted:
                i = self.index[a]
                if not (term[e, i] or trunc[e, i]) and a not in still:
                    # left without a done flag: nothing follows it in this episode, so its
                    # value is not bootstrapped (treated as terminal)
                    term[e, i] = True
            # what a truncated agent reached: its observation from this step
            for a in acted:
                i = self.index[a]
                if trunc[e, i] and a in obs:
                    final_obs[e, i, : self.spec.obs_dims[i]] = np.asarray(obs[a], np.float32).reshape(-1)
            if now:
                self._write_obs(e, obs, now, self._obs)
                self._alive[e] = False
                self._alive[e, [self.index[a] for a in now]] = True
                self._ep_present[e] |= self._alive[e]
                if self._state is not None:
                    self._state[e] = self._global_state(e, self._obs[e])
            else:
                if final_state is not None and trunc[e].any():
                    # only a truncated agent is bootstrapped from the final state (some envs,
                    # e.g. multiwalker after a fall, cannot even compute it once terminated)
                    rows = np.zeros_like(self._obs[: e + 1])
                    self._write_obs(e, obs, [a for a in acted if a in obs], rows)
                    final_state[e] = self._global_state(e, rows[e])
                episodes.append(EpisodeRecord(
                    returns={a: float(self._ep_return[e, i]) for i, a in enumerate(self.spec.agents)
                             if self._ep_present[e, i]},
                    length=int(self._ep_len[e])))
                was_reset[e] = True
                self._reset_copy(e)
        return VecStep(self._obs.copy(), self._alive.copy(),
                       None if self._state is None else self._state.copy(),
                       reward, term, trunc, final_obs, final_state, episodes, was_reset)

    def _step_env(self, env: Any, actions: dict[str, Any]):
        if self.lean_aec_step and type(env) is aec_to_parallel_wrapper:
            return _lean_aec_step(env, actions)
        return env.step(actions)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    # ---------------------------------------------------------------- exact resume
    def snapshot(self) -> dict[str, Any]:
        """Everything needed to rebuild the copies exactly: JSON-able numbers and numpy arrays."""
        import torch

        copies = []
        for e in range(self.num_envs):
            hist = self._history[e]
            copies.append({
                "seed": self._seeds[e],
                "actions": torch.from_numpy(np.stack(hist)) if hist else torch.zeros(0),
                "ep_return": self._ep_return[e].tolist(),
                "ep_present": self._ep_present[e].tolist(),
                "ep_len": int(self._ep_len[e]),
                "obs": torch.from_numpy(self._obs[e].copy()),
            })
        return {"rng": numpy_rng_to_json(self.rng), "copies": copies}

    def restore(self, snap: dict[str, Any]) -> VecStep:
        """Rebuild every copy by replaying its episode so far; verify the observation matches."""
        copies = snap["copies"]
        if len(copies) != self.num_envs:
            raise CheckpointError(f"checkpoint has {len(copies)} env copies, this run {self.num_envs}")
        for e, c in enumerate(copies):
            env = self.envs[e]
            self._seeds[e] = int(c["seed"])
            obs, _ = env.reset(seed=self._seeds[e])
            actions = c["actions"].numpy() if c["actions"].numel() else np.zeros((0,))
            self._history[e] = []
            for sent in actions:
                act_dict = {}
                for a in env.agents:
                    i = self.index[a]
                    act_dict[a] = int(sent[i]) if self.spec.discrete else sent[i, : self.spec.action_dims[i]]
                self._history[e].append(sent.copy())
                obs, *_ = self._step_env(env, act_dict)
            if not env.agents:
                raise CheckpointError(f"replaying env copy {e} ended its episode early; the env "
                                      "is not deterministic given its seed and actions")
            self._write_obs(e, obs, list(env.agents), self._obs)
            self._alive[e] = False
            self._alive[e, [self.index[a] for a in env.agents]] = True
            if not np.array_equal(self._obs[e], c["obs"].numpy()):
                raise CheckpointError(
                    f"replaying env copy {e} from its seed and actions gave a different "
                    "observation than the checkpoint recorded; the env is not deterministic "
                    "given (seed, actions), so this run cannot be resumed exactly"
                )
            if self._state is not None:
                self._state[e] = self._global_state(e, self._obs[e])
            self._ep_return[e] = np.asarray(c["ep_return"], np.float64)
            self._ep_present[e] = np.asarray(c["ep_present"], bool)
            self._ep_len[e] = int(c["ep_len"])
        self.rng = numpy_rng_from_json(snap["rng"])
        E, A = self._alive.shape
        zeros = np.zeros((E, A), np.float32)
        return VecStep(self._obs.copy(), self._alive.copy(),
                       None if self._state is None else self._state.copy(),
                       zeros, zeros.astype(bool), zeros.astype(bool), np.zeros_like(self._obs),
                       None if self._state is None else np.zeros_like(self._state))

