"""The paper's claims, tested: one :class:`Test` per claim, comparison and task, the same pooled
over tasks, the rules against the best constant clip, Holm over each family, and
:func:`analyse`, which runs them all on a results directory. The numbers tested are
:mod:`benchmarks.report.measures`'.

* **tests** — every per-task verdict comes from a two-sided Mann-Whitney U test on per-run values
  (final return; detrended std; convergence step with unconverged runs at the budget); pooled
  verdicts from a paired Wilcoxon signed-rank test over (task, seed) pairs; the overhead verdict
  from a one-sample t-test of the per-run overhead against 2%. A comparison with too few runs
  for its test to reach p < 0.05 at all (Mann-Whitney 3 vs 3: the smallest p is 0.1; Wilcoxon
  under 6 pairs) gets no test and is *inconclusive*.
* **multiplicity** — a report's family is every test it runs (per task and pooled); each p is
  shown raw and Holm-adjusted over that family, and win / partial / loss need the adjusted p
  below 0.05. A pre-registered re-test (``RESULTS/retests.json``) is its own family, and so are
  the tests of the question "does any rule beat the best constant?" (Mann-Whitney per task,
  Wilcoxon paired by task and seed pooled).
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.report.formats import UNTIMED, _digits, _fmt, _pv, _share, _steps
from benchmarks.report.load import _baseline, _held_out, _ordered, load_retests, load_summaries
from benchmarks.report.measures import (
    _POOLED_HOW,
    CONVERGENCE,
    OVERHEAD,
    RETURN,
    VARIANCE,
    TaskStats,
    _norm_finals,
    _paired_by_seed,
    _rules,
    _run_measures,
    _run_overheads,
    best_constant,
)
from benchmarks.suites import CONSTANT_GRID, comparisons
from ppobr.experiments import stats

ALPHA = 0.05


@dataclass
class Test:
    """One claim for one comparison: what was measured, its test, and (after Holm) its verdict."""

    claim: str
    scope: str
    """The task, or ``pooled``."""
    method: str
    baseline: str
    text: str
    """What we measured, in words."""
    cell: str
    """The measurement in a few characters (the summary table's column)."""
    p: float | None
    """Raw p-value; None when no test ran (``why`` says why)."""
    better: bool | None = None
    """The method is better than the baseline on the claim's measure."""
    full_size: bool = False
    """The effect reaches the paper's size (2.3x, 29.1%)."""
    why: str = ""
    test: str = "Mann-Whitney"
    p_adj: float | None = None
    verdict: str = ""

    def decide(self) -> None:
        if self.p is None:
            self.verdict = "inconclusive"
        elif self.p_adj is None or self.p_adj >= ALPHA:
            self.verdict = "inconclusive" if self.claim == OVERHEAD else "tie"
        elif self.claim in (RETURN, OVERHEAD):
            self.verdict = "win" if self.better else "loss"
        else:
            self.verdict = ("win" if self.full_size else "partial") if self.better else "loss"


def _mw(x: list[float], y: list[float]) -> tuple[float | None, str]:
    """Mann-Whitney p of two samples, or None and why no test ran."""
    return stats.mann_whitney_test(x, y, ALPHA)


def task_tests(ts: TaskStats, m: str, b: str, dg: int) -> list[Test]:
    """The paper's four claims for method ``m`` against ``b`` on one task (verdicts after Holm)."""
    r, br = ts.method_row(m), ts.method_row(b)
    out = []
    if r["final_mean"] is not None and br["final_mean"] is not None:
        p, why = _mw(r["finals"], br["finals"])
        out.append(Test(RETURN, ts.task, m, b,
                        f"{_fmt(r['final_mean'], dg)} vs {_fmt(br['final_mean'], dg)} ({b})",
                        _pv(p), p, r["final_mean"] > br["final_mean"], why=why))
    if r["detr_std"] is not None and br["detr_std"] is not None and r["n"] and br["n"]:
        ratio = br["detr_std"] / r["detr_std"] if r["detr_std"] > 0 else float("inf")
        raw = br["phase_std"] / r["phase_std"] if r["phase_std"] else float("inf")
        how = f"{ratio:.2f}x lower" if ratio >= 1 else f"{1 / ratio:.2f}x higher"
        raw_how = f"{raw:.2f}x lower" if raw >= 1 else f"{1 / raw:.2f}x higher"
        p, why = _mw(r["detrs"], br["detrs"])
        est = r["detr_estimated"] + br["detr_estimated"]
        out.append(Test(VARIANCE, ts.task, m, b,
                        f"detrended std {_fmt(r['detr_std'], dg)} vs {_fmt(br['detr_std'], dg)}: {how}"
                        + (f" ({est} of {r['n'] + br['n']} runs estimated)" if est else "")
                        + f"; raw final-phase std {_fmt(r['phase_std'], dg)} vs {_fmt(br['phase_std'], dg)}: {raw_how}",
                        f"{how} (raw {raw_how})", p, ratio > 1, ratio >= 2.3, why=why))
    if r["n"] and br["n"]:
        mc, bc = r["conv_censored_median"], br["conv_censored_median"]
        faster = (bc - mc) / bc * 100 if bc else 0.0
        p, why = _mw(r["convs"], br["convs"])
        if not why and r["conv_reached"] + br["conv_reached"] == 0:
            p, why = None, "no run converged"
        cell = (f"{_steps(r['conv_median'])} ({r['conv_reached']}/{r['n']}) vs "
                f"{_steps(br['conv_median'])} ({br['conv_reached']}/{br['n']})")
        out.append(Test(CONVERGENCE, ts.task, m, b, f"{cell}: {faster:+.1f}% faster (medians, unconverged = budget)",
                        cell, p, faster > 0, faster >= 29.1, why=why))
    ovh = _run_overheads(ts, m, b)
    if ovh is not None:
        mean = statistics.fmean(ovh)
        p = stats.one_sample_t(ovh, 2.0)
        out.append(Test(OVERHEAD, ts.task, m, b,
                        f"{mean:+.3f}% time per iteration, slowest run {max(ovh):+.3f}% (threshold rule "
                        f"timed inside each run: {_share(r['share'])} of training time vs {_share(br['share'])})",
                        f"{mean:+.3f}%", p, mean < 2.0, test="t-test vs 2%",
                        why="" if p is not None else "one run"))
    elif r["sps"] and br["sps"]:
        ov = (br["sps"] / r["sps"] - 1) * 100
        # runs of one suite share the machine at different times with different neighbours, so
        # unpaired steps/s cannot tell; benchmarks/speed.py measures the overhead paired
        out.append(Test(OVERHEAD, ts.task, m, b, f"{ov:+.2f}% wall time per step (median steps/s over "
                        "iterations, runs not paired; see benchmarks/speed.py)", UNTIMED, None,
                        why="timing noise: runs not timed in-run", test="–"))
    return out


@dataclass
class PooledTest(Test):
    tasks: int = 0
    runs: str = ""
    method_iqm: str = ""
    base_iqm: str = ""
    poi: float = float("nan")
    n_pairs: int = 0


def pooled_tests(task_stats: dict[str, TaskStats], method_order: list[str]) -> list[PooledTest]:
    """The four claims pooled over every task: per method and baseline, IQM with stratified
    bootstrap CI each side, the effect, P(method better) and the paired Wilcoxon."""
    measures: dict[str, dict[str, dict[str, dict[int, float]]]] = defaultdict(lambda: defaultdict(dict))
    for task, ts in task_stats.items():
        for m, runs in ts.by_method.items():
            for r in runs:
                for claim, value in _run_measures(ts, r).items():
                    if value is not None:
                        measures[claim][m].setdefault(task, {})[r["seed"]] = value
    present = [m for m in method_order if m in measures[RETURN]]
    pairs = [(m, _baseline(m)) for m in present if _baseline(m) in present]
    pairs += [(m, b) for m, b in comparisons(present) if b != _baseline(m)]
    out = []
    for claim in (RETURN, CONVERGENCE, VARIANCE, OVERHEAD):
        sign = _POOLED_HOW[claim][1]
        for m, b in pairs:
            xs, ys = measures[claim].get(m, {}), measures[claim].get(b, {})
            tasks = sorted(set(xs) & set(ys))
            if not tasks:
                continue
            sx = {t: [sign * v for v in xs[t].values()] for t in tasks}
            sy = {t: [sign * v for v in ys[t].values()] for t in tasks}
            raw_x = {t: list(xs[t].values()) for t in tasks}
            raw_y = {t: list(ys[t].values()) for t in tasks}
            (px, lx, hx), (py, ly, hy) = stats.stratified_bootstrap_ci(raw_x), stats.stratified_bootstrap_ci(raw_y)
            poi = stats.probability_of_improvement(sx, sy)
            p, n = stats.paired_wilcoxon(*_paired_by_seed(xs, ys))
            why = "" if p is not None else f"{n} pairs: too few for the paired test"
            test = "Wilcoxon"
            digits, unit, full = 2, "", False
            if claim == RETURN:
                effect, cell, better = px - py, f"{px - py:+.2f}", px > py
            elif claim == CONVERGENCE:
                effect = (py - px) / py * 100 if py > 0 else 0.0
                cell, better, full = f"{effect:+.1f}% faster", effect > 0, effect >= 29.1
            elif claim == VARIANCE:
                effect = py / px if px > 0 else float("inf")
                cell = f"{effect:.2f}x lower" if effect >= 1 else f"{1 / effect:.2f}x higher"
                better, full, digits = effect > 1, effect >= 2.3, 3
            else:
                # each run's overhead over its task's baseline median, against the 2% bound
                ovh = []
                for t in tasks:
                    base = statistics.median(ys[t].values())
                    ovh += [(v - base) / max(1e-12, 1 - v) * 100 for v in xs[t].values()]
                effect = statistics.fmean(ovh)
                p, test, why = stats.one_sample_t(ovh, 2.0), "t-test vs 2%", ""
                cell, better = f"{effect:+.3f}% (slowest run {max(ovh):+.3f}%)", effect < 2
                px, lx, hx, py, ly, hy = (v * 100 for v in (px, lx, hx, py, ly, hy))
                digits, unit = 3, "%"
            out.append(PooledTest(claim, "pooled", m, b, cell, cell, p, better, full, why=why, test=test,
                                  tasks=len(tasks),
                                  runs=f"{sum(len(xs[t]) for t in tasks)} vs {sum(len(ys[t]) for t in tasks)}",
                                  method_iqm=f"{px:.{digits}f}{unit} [{lx:.{digits}f}, {hx:.{digits}f}]",
                                  base_iqm=f"{py:.{digits}f}{unit} [{ly:.{digits}f}, {hy:.{digits}f}]",
                                  poi=poi, n_pairs=n))
    return out


BEST_CONSTANT = "best constant"
"""The baseline name of the tests against the best constant clip (per task, or each task's own)."""


@dataclass
class BestConstantTest(PooledTest):
    """A rule's final return against the best constant clip: on one task (Mann-Whitney against
    the task's best constant), or pooled (``scope == "pooled"``: Wilcoxon against each task's)."""

    best: str = ""
    """The best constant's method name (per task), or the tasks' bests in words (pooled)."""
    grid: str = ""
    """Every constant of the grid on the task with its mean final return (per task)."""


def best_constant_tests(task_stats: dict[str, TaskStats], order: list[str]) -> list[BestConstantTest]:
    """Every rule against the best constant: per task, then pooled over the tasks it ran on."""
    out: list[BestConstantTest] = []
    bests = {t: b for t, ts in task_stats.items() if (b := best_constant(ts))}
    pooled: dict[str, tuple[dict[str, dict[int, float]], dict[str, dict[int, float]]]] = {}
    for task, best in bests.items():
        ts = task_stats[task]
        dg = _digits(ts.r_low, ts.r_ref)
        grid = ", ".join(f"{m} {_fmt(ts.method_row(m)['final_mean'], dg)} ({ts.method_row(m)['n']})"
                         for m in CONSTANT_GRID[ts.kind] if m in ts.by_method)
        br = ts.method_row(best)
        for m in _rules(ts, order):
            r = ts.method_row(m)
            p, why = _mw(r["finals"], br["finals"])
            out.append(BestConstantTest(
                RETURN, task, m, BEST_CONSTANT, f"{_fmt(r['final_mean'], dg)} ± {_fmt(r['final_std'], dg)} "
                f"({r['n']}) vs {_fmt(br['final_mean'], dg)} ± {_fmt(br['final_std'], dg)} ({br['n']}, {best})",
                f"{r['final_mean'] - br['final_mean']:+.{dg}f}", p, r["final_mean"] > br["final_mean"], why=why,
                tasks=1, runs=f"{r['n']} vs {br['n']}", best=best, grid=grid))
            xs, ys = pooled.setdefault(m, ({}, {}))
            xs[task], ys[task] = _norm_finals(ts, m), _norm_finals(ts, best)
    for m, (xs, ys) in pooled.items():
        if len(xs) < 2:
            continue  # one task: its row above is the whole comparison
        tasks = sorted(xs)
        (px, lx, hx) = stats.stratified_bootstrap_ci({t: list(xs[t].values()) for t in tasks})
        (py, ly, hy) = stats.stratified_bootstrap_ci({t: list(ys[t].values()) for t in tasks})
        poi = stats.probability_of_improvement({t: list(xs[t].values()) for t in tasks},
                                               {t: list(ys[t].values()) for t in tasks})
        p, n = stats.paired_wilcoxon(*_paired_by_seed(xs, ys))
        out.append(BestConstantTest(
            RETURN, "pooled", m, BEST_CONSTANT, f"{px - py:+.2f}", f"{px - py:+.2f}", p, px > py,
            why="" if p is not None else f"{n} pairs: too few for the paired test", test="Wilcoxon",
            tasks=len(tasks), runs=f"{sum(len(xs[t]) for t in tasks)} vs {sum(len(ys[t]) for t in tasks)}",
            method_iqm=f"{px:.2f} [{lx:.2f}, {hx:.2f}]", base_iqm=f"{py:.2f} [{ly:.2f}, {hy:.2f}]",
            poi=poi, n_pairs=n, best=", ".join(f"{t}: {bests[t]}" for t in tasks)))
    return out


def adjust(tests: list[Test]) -> None:
    """Holm over the family ``tests`` (the tests that ran), then each verdict."""
    for t, q in zip(tests, stats.holm([t.p for t in tests])):
        t.p_adj = q
        t.decide()


@dataclass
class Analysis:
    """One results directory analysed: its tasks on their fixed scales and its family of tests."""

    results: Path
    manifest: dict[str, Any]
    rows: list[dict[str, Any]]
    held_out: list[dict[str, Any]]
    """Runs of pre-registered re-tests: kept out of the main analysis, tested on their own."""
    task_stats: dict[str, TaskStats]
    method_order: list[str]
    tests: list[Test]
    """Per-task tests, then pooled ones (the report's family), then those against the best constant."""
    retests: list[tuple[dict[str, Any], list[Test]]]

    @property
    def family(self) -> list[Test]:
        """The paper's claims' family (the tests against the best constant are a family apart)."""
        return [t for t in self.tests if t.p is not None and not isinstance(t, BestConstantTest)]


def analyse(results: str | Path) -> Analysis:
    results = Path(results)
    manifest, all_rows = load_summaries(results)
    registered = load_retests(results) + [rt for name in manifest.get("read_with", [])
                                           for rt in load_retests(results.parent / name)]
    held = [r for r in all_rows if _held_out(r, registered)]
    rows = [r for r in all_rows if not _held_out(r, registered)]
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_task[r["task"]].append(r)
    order = _ordered({r["method"] for r in rows})
    task_stats = {t: TaskStats(t, rs) for t, rs in by_task.items()}
    tests: list[Test] = []
    for ts in task_stats.values():
        dg = _digits(ts.r_low, ts.r_ref)
        for m, b in comparisons([m for m in order if m in ts.by_method]):
            tests += task_tests(ts, m, b, dg)
    tests += pooled_tests(task_stats, order)
    adjust(tests)
    # the question "does any rule beat the best constant?" is a family of its own, Holm over it alone
    versus_best = best_constant_tests(task_stats, order)
    adjust(versus_best)
    tests += versus_best
    retests = []
    for rt in registered:
        # the re-test's runs, on the main analysis' fixed scale for the task (its scale method's
        # runs are not held out unless the re-test names them)
        ts_main = task_stats[rt["task"]]
        runs = [r for r in held if r["task"] == rt["task"]] + [
            r for r in ts_main.ok
            if r["method"] == ts_main.scale_from and r["method"] not in (rt["method"], rt["versus"])]
        ts = TaskStats(rt["task"], runs) if runs else ts_main
        ts.r_low, ts.r_ref, ts.span, ts.threshold = ts_main.r_low, ts_main.r_ref, ts_main.span, ts_main.threshold
        ts.scale_from = ts_main.scale_from
        got = [t for t in task_tests(ts, rt["method"], rt["versus"], _digits(ts.r_low, ts.r_ref))
               if t.claim in rt["claims"]]
        missing = [(m, s) for m in (rt["method"], rt["versus"]) for s in rt["seeds"]
                   if not any(r["method"] == m and r["seed"] == s for r in ts.ok)]
        for t in got if missing else []:  # the registered test is on every registered seed, or none
            t.p, t.why = None, f"{len(missing)} of {2 * len(rt['seeds'])} registered runs not in yet"
        retests.append((rt, got))
    adjust([t for _, got in retests for t in got])
    return Analysis(results, manifest, all_rows, held, task_stats, order, tests, retests)
