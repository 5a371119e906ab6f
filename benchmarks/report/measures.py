"""Every number a benchmark report prints, defined once: here. The report's other modules (the
tests, the tables, ``summary``) and ``tests/test_committed_results.py`` import these; none
re-computes one. A run's own numbers are read from its summary, which
``ppobr.experiments.results.summarize_run`` writes from the run's metrics.jsonl (the field names
below); everything across runs is computed here, on a task's :class:`TaskStats`.

The definitions (the same for every method; each report's header repeats them in short):

* **final return** (summary ``final_return``) — the run's smoothed return at its last iteration:
  for single-agent and multi-agent runs the mean return of the last 100 training episodes
  (``episode_return_last100``, per agent for multi-agent runs); for language-model runs, whose
  trainer logs no last-100 window, a moving average of the per-iteration mean reward over the
  last 10% of iterations. The summary's ``final_return_key`` says which; the report header lists
  it per task.
* **std over seeds** (:func:`_sd`, ``final_std``) — the sample standard deviation (ddof 1) of the
  runs' final returns.
* **scale** (:class:`TaskStats`, ``stats.ReturnScale``) — fixed per task by its *scale method*
  alone, whatever else the directory holds: the family's reference (PPO, IPPO, TRL PPO:
  ``suites.reference``) when it has runs, otherwise the first method present in the suites'
  declaration order. ``R_low`` is the mean initial return of that method's runs, ``R_ref`` the
  median of their final returns. The normalised score is ``(R - R_low) / |R_ref - R_low|``
  (0 = where the reference starts, 1 = its median end).
* **convergence step** (:meth:`TaskStats.conv`, :meth:`TaskStats.conv_or_budget`) — the first env
  step at which the smoothed return reaches ``R_low + 0.9 (R_ref - R_low)`` and never falls more
  than 10% below it afterwards. A run that never gets there counts as its whole budget
  (censored), in the tests and in the median.
* **variance, two ways** (summary ``final_phase_std``, ``final_phase_detrended_std``;
  :func:`detrended_of`) — over the last 20% of iterations, on the per-iteration mean episode
  return: the *raw* final-phase std, and the *detrended* std, the RMS residual around a
  least-squares line in env steps, so that a run still climbing is not counted as unstable. The
  paper's "2.3x lower reward variance" is judged on the detrended std. Summaries written before
  it was recorded carry only the raw std and the smoothed curve; for them the report *estimates*
  it (:func:`estimated_detrended_std`) from the identity ``raw^2 = slope^2 var(steps) +
  residual^2`` of a least-squares fit, taking the slope from the smoothed curve over the same
  phase (the report says how many runs are estimated).
* **pooled measures** (:func:`_run_measures`, :data:`_POOLED_HOW`) — one number per run and claim
  on a scale that pools across tasks: normalised final return; convergence step over budget;
  detrended std over ``|R_ref - R_low|``; the threshold rule's share of training time.
* **best constant** (:func:`best_constant`) — on each task, the constant clip of the family's grid
  (``suites.CONSTANT_GRID``: 0.1, 0.2, 0.276, 0.3) with the highest mean final return there,
  chosen on the very runs it is tested on (which favours the constant). Every adaptive rule
  (:func:`_rules`: a treatment or an alternative) is tested against it per task and pooled,
  against each task's own best.
* **runtime overhead** (summary ``schedule_share``; :func:`_run_overheads`) — every run times the
  threshold rule's own code inside the run (``schedule_time_s`` per iteration: the schedule's
  ``update()``, KL-PPO's penalty step, the TRL trainers' per-token thresholds); with ``share`` its
  fraction of the run's training time, a run's overhead is ``(share_run - share_base) / (1 -
  share_run)``, ``share_base`` the baseline's median, the extra time per iteration over the
  baseline. The methods' iterations are otherwise the same code, so this is immune to what else
  the machine was doing. Runs from before the trainers timed the rule have only unpaired
  steps/s: *inconclusive*.
* **read_with** — a results directory whose ``suite.json`` names siblings of the same suite and
  scale (``"read_with": ["paper-mujoco"]``) is analysed with their runs as well as its own
  (:func:`benchmarks.report.load.load_summaries`).

How each number is tested (Mann-Whitney, Wilcoxon, the t-test against 2%, Holm) is
:mod:`benchmarks.report.tests`' docstring.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from typing import Any

import numpy as np

from benchmarks.report.load import _ordered
from benchmarks.suites import CONSTANT_GRID, METHODS, reference
from ppobr.experiments import stats

RETURN, VARIANCE, CONVERGENCE, OVERHEAD = ("higher final return (Table III)", "2.3x lower reward variance",
                                           "29.1% faster convergence", "< 2% runtime overhead")


CLAIMS = (RETURN, VARIANCE, CONVERGENCE, OVERHEAD)


def _sd(xs: list[float]) -> float | None:
    """Sample std over seeds (ddof 1); None for fewer than two."""
    return statistics.stdev(xs) if len(xs) > 1 else None


def estimated_detrended_std(run: dict[str, Any]) -> float | None:
    """The detrended final-phase std of a summary that predates it: from the least-squares
    identity ``raw^2 = slope^2 var(steps) + residual^2`` with the slope of the smoothed curve over
    the final phase and the steps of the raw iterations taken as evenly spaced."""
    raw, curve = run.get("final_phase_std"), run.get("curve") or []
    steps, iters = run.get("global_step"), run.get("iterations")
    if raw is None or not steps or not iters or len(curve) < 3:
        return None
    k = max(1, iters // 5)  # the raw phase: the last fifth of the iterations
    start = steps - (k - 1) * steps / iters
    pts = [(s, v) for s, v in curve if s >= start]
    if len(pts) < 3 or k < 3:
        return raw
    slope = float(np.polyfit([p[0] for p in pts], [p[1] for p in pts], 1)[0])
    var_steps = (steps / iters) ** 2 * (k * k - 1) / 12
    return math.sqrt(max(0.0, raw * raw - slope * slope * var_steps))


def detrended_of(run: dict[str, Any]) -> tuple[float | None, bool]:
    """(detrended final-phase std, recorded exactly?)."""
    if run.get("final_phase_detrended_std") is not None:
        return run["final_phase_detrended_std"], True
    return estimated_detrended_std(run), False


class TaskStats:
    """Everything the tables need for one task, on the task's fixed scale."""

    def __init__(self, task: str, runs: list[dict[str, Any]]) -> None:
        self.task = task
        self.kind = runs[0]["task_kind"]
        self.ok = [r for r in runs if r["status"] == "ok" and r.get("final_return") is not None]
        self.crashed = [r for r in runs if r not in self.ok]
        self.by_method: dict[str, list[dict]] = defaultdict(list)
        for r in self.ok:
            self.by_method[r["method"]].append(r)
        ref = reference(self.kind)
        present = _ordered(self.by_method)
        self.scale_from = ref if ref in self.by_method else (present[0] if present else None)
        base = self.by_method.get(self.scale_from or "", [])
        scale = stats.ReturnScale.of([r.get("initial_return") for r in base], [r["final_return"] for r in base])
        self.r_low, self.r_ref, self.span, self.threshold = scale.low, scale.ref, scale.span, scale.threshold

    def norm(self, r: float) -> float:
        return (r - self.r_low) / self.span

    def conv(self, run: dict) -> float | None:
        return stats.convergence_step(run["curve"], self.threshold)

    def conv_or_budget(self, run: dict) -> float:
        """The convergence step, or the run's budget if it never converged (censored)."""
        c = self.conv(run)
        return c if c is not None else float(run.get("global_step") or 0)

    def method_row(self, method: str) -> dict[str, Any]:
        runs = self.by_method.get(method, [])
        finals = [r["final_return"] for r in runs]
        convs = [self.conv_or_budget(r) for r in runs]
        reached = sum(self.conv(r) is not None for r in runs)
        detr = [detrended_of(r) for r in runs]
        return {
            "n": len(runs),
            "final_mean": statistics.fmean(finals) if finals else None,
            "final_std": _sd(finals),
            "phase_std": statistics.fmean(r["final_phase_std"] for r in runs) if runs else None,
            "detr_std": (statistics.fmean(d for d, _ in detr) if runs and all(d is not None for d, _ in detr)
                         else None),
            "detrs": [d for d, _ in detr],
            "detr_estimated": sum(not exact for _, exact in detr),
            # median with unconverged runs at the budget; shown only when converged runs decide it
            "conv_median": statistics.median(convs) if runs and 2 * reached > len(runs) else None,
            "conv_censored_median": statistics.median(convs) if runs else None,
            "convs": convs,
            "conv_reached": reached,
            "sps": statistics.median(r["steps_per_second"] for r in runs) if runs else None,
            # the results directories the runs come from (None: this one); steps/s compare only within one
            "dirs": sorted({r.get("read_from") or "" for r in runs}),
            # share of training time in the threshold rule's own code, timed inside each run;
            # None unless every run recorded it (runs from before the trainers timed it do not)
            "share": (statistics.median(r["schedule_share"] for r in runs)
                      if runs and all(r.get("schedule_share") is not None for r in runs) else None),
            "shares": [r.get("schedule_share") for r in runs],
            "finals": finals,
            "seeds": [r["seed"] for r in runs],
        }


def _run_overheads(ts: TaskStats, method: str, base: str) -> list[float] | None:
    """Each run's overhead (%) over the baseline's median in-run share; None if any is untimed."""
    r, b = ts.method_row(method), ts.method_row(base)
    if r["share"] is None or b["share"] is None:
        return None
    return [(s - b["share"]) / max(1e-12, 1 - s) * 100 for s in r["shares"]]


def _run_measures(ts: TaskStats, run: dict) -> dict[str, float | None]:
    """One run's number for each pooled claim, on a scale comparable across tasks."""
    budget = run.get("global_step") or 0
    detr, _ = detrended_of(run)
    return {
        RETURN: ts.norm(run["final_return"]),
        # a run that never converges counts as the whole budget: censored, so conservative
        CONVERGENCE: min(1.0, ts.conv_or_budget(run) / budget) if budget else None,
        VARIANCE: detr / ts.span if detr is not None else None,
        OVERHEAD: run.get("schedule_share"),
    }


_POOLED_HOW = {RETURN: ("normalised final return", +1),
               CONVERGENCE: ("convergence step / budget (not converged = 1)", -1),
               VARIANCE: ("detrended final-phase std / |R_ref - R_low|", -1),
               OVERHEAD: ("threshold rule's share of training time", -1)}


def _norm_finals(ts: TaskStats, method: str) -> dict[int, float]:
    """The method's normalised final returns on the task, by seed."""
    return {r["seed"]: ts.norm(r["final_return"]) for r in ts.by_method.get(method, [])}


def _paired_by_seed(xs: dict[str, dict[int, float]], ys: dict[str, dict[int, float]]
                    ) -> tuple[list[float], list[float]]:
    """Two methods' values, by task and seed, paired for the Wilcoxon: the tasks both ran and,
    on each, the seeds both ran, in a fixed order."""
    a: list[float] = []
    c: list[float] = []
    for t in sorted(set(xs) & set(ys)):
        for s in sorted(set(xs[t]) & set(ys[t])):
            a.append(xs[t][s])
            c.append(ys[t][s])
    return a, c


def best_constant(ts: TaskStats) -> str | None:
    """The constant clip with the highest mean final return on the task, of its family's grid
    (``suites.CONSTANT_GRID``); None unless at least two constants ran there, two runs each."""
    grid = [m for m in CONSTANT_GRID.get(ts.kind, {}) if len(ts.by_method.get(m, [])) >= 2]
    if len(grid) < 2:
        return None
    return max(grid, key=lambda m: statistics.fmean(r["final_return"] for r in ts.by_method[m]))


def _rules(ts: TaskStats, order: list[str]) -> list[str]:
    """The task's adaptive rules: its family's treatments and alternatives, not a constant."""
    grid = CONSTANT_GRID.get(ts.kind, {})
    return [m for m in order if m in ts.by_method and m not in grid and m in METHODS
            and METHODS[m].family == ts.kind and METHODS[m].role in ("treatment", "alternative")]
