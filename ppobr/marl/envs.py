"""Finding a PettingZoo Parallel env by import path, and describing its agents' spaces.

``--env mpe2.simple_spread_v3`` imports the module and calls its ``parallel_env(**kwargs)``;
``--env package.module:factory`` calls ``factory(**kwargs)``. What the trainer needs to know
about the agents (their fixed order, observation sizes, action spaces, whether the env has a
global state) is read once into an :class:`EnvSpec`, and anything the trainer cannot handle is
rejected there with a message that says what is supported.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["EnvSpec", "load_env_factory", "describe_env", "check_parallel_api"]


@dataclass(frozen=True)
class EnvSpec:
    """The agents of a Parallel env, in ``possible_agents`` order, and their spaces."""

    agents: tuple[str, ...]
    obs_dims: tuple[int, ...]
    """Flattened observation size per agent."""
    discrete: bool
    """True: every agent has a Discrete action space; False: every agent has a 1-D Box."""
    action_dims: tuple[int, ...]
    """Number of actions (discrete) or action dimension (continuous), per agent."""
    action_low: tuple[tuple[float, ...], ...] = ()
    action_high: tuple[tuple[float, ...], ...] = ()
    state_dim: int | None = None
    """Size of the flattened ``env.state()``; None when the env has no global state."""

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @property
    def max_obs_dim(self) -> int:
        return max(self.obs_dims)

    @property
    def max_action_dim(self) -> int:
        return max(self.action_dims)

    @property
    def critic_state_dim(self) -> int:
        """What a centralised critic sees: the state, or all observations concatenated."""
        return self.state_dim if self.state_dim is not None else sum(self.obs_dims)

    def max_entropy(self, i: int) -> float | None:
        """log(n) for a discrete agent (PPO-BR's entropy normaliser); None for Gaussian."""
        return math.log(self.action_dims[i]) if self.discrete else None


def load_env_factory(path: str, kwargs: dict[str, Any] | None = None) -> Callable[[], Any]:
    """Return a zero-argument function that builds the Parallel env named by ``path``."""
    kwargs = dict(kwargs or {})
    mod_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ImportError(
            f"cannot import env module {mod_name!r} ({exc}); name a module that has "
            "parallel_env, e.g. --env mpe2.simple_spread_v3 or --env pettingzoo.sisl.multiwalker_v9"
        ) from None
    name = attr or "parallel_env"
    fn = getattr(module, name, None)
    if fn is None:
        if not attr and (hasattr(module, "env") or hasattr(module, "raw_env")):
            raise ValueError(
                f"{mod_name} is an AEC-only env (it has env() but no parallel_env()); ppobr's "
                "multi-agent trainer needs the Parallel API: wrap it with "
                "pettingzoo.utils.conversions.aec_to_parallel in your own module:function"
            )
        raise ValueError(f"{mod_name} has no {name}(); name a module with parallel_env "
                         "or pass module:function")

    def make() -> Any:
        try:
            env = fn(**kwargs)
        except TypeError as exc:
            raise ValueError(f"cannot build {path} with env kwargs {kwargs} ({exc}); "
                             "fix --env-kwargs") from None
        _require_parallel(env, path)
        return env

    return make


def _require_parallel(env: Any, path: str) -> None:
    from pettingzoo.utils.env import AECEnv, ParallelEnv

    if isinstance(env, AECEnv) or (not isinstance(env, ParallelEnv) and hasattr(env, "agent_selection")):
        raise ValueError(f"{path} built an AEC env ({type(env).__name__}); the trainer needs a "
                         "ParallelEnv: convert it with pettingzoo.utils.conversions.aec_to_parallel")
    for attr in ("possible_agents", "reset", "step", "observation_space", "action_space"):
        if not hasattr(env, attr):
            raise ValueError(f"{path} built a {type(env).__name__}, which is not a PettingZoo "
                             f"ParallelEnv (no {attr})")


def describe_env(env: Any) -> EnvSpec:
    """Read an env's agents and spaces; raise ValueError for what the trainer cannot handle."""
    from gymnasium import spaces

    agents = tuple(env.possible_agents)
    if not agents:
        raise ValueError("the env has no possible_agents")
    obs_dims, act_dims, lows, highs, kinds = [], [], [], [], set()
    for a in agents:
        osp, asp = env.observation_space(a), env.action_space(a)
        if not isinstance(osp, spaces.Box):
            raise ValueError(f"agent {a!r} has observation space {osp}; only Box observations "
                             "are supported (flatten Dict/Tuple observations with a wrapper)")
        obs_dims.append(int(np.prod(osp.shape)))
        if isinstance(asp, spaces.Discrete):
            if int(asp.start) != 0:
                raise ValueError(f"agent {a!r} has Discrete(start={asp.start}); only start=0 is supported")
            kinds.add("discrete")
            act_dims.append(int(asp.n))
        elif isinstance(asp, spaces.Box) and len(asp.shape) == 1:
            if not (np.all(np.isfinite(asp.low)) and np.all(np.isfinite(asp.high))):
                raise ValueError(f"agent {a!r} has an unbounded Box action space; give it finite bounds")
            kinds.add("continuous")
            act_dims.append(int(asp.shape[0]))
            lows.append(tuple(float(x) for x in asp.low))
            highs.append(tuple(float(x) for x in asp.high))
        else:
            raise ValueError(f"agent {a!r} has action space {asp}; supported: Discrete, or a 1-D Box")
    if len(kinds) > 1:
        raise ValueError("agents mix Discrete and Box action spaces; ppobr supports one kind per env")
    state_dim = _state_dim(env)
    return EnvSpec(agents=agents, obs_dims=tuple(obs_dims), discrete=kinds == {"discrete"},
                   action_dims=tuple(act_dims), action_low=tuple(lows), action_high=tuple(highs),
                   state_dim=state_dim)


def _state_dim(env: Any) -> int | None:
    # Parallel envs expose a global state through state() (and usually state_space); many envs
    # have neither, and then MAPPO's critic falls back to the concatenated observations.
    try:
        space = getattr(env, "state_space", None)
    except (NotImplementedError, AttributeError):
        space = None
    if space is not None and getattr(space, "shape", None):
        return int(np.prod(space.shape))
    try:
        env.reset(seed=0)
        return int(np.asarray(env.state()).size)
    except (NotImplementedError, AttributeError):
        return None


def check_parallel_api(make_env: Callable[[], Any], num_cycles: int = 200) -> None:
    """Run PettingZoo's own ``parallel_api_test`` on a fresh copy of the env."""
    from pettingzoo.test import parallel_api_test

    env = make_env()
    try:
        parallel_api_test(env, num_cycles=num_cycles)
    finally:
        env.close()
