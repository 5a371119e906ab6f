"""Multi-agent env families as objects: one :class:`MARLFamily` per family, in :data:`MARL_ENV_FAMILIES`.

The multi-agent counterpart of :mod:`ppobr.families`. A family says, as data, which PettingZoo
envs are its own and which :data:`ppobr.presets.MARL_PRESETS` row fills the fields a run
leaves unset:

* ``packages``: the import-path prefixes of its env modules (``mpe2``, ``pettingzoo.mpe``): an env
  path ``package.module`` or ``package.module:function`` whose module lies under one of them is
  the family's; an empty tuple matches every env;
* ``preset``: its row of ``MARL_PRESETS``.

Everything else that differs between the families today is a value of their rows: MPE's gamma
(0.95, for its 25-step episodes) and ``fresh_env_per_episode`` (off: MPE's ``reset(seed)``
rebuilds its whole world from the seed). The multi-agent trainer builds the same networks and
vector env for every family.

The first family in :data:`MARL_ENV_FAMILIES` that matches is the env's: mpe, sisl, butterfly,
then ``default`` for every other Parallel env (a user's module, a factory's ``module:function``).
The match reads the env path as the trainer records it, after ``mpe2:simple_spread`` has been
resolved to ``mpe2.simple_spread_v4`` (:func:`ppobr.marl.envs.resolve_env_path`). A new family
is one :class:`MARLFamily` here and one row in ``MARL_PRESETS`` (docs/architecture.md, "How to
add an env family").
"""

from __future__ import annotations

from dataclasses import dataclass

from ppobr.presets import MARL_PRESETS

__all__ = ["MARLFamily", "MARL_ENV_FAMILIES", "find_marl_family"]


@dataclass(frozen=True)
class MARLFamily:
    """One multi-agent env family: which env modules it holds and its preset row (the fields
    are described in the module docstring)."""

    name: str
    about: str
    packages: tuple[str, ...]
    preset: str

    def __post_init__(self) -> None:
        if self.preset not in MARL_PRESETS:
            raise ValueError(f"multi-agent env family {self.name!r}: preset {self.preset!r} is no row of "
                             f"ppobr.presets.MARL_PRESETS ({', '.join(MARL_PRESETS)}); add the row")
        if isinstance(self.packages, str):
            raise ValueError(f"multi-agent env family {self.name!r}: packages is a tuple of import-path "
                             f"prefixes, e.g. ({self.packages!r},)")

    def matches(self, env_path: str) -> bool:
        """Whether the env at ``env_path`` (``package.module`` or ``module:function``) is the family's."""
        module = env_path.partition(":")[0]
        return not self.packages or any(module.startswith(p + ".") for p in self.packages)


MPE = MARLFamily("mpe", "the Multi-Particle Envs (mpe2, and PettingZoo's older pettingzoo.mpe): 25-step "
                 "episodes, gamma 0.95; reset(seed) rebuilds the world, so no new instance per episode",
                 ("mpe2", "pettingzoo.mpe"), preset="mpe")
SISL = MARLFamily("sisl", "PettingZoo's SISL envs (multiwalker, pursuit, waterworld): the shared MAPPO-style "
                  "settings", ("pettingzoo.sisl",), preset="sisl")
BUTTERFLY = MARLFamily("butterfly", "PettingZoo's Butterfly envs (pistonball, knights_archers_zombies, "
                       "cooperative_pong): the shared settings, a new instance per episode (KAZ keeps its "
                       "spawn timer across resets)", ("pettingzoo.butterfly",), preset="butterfly")
DEFAULT = MARLFamily("default", "every other Parallel env (a user's module, a factory's module:function): "
                     "the shared MAPPO-style settings", (), preset="default")

MARL_ENV_FAMILIES: tuple[MARLFamily, ...] = (MPE, SISL, BUTTERFLY, DEFAULT)
"""In matching order: the first that matches is the env's; the last matches every env."""


def find_marl_family(env_path: str) -> MARLFamily:
    """The family of the multi-agent env at import path ``env_path``."""
    return next(f for f in MARL_ENV_FAMILIES if f.matches(env_path))
