"""The ``EpsilonSchedule`` protocol: what every trainer hands a schedule, and what it gets back.

Plain Python, free of torch and of any RL framework: :class:`TrainingSignals` in, a threshold
out, state as JSON-able numbers. The schedules themselves are in :mod:`ppobr.schedules`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

__all__ = ["TrainingSignals", "EpsilonSchedule", "ElementwiseSchedule", "ScheduleError", "checked_update",
           "schedule_diagnostics", "thresholds", "Schedule", "require"]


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

    Per-token (per-state) thresholds additionally need :class:`ElementwiseSchedule`. A schedule
    may clip asymmetrically, ``[1 - value, 1 + value_high]``, by having a ``value_high``
    attribute that is not None (clip-higher); every trainer reads both through
    :func:`thresholds`, and one without it is symmetric.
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


def thresholds(schedule: EpsilonSchedule) -> tuple[float, float | None]:
    """(lower, upper) threshold of a schedule; the upper is None for a symmetric clip."""
    high = getattr(schedule, "value_high", None)
    return float(schedule.value), (None if high is None else float(high))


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
    high = getattr(schedule, "value_high", None)
    if high is not None and not (isinstance(high, (int, float)) and math.isfinite(high) and high > 0):
        raise ScheduleError(f"{type(schedule).__name__}.value_high is {high!r}; an upper clipping "
                            "threshold must be a finite number > 0 (or None for a symmetric clip)")
    return value


def schedule_diagnostics(schedule: EpsilonSchedule) -> dict[str, float]:
    """The schedule's own signals (PPO-BR: phi, rho), or nothing for a schedule without any."""
    diag = getattr(schedule, "diagnostics", None)
    return dict(diag()) if callable(diag) else {}


def require(cond: bool, field_name: str, value: Any, allowed: str) -> None:
    if not cond:
        raise ValueError(f"{field_name}={value!r} is invalid: {field_name} must be {allowed}")


class Schedule:
    """Base class of ppobr's schedules: a registry name, params, state, and the current value.

    A new schedule is a subclass that sets ``name``, takes ``eps0`` (and its own parameters) in
    ``__init__``, and implements ``params()`` (what rebuilds it) and ``update()``; dynamic state
    goes through ``_dynamic_state`` / ``_load_dynamic_state``. Register it in :data:`SCHEDULES`
    (or with :func:`register_schedule`) and ``--schedule <name>:key=value`` builds it.
    ``update`` must validate its signals before changing any state, so a bad signal leaves the
    schedule as it was.
    """

    name: ClassVar[str] = ""

    def __init__(self) -> None:
        self._value = 0.0

    @property
    def value(self) -> float:
        return self._value

    @property
    def value_high(self) -> float | None:
        """The upper threshold where it differs from the lower one (clip-higher); None: the
        clip is symmetric, ``[1 - value, 1 + value]``."""
        return None

    def update(self, signals: TrainingSignals) -> float:
        raise NotImplementedError

    def diagnostics(self) -> dict[str, float]:
        """Named internal signals to log next to the threshold (none by default)."""
        return {}

    def elementwise(self, entropy: Any, max_entropy: float | None = None, action_dims: int = 1) -> Any:
        """One threshold per element; a schedule that ignores entropy gives its value everywhere."""
        return entropy * 0.0 + self._value

    def elementwise_high(self, entropy: Any, max_entropy: float | None = None, action_dims: int = 1) -> Any:
        """The upper thresholds per element: :meth:`elementwise` unless the clip is asymmetric."""
        high = self.value_high
        if high is None:
            return self.elementwise(entropy, max_entropy, action_dims)
        return entropy * 0.0 + high

    def params(self) -> dict[str, Any]:
        raise NotImplementedError

    def _dynamic_state(self) -> dict[str, Any]:
        return {}

    def _load_dynamic_state(self, state: dict[str, Any]) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {
            "type": self.name,
            "params": self.params(),
            "value": self._value,
            **self._dynamic_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("type") != self.name:
            raise ValueError(
                f"cannot load a {state.get('type')!r} schedule state into a {self.name!r} schedule"
            )
        if state.get("params") != self.params():
            raise ValueError(
                f"schedule state was saved with params {state.get('params')} but this "
                f"{self.name!r} schedule has {self.params()}"
            )
        self._value = float(state["value"])
        self._load_dynamic_state(state)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({args})"
