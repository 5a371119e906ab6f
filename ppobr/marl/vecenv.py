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
* Every reset gets a seed drawn from the vectoriser's own generator, one per reset in copy
  order, and (by default) a new env instance, since some envs keep state across ``reset()``. An
  env copy's state is then fully given by (that seed, the actions taken since), which is how
  :meth:`snapshot` and :meth:`restore` resume a run exactly: replay the episode so far and
  verify the observation.

:class:`VecEnvLayout` is the part every backend keeps in the trainer's process (the seed
generator, the current arrays, the action checks); ``--vector-env async``
(:mod:`ppobr.marl.vecenv_async`) runs blocks of copies as ``MultiAgentVecEnv`` objects of their
own, with their resets deferred (:meth:`MultiAgentVecEnv.step_sent`) until the seeds come.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pettingzoo.utils.conversions import aec_to_parallel_wrapper
from pettingzoo.utils.wrappers import (
    AssertOutOfBoundsWrapper,
    ClipOutOfBoundsWrapper,
    OrderEnforcingWrapper,
)

from ppobr.checkpoint import CheckpointError, numpy_rng_from_json, numpy_rng_to_json
from ppobr.marl.envs import EnvSpec

__all__ = ["MultiAgentVecEnv", "VecEnvLayout", "VecStep", "EpisodeRecord", "AgentNameError", "lean_aec_step"]


# PettingZoo wrappers that only check (or, for in-bounds actions, leave unchanged) what passes
# through them. The vectoriser makes their checks itself, once per step for all copies: every
# copy has been reset, every action is in its space (discrete ones in range; continuous ones
# finite and clipped to the bounds), and no copy steps once its agents are gone.
CHECK_ONLY_WRAPPERS = (OrderEnforcingWrapper, AssertOutOfBoundsWrapper, ClipOutOfBoundsWrapper)


def lean_aec_step(par: Any, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
    """What PettingZoo's ``aec_to_parallel_wrapper.step`` returns, without its per-agent
    ``last()``, which computes every agent's observation a second time and is discarded, and
    past the checking wrappers of :data:`CHECK_ONLY_WRAPPERS` (each attribute read through them
    costs two Python-level ``__getattr__`` calls; a step reads dozens).

    Most PettingZoo envs (MPE, SISL, Butterfly) are AEC envs behind that wrapper; this skips
    ~40% of their step cost. Same cycle, same reward accumulation, same handling of agents
    that are done; it assumes ``observe()`` has no side effects (tests check the three envs
    used here step for step against the wrapper). ``--no-lean-aec-step`` turns it off.
    """
    aec = par.aec_env
    while type(aec) in CHECK_ONLY_WRAPPERS:
        aec = aec.env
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


class VecEnvLayout:
    """What every vectoriser over a Parallel env keeps in the parent process, whether it steps
    the copies itself (:class:`MultiAgentVecEnv`) or in workers
    (:class:`ppobr.marl.vecenv_async.AsyncMultiAgentVecEnv`): the spec, the seed generator
    of the resets, the current observation / alive / state arrays, and the action checks."""

    backend = "sync"

    def __init__(self, spec: EnvSpec, num_envs: int, seed: int, with_state: bool = False,
                 fresh_env_per_episode: bool = True, lean_aec_step: bool = True) -> None:
        self.lean_aec_step = lean_aec_step
        self.fresh_env_per_episode = fresh_env_per_episode
        self.spec = spec
        self.num_envs = int(num_envs)
        self.with_state = with_state
        self.rng = np.random.default_rng(seed)
        self.index = {a: i for i, a in enumerate(spec.agents)}
        A, D = spec.num_agents, spec.max_obs_dim
        E = self.num_envs
        self._obs = np.zeros((E, A, D), np.dtype(spec.obs_dtype))
        self._alive = np.zeros((E, A), bool)
        self._state = np.zeros((E, spec.critic_state_dim), np.float32) if with_state else None
        if spec.discrete:
            self._n_actions = np.asarray(spec.action_dims, np.int64)
        else:
            # bounds padded to max_action_dim with [0, 0]: padding dimensions are sent as 0
            self._low_pad = np.zeros((A, spec.max_action_dim), np.float32)
            self._high_pad = np.zeros((A, spec.max_action_dim), np.float32)
            for i, d in enumerate(spec.action_dims):
                self._low_pad[i, :d] = spec.action_low[i]
                self._high_pad[i, :d] = spec.action_high[i]

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> VecEnvLayout:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def closed_on_error(self) -> Iterator[None]:
        """Close the copies if the block raises (async workers must not outlive the trainer
        that failed to start with them)."""
        try:
            yield
        except BaseException:
            self.close()
            raise

    def draw_seed(self) -> int:
        """The seed of the next reset; every backend draws them in copy order, one per reset."""
        return int(self.rng.integers(0, 2**31 - 1))

    def _first_step(self) -> VecStep:
        """The arrays after a reset or a restore: nothing was stepped yet."""
        E, A = self._alive.shape
        zeros = np.zeros((E, A), np.float32)
        return VecStep(self._obs.copy(), self._alive.copy(),
                       None if self._state is None else self._state.copy(),
                       zeros, zeros.astype(bool), zeros.astype(bool), np.zeros_like(self._obs),
                       None if self._state is None else np.zeros_like(self._state))

    def _sent_actions(self, actions: np.ndarray) -> np.ndarray:
        """[E, A(, max_action_dim)]: the actions the envs get (for replay too): zero for agents
        that are not alive and for padding dimensions, continuous ones clipped to the bounds.
        Raises ValueError for an action outside its agent's space, which PettingZoo's own
        checking wrappers would have refused (the lean step goes past them)."""
        actions = np.asarray(actions)
        if self.spec.discrete:
            sent = np.where(self._alive, actions, 0).astype(np.int64)
            if ((sent < 0) | (sent >= self._n_actions)).any():
                bad = np.argwhere((sent < 0) | (sent >= self._n_actions))[0]
                raise ValueError(f"action {sent[tuple(bad)]} of agent {self.spec.agents[bad[1]]!r} "
                                 f"(env copy {bad[0]}) is outside Discrete({self._n_actions[bad[1]]})")
            return sent
        sent = np.clip(actions.astype(np.float32), self._low_pad, self._high_pad) * self._alive[..., None]
        if not np.isfinite(sent).all():
            bad = np.argwhere(~np.isfinite(sent).all(-1))[0]
            raise ValueError(f"agent {self.spec.agents[bad[1]]!r} (env copy {bad[0]}) got a non-finite "
                             "action; the policy has diverged")
        return sent


class MultiAgentVecEnv(VecEnvLayout):
    """``num_envs`` copies of a Parallel env; see the module docstring for the conventions.

    ``first_copy``: the index of copy 0 in a larger vectoriser (an async worker's block of
    copies), for the messages only."""

    def __init__(self, make_env: Callable[[], Any], num_envs: int, spec: EnvSpec, seed: int,
                 with_state: bool = False, fresh_env_per_episode: bool = True,
                 lean_aec_step: bool = True, first_copy: int = 0) -> None:
        super().__init__(spec, num_envs, seed, with_state, fresh_env_per_episode, lean_aec_step)
        self.make_env = make_env
        self.first_copy = int(first_copy)
        self.envs = [make_env() for _ in range(self.num_envs)]
        E, A = self._alive.shape
        # per copy: the reset seed of the current episode, its actions so far, its running stats
        self._seeds = [0] * E
        self._history: list[list[np.ndarray]] = [[] for _ in range(E)]
        self._ep_return = np.zeros((E, A), np.float64)
        self._ep_present = np.zeros((E, A), bool)
        self._ep_len = np.zeros(E, np.int64)
        self._names = frozenset(spec.agents)
        self._alive_rows: dict[tuple[str, ...], np.ndarray] = {}  # alive agents -> their [A] row
        self.current_copy = 0
        """The copy being stepped, reset or replayed (an async worker names it when it raises)."""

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
        row, dims = out[e], self.spec.obs_dims
        for a in alive_names:
            i = self.index.get(a)
            if i is None:
                self._index_of(a, "agents")
            o = obs.get(a)
            if o is None:
                raise ValueError(f"agent {a!r} is in env.agents but got no observation")
            row[i, : dims[i]] = np.ravel(o)

    def _set_alive(self, e: int, agents: list[str]) -> None:
        key = tuple(agents)
        alive = self._alive_rows.get(key)
        if alive is None:
            alive = np.isin(self.spec.agents, agents)
            if len(self._alive_rows) < 1024:
                self._alive_rows[key] = alive
        self._alive[e] = alive

    def _global_state(self, e: int, obs_row: np.ndarray) -> np.ndarray:
        if self.spec.state_dim is not None:
            return np.asarray(self.envs[e].state(), np.float32).reshape(-1)
        # no state(): the observations of all agents side by side (zeros for absent agents)
        return np.concatenate([obs_row[i, :d] for i, d in enumerate(self.spec.obs_dims)])

    def _reset_copy(self, e: int, rebuild: bool = True, seed: int | None = None) -> None:
        """A new episode of copy ``e``, with ``seed`` (None: the next one :meth:`draw_seed` gives)."""
        self.current_copy = e
        seed = self.draw_seed() if seed is None else int(seed)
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
        self._set_alive(e, agents)
        if self._state is not None:
            self._state[e] = self._global_state(e, self._obs[e])
        self._ep_return[e] = 0.0
        self._ep_present[e] = self._alive[e]
        self._ep_len[e] = 0

    def reset(self, seeds: list[int] | None = None) -> VecStep:
        """Every copy's first episode; ``seeds``: one per copy (None: drawn in copy order)."""
        for e in range(self.num_envs):
            # the instances are new already
            self._reset_copy(e, rebuild=False, seed=None if seeds is None else seeds[e])
        return self._first_step()

    # ---------------------------------------------------------------- stepping
    def _action_dict(self, e: int, sent: np.ndarray, agents: list[str]) -> dict[str, Any]:
        """The env's action dict for copy ``e`` from its row of :meth:`_sent_actions`."""
        index = self.index
        if self.spec.discrete:
            row = sent[e].tolist()
            return {a: row[index[a]] for a in agents}
        # a copy per agent: the env may keep the array it is given
        return {a: sent[e, index[a], : self.spec.action_dims[index[a]]].copy() for a in agents}

    def _check_names(self, names: Any, where: str) -> None:
        if not self._names.issuperset(names):
            for a in names:
                self._index_of(a, where)

    def step(self, actions: np.ndarray) -> VecStep:
        """``actions``: [E, A] ints (discrete) or [E, A, max_action_dim] floats; entries of
        agents that are not alive are ignored."""
        return self.step_sent(self._sent_actions(actions))

    def step_sent(self, sent_all: np.ndarray, defer_resets: bool = False) -> VecStep:
        """One step of every copy with checked actions (:meth:`_sent_actions`). A copy whose
        episode ends is reset at once, or with ``defer_resets`` left for :meth:`reset_copies`
        (an async worker's copies wait for the seeds the parent draws in copy order); its
        ``reset_mask`` entry is True either way and its row of ``obs`` is then stale."""
        E, A = self._alive.shape
        index, dims = self.index, self.spec.obs_dims
        # per copy, plain lists first (a list write is a fraction of a numpy scalar write)
        rewards: list[list[float]] = []
        terms: list[list[bool]] = []
        truncs: list[list[bool]] = []
        final_obs = np.zeros_like(self._obs)
        final_state = None if self._state is None else np.zeros_like(self._state)
        episodes: list[EpisodeRecord] = []
        was_reset = np.zeros(E, bool)
        for e in range(E):
            self.current_copy = e
            env = self.envs[e]
            acted = list(env.agents)
            self._history[e].append(sent_all[e])
            obs, rew, te, tr, _ = self._step_env(env, self._action_dict(e, sent_all, acted))
            self._ep_len[e] += 1
            self._check_names(rew, "step() output")
            self._check_names(te, "step() output")
            self._check_names(tr, "step() output")
            now = env.agents
            self._check_names(now, "agents after step()")
            still = set(now)
            r_row, te_row, tr_row = [0.0] * A, [False] * A, [False] * A
            for a in acted:
                i = index[a]
                r_row[i] = float(rew.get(a, 0.0))
                done = bool(te.get(a, False))
                truncated = bool(tr.get(a, False)) and not done
                if not (done or truncated) and a not in still:
                    # left without a done flag: nothing follows it in this episode, so its
                    # value is not bootstrapped (treated as terminal)
                    done = True
                te_row[i], tr_row[i] = done, truncated
                if truncated and a in obs:
                    # what a truncated agent reached: its observation from this step
                    final_obs[e, i, : dims[i]] = np.ravel(obs[a])
            rewards.append(r_row)
            terms.append(te_row)
            truncs.append(tr_row)
            self._ep_return[e] += r_row
            if now:
                self._write_obs(e, obs, now, self._obs)
                self._set_alive(e, now)
                self._ep_present[e] |= self._alive[e]
                if self._state is not None:
                    self._state[e] = self._global_state(e, self._obs[e])
            else:
                if final_state is not None and any(tr_row):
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
                if not defer_resets:
                    self._reset_copy(e)
        return VecStep(self._obs.copy(), self._alive.copy(),
                       None if self._state is None else self._state.copy(),
                       np.array(rewards, np.float32), np.array(terms, bool), np.array(truncs, bool),
                       final_obs, final_state, episodes, was_reset)

    def reset_copies(self, copies: list[int], seeds: list[int]) -> tuple[np.ndarray, ...]:
        """Reset the copies a deferred step ended, with the parent's seeds; their new rows of
        obs, alive and state (None without states)."""
        for e, seed in zip(copies, seeds):
            self._reset_copy(e, seed=seed)
        return (self._obs[copies], self._alive[copies],
                None if self._state is None else self._state[copies])

    def _step_env(self, env: Any, actions: dict[str, Any]):
        if self.lean_aec_step and type(env) is aec_to_parallel_wrapper:
            return lean_aec_step(env, actions)
        return env.step(actions)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    # ---------------------------------------------------------------- exact resume
    def snapshot(self) -> dict[str, Any]:
        """Everything needed to rebuild the copies exactly: JSON-able numbers and numpy arrays."""
        return {"rng": numpy_rng_to_json(self.rng), "copies": self.copy_snapshots()}

    def copy_snapshots(self) -> list[dict[str, Any]]:
        """Per copy: the seed of its episode, the actions since, its running stats, its obs."""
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
        return copies

    def restore(self, snap: dict[str, Any]) -> VecStep:
        """Rebuild every copy by replaying its episode so far; verify the observation matches."""
        copies = snap["copies"]
        if len(copies) != self.num_envs:
            raise CheckpointError(f"checkpoint has {len(copies)} env copies, this run {self.num_envs}")
        self.restore_copies(copies)
        self.rng = numpy_rng_from_json(snap["rng"])
        return self._first_step()

    def restore_copies(self, copies: list[dict[str, Any]]) -> tuple[np.ndarray, ...]:
        """:meth:`restore` without the seed generator; the copies' obs, alive and state."""
        for e, c in enumerate(copies):
            self.current_copy = e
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
                raise CheckpointError(f"replaying env copy {self.first_copy + e} ended its episode early; the env "
                                      "is not deterministic given its seed and actions")
            self._write_obs(e, obs, list(env.agents), self._obs)
            self._set_alive(e, list(env.agents))
            if not np.array_equal(self._obs[e], c["obs"].numpy()):
                raise CheckpointError(
                    f"replaying env copy {self.first_copy + e} from its seed and actions gave a different "
                    "observation than the checkpoint recorded; the env is not deterministic "
                    "given (seed, actions), so this run cannot be resumed exactly"
                )
            if self._state is not None:
                self._state[e] = self._global_state(e, self._obs[e])
            self._ep_return[e] = np.asarray(c["ep_return"], np.float64)
            self._ep_present[e] = np.asarray(c["ep_present"], bool)
            self._ep_len[e] = int(c["ep_len"])
        return self._obs.copy(), self._alive.copy(), None if self._state is None else self._state.copy()
