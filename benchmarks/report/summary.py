"""``python -m benchmarks summary DIR ...``: one table over several results directories, and the
aggregate table (IQM, probability of improvement, Wilcoxon) that the reports share with it."""

from __future__ import annotations

import os
import statistics
from collections import defaultdict
from pathlib import Path

from benchmarks.report.formats import _digits, _fmt, _p, _pv, _steps
from benchmarks.report.links import anchor, runs_cell
from benchmarks.report.load import _baseline, _ordered
from benchmarks.report.measures import CLAIMS, TaskStats, _norm_finals, _paired_by_seed
from benchmarks.report.tests import Test, analyse
from benchmarks.suites import comparisons
from ppobr.experiments import stats


def _aggregate_table(task_stats: dict[str, TaskStats], norm_scores: dict[str, dict[str, list[float]]],
                     method_order: list[str], links: bool = False) -> list[str]:
    """IQM with stratified-bootstrap CI, P(improvement) and paired Wilcoxon, one row per method
    (descriptive: the Wilcoxon here is the pooled return test, whose adjusted verdict is below).
    ``links``: each row ends in a link to its runs (the report's runs section)."""
    lines = ["| method | tasks | runs | IQM [95% stratified bootstrap CI] | P(method > baseline) | "
             "Wilcoxon vs baseline (paired by task, seed; raw p) |" + (" summaries |" if links else ""),
             "|---|---|---|---|---|---|" + ("---|" if links else "")]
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
                     f"{_fmt(point, 2)} [{_fmt(lo, 2)}, {_fmt(hi, 2)}] | {poi} | {wil} |"
                     + (f" {runs_cell((None, m), *([(None, b)] if b in norm_scores else []))} |" if links else ""))
    return lines


def _links(report: str | None, *keys: tuple[str, str]) -> str:
    """A last cell linking to the runs of each (task, method) in ``report`` (None: no cell)."""
    if report is None:
        return ""
    return " " + " · ".join(f"[{m}]({report}#{anchor(t, m)})" for t, m in keys) + " |"


def summary_table(results_dirs: list[str | Path], links_from: str | Path | None = None) -> str:
    """One Markdown table over several results directories: each method vs what it is compared
    against (``Method.versus``), with each directory's Holm-adjusted verdicts (as its report).

    ``python -m benchmarks summary DIR [DIR ...] [--links-from PAGE_DIR]``; the results table of
    benchmarks/results/claims.md is its output. ``links_from``: the directory of the page the
    table goes into; each row then ends in links, relative to it, to the rows of its directory's
    report that list the runs behind it.
    """
    head = ["| suite / scale | task | steps | seeds | method vs baseline | final return (mean ± std) | "
            "Mann-Whitney p (raw / Holm) | convergence (median step) | variance: detrended (raw) | "
            "overhead (in-run) | verdicts: return · variance · convergence · overhead |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    if links_from is not None:
        head = [head[0] + " runs |", head[1] + "---|"]
    lines = []
    pooled: dict[str, TaskStats] = {}
    for d in results_dirs:
        a = analyse(d)
        manifest = a.manifest
        report = os.path.relpath(Path(d) / "report.md", links_from) if links_from is not None else None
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
                             f"{len(ts.crashed) - crashed} finished no episode | – | – | – | – | – | – |"
                             + _links(report, *((task, m) for m in dict.fromkeys(r["method"] for r in ts.crashed))))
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
                    f"{ret.verdict} · {var.verdict} · {conv.verdict} · {ovh.verdict} |"
                    + _links(report, (task, m), (task, b)))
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
