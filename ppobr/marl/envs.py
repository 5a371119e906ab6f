"""Finding a PettingZoo Parallel env by import path, and describing its agents' spaces.

``--env mpe2.simple_spread_v4`` imports the module and calls its ``parallel_env(**kwargs)``;
``--env package.module:factory`` calls ``factory(**kwargs)``; ``--env mpe2:simple_spread``
(Gymnasium's ``module:EnvId`` spelling) is ``mpe2.simple_spread``. A factory handed to
``MARLTrainer(config, env_fn=...)`` is recorded by its ``module:function`` path, which
``ppobr evaluate`` and ``--resume`` rebuild (:func:`factory_env`). A name without its ``_vN`` suffix
(``--env mpe2.simple_spread``) resolves to the newest ``simple_spread_vN`` the installed package
ships (:func:`resolve_env_path`): upstream bumps env versions often, and a run records the
resolved name so that resuming or evaluating it uses the same env. What the trainer needs to know
about the agents (their fixed order, observation sizes, action spaces, whether the env has a
global state) is read once into an :class:`EnvSpec`, and anything the trainer cannot handle is
rejected there with a message that says what is supported.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import pkgutil
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from ppobr.env_sources import PIP_PACKAGES, callable_path, check_path, missing_package, pip_hint
from ppobr.runlog import RunDir

__all__ = ["EnvSpec", "load_env_factory", "resolve_env_path", "env_versions", "same_env_family",
           "describe_env", "check_parallel_api", "factory_env", "module_form", "run_env"]

_VERSIONED = re.compile(r"^(?P<base>.+)_v(?P<n>\d+)$")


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
    obs_dtype: str = "float32"
    """How observations are stored: float32, or uint8 for packed observations that are all
    bytes (images; :mod:`ppobr.marl.spaces`)."""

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


def env_versions(package: str, base: str) -> list[str]:
    """Names ``<base>_vN`` that ``package`` ships, oldest first (empty if it is not installed)."""
    try:
        pkg = importlib.import_module(package)
    except ImportError:
        return []
    names = {n for _, n, _ in pkgutil.iter_modules(getattr(pkg, "__path__", []))}
    names |= set(vars(pkg))  # some packages expose versioned modules as attributes only
    found = []
    for name in names:
        m = _VERSIONED.match(name)
        if m and m.group("base") == base:
            found.append((int(m.group("n")), name))
    return [name for _, name in sorted(found)]


def module_form(path: str) -> str:
    """``package:env`` (Gymnasium's ``module:EnvId`` spelling) as the module path it names,
    ``package.env``, when ``env`` is one of the package's env modules (``mpe2:simple_spread``,
    ``pettingzoo.sisl:multiwalker_v9``); a ``module:function`` path is returned as it is."""
    mod_name, sep, attr = path.partition(":")
    if not sep or not attr.isidentifier():
        return path
    m = _VERSIONED.match(attr)
    if env_versions(mod_name, m.group("base") if m else attr) or \
            isinstance(getattr(sys.modules.get(mod_name), attr, None), ModuleType):
        return f"{mod_name}.{attr}"
    return path


def resolve_env_path(path: str) -> str:
    """The env ``path`` names, with the newest installed ``_vN`` filled in when it has none.

    ``mpe2.simple_spread`` (or ``mpe2:simple_spread``) -> ``mpe2.simple_spread_v4`` (whatever is
    newest here); a versioned name is returned as given if it imports, and refused naming the
    versions that exist if not; a name with no versioned siblings (a user's own module) is
    returned unchanged.
    """
    path = module_form(path)
    mod_name, sep, attr = path.partition(":")
    package, _, leaf = mod_name.rpartition(".")
    suffix = sep + attr
    m = _VERSIONED.match(leaf)
    if not package:
        return path
    if m is None:
        versions = env_versions(package, leaf)
        return f"{package}.{versions[-1]}{suffix}" if versions else path
    try:
        present = importlib.util.find_spec(mod_name) is not None or \
            hasattr(importlib.import_module(package), leaf)
    except ImportError:
        return path  # the package itself is missing or broken: load_env_factory says so
    if not present:
        versions = env_versions(package, m.group("base"))
        if versions:
            raise ValueError(
                f"{mod_name} is not installed: {package} has {', '.join(versions)} "
                f"(--env {package}.{m.group('base')} picks the newest)")
    return path


def same_env_family(requested: str, resolved: str) -> bool:
    """True when ``requested`` is the unversioned name of which ``resolved`` is a version."""
    req_mod, _, req_attr = module_form(requested).partition(":")
    res_mod, _, res_attr = resolved.partition(":")
    package, _, leaf = res_mod.rpartition(".")
    m = _VERSIONED.match(leaf)
    return bool(m) and req_attr == res_attr and req_mod == f"{package}.{m.group('base')}"


def load_env_factory(path: str, kwargs: dict[str, Any] | None = None) -> Callable[[], Any]:
    """Return a zero-argument function that builds the Parallel env named by ``path``.

    ``path`` may leave out the ``_vN`` suffix (see :func:`resolve_env_path`).
    """
    kwargs = dict(kwargs or {})
    path = resolve_env_path(path)
    mod_name, _, attr = path.partition(":")
    if attr:
        check_path(path)  # a lambda's or a local function's recorded path says so, in one line
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        missing = missing_package(exc)
        fix = pip_hint(missing) if missing in PIP_PACKAGES else (
            "name a module that has parallel_env, e.g. --env mpe2.simple_spread or --env "
            "pettingzoo.sisl.multiwalker (installed with pip install -e '.[marl]')")
        raise ImportError(f"cannot import env module {mod_name!r} ({exc}); {fix}") from None
    name = attr or "parallel_env"
    fn: Any = module
    for part in name.split("."):  # a class's method or a nested name: module:Class.make
        fn = getattr(fn, part, None)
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
    kind = type(env)
    got = "None" if env is None else f"a {kind.__module__}.{kind.__qualname__}"
    if hasattr(env, "unwrapped") and hasattr(env, "observation_space") and not callable(env.observation_space):
        raise ValueError(f"{path} built {got}, a single-agent env; MARLTrainer needs a PettingZoo "
                         "ParallelEnv (single-agent envs train with ppobr.ppo.PPOTrainer)")
    for attr in ("possible_agents", "reset", "step", "observation_space", "action_space"):
        if not hasattr(env, attr):
            raise ValueError(f"{path} built {got}, which is not a PettingZoo ParallelEnv (no {attr}); "
                             "MARLTrainer needs a ParallelEnv")


def factory_env(fn: Callable[..., Any], kwargs: dict[str, Any] | None = None) -> tuple[str, Callable[[], Any]]:
    """A user's factory as the trainer uses it: its ``module:function`` path (what config.json
    records as the env, and what ``--env`` rebuilds where it is importable) and a builder that
    calls it with ``kwargs`` (as ``--env module:function`` does) and checks that it built a
    ParallelEnv."""
    if not callable(fn):
        raise ValueError(f"env_fn must be a function that returns a PettingZoo ParallelEnv, got a "
                         f"{type(fn).__qualname__}")
    path, kwargs = callable_path(fn), dict(kwargs or {})

    def make() -> Any:
        env = fn(**kwargs)
        _require_parallel(env, f"env_fn {path}")
        return env

    return path, make


def run_env(cfg: Any, env_fn: Callable[..., Any] | None = None,
            make_env: Callable[..., Any] | None = None) -> tuple[str, Callable[[], Any] | None]:
    """What a run records as its env, and the factory that builds it (None: build it from that
    name): a factory's ``module:function`` path (``env_fn``; ``make_env`` is its older name),
    or the versioned module path the name resolves to; on resume, the one the run started with."""
    if make_env is not None and env_fn is not None:
        raise ValueError("give env_fn or make_env (its older name), not both")
    if env_fn is not None or make_env is not None:
        return factory_env(env_fn or make_env, cfg.env_kwargs_dict())
    if cfg.resume and cfg.run_dir and RunDir(cfg.run_dir).config_path.is_file():
        saved = RunDir(cfg.run_dir).read_config().get("env")
        # `--env mpe2.simple_spread --resume` continues on the version the run began with,
        # even if a newer one has been installed since
        if isinstance(saved, str) and (saved == cfg.env or same_env_family(cfg.env, saved)):
            return saved, None
    return resolve_env_path(cfg.env), None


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
