"""The statistics of a comparison over seeds, one definition each.

Aggregates as rliable (Agarwal et al., 2021) computes them, written from the definitions:
interquartile mean, stratified bootstrap confidence intervals, probability of improvement,
performance profiles. Tests: two-sided Mann-Whitney U (per task), paired Wilcoxon signed-rank
(pooled over tasks), a one-sample t-test, Holm's adjustment of a family. Measures of one run's
curve: its detrended std and its convergence step. Power: Monte Carlo power of the two tests.
``tests/test_rliable.py`` checks the aggregates against rliable itself on committed results.

Scores come as ``{task: [score of each run]}`` rather than rliable's ``(num_runs, num_tasks)``
matrix, so a task may have fewer runs than another (a crashed seed, a suite that gave one task
more seeds). Where it does, the aggregates pool runs: every run weighs the same, so a task with
more runs weighs more, which is what rliable's own functions do when handed the pooled runs (its
``aggregate_iqm`` flattens its matrix, and its bootstrap takes per-task arrays of different
lengths as independent samples). With equal counts the two layouts give the same numbers. The
scores are whatever the caller puts on one scale across tasks (the benchmark report normalises
each task's returns by its reference method's start and median end).

numpy only at import; the tests and power need scipy (``pip install 'ppobr[bench]'``).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["iqm", "stratified_bootstrap_ci", "probability_of_improvement", "performance_profile",
           "convergence_step", "ReturnScale", "paired_wilcoxon", "mann_whitney", "mann_whitney_min_p",
           "mann_whitney_test", "holm",
           "detrended_std", "one_sample_t", "mann_whitney_power", "empirical_mann_whitney_power",
           "pooled_wilcoxon_power", "smallest_effect"]


def _scipy_stats():
    """scipy.stats, or an ImportError that names the extra that brings it."""
    try:
        from scipy import stats
    except ImportError as e:
        raise ImportError("ppobr's significance tests and power need scipy: "
                          "pip install 'ppobr[bench]'") from e
    return stats


# ------------------------------------------------------------------------------ aggregates

def iqm(x: Sequence[float]) -> float:
    """Interquartile mean: sort, drop ``floor(n / 4)`` runs from each end, average the rest
    (NaN for no runs).

    This is ``scipy.stats.trim_mean(x, 0.25)``, which rliable's ``aggregate_iqm`` calls, so our
    IQM is the number rliable prints. When ``n`` is not a multiple of 4 it keeps slightly more
    than the middle 50% (4 of 6 runs, 6 of 9); we keep rliable's rule rather than trimming
    fractionally, so that an IQM here compares with IQMs published with rliable.
    """
    a = np.sort(np.asarray(x, float).ravel())
    n = len(a)
    if n == 0:
        return float("nan")
    k = n // 4
    return float(a[k:n - k].mean())


def stratified_bootstrap_ci(scores: dict[str, Sequence[float]], stat: Callable = iqm, reps: int = 2000,
                            alpha: float = 0.05, seed: int = 0) -> tuple[float, float, float]:
    """(point, low, high) of ``stat`` over the pooled runs of every task.

    The point is ``stat`` of the pooled runs. Each of ``reps`` resamples draws, *within each
    task*, as many runs as the task has, with replacement, and pools them; the interval is the
    percentile one (rliable's default ``method='percentile'``): the ``alpha / 2`` and
    ``1 - alpha / 2`` quantiles of the resampled statistics, interpolated linearly as
    ``np.quantile`` does. ``seed`` fixes the draws, so a report regenerates exactly.
    """
    rng = np.random.default_rng(seed)
    tasks = [np.asarray(v, float) for v in scores.values() if len(v)]
    if not tasks:
        return float("nan"), float("nan"), float("nan")
    pooled = np.concatenate(tasks)
    point = stat(pooled)
    # all resamples at once: row b holds, task after task, len(t) draws in [0, len(t)) offset to
    # task t's runs in the pooled array (the same draws, in the same order, as one task at a time)
    sizes = np.array([len(t) for t in tasks])
    draws = rng.integers(0, np.broadcast_to(np.repeat(sizes, sizes), (reps, len(pooled))))
    samples = pooled[np.repeat(np.cumsum(sizes) - sizes, sizes) + draws]
    if stat is iqm:  # row-wise, as iqm trims one sample
        ordered = np.sort(samples, axis=1)
        k = len(pooled) // 4
        boots = ordered[:, k:len(pooled) - k].mean(axis=1)
    else:
        boots = np.array([stat(row) for row in samples])
    return point, float(np.quantile(boots, alpha / 2)), float(np.quantile(boots, 1 - alpha / 2))


def probability_of_improvement(x: dict[str, Sequence[float]], y: dict[str, Sequence[float]]) -> float:
    """P(X > Y): per task, the fraction of (x run, y run) pairs where x wins, a tie counting 1/2
    (the Mann-Whitney U of x over ``n_x n_y``, as rliable computes it), averaged over the tasks
    both have (rliable's matrices must hold the same tasks; here a task only one has is left
    out). NaN when they share no task."""
    per_task = []
    for task in x:
        if task not in y or not len(x[task]) or not len(y[task]):
            continue
        a, b = np.asarray(x[task], float), np.asarray(y[task], float)
        wins = (a[:, None] > b[None, :]).mean() + 0.5 * (a[:, None] == b[None, :]).mean()
        per_task.append(wins)
    return float(np.mean(per_task)) if per_task else float("nan")


def performance_profile(scores: Sequence[float], taus: Sequence[float]) -> list[float]:
    """For each tau, the fraction of runs whose score is strictly above it (rliable's score
    distribution, ``create_performance_profile``'s default); NaN for no runs."""
    s = np.asarray(scores, float)
    return [float((s > t).mean()) if len(s) else float("nan") for t in taus]


# ------------------------------------------------------------------------------ one run's curve

@dataclass(frozen=True)
class ReturnScale:
    """A task's fixed return scale, taken from one reference method's runs alone, so that adding
    methods never moves it: ``low`` is the mean of their initial returns (0 with none), ``ref``
    the median of their final returns (1 with none). A normalised score is
    ``(R - low) / |ref - low|`` (0 = where the reference starts, 1 = its median end), and a run
    has converged at ``low + 0.9 (ref - low)`` (:func:`convergence_step`)."""

    low: float
    ref: float

    @classmethod
    def of(cls, initial_returns: Sequence[float | None], final_returns: Sequence[float]) -> ReturnScale:
        inits = [r for r in initial_returns if r is not None]
        return cls(statistics.fmean(inits) if inits else 0.0,
                   statistics.median(final_returns) if final_returns else 1.0)

    @property
    def span(self) -> float:
        """``|ref - low|``, or 1 where the reference did not move (no division by 0)."""
        span = abs(self.ref - self.low)
        return span if span > 0 else 1.0

    @property
    def threshold(self) -> float:
        return self.low + 0.9 * (self.ref - self.low)

    def norm(self, r: float) -> float:
        return (r - self.low) / self.span


def convergence_step(curve: Sequence[Sequence[float]], threshold: float) -> float | None:
    """First env step at which the smoothed return reaches ``threshold`` and never again falls
    below it by more than 10% of |threshold| (0.1 when the threshold is 0).

    ``curve`` is ``[[step, smoothed return], ...]`` in step order. None: not converged within
    the run (the caller decides how to count it; the benchmark report counts its budget).
    """
    if not curve:
        return None
    steps = [c[0] for c in curve]
    vals = [c[1] for c in curve]
    slack = 0.1 * abs(threshold) if threshold != 0 else 0.1
    for i, v in enumerate(vals):
        if v >= threshold and min(vals[i:]) >= threshold - slack:
            return float(steps[i])
    return None


def detrended_std(steps: Sequence[float], values: Sequence[float]) -> float:
    """Root-mean-square residual of ``values`` around their least-squares line in ``steps``:
    fluctuation with the learning trend removed (a run still climbing is not unstable for it).

    With fewer than 3 values, or all at one step, no line is fitted: the population std of the
    values (NaN for none).
    """
    x = np.asarray(steps, float)
    y = np.asarray(values, float)
    if len(y) < 3 or np.ptp(x) == 0:
        return float(np.std(y)) if len(y) else float("nan")
    slope, intercept = np.polyfit(x, y, 1)
    return float(np.sqrt(np.mean((y - (slope * x + intercept)) ** 2)))


# ------------------------------------------------------------------------------ tests

def paired_wilcoxon(x: Sequence[float], y: Sequence[float]) -> tuple[float | None, int]:
    """(two-sided Wilcoxon signed-rank p of the pairs ``x[i] - y[i]``, pairs that differ).

    Zero differences are dropped first; with fewer than 6 left no test runs (p None): under 6
    pairs the smallest two-sided p the test can give is above 0.05.
    """
    d = np.asarray(x, float) - np.asarray(y, float)
    d = d[d != 0]
    if len(d) < 6:
        return None, len(d)
    return float(_scipy_stats().wilcoxon(d).pvalue), len(d)


def mann_whitney(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Two-sided Mann-Whitney U p of two independent samples (scipy's default method: exact for
    small samples without ties, else the normal approximation). None with fewer than 2 values on
    a side, or when scipy returns NaN."""
    if len(x) < 2 or len(y) < 2:
        return None
    p = _scipy_stats().mannwhitneyu(x, y, alternative="two-sided").pvalue
    return None if math.isnan(p) else float(p)


def mann_whitney_test(x: Sequence[float], y: Sequence[float], alpha: float = 0.05) -> tuple[float | None, str]:
    """(p, "") of :func:`mann_whitney`, or (None, why no test ran): no runs on a side, or too few
    for the test to reach p < ``alpha`` at all (:func:`mann_whitney_min_p`), which makes the
    comparison inconclusive rather than a tie. Every value equal: p = 1 (it ran and found no
    difference)."""
    if len(x) < 1 or len(y) < 1:
        return None, "no runs"
    if (min_p := mann_whitney_min_p(len(x), len(y))) >= alpha:
        return None, f"{len(x)} vs {len(y)} runs: the smallest attainable p is {min_p:.3f}"
    if len(set(x) | set(y)) == 1:
        return 1.0, ""
    return mann_whitney(x, y), ""


def mann_whitney_min_p(n_x: int, n_y: int) -> float:
    """The smallest two-sided p-value an exact Mann-Whitney test of ``n_x`` against ``n_y`` runs
    can give (complete separation, no ties): ``2 / C(n_x + n_y, n_x)``, at most 1. Where it is
    0.05 or more (3 against 3: 0.1) the test cannot reject at any effect."""
    if n_x < 1 or n_y < 1:
        return 1.0
    return min(1.0, 2.0 / math.comb(n_x + n_y, n_x))


def one_sample_t(x: Sequence[float], bound: float) -> float | None:
    """Two-sided p-value of a one-sample t-test of the mean of ``x`` against ``bound`` (None with
    fewer than 2 values). Values that are all equal give 0 (they differ from the bound) or 1."""
    a = np.asarray(x, float)
    if len(a) < 2:
        return None
    if np.ptp(a) == 0:
        return 0.0 if a[0] != bound else 1.0
    return float(_scipy_stats().ttest_1samp(a, bound).pvalue)


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjustment of a family of p-values, in the input's order.

    Sorted ascending, the i-th smallest (from 0) of the m tests becomes ``(m - i) p``, capped at
    1 and never below the adjusted value before it. None (no test) is left out of the family and
    returned as None. Controls the family-wise error rate under any dependence.
    """
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    m = len(idx)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda i: pvalues[i])):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        out[i] = running
    return out


# ------------------------------------------------------------------------------ power

def mann_whitney_power(n: int, d: float, reps: int, rng: np.random.Generator, alpha: float = 0.05) -> float:
    """Monte Carlo power of the two-sided Mann-Whitney test of ``n`` runs against ``n``: the
    share of ``reps`` draws that reject at ``alpha``, both arms standard normal, one shifted by
    ``d`` (the effect, in seed standard deviations)."""
    a = rng.standard_normal((reps, n))
    b = rng.standard_normal((reps, n)) + d
    p = _scipy_stats().mannwhitneyu(b, a, alternative="two-sided", axis=1).pvalue
    return float(np.mean(p < alpha))


def empirical_mann_whitney_power(sample: Sequence[float], n: int, d: float, reps: int,
                                 rng: np.random.Generator, alpha: float = 0.05) -> float:
    """:func:`mann_whitney_power` with both arms resampled (with replacement) from ``sample``,
    standardised by its sample std (ddof 1), one arm shifted by ``d``: the power that a measured,
    possibly non-normal, distribution of final returns gives."""
    z = (np.asarray(sample, float) - np.mean(sample)) / np.std(sample, ddof=1)
    a = rng.choice(z, (reps, n))
    b = rng.choice(z, (reps, n)) + d
    p = _scipy_stats().mannwhitneyu(b, a, alternative="two-sided", axis=1).pvalue
    return float(np.mean(p < alpha))


def pooled_wilcoxon_power(n: int, tasks: int, d: float, reps: int, rng: np.random.Generator,
                          alpha: float = 0.05) -> float:
    """Monte Carlo power of the two-sided paired Wilcoxon test over ``n * tasks`` (task, seed)
    pairs, the same effect ``d`` on every task; the two methods' seeds are independent, so each
    pair's difference is the difference of two standard normals plus ``d``."""
    diff = rng.standard_normal((reps, n * tasks)) + d - rng.standard_normal((reps, n * tasks))
    p = _scipy_stats().wilcoxon(diff, alternative="two-sided", axis=1).pvalue
    return float(np.mean(p < alpha))


def smallest_effect(power_of: Callable[[float], float], target: float = 0.8) -> float | None:
    """The smallest effect on a 0.05 grid from 0.05 up to 3 seed stds whose ``power_of(d)``
    reaches ``target`` (None: none does)."""
    for d in np.arange(0.05, 3.0001, 0.05):
        if power_of(float(d)) >= target:
            return float(round(d, 2))
    return None
