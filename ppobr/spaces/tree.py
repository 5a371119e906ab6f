"""The leaves of a space: Dict and Tuple spaces (nested too) walked in one order, everywhere.

A leaf's *key* is its path joined by dots: ``"image"``, ``"0"`` for a Tuple's first entry,
``"goal.pos"`` when nested. Gymnasium sorts a Dict's keys, so the order is the sorted one; the
observation packing, the action layout and the mask layout all walk it through :func:`leaves`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from gymnasium import spaces

__all__ = ["Path", "leaves", "is_composite", "key_of", "get_path", "build_nested"]

Path = tuple[str | int, ...]


def is_composite(space: spaces.Space) -> bool:
    """Whether ``space`` is made of entries (a Dict or a Tuple)."""
    return isinstance(space, (spaces.Dict, spaces.Tuple))


def leaves(space: spaces.Space, skip_top: tuple[str, ...] = ()) -> Iterator[tuple[Path, spaces.Space]]:
    """``(path, leaf space)`` of every leaf in order; top-level Dict keys in ``skip_top`` are left
    out (the observation's ``action_mask``)."""

    def walk(sp: spaces.Space, path: Path) -> Iterator[tuple[Path, spaces.Space]]:
        if isinstance(sp, spaces.Dict):
            for k, sub in sp.spaces.items():
                if path or k not in skip_top:
                    yield from walk(sub, path + (k,))
        elif isinstance(sp, spaces.Tuple):
            for i, sub in enumerate(sp.spaces):
                yield from walk(sub, path + (i,))
        else:
            yield path, sp

    yield from walk(space, ())


def key_of(path: Path, default: str) -> str:
    """The dotted key of a path (``default`` for the empty path: a space that is one leaf)."""
    return ".".join(map(str, path)) if path else default


def get_path(x: Any, path: Path) -> Any:
    """``x[path[0]][path[1]]...``: one leaf of a raw observation."""
    for p in path:
        x = x[p]
    return x


def build_nested(space: spaces.Space, values: dict[Path, Any]) -> Any:
    """The raw value of a composite ``space`` (dicts and tuples) from its leaves' values."""

    def build(sp: spaces.Space, path: Path) -> Any:
        if isinstance(sp, spaces.Dict):
            return {k: build(sub, path + (k,)) for k, sub in sp.spaces.items()}
        if isinstance(sp, spaces.Tuple):
            return tuple(build(sub, path + (i,)) for i, sub in enumerate(sp.spaces))
        return values[path]

    return build(space, ())
