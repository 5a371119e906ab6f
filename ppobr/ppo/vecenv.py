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
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["EnvPool", "StepResult"]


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


class EnvPool:
    """``num_envs`` copies of one env, stepped in turn in this process."""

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
            a = actions[i]
            obs, r, term, trunc, info = slot.env.step(a)
            slot.actions.append(a)
            rewards[i] = r
            terminated[i] = term
            truncated[i] = trunc
            if term or trunc:
                final_obs[i] = obs
                ep = info.get("episode")
                if ep is not None:
                    episodes.append((float(ep["r"]), int(ep["l"])))
                obs = slot.reset()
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
            "seed": self.seed,
            "slots": [
                {
                    "episode_seed": s.episode_seed,
                    "episode_rng": s.episode_rng,
                    "actions": np.asarray(s.actions) if s.actions else np.zeros((0,)),
                    "num_actions": len(s.actions),
                }
                for s in self.slots
            ],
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
            if done or not np.array_equal(np.asarray(obs), np.asarray(state["obs"][i])):
                mismatched.append(i)
                obs = slot.reset(seed=self.seed + 7919 * (i + 1) + len(actions))
            obs_out.append(obs)
        if mismatched:
            warnings.warn(
                f"envs {mismatched} could not be restored exactly by replay (the env has "
                "randomness outside env.np_random); they start fresh episodes",
                RuntimeWarning,
                stacklevel=2,
            )
        self._obs = np.stack(obs_out)
        return self._obs
