"""``make_vector_env``: the ``--vector-env`` backends by name (sync, async, envpool).

The factory sits above the backends (:mod:`ppobr.ppo.vecenv`, :mod:`ppobr.ppo.vecenv_async`,
:mod:`ppobr.ppo.vecenv_envpool`), so that they need not import each other. The envpool
backend imports the ``envpool`` package only when it is built.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from ppobr.ppo.envs import EnvSource, env_factory
from ppobr.ppo.vecenv import EnvPool, VectorEnv
from ppobr.ppo.vecenv_async import AsyncEnvPool
from ppobr.ppo.vecenv_envpool import EnvpoolVecEnv

__all__ = ["VECTOR_ENV_BUILDERS", "make_vector_env"]


Wrap = Callable[[gym.Env], gym.Env]


def _wrapped(make: Callable[[], gym.Env], wrap: Wrap) -> gym.Env:
    return wrap(make())


def _factory(env_id: str | EnvSource, env_kwargs: dict[str, Any], sticky_actions: bool,
             wrap: Wrap | None) -> Callable[[], gym.Env]:
    make = env_factory(env_id, env_kwargs, sticky_actions=sticky_actions)
    return make if wrap is None else functools.partial(_wrapped, make, wrap)  # a partial: it pickles


def _build_sync(env_id: str | EnvSource, env_kwargs: dict[str, Any], sticky_actions: bool, num_envs: int,
                seed: int, wrap: Wrap | None = None) -> VectorEnv:
    return EnvPool(_factory(env_id, env_kwargs, sticky_actions, wrap), num_envs, seed)


def _build_async(env_id: str | EnvSource, env_kwargs: dict[str, Any], sticky_actions: bool, num_envs: int,
                 seed: int, wrap: Wrap | None = None) -> VectorEnv:
    return AsyncEnvPool(_factory(env_id, env_kwargs, sticky_actions, wrap), num_envs, seed)


def _build_envpool(env_id: str, env_kwargs: dict[str, Any], sticky_actions: bool, num_envs: int,
                   seed: int, wrap: Wrap | None = None) -> VectorEnv:
    if wrap is not None:
        raise ValueError("vector_env='envpool' steps Box observations and Discrete or Box actions without masks; "
                         "this env's spaces step with --vector-env sync or async")
    return EnvpoolVecEnv(env_id, num_envs, seed, env_kwargs=env_kwargs, sticky_actions=sticky_actions)


VECTOR_ENV_BUILDERS: dict[str, Callable[..., VectorEnv]] = {
    "sync": _build_sync, "async": _build_async, "envpool": _build_envpool}


def make_vector_env(kind: str, env_id: str | EnvSource, num_envs: int, seed: int,
                    env_kwargs: dict[str, Any] | None = None, sticky_actions: bool = False,
                    wrap: Wrap | None = None) -> VectorEnv:
    """The ``--vector-env`` backend ``kind`` over ``num_envs`` copies of ``env_id`` (a name, or
    an :class:`~ppobr.ppo.envs.EnvSource`, whose factory envpool cannot use: it builds by name).
    ``wrap``: applied outermost to each copy (:class:`ppobr.spaces.SpacesWrapper`)."""
    if isinstance(env_id, EnvSource) and kind == "envpool":
        if env_id.fn is not None:
            raise ValueError("vector_env='envpool' builds its own envs by name; an env from env_fn steps "
                             "with --vector-env sync or async")
        env_id = env_id.env
    try:
        build = VECTOR_ENV_BUILDERS[kind]
    except KeyError:
        raise ValueError(f"vector_env={kind!r} is invalid: choose one of "
                         f"{', '.join(VECTOR_ENV_BUILDERS)}") from None
    if wrap is None:
        return build(env_id, dict(env_kwargs or {}), sticky_actions, num_envs, seed)
    return build(env_id, dict(env_kwargs or {}), sticky_actions, num_envs, seed, wrap)
