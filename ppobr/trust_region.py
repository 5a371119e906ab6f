"""Trust-region rules beyond PPO-BR, as schedules under the same protocol.

* :class:`KLTargetSchedule` (``--schedule kl-target``): a controller on epsilon that holds each
  iteration's approximate KL near a target. Epsilon is multiplied by ``factor`` when the last
  update's KL was below ``target / band`` and divided by it when the KL was above
  ``target * band``, within ``[eps_min, eps_max]``: the rule rl_games and rsl_rl apply to the
  learning rate (factor 1.5, band 2), applied here to the clip threshold.
* :class:`ClipHigherSchedule` (``--schedule clip-higher``): DAPO's clip-higher (Yu et al. 2025),
  asymmetric bounds ``[1 - eps_low, 1 + eps_high]`` (0.2 / 0.28): a wider upper bound lets
  unlikely tokens (or actions) with a positive advantage grow faster.

The dual-clip surrogate (Ye et al. 2020) is an objective, not a schedule:
``--objective dual-clip`` (:class:`ppobr.objectives.DualClipObjective`); it composes with any
schedule.
"""

from __future__ import annotations

import math
from typing import Any

from ppobr.protocol import Schedule, TrainingSignals, require
from ppobr.signals import check_finite

__all__ = ["KLTargetSchedule", "ClipHigherSchedule"]


class KLTargetSchedule(Schedule):
    """Epsilon steered by the approximate KL of the previous update (see the module docstring).
    The first iteration, which has no update behind it yet, keeps ``eps0``."""

    name = "kl-target"

    def __init__(self, eps0: float = 0.2, target: float = 0.01, factor: float = 1.5, band: float = 2.0,
                 eps_min: float = 0.05, eps_max: float = 0.5) -> None:
        super().__init__()
        require(math.isfinite(eps0) and eps0 > 0, "eps0", eps0, "a finite number > 0")
        require(math.isfinite(target) and target > 0, "target", target, "a finite number > 0")
        require(math.isfinite(factor) and factor > 1, "factor", factor, "a finite number > 1")
        require(math.isfinite(band) and band >= 1, "band", band, "a finite number >= 1")
        require(math.isfinite(eps_min) and 0 < eps_min <= eps0, "eps_min", eps_min, f"in (0, eps0={eps0}]")
        require(math.isfinite(eps_max) and eps_max >= eps0, "eps_max", eps_max, f">= eps0={eps0}")
        self.eps0, self.target, self.factor, self.band = float(eps0), float(target), float(factor), float(band)
        self.eps_min, self.eps_max = float(eps_min), float(eps_max)
        self._value = self.eps0
        self._kl: float | None = None
        self._move = 0.0

    def params(self) -> dict[str, Any]:
        return {"eps0": self.eps0, "target": self.target, "factor": self.factor, "band": self.band,
                "eps_min": self.eps_min, "eps_max": self.eps_max}

    def update(self, signals: TrainingSignals) -> float:
        if signals.approx_kl is None:  # no update yet: nothing to steer by
            self._move = 0.0
            return self._value
        kl = check_finite("approx_kl", signals.approx_kl)
        if kl > self.target * self.band:
            eps, self._move = self._value / self.factor, -1.0
        elif kl < self.target / self.band:
            eps, self._move = self._value * self.factor, 1.0
        else:
            eps, self._move = self._value, 0.0
        self._kl = kl
        self._value = min(self.eps_max, max(self.eps_min, eps))
        return self._value

    def diagnostics(self) -> dict[str, float]:
        """``kl``: the KL the step read; ``move``: +1 widened, -1 narrowed, 0 held."""
        return {} if self._kl is None else {"kl": self._kl, "move": self._move}

    def _dynamic_state(self) -> dict[str, Any]:
        return {"kl": self._kl, "move": self._move}

    def _load_dynamic_state(self, state: dict[str, Any]) -> None:
        self._kl = None if state.get("kl") is None else float(state["kl"])
        self._move = float(state.get("move", 0.0))


class ClipHigherSchedule(Schedule):
    """DAPO's clip-higher: a constant lower threshold ``eps0`` and a wider upper one."""

    name = "clip-higher"

    def __init__(self, eps0: float = 0.2, eps_high: float = 0.28) -> None:
        super().__init__()
        require(math.isfinite(eps0) and eps0 > 0, "eps0", eps0, "a finite number > 0")
        require(math.isfinite(eps_high) and eps_high > 0, "eps_high", eps_high, "a finite number > 0")
        self.eps0, self.eps_high = float(eps0), float(eps_high)
        self._value = self.eps0

    @property
    def value_high(self) -> float:
        return self.eps_high

    def params(self) -> dict[str, Any]:
        return {"eps0": self.eps0, "eps_high": self.eps_high}

    def update(self, signals: TrainingSignals) -> float:
        return self._value
