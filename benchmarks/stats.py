"""Statistics for the report, in the style of rliable (Agarwal et al., 2021), written from the
definitions: interquartile mean, stratified bootstrap confidence intervals, probability of
improvement, performance profiles; plus the paper's Wilcoxon test where n allows.

Scores are normalised per task before aggregating: ``(R - R_low) / (R_high - R_low)`` with
``R_low`` the mean initial return of all runs of the task and ``R_high`` the best final return
any run of the task reached, so 0 = where training starts and 1 = the best seen.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["iqm", "stratified_bootstrap_ci", "probability_of_improvement", "performance_profile",
           "convergence_step", "paired_wilcoxon", "mann_whitney"]


def iqm(x: Sequence[float]) -> float:
    """Mean of the middle 50% (scipy's trim_mean(x, 0.25), with fractional trimming)."""
    a = np.sort(np.asarray(x, float))
    n = len(a)
    if n == 0:
        return float("nan")
    lo, hi = 0.25 * n, 0.75 * n
    # weight each sorted element by how much of it lies inside [lo, hi]
    idx = np.arange(n)
    w = np.clip(np.minimum(idx + 1, hi) - np.maximum(idx, lo), 0, 1)
    return float((a * w).sum() / w.sum())


def stratified_bootstrap_ci(scores: dict[str, Sequence[float]], stat=iqm, reps: int = 2000,
                            alpha: float = 0.05, seed: int = 0) -> tuple[float, float, float]:
    """(point, low, high): resample runs with replacement *within each task*, pool, apply stat."""
    rng = np.random.default_rng(seed)
    tasks = [np.asarray(v, float) for v in scores.values() if len(v)]
    if not tasks:
        return float("nan"), float("nan"), float("nan")
    point = stat(np.concatenate(tasks))
    boots = np.empty(reps)
    for b in range(reps):
        boots[b] = stat(np.concatenate([t[rng.integers(0, len(t), len(t))] for t in tasks]))
    return point, float(np.quantile(boots, alpha / 2)), float(np.quantile(boots, 1 - alpha / 2))


def probability_of_improvement(x: dict[str, Sequence[float]], y: dict[str, Sequence[float]]) -> float:
    """P(X > Y): per task, the fraction of (x run, y run) pairs where x wins (ties count 1/2),
    averaged over the tasks both have."""
    per_task = []
    for task in x:
        if task not in y or not len(x[task]) or not len(y[task]):
            continue
        a, b = np.asarray(x[task], float), np.asarray(y[task], float)
        wins = (a[:, None] > b[None, :]).mean() + 0.5 * (a[:, None] == b[None, :]).mean()
        per_task.append(wins)
    return float(np.mean(per_task)) if per_task else float("nan")


def performance_profile(scores: Sequence[float], taus: Sequence[float]) -> list[float]:
    """Fraction of runs whose normalised score exceeds each tau."""
    s = np.asarray(scores, float)
    return [float((s > t).mean()) if len(s) else float("nan") for t in taus]


def convergence_step(curve: Sequence[Sequence[float]], threshold: float) -> float | None:
    """First env step at which the smoothed return reaches ``threshold`` and never again falls
    below it by more than 10% of |threshold| (None: not converged within the budget)."""
    if not curve:
        return None
    steps = [c[0] for c in curve]
    vals = [c[1] for c in curve]
    slack = 0.1 * abs(threshold) if threshold != 0 else 0.1
    for i, v in enumerate(vals):
        if v >= threshold and min(vals[i:]) >= threshold - slack:
            return float(steps[i])
    return None


def paired_wilcoxon(x: Sequence[float], y: Sequence[float]) -> tuple[float | None, int]:
    """Two-sided Wilcoxon signed-rank p-value of paired samples (None when n < 6 or all ties)."""
    from scipy import stats

    d = np.asarray(x, float) - np.asarray(y, float)
    d = d[d != 0]
    if len(d) < 6:
        return None, len(d)
    return float(stats.wilcoxon(d).pvalue), len(d)


def mann_whitney(x: Sequence[float], y: Sequence[float]) -> float | None:
    from scipy import stats

    if len(x) < 2 or len(y) < 2:
        return None
    p = stats.mannwhitneyu(x, y, alternative="two-sided").pvalue
    return None if math.isnan(p) else float(p)
