"""How the report writes a number: returns, p-values, steps, shares (one cell format each)."""

from __future__ import annotations

import numpy as np


def _fmt(x: float | None, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "–"
    if abs(x) >= 1e4:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def _digits(*scale: float | None) -> int:
    """Decimals that keep returns readable: 3 for rewards in [0, 1], 2 up to 50, else 1."""
    big = max((abs(x) for x in scale if x is not None and np.isfinite(x)), default=0.0)
    return 3 if big < 2 else 2 if big < 50 else 1


def _p(p: float | None) -> str:
    return "p=–" if p is None else "p<0.001" if p < 0.001 else f"p={p:.3f}"


def _pv(p: float | None) -> str:
    """A p-value cell: ``0.031``, ``<0.001``, or ``–`` when no test ran."""
    return "–" if p is None else "<0.001" if p < 0.001 else f"{p:.3f}"


def _steps(x: float | None) -> str:
    if x is None:
        return "n/c"
    if x < 1e3:
        return f"{x:.0f}"
    return f"{x / 1e3:.0f}k" if x < 1e6 else f"{x / 1e6:.2f}M"


def _share(x: float | None) -> str:
    return "–" if x is None else f"{x * 100:.3f}%"


def _sample_share(v: float) -> str:
    """A share of samples to three places; one that rounds to 0 but is not 0 reads ``<0.001``, so
    that a rule which acted on a handful of samples is not reported as one that never acted."""
    return "<0.001" if 0 < v < 0.0005 else f"{v:.3f}"


UNTIMED = "not timed in-run"
"""The overhead cell of runs that predate the in-run timing (their unpaired steps/s cannot tell)."""


def _binding_label(key: str, everyone: str) -> str:
    """What a summary's binding key counts: ``everyone`` (the clip fraction over all samples),
    dual-clip's floor, or the agent of a ``clip_fraction/<agent>``."""
    if key == "clip_fraction":
        return everyone
    return "dual-clip floor" if key == "dual_clip_fraction" else key.split("/", 1)[1]
