"""``--vector-env envpool``: the envpool library's C++ thread pool behind our ``StepResult``.

(Our synchronous vector env is also called ``EnvPool``; in code and docs the library is
"envpool", lower case.)

envpool implements its own copy of each task, so a task is used only where envpool has the very
id we were given: Gymnasium ids it ships with the same version (``CartPole-v1``, ``Hopper-v5``,
``LunarLander-v3``...), and ``ALE/<Game>-v5`` as its ``<Game>-v5``. ``Hopper-v5`` is never
swapped for another version: a different version is a different env.

Semantics kept from the sync pool:

* same-step autoreset: envpool resets an env on the step *after* its episode ended; we reset it
  at once (``reset(env_id=...)``), so ``step`` returns the reset observation and the final one in
  ``final_obs``;
* env ``i`` is seeded ``seed + i`` (envpool's own RNG: the episodes are not those of the sync
  pool);
* a family with games (``EnvFamily.envpool``, :class:`ppobr.families.EnvpoolGames`: Atari's)
  gets its preprocessing as far as envpool allows (for Atari: noop reset 30, frame skip 4 with
  max-pool, 84x84 gray, 4 stacked frames, a lost life ends the learning episode but not the
  game, FIRE then 2 after each (re)start, rewards clipped to their sign, returns and lengths of
  whole games on the raw reward). We keep envpool's episodic-life and fire-reset off and do both
  here, since envpool's reset after a lost life restarts the whole game.

What differs is in ``docs/vector-env.md``. envpool keeps no replayable env state: a resume
starts fresh episodes, with one warning.
"""

from __future__ import annotations

import difflib
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from ppobr.families import ENV_FAMILIES, EnvpoolGames, find_family
from ppobr.ppo.envs import UnknownEnvError, check_env_id
from ppobr.ppo.vecenv import StepResult, VectorEnv, fresh_seed, warn_fresh_episodes

__all__ = ["EnvpoolVecEnv", "envpool_task", "supported_envs", "import_envpool"]

# Gymnasium ids envpool also registers but whose envs are other things (jax-functional ports)
_NOT_OURS = ("phys2d/", "tabular/")


def import_envpool() -> Any:
    try:
        import envpool
    except ImportError as exc:
        raise ImportError(
            f"--vector-env envpool needs the envpool package: pip install -e '.[envpool]' ({exc})"
        ) from None
    return envpool


def _games(env_id: str) -> EnvpoolGames | None:
    """The envpool rules of the env's family, known from its id (envpool builds by name)."""
    return find_family(env_id).envpool


def _game_tasks(envpool: Any, games: EnvpoolGames) -> list[str]:
    return sorted(t for t, spec in envpool.registration.registry.specs.items() if games.task_registry in spec[0])


def supported_envs() -> tuple[list[str], list[str]]:
    """(Gymnasium ids envpool has under the same name, our ids of the tasks it has for the families
    with games: ALE/<Game>-v5 for its Atari tasks)."""
    envpool = import_envpool()
    theirs = set(envpool.list_all_envs())
    game_ids: list[str] = []
    game_tasks: set[str] = set()
    for games in (f.envpool for f in ENV_FAMILIES if f.envpool is not None):
        tasks = _game_tasks(envpool, games)
        game_tasks.update(tasks)
        game_ids += [f"{games.id_prefix}{t}" for t in tasks]
    same = sorted(i for i in gym.registry if i in theirs and i not in game_tasks
                  and not i.startswith(_NOT_OURS))
    return same, game_ids


def envpool_task(env_id: str) -> str:
    """envpool's task id for our ``env_id``, or :class:`UnknownEnvError` saying what it has."""
    envpool = import_envpool()
    theirs = set(envpool.list_all_envs())
    games = _games(env_id)
    if games is not None:
        tasks = set(_game_tasks(envpool, games))
        if env_id.startswith(games.id_prefix) and env_id[len(games.id_prefix):] in tasks:
            return env_id[len(games.id_prefix):]
        game = env_id[4:] if env_id.startswith("ALE/") else env_id.split("NoFrameskip")[0]
        game = game.split("-v")[0]
        hint = f"; use ALE/{game}-v5" if f"{game}-v5" in tasks else ""
        raise UnknownEnvError(
            f"envpool has no Atari task for {env_id!r}{hint} (it has ALE/<Game>-v5 for "
            f"{len(tasks)} games, e.g. ALE/Pong-v5, ALE/Breakout-v5)")
    if env_id in theirs and not env_id.startswith(_NOT_OURS):
        return env_id
    same, game_ids = supported_envs()
    family = env_id.split("-v")[0]
    versions = [i for i in sorted(theirs) if i.split("-v")[0] == family]
    other = (f"; envpool has only {', '.join(versions)}, other versions of the env, and ppobr does "
             "not swap versions") if versions else ""
    close = difflib.get_close_matches(env_id, same, n=3, cutoff=0.6)
    near = f"; did you mean {', '.join(close)}?" if close and not versions else ""
    raise UnknownEnvError(
        f"envpool does not support {env_id!r}{other}{near}. It supports these Gymnasium ids: "
        f"{', '.join(same)}; and ALE/<Game>-v5 for {len(game_ids)} Atari games")


class EnvpoolVecEnv(VectorEnv):
    """``num_envs`` envs of one task in envpool's thread pool, with our step semantics."""

    backend = "envpool"

    def __init__(self, env_id: str, num_envs: int, seed: int,
                 env_kwargs: dict[str, Any] | None = None, sticky_actions: bool = False,
                 num_threads: int = 0) -> None:
        if env_kwargs:
            raise ValueError(
                f"--env-kwargs {env_kwargs} cannot be passed to envpool (its tasks take other "
                "options); use --vector-env sync or async for env kwargs")
        self.envpool = import_envpool()
        self.env_id, self.task = env_id, envpool_task(env_id)
        self.num_envs, self.seed = num_envs, int(seed)
        self.games = _games(env_id)
        """The family's game rules on top of envpool's steps (Atari's); None: envpool's task as is."""
        self.frame_skip = 1 if self.games is None else self.games.frame_skip
        self.sticky_actions = sticky_actions
        self.num_threads = num_threads
        self._steps = 0  # env steps taken; seeds the fresh episodes of a resume
        self._env = self._make([self.seed + i for i in range(num_envs)])
        self.single_observation_space = self._env.observation_space
        self.single_action_space = self._env.action_space
        self._fire = False
        if self.games is not None:
            check_env_id(env_id)  # registers ale-py's envs: the action meanings come from ALE
            probe = gym.make(env_id)
            try:
                self._fire = "FIRE" in probe.unwrapped.get_action_meanings()
            finally:
                probe.close()
        self._ret = np.zeros(num_envs, np.float64)
        self._len = np.zeros(num_envs, np.int64)
        self._lives = np.zeros(num_envs, np.int64)
        self._obs: np.ndarray | None = None

    def _make(self, env_seeds: list[int]) -> Any:
        kwargs: dict[str, Any] = {"num_envs": self.num_envs, "seed": env_seeds[0],
                                  "env_seed": env_seeds, "num_threads": self.num_threads}
        if self.games is not None:
            kwargs.update(self.games.options, max_episode_steps=self.games.max_episode_steps,
                          repeat_action_probability=0.25 if self.sticky_actions else 0.0)
        with warnings.catch_warnings():
            # envpool declares float64 bounds for float32 boxes; Gymnasium warns on every make
            warnings.filterwarnings("ignore", message=".*precision lowered by casting")
            return self.envpool.make(self.task, env_type="gymnasium", **kwargs)

    # ---- stepping ------------------------------------------------------------------------
    def _partial_step(self, ids: np.ndarray, action: int, obs: np.ndarray) -> np.ndarray:
        """Step envs ``ids`` alone with ``action`` (a game's restart); the ids whose game ended."""
        o, r, te, tr, info = self._env.step(np.full(len(ids), action), env_id=ids)
        idx = np.asarray(info["env_id"])
        obs[idx] = o
        self._ret[idx] += r
        self._len[idx] += self.frame_skip
        self._lives[idx] = info["lives"]
        return idx[np.asarray(te) | np.asarray(tr)]

    def _reset_ids(self, ids: np.ndarray, obs: np.ndarray) -> None:
        o, info = self._env.reset(env_id=ids.astype(np.int32))
        idx = np.asarray(info["env_id"])
        obs[idx] = o
        self._ret[idx] = 0.0
        self._len[idx] = 0
        if self.games is not None:
            self._lives[idx] = info["lives"]

    def _restart(self, game_over: np.ndarray, life_lost: np.ndarray, obs: np.ndarray) -> None:
        """Same-step autoreset: a new game where one ended; after a lost life, one NOOP step in
        the same game (as ``LifeLossTerminal`` does); then FIRE and 2 where the game needs it."""
        if len(game_over):
            self._reset_ids(game_over, obs)
        if self.games is None:
            return
        restarted = np.sort(np.concatenate([game_over, life_lost])).astype(np.int32)
        if len(life_lost):
            ended = self._partial_step(life_lost.astype(np.int32), 0, obs)
            if len(ended):
                self._reset_ids(ended, obs)
        if self._fire and len(restarted):
            for action in (1, 2):
                ended = self._partial_step(restarted, action, obs)
                if len(ended):
                    self._reset_ids(ended, obs)

    def reset(self) -> np.ndarray:
        o, info = self._env.reset()
        obs = np.empty_like(o)
        obs[np.asarray(info["env_id"])] = o
        self._ret[:] = 0.0
        self._len[:] = 0
        if self.games is not None:
            self._lives[np.asarray(info["env_id"])] = info["lives"]
            if self._fire:
                ids = np.arange(self.num_envs, dtype=np.int32)
                for action in (1, 2):
                    ended = self._partial_step(ids, action, obs)
                    if len(ended):
                        self._reset_ids(ended, obs)
        self._obs = obs
        return obs.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        n = self.num_envs
        o, r, te, tr, info = self._env.step(np.asarray(actions))
        idx = np.asarray(info["env_id"])
        obs = np.empty_like(o)
        obs[idx] = o
        raw = np.zeros(n, np.float64)
        raw[idx] = r
        terminated = np.zeros(n, bool)
        terminated[idx] = te
        truncated = np.zeros(n, bool)
        truncated[idx] = tr
        self._steps += n
        self._ret += raw
        self._len += self.frame_skip
        game_over = terminated | truncated
        life_lost = np.zeros(n, bool)
        rewards = raw
        if self.games is not None:
            lives = np.zeros(n, np.int64)
            lives[idx] = info["lives"]
            life_lost = (0 < lives) & (lives < self._lives) & ~game_over
            self._lives = lives
            terminated = terminated | life_lost
            rewards = np.sign(raw)
        ended = np.flatnonzero(game_over | life_lost)
        final_obs = {int(i): obs[i].copy() for i in ended}
        episodes = [(float(self._ret[i]), int(self._len[i])) for i in np.flatnonzero(game_over)]
        if len(ended):
            self._restart(np.flatnonzero(game_over).astype(np.int32),
                          np.flatnonzero(life_lost).astype(np.int32), obs)
        self._obs = obs
        return StepResult(obs.copy(), rewards, terminated, truncated, final_obs, episodes)

    # ---- save / restore: nothing to replay -------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        if self._obs is None:
            raise RuntimeError("EnvpoolVecEnv.state_dict() before reset()")
        empty = {"episode_seed": None, "episode_rng": None, "actions": np.zeros((0,)),
                 "num_actions": 0}
        return {"backend": self.backend, "seed": self.seed, "steps": self._steps,
                "slots": [dict(empty) for _ in range(self.num_envs)], "obs": self._obs.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        """envpool's envs cannot be rebuilt: every env starts a fresh episode (one warning), with
        seeds that depend on how far the saved run had stepped, so it does not replay its own
        first episodes."""
        if len(state["slots"]) != self.num_envs:
            raise ValueError(f"checkpoint has {len(state['slots'])} envs, this run has {self.num_envs}")
        steps = int(state.get("steps", 0)) + sum(int(s["num_actions"]) for s in state["slots"])
        self._env.close()
        self._steps = steps
        self._env = self._make([fresh_seed(self.seed, i, steps) for i in range(self.num_envs)])
        obs = self.reset()
        warn_fresh_episodes(list(range(self.num_envs)), state,
                            why="--vector-env envpool keeps no replayable env state")
        return obs

    def close(self) -> None:
        env = getattr(self, "_env", None)
        if env is not None:
            env.close()
            self._env = None
