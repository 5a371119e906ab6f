"""Parameter ranges as data: what a schedule parameter may be (its validation checks it) and the
window a tuner searches (``ppobr tune``), declared once per parameter."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ppobr.protocol import require

__all__ = ["ParamRange", "POSITIVE"]


@dataclass(frozen=True)
class ParamRange:
    """The values a schedule parameter may take, as data: the schedule's validation checks it,
    and ``ppobr tune`` searches ``search`` (a window inside it; None: not tuned), on a log
    scale where ``log``. ``low``/``high`` None: unbounded on that side."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    """``low`` itself is excluded (``> low``)."""
    high_open: bool = False
    integer: bool = False
    search: tuple[float, float] | None = None
    log: bool = False
    note: str = ""
    """Why the bound is there, appended to the error."""

    def __post_init__(self) -> None:
        if self.search is not None:
            lo, hi = self.search
            if not (lo < hi and self.contains(lo) and self.contains(hi)) or (self.log and lo <= 0):
                raise ValueError(f"search window {self.search} must lie inside {self.describe()}")

    def contains(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.integer and not isinstance(value, int):
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        return not (self.high is not None and (value > self.high or (self.high_open and value == self.high)))

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        if self.low is not None and self.high is not None:
            text = f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"
        elif self.low is not None:
            text = f"{kind} {'>' if self.low_open else '>='} {self.low:g}"
        elif self.high is not None:
            text = f"{kind} {'<' if self.high_open else '<='} {self.high:g}"
        else:
            text = kind
        return f"{text} ({self.note})" if self.note else text

    def check(self, name: str, value: Any) -> None:
        require(self.contains(value), name, value, self.describe())


POSITIVE = ParamRange(0, low_open=True)
"""A finite number > 0 (eps0, and any other scale)."""
