"""Building Gymnasium environments: where an env comes from, and its family (``ppobr.families``).

An env is named the way ``gym.make`` names it: a registered id (``CartPole-v1``), or
``module:EnvId`` (``minigrid:MiniGrid-Empty-5x5-v0``), whose module is imported first, for the
envs it registers. :func:`check_env_id` resolves either, and :func:`qualified_env` is the name a
run records: the id with the top-level package of its entry point when that is a third-party
package, so a run on an env that ``import popgym`` registered reopens without that import. An
env may also come from a factory (``PPOTrainer(config, env_fn=...)``): :func:`env_source`
turns either into one :class:`EnvSource`, which is what the trainer and ``ppobr evaluate`` build
envs from.
"""

from __future__ import annotations

import difflib
import functools
import importlib.util
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from gymnasium import spaces

from ppobr.env_sources import EnvSourceError, callable_path, import_env_module, load_callable, pip_hint
from ppobr.errors import UnsupportedSpaceError
from ppobr.families import EnvFamily, FireOnReset, LifeLossTerminal, find_family
from ppobr.spaces import SpacePlan, space_plan

__all__ = ["UnknownEnvError", "UnsupportedSpaceError", "EnvSource", "check_env_id", "env_family",
           "env_family_of", "env_source", "make_env", "check_spaces", "split_env",
           "qualified_env", "env_from_fn", "recorded_env", "FireOnReset", "LifeLossTerminal"]

_MODULE = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")

# packages whose envs need no module in a recorded name: Gymnasium's own, and ALE's (which
# check_env_id registers by itself for ALE/ and NoFrameskip ids)
_BUILTIN_PACKAGES = ("gymnasium", "ale_py")

# id prefix -> the package that registers it, for the hint an unknown id gets
_ID_PACKAGES: tuple[tuple[str, str], ...] = (
    ("MiniGrid-", "minigrid"), ("BabyAI-", "minigrid"), ("popgym-", "popgym"),
    ("PointMaze_", "gymnasium_robotics"), ("AntMaze_", "gymnasium_robotics"),
    ("Fetch", "gymnasium_robotics"), ("HandManipulate", "gymnasium_robotics"),
    ("AdroitHand", "gymnasium_robotics"), ("FrankaKitchen", "gymnasium_robotics"),
    ("highway-", "highway_env"), ("merge-", "highway_env"), ("roundabout-", "highway_env"),
    ("parking-", "highway_env"), ("intersection-", "highway_env"), ("racetrack-", "highway_env"),
)


class UnknownEnvError(ValueError):
    """The env id is not registered with Gymnasium."""


def split_env(env: str) -> tuple[str | None, str]:
    """``"module:EnvId"`` -> ``("module", "EnvId")``; a plain id -> ``(None, id)``."""
    module, sep, env_id = env.partition(":")
    if sep and _MODULE.match(module):
        return module, env_id
    return None, env


def _unknown_hint(env_id: str) -> str:
    """Where an unregistered id probably comes from: a package to import or to install."""
    pkg = next((p for prefix, p in _ID_PACKAGES if env_id.startswith(prefix)), None)
    if pkg is not None:
        if importlib.util.find_spec(pkg) is None:
            return f"; it is {pkg}'s: {pip_hint(pkg)}, then --env {pkg}:{env_id}"
        return f"; {pkg} registers it on import: --env {pkg}:{env_id}"
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
    if close:
        return f"; did you mean {', '.join(close)}?"
    return f"; if an import registers it, name the module: --env module:{env_id}"


def check_env_id(env_id: str) -> gym.envs.registration.EnvSpec:
    """The env's spec, after importing the module of a ``module:EnvId`` name (a missing one is
    one line naming its pip package); else :class:`UnknownEnvError` saying where to look."""
    module, name = split_env(env_id)
    if module is not None:
        import_env_module(module, f"--env {env_id}")
    register = find_family(name).register  # a family known by its id may register its envs first (ALE)
    if register is not None:
        register()
    try:
        return gym.spec(name)
    except gym.error.Error:
        pass
    if module is not None:
        theirs = [k for k, s in gym.registry.items() if _entry_module(s).split(".")[0] == module.split(".")[0]]
        close = difflib.get_close_matches(name, theirs, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else \
            f" ({len(theirs)} envs are registered from {module.split('.')[0]})"
        raise UnknownEnvError(f"importing {module} registered no env {name!r}{hint}")
    raise UnknownEnvError(f"unknown Gymnasium env {name!r}{_unknown_hint(name)}")


def _entry_module(spec: gym.envs.registration.EnvSpec) -> str:
    entry = spec.entry_point
    if isinstance(entry, str):
        return entry.partition(":")[0]
    return getattr(entry, "__module__", "") or ""


def qualified_env(env_id: str) -> str:
    """The name a run records: the id, with the top-level package of the env's entry point in
    front when that is a third-party package (``popgym:popgym-PositionOnlyCartPoleEasy-v0``),
    so that ``ppobr evaluate`` and ``--resume`` rebuild it in a process that never imported it.
    Gymnasium's and ALE's own envs, and envs defined in a script (``__main__``), keep the bare id;
    a ``module:EnvId`` the user named keeps that module (the one whose import registers it)."""
    top = _entry_module(check_env_id(env_id)).split(".")[0]
    module, name = split_env(env_id)
    if module is not None and top not in _BUILTIN_PACKAGES:
        return env_id
    if top in _BUILTIN_PACKAGES:
        return name
    if not top or top == "__main__":
        return env_id
    return f"{top}:{name}"


def recorded_env(env: str, saved: str | None) -> str:
    """The name a resumption uses: the run's recorded ``module:EnvId`` when ``env`` is its bare
    id (a run on an env that ``import popgym`` registered resumes without that import)."""
    if isinstance(saved, str) and split_env(env)[0] is None and split_env(saved)[1] == env:
        return saved
    return env


def env_family(env_id: str) -> EnvFamily:
    """The family of a named env (``module:EnvId`` or a registered id), from its id and the
    module of its entry point (:func:`ppobr.families.find_family`)."""
    name = split_env(env_id)[1]
    return find_family(name, _entry_module(check_env_id(env_id)))


def env_family_of(env: gym.Env) -> EnvFamily:
    """The family of a built env (a factory's): from its spec's id and entry point when it has
    one, else from its class's module."""
    spec = getattr(env, "spec", None)
    if spec is not None:
        return find_family(spec.id, _entry_module(spec))
    return find_family(type(env.unwrapped).__name__, type(env.unwrapped).__module__)


def check_spaces(obs_space: spaces.Space, act_space: spaces.Space, env_id: str, obs_keys: str | None = None,
                 env: Any = None) -> SpacePlan:
    """What the trainer builds from the env's spaces (:func:`ppobr.spaces.space_plan`; ``env``:
    the probe, to find an ``action_masks()`` method), or one line naming what cannot be built."""
    try:
        return space_plan(obs_space, act_space, obs_keys, env)
    except UnsupportedSpaceError as exc:
        raise UnsupportedSpaceError(f"{env_id}: {exc}") from None


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None,
             render_mode: str | None = None, sticky_actions: bool = False) -> gym.Env:
    """One env, preprocessed by its family (``EnvFamily.make``), with episode statistics
    recorded on the raw (unclipped, unscaled) reward."""
    env_kwargs = dict(env_kwargs or {})
    spec = check_env_id(env_id)
    name = split_env(env_id)[1]  # check_env_id imported the module
    family = find_family(name, _entry_module(spec))
    try:
        return family.make(name, env_kwargs, render_mode, sticky_actions)
    except TypeError as exc:
        raise ValueError(f"{env_id}: bad env_kwargs {env_kwargs} ({exc})") from None


def _records_episodes(env: gym.Env) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.RecordEpisodeStatistics):
            return True
        env = env.env
    return False


def _describe(obj: Any) -> str:
    kind = type(obj)
    return f"{'None' if obj is None else f'a {kind.__module__}.{kind.__qualname__}'}"


def env_from_fn(fn: Callable[[], Any]) -> gym.Env:
    """One env from a user's factory, checked to be a ``gymnasium.Env``, with episode
    statistics (unless the factory's env records them already)."""
    env = fn()
    if not isinstance(env, gym.Env):
        vector = isinstance(env, gym.vector.VectorEnv) or hasattr(env, "num_envs")
        hint = " (a vector env: return one env, ppobr makes the copies)" if vector else \
            " (a PettingZoo env trains with ppobr.marl.MARLTrainer)" if hasattr(env, "possible_agents") else ""
        env_close = getattr(env, "close", None)
        if callable(env_close):
            env_close()
        raise EnvSourceError(f"env_fn {callable_path(fn)} returned {_describe(env)}; PPOTrainer needs a "
                             f"gymnasium.Env{hint}")
    return env if _records_episodes(env) else gym.wrappers.RecordEpisodeStatistics(env)


@dataclass(frozen=True)
class EnvSource:
    """What builds a run's envs: a Gymnasium name (``env``, with ``env_kwargs``) or a factory
    (``fn``, whose path ``env_fn`` is what config.json records; ``env`` is then its env's id
    or class name, a label)."""

    env: str
    env_fn: str | None = None
    fn: Callable[[], Any] | None = None
    env_kwargs: dict[str, Any] | None = None
    sticky_actions: bool = False

    def factory(self, render_mode: str | None = None) -> Callable[[], gym.Env]:
        """A zero-argument builder of one env (a partial, not a lambda: it pickles, so async
        workers can start with spawn too, where the factory is importable)."""
        if self.fn is not None:
            return functools.partial(env_from_fn, self.fn)
        return functools.partial(make_env, self.env, self.env_kwargs, render_mode, self.sticky_actions)


def env_source(env: str, env_fn: str | Callable[[], Any] | None = None,
               env_kwargs: dict[str, Any] | None = None,
               sticky_actions: bool = False) -> tuple[EnvSource, gym.Env]:
    """Resolve where a run's envs come from, and build one (the probe: its spaces). ``env_fn``
    (a callable, or a ``module:function`` path) wins over ``env``; the returned source's
    ``env`` is then the env's id or class name, and its ``env_fn`` the factory's path. A name
    is returned in its recorded form (:func:`qualified_env`)."""
    if env_fn is None:
        source = EnvSource(qualified_env(env), None, None, env_kwargs, sticky_actions)
        return source, source.factory()()
    if env_kwargs:
        raise EnvSourceError(f"env_kwargs={env_kwargs} is for an env built by name; a factory takes no "
                             "arguments: bind them in the factory")
    fn = load_callable(env_fn) if isinstance(env_fn, str) else env_fn
    if not callable(fn):
        raise EnvSourceError(f"env_fn must be a function that returns a gymnasium.Env, got {_describe(fn)}")
    probe = env_from_fn(fn)
    spec = probe.spec
    label = spec.id if spec is not None else type(probe.unwrapped).__name__
    return EnvSource(label, env_fn if isinstance(env_fn, str) else callable_path(fn), fn), probe


def env_factory(env_id: str | EnvSource, env_kwargs: dict[str, Any] | None = None,
                render_mode: str | None = None, sticky_actions: bool = False) -> Callable[[], gym.Env]:
    """A builder of one env: by name, or from an :class:`EnvSource` (which carries its own
    kwargs; :meth:`EnvSource.factory`)."""
    if isinstance(env_id, EnvSource):
        return env_id.factory(render_mode)
    return EnvSource(env_id, env_kwargs=env_kwargs, sticky_actions=sticky_actions).factory(render_mode)
