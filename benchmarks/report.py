"""``python -m benchmarks report RESULTS``: the Markdown report and its figures, from the run
summaries alone (so committed summaries regenerate every number).

Definitions (the same for every method; each report's header repeats them):

* **final return** — the run's smoothed return at its last iteration: for single-agent and
  multi-agent runs the mean return of the last 100 training episodes (``episode_return_last100``,
  per agent for multi-agent runs); for language-model runs, whose trainer logs no last-100 window,
  a moving average of the per-iteration mean reward over the last 10% of iterations. The
  summary's ``final_return_key`` says which; the report header lists it per task.
* **std over seeds** — the sample standard deviation (ddof 1) of the runs' final returns.
* **scale** — fixed per task by its *scale method* alone, whatever else the directory holds:
  the family's reference (PPO, IPPO, TRL PPO: ``suites.reference``) when it has runs, otherwise
  the first method present in the suites' declaration order. ``R_low`` is the mean initial
  return of that method's runs, ``R_ref`` the median of their final returns. The normalised
  score is ``(R - R_low) / |R_ref - R_low|`` (0 = where the reference starts, 1 = its median end).
* **convergence step** — the first env step at which the smoothed return reaches
  ``R_low + 0.9 (R_ref - R_low)`` and never falls more than 10% below it afterwards. A run that
  never gets there counts as its whole budget (censored), in the tests and in the median.
* **variance, two ways** — over the last 20% of iterations, on the per-iteration mean episode
  return: the *raw* final-phase std (``final_phase_std``), and the *detrended* std, the RMS
  residual around a least-squares line in env steps (``final_phase_detrended_std``), so that a
  run still climbing is not counted as unstable. The paper's "2.3x lower reward variance" is
  judged on the detrended std. Summaries written before it was recorded carry only the raw std
  and the smoothed curve; for them the report *estimates* it from the identity
  ``raw^2 = slope^2 var(steps) + residual^2`` of a least-squares fit, taking the slope from the
  smoothed curve over the same phase (the report says how many runs are estimated).
* **tests** — every per-task verdict comes from a two-sided Mann-Whitney U test on per-run values
  (final return; detrended std; convergence step with unconverged runs at the budget); pooled
  verdicts from a paired Wilcoxon signed-rank test over (task, seed) pairs; the overhead verdict
  from a one-sample t-test of the per-run overhead against 2%. A comparison with too few runs
  for its test to reach p < 0.05 at all (Mann-Whitney 3 vs 3: the smallest p is 0.1; Wilcoxon
  under 6 pairs) gets no test and is *inconclusive*.
* **multiplicity** — a report's family is every test it runs (per task and pooled); each p is
  shown raw and Holm-adjusted over that family, and win / partial / loss need the adjusted p
  below 0.05. A pre-registered re-test (``RESULTS/retests.json``) is its own family, and so are
  the tests of the question "does any rule beat the best constant?" (below).
* **best constant** — on each task, the constant clip of the family's grid
  (``suites.CONSTANT_GRID``: 0.1, 0.2, 0.276, 0.3) with the highest mean final return there,
  chosen on the very runs it is tested on (which favours the constant). Every adaptive rule
  (a treatment or an alternative) is tested against it per task (Mann-Whitney) and pooled,
  against each task's own best (Wilcoxon paired by task and seed).
* **read_with** — a results directory whose ``suite.json`` names siblings of the same suite and
  scale (``"read_with": ["paper-mujoco"]``) is analysed with their runs as well as its own.
* **runtime overhead** — every run times the threshold rule's own code inside the run
  (``schedule_time_s`` per iteration: the schedule's ``update()``, KL-PPO's penalty step, the
  TRL trainers' per-token thresholds); with ``share`` its fraction of the run's training time,
  a run's overhead is ``(share_run - share_base) / (1 - share_run)``, ``share_base`` the
  baseline's median, the extra time per iteration over the baseline. The methods' iterations
  are otherwise the same code, so this is immune to what else the machine was doing. Runs from
  before the trainers timed the rule have only unpaired steps/s: *inconclusive*.
"""

from __future__ import annotations

import json
import math
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.runner import siblings
from benchmarks.suites import CONSTANT_GRID, METHODS, comparisons, reference
from ppobr.experiments import stats

__all__ = ["load_summaries", "build_report", "summary_table", "analyse", "Analysis", "TaskStats", "Test"]

ALPHA = 0.05
RETURN, VARIANCE, CONVERGENCE, OVERHEAD = ("higher final return (Table III)", "2.3x lower reward variance",
                                           "29.1% faster convergence", "< 2% runtime overhead")
CLAIMS = (RETURN, VARIANCE, CONVERGENCE, OVERHEAD)
PAPER_TABLE3 = {"CartPole": (195.0, 200.0), "LunarLander": (180.0, 230.0), "Hopper": (2200.0, 2600.0),
                "HalfCheetah": (2500.0, 3000.0), "Walker2d": (2100.0, 2450.0), "Humanoid": (1600.0, 2100.0),
                "Pong": (18.2, 20.1)}
"""The PPO-BR paper's Table III (PPO, PPO-BR), by env family: its claimed gain in our seed stds."""


def _ordered(methods) -> list[str]:
    """Methods in the suites' declaration order; names the suites do not declare go last."""
    known = [m for m in METHODS if m in methods]
    return known + sorted(m for m in set(methods) if m not in METHODS)


def _baseline(method: str) -> str | None:
    """The method's own baseline (the first it is compared against), if the suites declare one."""
    m = METHODS.get(method)
    return m.versus[0] if m and m.versus else None


def load_summaries(results: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    results = Path(results)
    manifest_path = results / "suite.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{results} is not a benchmark results directory (no suite.json)")
    manifest = json.loads(manifest_path.read_text())
    rows = [json.loads(p.read_text()) for p in sorted((results / "summaries").glob("*.json"))]
    if not rows:
        raise ValueError(f"{results} has no run summaries yet; run `python -m benchmarks run` first")
    # a sibling directory of the same suite and scale whose runs this one is read together with
    # (suite.json's "read_with", names relative to this directory's parent)
    seen = {(r["task"], r["method"], r["seed"]) for r in rows}
    for name, other in zip(manifest.get("read_with", []),
                           siblings(results, manifest.get("read_with", []), manifest.get("suite"),
                                    manifest.get("scale"))):
        for p in sorted((other / "summaries").glob("*.json")):
            row = json.loads(p.read_text())
            key = (row["task"], row["method"], row["seed"])
            if key in seen:
                raise ValueError(f"{key[0]} / {key[1]} seed {key[2]} is in both {results} and {other}; "
                                 "a run belongs to one results directory")
            seen.add(key)
            row["read_from"] = name  # ran elsewhere: its steps/s are another machine's and load's
            rows.append(row)
    return manifest, rows


def load_retests(results: str | Path) -> list[dict[str, Any]]:
    """The pre-registered re-tests of a results directory (``retests.json``; none if absent)."""
    p = Path(results) / "retests.json"
    return json.loads(p.read_text())["tests"] if p.is_file() else []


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


UNTIMED = "not timed in-run"
"""The overhead cell of runs that predate the in-run timing (their unpaired steps/s cannot tell)."""


def _share(x: float | None) -> str:
    return "–" if x is None else f"{x * 100:.3f}%"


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


def _run_overheads(ts: TaskStats, method: str, base: str) -> list[float] | None:
    """Each run's overhead (%) over the baseline's median in-run share; None if any is untimed."""
    r, b = ts.method_row(method), ts.method_row(base)
    if r["share"] is None or b["share"] is None:
        return None
    return [(s - b["share"]) / max(1e-12, 1 - s) * 100 for s in r["shares"]]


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


@dataclass
class PooledTest(Test):
    tasks: int = 0
    runs: str = ""
    method_iqm: str = ""
    base_iqm: str = ""
    poi: float = float("nan")
    n_pairs: int = 0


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


def _held_out(row: dict[str, Any], retests: list[dict[str, Any]]) -> bool:
    return any(row["task"] == rt["task"] and row["method"] in (rt["method"], rt["versus"])
               and row["seed"] in rt["seeds"] for rt in retests)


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


def _binding_label(key: str, everyone: str) -> str:
    """What a summary's binding key counts: ``everyone`` (the clip fraction over all samples),
    dual-clip's floor, or the agent of a ``clip_fraction/<agent>``."""
    if key == "clip_fraction":
        return everyone
    return "dual-clip floor" if key == "dual_clip_fraction" else key.split("/", 1)[1]


def _plot_task(ts: TaskStats, methods: list[str], fig_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[str] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(fig_dir / name, dpi=110)
        plt.close(fig)
        files.append(name)

    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(11, 4))
    for m in methods:
        runs = ts.by_method.get(m, [])
        if not runs:
            continue
        grid = np.linspace(0, min(r["global_step"] for r in runs), 100)
        ys = np.array([np.interp(grid, [c[0] for c in r["curve"]], [c[1] for c in r["curve"]]) for r in runs])
        mean, sd = ys.mean(0), (ys.std(0, ddof=1) if len(ys) > 1 else np.zeros_like(ys[0]))
        line, = ax_r.plot(grid, mean, label=f"{m} (n={len(runs)})")
        ax_r.fill_between(grid, mean - sd, mean + sd, color=line.get_color(), alpha=0.15)
        eps = [r["epsilon"].get("epsilon") for r in runs if r.get("epsilon", {}).get("epsilon")]
        if eps:
            e = np.array([np.interp(grid, [p[0] for p in s], [p[1] for p in s]) for s in eps])
            ax_e.plot(grid, e.mean(0), color=line.get_color(), label=m)
    ax_r.axhline(ts.threshold, color="grey", ls=":", lw=1, label="convergence threshold")
    ax_r.set(title=f"{ts.task}: return (mean ± 1 sample std over seeds)", xlabel="env steps", ylabel="return")
    ax_e.set(title=f"{ts.task}: epsilon (mean over seeds)", xlabel="env steps", ylabel="epsilon")
    for ax in (ax_r, ax_e):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save(fig, f"{ts.task.replace('/', '_')}_curves.png")

    # per-agent epsilon: every method whose threshold moves, each agent's mean over seeds with
    # the seeds' min-max band (a constant clip is one flat line, so it is left out)
    per_method = defaultdict(list)
    for r in ts.ok:
        agent = {k: s for k, s in r.get("epsilon", {}).items() if k.startswith("epsilon/") and s}
        if agent and any(max(p[1] for p in s) > min(p[1] for p in s) for s in agent.values()):
            per_method[r["method"]].append(agent)
    if per_method:
        shown = [m for m in methods if m in per_method] + sorted(set(per_method) - set(methods))
        fig, axes = plt.subplots(1, len(shown), figsize=(min(4.2 * len(shown), 16), 3.6),
                                 squeeze=False, sharey=True)
        for ax, m in zip(axes[0], shown):
            runs = per_method[m]
            for k in sorted({k for r in runs for k in r}):
                curves = [r[k] for r in runs if k in r]
                grid = np.linspace(0, min(c[-1][0] for c in curves), 100)
                ys = np.array([np.interp(grid, [p[0] for p in c], [p[1] for p in c]) for c in curves])
                line, = ax.plot(grid, ys.mean(0), label=k.split("/", 1)[1])
                ax.fill_between(grid, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
            ax.set(title=f"{m} (n={len(runs)})", xlabel="env steps")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        axes[0][0].set_ylabel("epsilon per agent (mean, min-max over seeds)")
        save(fig, f"{ts.task.replace('/', '_')}_agent_epsilon.png")

    clip_runs = [r for r in ts.ok if r.get("clip_fraction_curve")]
    if clip_runs:
        keys = sorted({k for r in clip_runs for k in r["clip_fraction_curve"]},
                      key=lambda k: (k != "clip_fraction", k))
        fig, axes = plt.subplots(1, len(keys), figsize=(min(4.2 * len(keys), 16), 3.6), squeeze=False)
        for ax, k in zip(axes[0], keys):
            for m in methods:
                curves = [r["clip_fraction_curve"][k] for r in ts.by_method.get(m, [])
                          if r.get("clip_fraction_curve", {}).get(k)]
                if not curves:
                    continue
                grid = np.linspace(0, min(c[-1][0] for c in curves), 100)
                ys = np.array([np.interp(grid, [p[0] for p in c], [p[1] for p in c]) for c in curves])
                ax.plot(grid, ys.mean(0), label=f"{m} (n={len(curves)})")
            who = _binding_label(k, "all samples")
            ax.set(title=f"{ts.task}: clip fraction, {who}", xlabel="env steps", ylabel="share clipped")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        save(fig, f"{ts.task.replace('/', '_')}_clip_fraction.png")

    if ts.kind == "lm":
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for m in methods:
            for r in ts.by_method.get(m, [])[:1]:
                if r.get("approx_kl"):
                    ax.plot([p[0] for p in r["approx_kl"]], [p[1] for p in r["approx_kl"]], label=m)
        ax.set(title=f"{ts.task}: approx KL (seed 1)", xlabel="iteration", ylabel="approx KL")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        save(fig, f"{ts.task}_kl.png")
    return files


def _profile_figure(norm_scores: dict[str, dict[str, list[float]]], fig_dir: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(-0.1, 1.05, 60)
    fig, ax = plt.subplots(figsize=(6, 4))
    for m, by_task in sorted(norm_scores.items()):
        flat = [s for v in by_task.values() for s in v]
        ax.plot(taus, stats.performance_profile(flat, taus), label=m)
    ax.set(xlabel="normalised score tau", ylabel="fraction of runs with score > tau",
           title="Performance profiles")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(fig_dir / "performance_profiles.png", dpi=110)
    plt.close(fig)
    return "performance_profiles.png"




def _aggregate_table(task_stats: dict[str, TaskStats], norm_scores: dict[str, dict[str, list[float]]],
                     method_order: list[str]) -> list[str]:
    """IQM with stratified-bootstrap CI, P(improvement) and paired Wilcoxon, one row per method
    (descriptive: the Wilcoxon here is the pooled return test, whose adjusted verdict is below)."""
    lines = ["| method | tasks | runs | IQM [95% stratified bootstrap CI] | P(method > baseline) | "
             "Wilcoxon vs baseline (paired by task, seed; raw p) |", "|---|---|---|---|---|---|"]
    # one row per method against its own baseline, then its further comparisons
    rows = [(m, _baseline(m), m) for m in method_order if m in norm_scores]
    rows += [(m, b, f"{m} vs {b}") for m, b in comparisons([m for m in method_order if m in norm_scores])
             if b != _baseline(m)]
    for m, b, label in rows:
        sc = norm_scores[m]
        if label != m and b in norm_scores:  # a further comparison: only the tasks both ran
            sc = {task: v for task, v in sc.items() if task in norm_scores[b]}
            if not sc:
                continue
        point, lo, hi = stats.stratified_bootstrap_ci(sc)
        poi, wil = "–", "–"
        if b in norm_scores:
            poi = _fmt(stats.probability_of_improvement(sc, norm_scores[b]), 2)
            p, n = stats.paired_wilcoxon(*_paired_by_seed(
                {t: _norm_finals(task_stats[t], m) for t in sc}, {t: _norm_finals(task_stats[t], b) for t in sc}))
            wil = f"{_p(p)} (n={n})" if p is not None else f"n={n} too small"
        lines.append(f"| {label} | {len(sc)} | {sum(len(v) for v in sc.values())} | "
                     f"{_fmt(point, 2)} [{_fmt(lo, 2)}, {_fmt(hi, 2)}] | {poi} | {wil} |")
    return lines


def _pooled_lines(tests: list[Test]) -> list[str]:
    pooled = [t for t in tests if isinstance(t, PooledTest) and not isinstance(t, BestConstantTest)]
    if not pooled:
        return []
    lines = ["## The paper's claims, pooled over tasks", "",
             "Each run gives one number per claim, on a scale that pools across tasks: "
             + "; ".join(f"*{c.split(' (')[0]}*: {how} ({'higher' if s > 0 else 'lower'} is better)"
                         for c, (how, s) in _POOLED_HOW.items())
             + ". IQM with a 95% stratified bootstrap CI per method; *P(better)* is the probability "
             "that a run of the method beats a run of the baseline (rliable's probability of "
             "improvement, taken in the claim's direction); Wilcoxon pairs runs by task and seed; the "
             "overhead is each run's against its task's baseline median, t-tested against 2%. "
             "p is raw and Holm-adjusted over this report's family; a verdict other than tie needs "
             "the adjusted p < 0.05; *win* also needs the paper's size (2.3x, 29.1%).", "",
             "| claim | method vs baseline | tasks | runs | method: IQM [95% CI] | baseline: IQM [95% CI] "
             "| effect | P(better) | test | p | p (Holm) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in pooled:
        test = f"{t.test} (n={t.n_pairs})" if t.test == "Wilcoxon" else t.test
        if t.p is None:
            test = f"n={t.n_pairs} too small"
        lines.append(f"| {t.claim} | {t.method} vs {t.baseline} | {t.tasks} | {t.runs} | {t.method_iqm} | "
                     f"{t.base_iqm} | {t.cell} | {t.poi:.2f} | {test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict} |")
    return lines + [""]


def _best_constant_lines(a: Analysis) -> list[str]:
    """The section that asks whether any rule beats a well-chosen constant clip."""
    tests = [t for t in a.tests if isinstance(t, BestConstantTest)]
    if not tests:
        return []
    kinds = sorted({a.task_stats[t.scope].kind for t in tests if t.scope in a.task_stats})
    grid = "; ".join(", ".join(f"{m} = {eps:g}" for m, eps in CONSTANT_GRID[k].items()) for k in kinds)
    lines = ["## Against the best constant clip", "",
             "Does any adaptive rule beat a well-chosen constant? On each task the *best constant* is the "
             f"constant clip of the grid ({grid}) with the highest mean final return there. It is chosen "
             "on the same runs it is then tested on, which favours the constant: a rule that beats it "
             "has beaten a clip tuned per task. Per task: Mann-Whitney on the final return; pooled: the "
             "normalised final return against each task's own best constant, Wilcoxon paired by (task, "
             "seed), IQM with a 95% stratified bootstrap CI, P(better) as above. These tests are a family "
             "of their own: p raw and Holm-adjusted over this section's tests.", "",
             "| task | constants: mean final return (runs) | best constant | rule | rule vs best: mean ± std "
             "(runs) | difference | test | p | p (Holm) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for t in tests:
        if t.scope != "pooled":
            lines.append(f"| {t.scope} | {t.grid} | {t.best} | {t.method} | {t.text} | {t.cell} | "
                         f"{t.test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict}"
                         + (f" ({t.why})" if t.why else "") + " |")
    pooled = [t for t in tests if t.scope == "pooled"]
    if pooled:
        lines += ["", "| rule | tasks | runs | rule: IQM [95% CI] | best constant per task: IQM [95% CI] | "
                  "effect | P(better) | test | p | p (Holm) | verdict |", "|---" * 11 + "|"]
        for t in pooled:
            test = f"Wilcoxon (n={t.n_pairs})" if t.p is not None else f"n={t.n_pairs} too small"
            lines.append(f"| {t.method} | {t.tasks} | {t.runs} | {t.method_iqm} | {t.base_iqm} | {t.cell} | "
                         f"{t.poi:.2f} | {test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict} |")
        lines += ["", "Each task's best constant: " + "; ".join(
            f"{task} {best}" for task, best in ((s, best_constant(ts)) for s, ts in a.task_stats.items())
            if best) + "."]
        # one constant for every task instead: each constant's IQM over the tasks that ran it
        single = []
        for k in kinds:
            for m in CONSTANT_GRID[k]:
                sc = {task: [ts.norm(r["final_return"]) for r in ts.by_method[m]]
                      for task, ts in a.task_stats.items() if ts.kind == k and ts.by_method.get(m)}
                if sc:
                    single.append((stats.iqm([v for vs in sc.values() for v in vs]), m, len(sc)))
        if single:
            # only constants that ran every task compete (an IQM over fewer tasks is not comparable)
            n_all = max(n for _, _, n in single)
            full = [c for c in single if c[2] == n_all]
            partial = [c for c in single if c[2] < n_all]
            text = ("One constant for every task instead, each constant's IQM of normalised final "
                    "return over the tasks it ran: " + ", ".join(
                        f"{m} {v:.2f} ({n} tasks)" for v, m, n in full))
            if partial:
                text += "; not yet on every task, so not compared: " + ", ".join(
                    f"{m} {v:.2f} ({n} of {n_all} tasks)" for v, m, n in partial)
            lines += ["", text + f"; the best single constant over the {n_all} tasks is {max(full)[1]}."]
    return lines + [""]


def _scale_lines(a: Analysis) -> list[str]:
    """The header's definitions, scale per task and family of tests, from the analysis itself."""
    keys = defaultdict(set)
    for r in a.rows:
        if r.get("final_return_key"):
            keys[r["task"]].add(r["final_return_key"])
    what = {"episode_return_last100": "mean of the last 100 training episodes",
            "episode_return_mean": "moving average of the per-iteration mean return over the last 10% of iterations"}
    lines = ["## Definitions, scale and tests", "",
             "Definitions: the docstring of `benchmarks/report.py`. In short: *std* over seeds is the "
             "sample std (ddof 1); *raw* final-phase std = std of the per-iteration mean return over "
             "the last 20% of iterations; *detrended* = the RMS residual of the same iterations around "
             "a least-squares line (the 2.3x claim is judged on it); convergence = first step reaching "
             "90% of the way from R_low to R_ref and staying within 10% of it, unconverged runs at the "
             "budget; every verdict from a test, Holm-adjusted over this report's family.", "",
             "| task | final return is | scale method | runs | R_low (mean initial) | R_ref (median final) "
             "| convergence threshold |", "|---|---|---|---|---|---|---|"]
    for task, ts in a.task_stats.items():
        dg = _digits(ts.r_low, ts.r_ref)
        how = "; ".join(what.get(k, k) for k in sorted(keys.get(task, ()))) or "–"
        lines.append(f"| {task} | {how} | {ts.scale_from} | {len(ts.by_method.get(ts.scale_from or '', []))} | "
                     f"{_fmt(ts.r_low, dg)} | {_fmt(ts.r_ref, dg)} | {_fmt(ts.threshold, dg)} |")
    est = sum(not detrended_of(r)[1] for ts in a.task_stats.values() for r in ts.ok)
    n_ok = sum(len(ts.ok) for ts in a.task_stats.values())
    fam = a.family
    lines += ["", f"- detrended std: recorded in {n_ok - est} of {n_ok} summaries, estimated for {est} "
              "(summaries from before it was recorded: from the raw std and the smoothed curve's slope "
              "over the final phase).",
              f"- family of tests: {len(fam)} tests ran ({sum(not isinstance(t, PooledTest) for t in fam)} per "
              f"task, {sum(isinstance(t, PooledTest) for t in fam)} pooled); "
              f"{sum(t.p is None and not isinstance(t, BestConstantTest) for t in a.tests)} comparisons "
              "had too few runs for a test (inconclusive). "
              f"Raw p < 0.05: {sum(t.p < ALPHA for t in fam)}; Holm-adjusted p < 0.05: "
              f"{sum(t.p_adj < ALPHA for t in fam)}."]
    configs = a.results / "configs"
    kept = {p.stem for p in configs.glob("*.json")} if configs.is_dir() else set()
    n_runs = len(a.rows)
    have = sum(f"{r['task']}__{r['method']}__seed{r['seed']}" in kept for r in a.rows)
    lines.append(f"- resolved configs: {have} of {n_runs} runs keep theirs in `configs/`"
                 + ("" if have == n_runs else "; the others' run directories were not committed and are "
                    "gone, so their summary's command line at the recorded commit is the record"))
    if a.held_out:
        lines.append(f"- held out of the main analysis: {len(a.held_out)} runs of the pre-registered "
                     "re-test (`retests.json`), tested on their own below")
    return lines + [""]


def _paper_gain_line(ts: TaskStats, rows: dict[str, dict]) -> str | None:
    """The paper's claimed PPO -> PPO-BR gain in our seed stds (what the tests can hope to see)."""
    paper = PAPER_TABLE3.get(ts.task.split("-")[0])
    if not paper or "ppo" not in rows:
        return None
    gain = paper[1] - paper[0]
    sds = [(m, rows[m]["final_std"]) for m in ("ppo", "ppobr-plateau") if m in rows and rows[m]["final_std"]]
    if not sds:
        return None
    dg = _digits(*paper)
    return (f"The paper's claimed gain (Table III: {_fmt(paper[0], dg)} -> {_fmt(paper[1], dg)}, "
            f"{gain:+.{dg}f}) is " + ", ".join(f"{gain / sd:.2f} seed stds of {m}" for m, sd in sds) + ".")


def _retest_lines(a: Analysis) -> list[str]:
    if not a.retests:
        return []
    lines = ["## Pre-registered re-tests", "",
             "Each re-test was registered (`retests.json`) before its runs existed: fresh seeds, the "
             "claims named there, tested on the new seeds alone, and a family of its own (Holm over the "
             "registered tests). Its runs are held out of every table above.", "",
             "| task | method vs baseline | seeds | registered | claim | measured | test | p | p (Holm) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for rt, got in a.retests:
        done = [r for r in a.held_out if r["task"] == rt["task"] and r["status"] == "ok"
                and r.get("final_return") is not None]
        have = {r["seed"] for r in done if r["method"] == rt["method"]}
        base = {r["seed"] for r in done if r["method"] == rt["versus"]}
        seeds = f"{min(rt['seeds'])}–{max(rt['seeds'])} ({len(have)} vs {len(base)} of {len(rt['seeds'])} in)"
        for t in got:
            lines.append(f"| {rt['task']} | {t.method} vs {t.baseline} | {seeds} | {rt['registered']} | {t.claim} | "
                         f"{t.text} | {t.test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict}"
                         + (f" ({t.why})" if t.why else "") + " |")
        if not got:
            lines.append(f"| {rt['task']} | {rt['method']} vs {rt['versus']} | {seeds} | {rt['registered']} | "
                         f"{', '.join(rt['claims'])} | not all of its runs are in yet | – | – | – | inconclusive |")
    return lines + [""]


def summary_table(results_dirs: list[str | Path]) -> str:
    """One Markdown table over several results directories: each method vs what it is compared
    against (``Method.versus``), with each directory's Holm-adjusted verdicts (as its report).

    ``python -m benchmarks summary DIR [DIR ...]``; the results table of docs/results.md is its output.
    """
    head = ["| suite / scale | task | steps | seeds | method vs baseline | final return (mean ± std) | "
            "Mann-Whitney p (raw / Holm) | convergence (median step) | variance: detrended (raw) | "
            "overhead (in-run) | verdicts: return · variance · convergence · overhead |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines = []
    pooled: dict[str, TaskStats] = {}
    for d in results_dirs:
        a = analyse(d)
        manifest = a.manifest
        got = {(t.scope, t.method, t.baseline, t.claim): t for t in a.tests}
        for task, ts in a.task_stats.items():
            if task in pooled:
                raise ValueError(f"task {task!r} appears in more than one results directory")
            pooled[task] = ts
            runs = ts.ok + ts.crashed
            rows = {m: ts.method_row(m) for m in _ordered(ts.by_method)}
            dg = _digits(ts.r_low, ts.r_ref)
            steps = statistics.median(r.get("global_step") or 0 for r in (ts.ok or runs))
            if ts.crashed:  # never silently dropped: say how many runs have no result to compare
                crashed = sum(r["status"] != "ok" for r in ts.crashed)
                lines.append(f"| {manifest['suite']} / {manifest['scale']} | {task} | {_steps(steps)} | "
                             f"{len(ts.crashed)} of {len(runs)} runs | without a result: {crashed} crashed, "
                             f"{len(ts.crashed) - crashed} finished no episode | – | – | – | – | – | – |")
            for m, b in comparisons(list(rows)):
                r, br = rows[m], rows[b]
                none = Test("", "", m, b, "–", "–", None, verdict="–")
                ret, var, conv, ovh = (got.get((task, m, b, c), none) for c in CLAIMS)
                lines.append(
                    f"| {manifest['suite']} / {manifest['scale']} | {task} | {_steps(steps)} | "
                    f"{r['n']} vs {br['n']} | {m} vs {b} | "
                    f"{_fmt(r['final_mean'], dg)} ± {_fmt(r['final_std'], dg)} vs "
                    f"{_fmt(br['final_mean'], dg)} ± {_fmt(br['final_std'], dg)} | "
                    f"{_pv(ret.p)} / {_pv(ret.p_adj)} | {conv.cell} | {var.cell} | {ovh.cell} | "
                    f"{ret.verdict} · {var.verdict} · {conv.verdict} · {ovh.verdict} |")
    if not lines:
        raise ValueError("no method with its baseline in these results directories")
    out = head + lines
    out += ["", "Each row's p and verdicts are its results directory's own (Holm over that report's "
            "family, as the report shows them); *inconclusive* = too few runs for the test to reach "
            "p < 0.05 at all, or overhead not timed in-run."]
    for kind in ("gym", "marl", "lm"):  # pooled over every directory given, per trainer family
        family = {t: ts for t, ts in pooled.items() if ts.kind == kind and ts.ok}
        if len(family) < 2:
            continue
        norm = defaultdict(dict)
        for t, ts in family.items():
            for m, runs in ts.by_method.items():
                norm[m][t] = [ts.norm(r["final_return"]) for r in runs]
        out += ["", f"Pooled over the {len(family)} {kind} tasks above (normalised score per task; "
                "IQM, probability of improvement, Wilcoxon, raw p):", ""]
        out += _aggregate_table(family, norm, _ordered(norm))
    return "\n".join(out) + "\n"


def _version_lines(manifest: dict[str, Any], rows: list[dict[str, Any]]) -> list[str]:
    """The env each task ran and the package versions, as the manifest and summaries record them."""
    envs = dict(manifest.get("envs", {}))  # written by hand into manifests that predate `env`
    for r in rows:
        if r.get("env"):
            envs.setdefault(r["task"], r["env"])
    lines = []
    if envs:
        lines.append("- envs: " + ", ".join(f"{t} = `{e}`" for t, e in sorted(envs.items())))
    if manifest.get("packages"):
        lines.append("- packages: " + ", ".join(f"{k} {v}" for k, v in manifest["packages"].items() if v))
    elif manifest.get("packages_note"):
        lines.append(f"- packages: {manifest['packages_note']}")
    for r in manifest.get("resumed", []):
        if r.get("packages"):
            lines.append(f"- packages from the resumption at `{r['commit']}`: "
                         + ", ".join(f"{k} {v}" for k, v in r["packages"].items() if v))
    return lines


def _commit_header(manifest: dict) -> str:
    """The header's commit line: the commit that started the directory, and, when later ``run``
    invocations resumed it or added populations, how many and the last (each one is listed in
    the report's last section, :func:`_invocation_lines`)."""
    line = f"- commit: `{manifest.get('commit', 'unknown')}`"
    later = manifest.get("resumed", [])
    if later:
        line += (f"; {len(later)} later `run` invocation{'s' if len(later) != 1 else ''} (resumes and "
                 f"further populations), the last at `{later[-1]['commit']}`: see "
                 f"[Invocations](#invocations)")
    return line


def _invocation_lines(manifest: dict) -> list[str]:
    """Every ``run`` that wrote into the directory, in order (suite.json's ``command`` and
    ``resumed``): when, the commit it ran at, its command, and the CPU where it changed."""
    later = manifest.get("resumed", [])
    if not later:
        return []
    rows = [{"time": manifest.get("started", ""), "commit": manifest.get("commit", "unknown"),
             "command": manifest.get("command", "")}, *later]
    lines = ["## Invocations", "",
             "Every `python -m benchmarks run` into this directory, in order; a later one resumes "
             "unfinished runs and adds those its command names (suite.json keeps the same record).", "",
             "| # | time | commit | command | machine (where the CPU changed) |", "|---|---|---|---|---|"]
    for i, r in enumerate(rows, 1):
        machine = r["machine"].get("cpu_model", r["machine"]) if r.get("machine") else ""
        command = f"`{r['command']}`" if r.get("command") else ""
        lines.append(f"| {i} | {r.get('time', '')} | `{r['commit'][:12]}` | {command} | {machine} |")
    return lines + [""]


def _commit_lines(rows: list[dict]) -> list[str]:
    """Which commit trained how many runs, from the summaries that record it (a suite resumed
    on newer code mixes commits; summaries written before runs recorded theirs say nothing)."""
    counts: dict[str, int] = defaultdict(int)
    for r in rows:
        if r.get("commit"):
            counts[r["commit"]] += 1
    if not counts:
        return []
    return ["- runs per commit: " + ", ".join(f"`{c}` {n}" for c, n in sorted(counts.items()))]


def _threshold_dynamics(by_task: dict[str, list[dict]], order: list[str]) -> list[str]:
    """How the threshold moved (summaries that record ``epsilon_jump_rate``; absent before)."""
    ok = {t: [r for r in rs if r["status"] == "ok" and r.get("epsilon_jump_rate") is not None]
          for t, rs in by_task.items()}
    if not any(ok.values()):
        return []
    lines = ["## Threshold dynamics", "",
             "Jump rate: the share of iterations whose epsilon moved by more than half the range the "
             "run's epsilon covered (bang-bang switching scores high, a gradual trace near 0); mean "
             "over seeds. Range: the median over seeds of the lowest and highest epsilon.", ""]
    rho_cols = any(r.get("reward_term") for rs in ok.values() for r in rs)
    if rho_cols:
        lines += ["Reward term (PPO-BR's rho_t, once it switches on): *graded* = share of iterations "
                  "with 0.05 < rho < 0.95 (a gradual contraction; a bang-bang term sits at 0 or 1), "
                  "*flips* = share of iterations where rho moves by more than 0.5, *mean rho*; mean "
                  "over seeds, – for schedules without a reward term.", ""]
    for task, rs in ok.items():
        if not rs:
            continue
        extra_head, extra_rule = (" rho graded | rho flips | mean rho |", "---|---|---|") if rho_cols else ("", "")
        lines += [f"### {task}", "", "| method | n | final return (mean ± std) | final-phase std | "
                  "epsilon range | jump rate |" + extra_head, "|---|---|---|---|---|---|" + extra_rule]
        for m in [m for m in order if any(r["method"] == m for r in rs)]:
            mr = [r for r in rs if r["method"] == m]
            finals = [r["final_return"] for r in mr if r.get("final_return") is not None]
            dg = _digits(*finals) if finals else 1
            lo = statistics.median(r["epsilon_range"][0] for r in mr)
            hi = statistics.median(r["epsilon_range"][1] for r in mr)
            std = _sd(finals)
            lines.append(f"| {m} | {len(mr)} | {_fmt(statistics.fmean(finals), dg) if finals else '–'} ± "
                         f"{_fmt(std, dg)} | {_fmt(statistics.fmean(r['final_phase_std'] for r in mr), dg)} | "
                         f"{lo:.3f}–{hi:.3f} | {statistics.fmean(r['epsilon_jump_rate'] for r in mr):.3f} |"
                         + (_rho_cells(mr) if rho_cols else ""))
        lines.append("")
    return lines


def _rho_cells(runs: list[dict]) -> str:
    terms = [r["reward_term"] for r in runs if r.get("reward_term")]
    if not terms:
        return " – | – | – |"
    return "".join(f" {statistics.fmean(t[k] for t in terms):.2f} |" if k != "flip_rate" else
                   f" {statistics.fmean(t[k] for t in terms):.3f} |" for k in ("graded", "flip_rate", "mean"))


def _sample_share(v: float) -> str:
    """A share of samples to three places; one that rounds to 0 but is not 0 reads ``<0.001``, so
    that a rule which acted on a handful of samples is not reported as one that never acted."""
    return "<0.001" if 0 < v < 0.0005 else f"{v:.3f}"


def _clip_binding(by_task: dict[str, list[dict]], order: list[str]) -> list[str]:
    """How often the clip binds, per agent where runs log it (summaries with ``clip_fraction``)."""
    ok = {t: [r for r in rs if r["status"] == "ok" and r.get("clip_fraction")] for t, rs in by_task.items()}
    if not any(ok.values()):
        return []
    lines = ["## How often the clip binds", "",
             "Clip fraction: the share of samples whose ratio left [1 - eps, 1 + eps], mean over the "
             "run / over its last 20%, averaged over seeds; per agent where the trainer logs it."
             + (" *dual-clip floor*: the share of samples whose objective dual-clip's floor c A bounds "
                "(a ratio above c on a negative advantage)."
                if any("dual_clip_fraction" in r["clip_fraction"] for rs in ok.values() for r in rs) else ""), ""]
    for task, rs in ok.items():
        if not rs:
            continue
        keys = sorted({k for r in rs for k in r["clip_fraction"]}, key=lambda k: (k != "clip_fraction", k))
        names = [_binding_label(k, "all") for k in keys]
        lines += [f"### {task}", "", "| method | n | " + " | ".join(names) + " |",
                  "|---|---|" + "---|" * len(keys)]
        for m in [m for m in order if any(r["method"] == m for r in rs)]:
            mr = [r for r in rs if r["method"] == m]
            cells = []
            for k in keys:
                vals = [r["clip_fraction"][k] for r in mr if k in r["clip_fraction"]]
                cells.append(f"{_sample_share(statistics.fmean(v['mean'] for v in vals))} / "
                             f"{_sample_share(statistics.fmean(v['final'] for v in vals))}" if vals else "–")
            lines.append(f"| {m} | {len(mr)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines




def _parked_lines(results: Path) -> list[str]:
    """The unfinished runs parked in ``results/parked/`` (``python -m benchmarks park``): in
    flight, not in any table until they finish."""
    names = sorted(p.name.removesuffix(".tar.gz") for p in (results / "parked").glob("*.tar.gz"))
    if not names:
        return []
    return [f"- in flight (parked, resumed by the next `run`; in no table yet): {len(names)} runs, "
            + ", ".join(f"`{n}`" for n in names)]


def build_report(results: str | Path, out: str | Path | None = None) -> Path:
    results = Path(results)
    a = analyse(results)
    manifest, rows = a.manifest, a.rows
    fig_dir = results / "figures"
    fig_dir.mkdir(exist_ok=True)
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        if r not in a.held_out:
            by_task[r["task"]].append(r)
    method_order = a.method_order
    lines = [
        f"# Benchmark report: suite `{manifest['suite']}`, scale `{manifest['scale']}`",
        "",
        f"- command: `{manifest.get('command', '')}`",
        _commit_header(manifest),
        f"- machine: {manifest.get('machine', {})}",
        *_commit_lines(rows),
        *_version_lines(manifest, rows),
        f"- runs: {sum(r['status'] == 'ok' for r in rows)} finished, "
        f"{sum(r['status'] != 'ok' for r in rows)} crashed, over {len(by_task)} tasks",
        *([f"- note: {manifest['note']}"] if manifest.get("note") else []),
        *_parked_lines(results),
        "",
    ]
    lines += _scale_lines(a)
    task_stats = a.task_stats
    norm_scores: dict[str, dict[str, list[float]]] = defaultdict(dict)
    lines += ["## Table III, measured", ""]
    for task, ts in task_stats.items():
        methods = [m for m in method_order if m in ts.by_method]
        dg = _digits(ts.r_low, ts.r_ref)
        base_rows = {m: ts.method_row(m) for m in methods}
        lines += [f"### {task}", "",
                  f"Scale ({ts.scale_from}'s runs): initial {_fmt(ts.r_low, dg)}, median final "
                  f"{_fmt(ts.r_ref, dg)}; convergence threshold {_fmt(ts.threshold, dg)}."]
        gain = _paper_gain_line(ts, base_rows)
        lines += ([gain] if gain else []) + [""]
        lines += ["| method | n | final return (mean ± std over seeds) | raw final-phase std | "
                  "detrended final-phase std | convergence step (median, unconverged = budget; converged/n) "
                  "| steps/s | time vs baseline | threshold rule's share of time (in-run) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for m in methods:
            row = base_rows[m]
            base = base_rows.get(_baseline(m) or "", None)
            overhead = "–"
            if base and base["sps"] and row["sps"]:
                overhead = (f"{(base['sps'] / row['sps'] - 1) * 100:+.1f}%" if base["dirs"] == row["dirs"]
                            else "– (ran in another directory)")
            est = "*" if row["detr_estimated"] else ""
            lines.append(
                f"| {m} | {row['n']} | {_fmt(row['final_mean'], dg)} ± {_fmt(row['final_std'], dg)} | "
                f"{_fmt(row['phase_std'], dg)} | {_fmt(row['detr_std'], dg)}{est} | "
                f"{_steps(row['conv_median'])} ({row['conv_reached']}/{row['n']}) | "
                f"{_fmt(row['sps'], 0)} | {overhead} | {_share(row['share'])} |")
            norm_scores[m][task] = [ts.norm(f) for f in row["finals"]]
        for cr in ts.crashed:
            lines.append(f"| {cr['method']} seed {cr['seed']} | **crashed** | {cr.get('error', '')[:150]} "
                         "| | | | | | |")
        if any(base_rows[m]["detr_estimated"] for m in methods):
            lines += ["", "\\* estimated from the summaries (raw std and the smoothed curve's slope), "
                      "not recorded by the run."]
        lines += [""]
        for fname in _plot_task(ts, methods, fig_dir):
            lines += [f"![{fname}](figures/{fname})", ""]

    lines += ["## The paper's claims, one row per task and comparison", "",
              "| claim | task | method | measured | test | p | p (Holm) | verdict |",
              "|---|---|---|---|---|---|---|---|"]
    for t in a.tests:
        if isinstance(t, PooledTest):
            continue
        lines.append(f"| {t.claim} | {t.scope} | {t.method} | {t.text} | {t.test} | {_pv(t.p)} | "
                     f"{_pv(t.p_adj)} | {t.verdict}" + (f" ({t.why})" if t.why else "") + " |")
    lines += ["", "Verdicts, from the Holm-adjusted p: *win* = significant and at the paper's size "
              "(2.3x, 29.1%; for return, any significant gain; for overhead, significantly below 2%); "
              "*partial* = significant, same direction, smaller effect; *tie* = a test ran and found no "
              "significant difference; *loss* = significant, the opposite direction; *inconclusive* = no "
              "test could run (too few runs for p < 0.05 to be attainable, no run converged, overhead not "
              "timed in-run) or the overhead test did not separate from 2%.", ""]
    lines += _retest_lines(a)
    lines += _threshold_dynamics(by_task, method_order)
    lines += _clip_binding(by_task, method_order)
    lines += ["## Aggregates over tasks (normalised scores)", ""]
    lines += _aggregate_table(task_stats, norm_scores, method_order)
    prof = _profile_figure(norm_scores, fig_dir)
    lines += ["", f"![performance profiles](figures/{prof})", ""]
    lines += _pooled_lines(a.tests)
    lines += _best_constant_lines(a)
    lines += _invocation_lines(manifest)
    out_path = Path(out) if out else results / "report.md"
    out_path.write_text("\n".join(lines) + "\n")
    return out_path
