"""The versions of the packages a result depends on, read from the installed distributions.

Env dynamics change between releases (mpe2 1.2 made ``simple_spread``'s last step a termination),
so every results manifest records these next to the commit and the machine.
"""

from __future__ import annotations

from importlib import metadata

__all__ = ["RECORDED_PACKAGES", "package_versions"]

RECORDED_PACKAGES = ("numpy", "torch", "gymnasium", "mujoco", "box2d", "ale-py", "pettingzoo", "mpe2",
                     "stable-baselines3", "supersuit", "trl", "transformers", "accelerate")
"""Distributions whose version can change a result (None in the record: not installed)."""


def package_versions(names: tuple[str, ...] = RECORDED_PACKAGES) -> dict[str, str | None]:
    """``{distribution: version or None}`` for each name, in the order given."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out
