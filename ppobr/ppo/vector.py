"""``make_vector_env``: the ``--vector-env`` backends by name (sync, async, envpool).

The factory sits above the backends (:mod:`ppobr.ppo.vecenv`, :mod:`ppobr.ppo.vecenv_async`,
:mod:`ppobr.ppo.vecenv_envpool`), so that they need not import each other. The envpool
backend imports the ``envpool`` package only when it is built.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ppobr.ppo.envs import env_factory
from ppobr.ppo.vecenv import EnvPool, VectorEnv
from ppobr.ppo.vecenv_async import AsyncEnvPool
from ppobr.ppo.vecenv_envpool import EnvpoolVecEnv

__all__ = ["VECTOR_ENV_BUILDERS", "make_vector_env"]


def _build_sync(env_id: str, env_kwargs: dict[str, Any], sticky_actions: bool, num_envs: int,
                seed: int) -> VectorEnv:
    return EnvPool(env_factory(env_id, env_kwargs, sticky_actions=sticky_actions), num_envs, seed)


def _build_async(env_id: str, env_kwargs: dict[str, Any], sticky_actions: bool, num_envs: int,
                 seed: int) -> VectorEnv:
    return AsyncEnvPool(env_factory(env_id, env_kwargs, sticky_actions=sticky_actions), num_envs, seed)


def _build_envpool(env_id: str, env_kwargs: dict[str, Any], sticky_actions: bool, num_envs: int,
                   seed: int) -> VectorEnv:
    return EnvpoolVecEnv(env_id, num_envs, seed, env_kwargs=env_kwargs, sticky_actions=sticky_actions)


VECTOR_ENV_BUILDERS: dict[str, Callable[..., VectorEnv]] = {
    "sync": _build_sync, "async": _build_async, "envpool": _build_envpool}


def make_vector_env(kind: str, env_id: str, num_envs: int, seed: int,
                    env_kwargs: dict[str, Any] | None = None, sticky_actions: bool = False) -> VectorEnv:
    """The ``--vector-env`` backend ``kind`` over ``num_envs`` copies of ``env_id``."""
    try:
        build = VECTOR_ENV_BUILDERS[kind]
    except KeyError:
        raise ValueError(f"vector_env={kind!r} is invalid: choose one of "
                         f"{', '.join(VECTOR_ENV_BUILDERS)}") from None
    return build(env_id, dict(env_kwargs or {}), sticky_actions, num_envs, seed)
