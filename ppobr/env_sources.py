"""Where an env comes from, for both trainers: the module to import, and a factory's path.

A run records what rebuilds its env (``config.json``): a Gymnasium id with the module that
registers it (``popgym:popgym-PositionOnlyCartPoleEasy-v0``), a PettingZoo module path, or
the ``module:function`` path of the factory a user handed the trainer. This module holds the
pieces both trainers share: importing an env's module with one line that names the pip package
when it is missing (:func:`import_env_module`), and turning a factory into its path and back
(:func:`callable_path`, :func:`load_callable`). Nothing here imports Gymnasium or PettingZoo.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
from collections.abc import Callable
from types import ModuleType
from typing import Any

__all__ = ["PIP_PACKAGES", "EnvSourceError", "pip_hint", "import_env_module", "callable_path",
           "importable", "check_path", "load_callable", "missing_package"]

PIP_PACKAGES: dict[str, str] = {
    "minigrid": "minigrid",
    "miniworld": "miniworld",
    "gymnasium_robotics": "gymnasium-robotics",
    "popgym": "popgym",
    "highway_env": "highway-env",
    "ale_py": "ale-py",
    "shimmy": "shimmy",
    "mujoco": "mujoco",
    "Box2D": "box2d",
    "pygame": "pygame-ce",
    "pettingzoo": "pettingzoo",
    "mpe2": "mpe2",
    "pymunk": "pymunk",
    "sb3_contrib": "sb3-contrib",
    "craftax": "craftax",
    "metaworld": "metaworld",
    "panda_gym": "panda-gym",
}
"""Top-level import name -> the pip package that ships it (where the two differ, or where a
user would otherwise guess): the hint a missing env module gets."""


class EnvSourceError(ValueError):
    """An env's module or factory cannot be found or built (one line, the fix in it)."""


def pip_hint(module: str) -> str:
    """``pip install <package>`` for the top-level package of ``module``."""
    top = module.split(".")[0]
    return f"pip install {PIP_PACKAGES.get(top, top.replace('_', '-'))}"


def missing_package(exc: ImportError) -> str | None:
    """The top-level package an import failed for, when that package is not installed at all
    (not a missing submodule of an installed one, nor a broken import)."""
    name = getattr(exc, "name", None)
    if not isinstance(exc, ModuleNotFoundError) or not name:
        return None
    top = name.split(".")[0]
    return top if importlib.util.find_spec(top) is None else None


def import_env_module(module: str, for_env: str) -> ModuleType:
    """Import ``module`` (what ``gym.make("module:EnvId")`` does first); a module that is not
    installed, or one whose own dependency is missing, is one line naming the pip package."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = missing_package(exc)
        if top is None:
            raise EnvSourceError(f"{for_env}: cannot import {module!r} ({exc})") from None
        if top == module.split(".")[0]:
            fix = pip_hint(top) if top in PIP_PACKAGES else f"{pip_hint(top)}, if its package has that name"
            raise EnvSourceError(f"{for_env} needs the module {module!r}, which is not installed: {fix}") from None
        raise EnvSourceError(f"{for_env}: importing {module!r} failed, it needs {top!r}: {pip_hint(top)}") from None


def callable_path(fn: Callable[..., Any]) -> str:
    """``module:qualname`` of a factory. A lambda, a local function, a ``functools.partial``
    or a script's own function gets a path too, which :func:`load_callable` refuses: it says
    what the factory was."""
    if isinstance(fn, functools.partial):
        return f"{callable_path(fn.func)}(partial)"
    module = getattr(fn, "__module__", None) or type(fn).__module__
    qualname = getattr(fn, "__qualname__", None) or f"{type(fn).__qualname__}()"
    return f"{module}:{qualname}"


def _unimportable(path: str) -> str:
    return (f"the env factory {path} has no importable path (a lambda, a local function, a partial "
            "or a script's own function); pass the same function again from Python (env_fn=...), "
            "or define it at the top level of an importable module")


def importable(fn: Callable[..., Any]) -> bool:
    """Whether :func:`load_callable` of ``fn``'s path gives ``fn`` back."""
    try:
        return load_callable(callable_path(fn)) is fn
    except EnvSourceError:
        return False


def check_path(path: str) -> None:
    """Refuse a path that names no importable function (see :func:`callable_path`), in one line."""
    module, sep, qualname = path.partition(":")
    if not sep or not module or not qualname:
        raise EnvSourceError(f"env_fn={path!r} is invalid: give module:function, e.g. mypkg.envs:make_env")
    if module == "__main__" or not all(p.isidentifier() for p in qualname.split(".")):
        raise EnvSourceError(_unimportable(path))


def load_callable(path: str) -> Callable[..., Any]:
    """The function a ``module:qualname`` path names (a class counts: calling it builds)."""
    check_path(path)
    module, _, qualname = path.partition(":")
    obj: Any = import_env_module(module, f"env_fn={path}")
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise EnvSourceError(f"env_fn={path!r}: {module} has no {qualname}")
    if not callable(obj):
        raise EnvSourceError(f"env_fn={path!r} names a {type(obj).__name__}, not a function")
    return obj
