"""The ``EpsilonSchedule`` protocol: what every trainer hands a schedule, and what it gets back.

Plain Python, free of torch and of any RL framework: :class:`TrainingSignals` in, a threshold
out, state as JSON-able numbers. The schedules themselves are in :mod:`ppobr.schedules`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

__all__ = ["TrainingSignals", "EpsilonSchedule", "ElementwiseSchedule", "ScheduleError", "checked_update",
           "schedule_diagnostics"]


@dataclass(frozen=True)
class TrainingSignals:
    """What a trainer knows after collecting a rollout, before its update epochs."""

    iteration: int
    """PPO iteration index, starting at 0."""
    progress: float
    """Fraction of the training budget already used, in [0, 1]."""
    entropy: float
    """Mean policy entropy over the rollout's states (nats; per token for language models)."""
    max_entropy: float | None = None
    """log(number of actions) for discrete policies; None for Gaussian policies."""
    action_dims: int = 1
    """Action dimension of a Gaussian policy (normalises its entropy per dimension)."""
    episode_returns: tuple[float, ...] = ()
    """Undiscounted returns of the episodes that ended during this rollout."""
    approx_kl: float | None = None
    """Optional diagnostic from the previous update."""
    clip_fraction: float | None = None
    """Optional diagnostic from the previous update."""


@runtime_checkable
class EpsilonSchedule(Protocol):
    """Turns training signals into the clipping threshold of the next PPO update.

    What every trainer (``ppobr train``, ``ppobr train-marl``, the TRL and SB3 adapters) does
    with a schedule:

    * builds a registry schedule with ``eps0`` = its base clip threshold (``--clip-coef``), so a
      registry schedule's constructor accepts ``eps0`` (ConstantSchedule reads it as its value);
    * calls ``update`` once per PPO iteration, after the rollout and before the update epochs,
      through :func:`checked_update`, which refuses a returned threshold that is not a finite
      number > 0; the threshold then stays fixed for the iteration's epochs;
    * logs ``value`` as ``train/epsilon`` and :meth:`Schedule.diagnostics` as ``epsilon_<key>``;
    * checkpoints ``state_dict()`` (plain JSON numbers) and resumes with ``load_state_dict``.

    Per-token (per-state) thresholds additionally need :class:`ElementwiseSchedule`.
    """

    @property
    def value(self) -> float:
        """The current threshold (the one the last ``update`` returned)."""
        ...

    def update(self, signals: TrainingSignals) -> float:
        """Advance one PPO iteration and return the new threshold."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state (plain numbers, lists and strings only)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` returned."""
        ...


@runtime_checkable
class ElementwiseSchedule(Protocol):
    """A schedule that can also give one threshold per element (token, state) of a tensor."""

    def elementwise(self, entropy: Any, max_entropy: float | None = None, action_dims: int = 1) -> Any:
        """Thresholds of the shape of ``entropy`` (numpy or torch), from per-element entropies."""
        ...


class ScheduleError(ValueError):
    """A schedule returned a threshold that cannot be used (NaN, inf, or <= 0)."""


def checked_update(schedule: EpsilonSchedule, signals: TrainingSignals) -> float:
    """``schedule.update(signals)``, refusing a threshold that is not a finite number > 0.

    The one call every driver makes, so a user's schedule that returns garbage stops training
    with its name in the message instead of silently clipping at NaN.
    """
    eps = schedule.update(signals)
    try:
        value = float(eps)
    except (TypeError, ValueError):
        raise ScheduleError(f"{type(schedule).__name__}.update returned {eps!r}, not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise ScheduleError(f"{type(schedule).__name__}.update returned epsilon={value}; a clipping "
                            "threshold must be a finite number > 0")
    return value


def schedule_diagnostics(schedule: EpsilonSchedule) -> dict[str, float]:
    """The schedule's own signals (PPO-BR: phi, rho), or nothing for a schedule without any."""
    diag = getattr(schedule, "diagnostics", None)
    return dict(diag()) if callable(diag) else {}
