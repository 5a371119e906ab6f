"""A small synchronous vector env whose state can be checkpointed exactly.

Why not ``gymnasium.vector.SyncVectorEnv``: PPO needs, at every step, the observation the step
*really* reached (to bootstrap truncated episodes) and a way to save the envs mid-episode so
that a resumed run continues bit-for-bit. Gymnasium envs draw all their randomness from
``env.unwrapped.np_random`` at reset, so an env's state is fully determined by (a) that
generator's state just before the reset that started the current episode and (b) the actions
taken since. :meth:`EnvPool.state_dict` saves exactly that; :meth:`EnvPool.load_state_dict`
rebuilds each env by replaying, then checks the replayed observation equals the saved one. An
env with randomness elsewhere (ALE's own RNG) fails that check: it then starts a fresh episode
and a warning says so.

Autoreset is same-step: when an episode ends, ``step`` returns the reset observation and
reports the final one in ``final_obs``.

The per-env work (one step with its autoreset, one env's save and replay) lives in the
module-level ``step_slot`` / ``slot_state`` / ``restore_slot``, which the subprocess workers of
:mod:`ppobr.ppo.vecenv_async` run too: that is what makes a sync and an async run of one seed
step identical envs.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["EnvPool", "StepResult", "VectorEnv", "warn_fresh_episodes"]


@dataclass
class StepResult:
    obs: np.ndarray
    """Next observations (reset observation where an episode ended)."""
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: dict[int, np.ndarray]
    """Env index -> the last observation of the episode that ended at this step."""
    episodes: list[tuple[float, int]]
    """(return, length) of the episodes that ended at this step (raw rewards)."""


class VectorEnv:
    """What the trainer asks of a vector env: :class:`EnvPool` (sync), ``AsyncEnvPool`` and
    ``EnvpoolVecEnv`` all give it. ``state_dict`` holds plain arrays and numbers (checkpoints
    load with ``weights_only``), in one layout for every backend, so a run may resume on
    another backend (see ``docs/vector-env.md``)."""

    num_envs: int
    single_observation_space: gym.Space
    single_action_space: gym.Space

    def reset(self) -> np.ndarray:
        raise NotImplementedError

    def step(self, actions: np.ndarray) -> StepResult:
        raise NotImplementedError

    def step_async(self, actions: np.ndarray) -> None:
        """Start a step and return at once; :meth:`step_wait` ends it. A backend whose envs
        step elsewhere (worker processes) steps them meanwhile, so several pools step at once;
        here the step waits for :meth:`step_wait`."""
        self._pending = actions

    def step_wait(self) -> StepResult:
        actions, self._pending = self._pending, None
        return self.step(actions)

    def state_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Slot:
    """One env and what is needed to rebuild its current episode."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env
        self.episode_seed: int | None = None
        self.episode_rng: str | None = None
        self.actions: list[Any] = []

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is None:
            self.episode_seed = None
            self.episode_rng = json.dumps(self.env.unwrapped.np_random.bit_generator.state)
        else:
            self.episode_seed, self.episode_rng = int(seed), None
        self.actions = []
        obs, _ = self.env.reset(seed=seed)
        return obs


def step_slot(slot: _Slot, action: Any) -> tuple[np.ndarray, float, bool, bool, np.ndarray | None,
                                                  tuple[float, int] | None]:
    """One env step with same-step autoreset: (obs, reward, terminated, truncated, final obs or
    None, (return, length) or None)."""
    obs, r, term, trunc, info = slot.env.step(action)
    slot.actions.append(action)
    final, episode = None, None
    if term or trunc:
        final = obs
        ep = info.get("episode")
        if ep is not None:
            episode = (float(ep["r"]), int(ep["l"]))
        obs = slot.reset()
    return obs, float(r), bool(term), bool(trunc), final, episode


def slot_state(slot: _Slot) -> dict[str, Any]:
    return {
        "episode_seed": slot.episode_seed,
        "episode_rng": slot.episode_rng,
        "actions": np.asarray(slot.actions) if slot.actions else np.zeros((0,)),
        "num_actions": len(slot.actions),
    }


def fresh_seed(seed: int, index: int, num_actions: int) -> int:
    """The seed of the fresh episode an env starts when its saved one cannot be rebuilt."""
    return seed + 7919 * (index + 1) + num_actions


def restore_slot(slot: _Slot, saved: dict[str, Any], saved_obs: np.ndarray,
                 fallback_seed: int) -> tuple[np.ndarray, bool]:
    """Rebuild ``slot``'s saved episode by replay; (observation, exact). Not exact: the replay
    did not reach ``saved_obs`` (or the checkpoint has nothing to replay, as after envpool), and
    the env starts a fresh episode seeded ``fallback_seed``."""
    if saved["episode_seed"] is None and saved["episode_rng"] is None:
        return slot.reset(seed=fallback_seed), False
    if saved["episode_seed"] is not None:
        obs = slot.reset(seed=saved["episode_seed"])
    else:
        gen_state = json.loads(saved["episode_rng"])
        bitgen = getattr(np.random, gen_state["bit_generator"])()
        bitgen.state = gen_state
        slot.env.unwrapped.np_random = np.random.Generator(bitgen)
        obs = slot.reset()
    actions = np.asarray(saved["actions"])[: int(saved["num_actions"])]
    done = False
    for a in actions:
        a = a.item() if a.ndim == 0 else a
        obs, _, term, trunc, _ = slot.env.step(a)
        slot.actions.append(a)
        done = term or trunc
    if done or not np.array_equal(np.asarray(obs), np.asarray(saved_obs)):
        return slot.reset(seed=fallback_seed), False
    return obs, True


def warn_fresh_episodes(mismatched: list[int], state: dict[str, Any], why: str | None = None) -> None:
    """The one warning of a resume that could not rebuild every env's episode."""
    if not mismatched:
        return
    if why is None and state.get("backend") == "envpool":
        why = "the checkpoint was written by --vector-env envpool, which keeps no replayable env state"
    elif why is None:
        why = "the env has randomness outside env.np_random"
    warnings.warn(
        f"envs {mismatched} could not be restored exactly by replay ({why}); they start fresh "
        "episodes",
        RuntimeWarning,
        stacklevel=3,
    )


class EnvPool(VectorEnv):
    """``num_envs`` copies of one env, stepped in turn in this process (``--vector-env sync``)."""

    backend = "sync"

    def __init__(self, make_env: Callable[[], gym.Env], num_envs: int, seed: int) -> None:
        self.make_env = make_env
        self.seed = int(seed)
        self.slots = [_Slot(make_env()) for _ in range(num_envs)]
        env0 = self.slots[0].env
        self.single_observation_space = env0.observation_space
        self.single_action_space = env0.action_space
        self.num_envs = num_envs
        self._obs: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        self._obs = np.stack([s.reset(seed=self.seed + i) for i, s in enumerate(self.slots)])
        return self._obs

    def step(self, actions: np.ndarray) -> StepResult:
        n = self.num_envs
        obs_list = []
        rewards = np.zeros(n, np.float64)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        final_obs: dict[int, np.ndarray] = {}
        episodes: list[tuple[float, int]] = []
        for i, slot in enumerate(self.slots):
            obs, rewards[i], terminated[i], truncated[i], final, ep = step_slot(slot, actions[i])
            if final is not None:
                final_obs[i] = final
            if ep is not None:
                episodes.append(ep)
            obs_list.append(obs)
        self._obs = np.stack(obs_list)
        return StepResult(self._obs, rewards, terminated, truncated, final_obs, episodes)

    def close(self) -> None:
        for s in self.slots:
            s.env.close()

    # ---- exact save / restore --------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        if self._obs is None:
            raise RuntimeError("EnvPool.state_dict() before reset()")
        return {
            "backend": self.backend,
            "seed": self.seed,
            "slots": [slot_state(s) for s in self.slots],
            "obs": self._obs.copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        """Rebuild every env's current episode; return the current observations."""
        saved_slots = state["slots"]
        if len(saved_slots) != self.num_envs:
            raise ValueError(f"checkpoint has {len(saved_slots)} envs, this run has {self.num_envs}")
        obs_out = []
        mismatched = []
        for i, (slot, saved) in enumerate(zip(self.slots, saved_slots)):
            seed = fresh_seed(self.seed, i, int(saved["num_actions"]) + int(state.get("steps", 0)))
            obs, exact = restore_slot(slot, saved, state["obs"][i], seed)
            if not exact:
                mismatched.append(i)
            obs_out.append(obs)
        warn_fresh_episodes(mismatched, state)
        self._obs = np.stack(obs_out)
        return self._obs
