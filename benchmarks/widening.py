"""What an adaptive epsilon's last widening costs: return over the window in which it widens.

    python -m benchmarks.widening benchmarks/results/paper-mujoco-rules --method kl-target
    python -m benchmarks.widening DIR --method kl-target --baseline ppo --tasks Hopper-v5

A controller on epsilon (``kl-target``) holds the update's KL near a target. With the learning
rate annealed to zero, the KL of the last iterations falls whatever the clip, so the controller
widens epsilon, iteration after iteration, to its upper bound. This script finds that window in
each run's epsilon curve and measures what the run's return does inside it, against the
baseline's run of the same seed over the same steps.

The window starts at the first rise of epsilon after its last fall (a run whose epsilon never
falls starts it at its first rise) and ends at the run's end; a run whose epsilon never rises
has none. Returns are the summaries' ``curve`` (the trainer's return over its last 100
episodes), read at the first logged step at or after the window's start. The paired test is a
two-sided Wilcoxon signed-rank test of (method's change − baseline's change) over seeds, one
test per task, Holm-adjusted over the tasks shown.

The directory is read like the report reads it, with the siblings its ``suite.json`` names in
``read_with``, so the baseline may be a run of a sibling directory.
"""

from __future__ import annotations

import argparse
import bisect
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.report import _pv, load_summaries
from ppobr.experiments import stats

_TOL = 1e-12


def widening_start(epsilon: Sequence[Sequence[float]]) -> float | None:
    """The step at which the final widening of an ``[[step, epsilon], ...]`` curve starts: the
    first rise after the last fall. None if epsilon never rises after its last fall."""
    values = [float(e) for _, e in epsilon]
    last_fall = max([i for i in range(1, len(values)) if values[i] < values[i - 1] - _TOL], default=0)
    for i in range(last_fall, len(values) - 1):
        if values[i + 1] > values[i] + _TOL:
            return float(epsilon[i][0])
    return None


def value_at(curve: Sequence[Sequence[float]], step: float) -> float:
    """The first value of an ``[[step, value], ...]`` curve logged at or after ``step`` (its last
    value if none is)."""
    if not curve:
        raise ValueError("an empty curve has no value at any step")
    xs = [p[0] for p in curve]
    i = min(bisect.bisect_left(xs, step), len(curve) - 1)
    return float(curve[i][1])


def _epsilon_curve(row: dict[str, Any]) -> list | None:
    eps = row.get("epsilon")
    return eps.get("epsilon") if isinstance(eps, dict) else None


def task_windows(rows: Sequence[dict[str, Any]], task: str, method: str, baseline: str) -> list[dict[str, Any]]:
    """One record per seed of ``method`` on ``task`` that has a widening window and a baseline
    run of the same seed."""
    base = {r["seed"]: r for r in rows if r["task"] == task and r["method"] == baseline
            and r.get("status") == "ok" and r.get("curve")}
    out = []
    for r in sorted((r for r in rows if r["task"] == task and r["method"] == method
                     and r.get("status") == "ok" and r.get("curve")), key=lambda r: r["seed"]):
        eps = _epsilon_curve(r)
        start = widening_start(eps) if eps else None
        if start is None or r["seed"] not in base:
            continue
        b = base[r["seed"]]["curve"]
        end = float(r["curve"][-1][0])
        out.append({"seed": r["seed"], "start": start, "share": 1.0 - start / end if end else 0.0,
                    "epsilon_start": value_at(eps, start), "epsilon_end": float(eps[-1][1]),
                    "method_start": value_at(r["curve"], start), "method_end": float(r["curve"][-1][1]),
                    "baseline_start": value_at(b, start), "baseline_end": float(b[-1][1])})
    return out


def table(results: str | Path, method: str, baseline: str = "ppo",
          tasks: Sequence[str] | None = None) -> str:
    _, rows = load_summaries(results)
    names = list(tasks) if tasks else sorted({r["task"] for r in rows if r["method"] == method})
    if not names:
        raise ValueError(f"{results} holds no runs of method {method!r}")
    per_task = []  # (task, windows, method's changes, baseline's changes, p)
    for task in names:
        w = task_windows(rows, task, method, baseline)
        dm = [x["method_end"] - x["method_start"] for x in w]
        db = [x["baseline_end"] - x["baseline_start"] for x in w]
        per_task.append((task, w, dm, db, stats.paired_wilcoxon(dm, db)[0] if w else None))
    adjusted = stats.holm([p for *_, p in per_task])
    lines = [f"{method} against {baseline} over {method}'s last widening of epsilon ({results})", "",
             f"| task | runs | window starts (median step) | share of run | epsilon | {method} at start → end "
             f"| {baseline} at start → end | change, {method} − {baseline} (mean) | {method} better | "
             "p (Wilcoxon) | Holm |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    mean, median = statistics.fmean, statistics.median
    for (task, w, dm, db, p), ph in zip(per_task, adjusted):
        if not w:
            lines.append(f"| {task} | 0 | – | – | – | – | – | – | – | – | – |")
            continue
        better = sum(a > b for a, b in zip(dm, db))
        lines.append(
            f"| {task} | {len(w)} | {median(x['start'] for x in w):,.0f} "
            f"| {100 * median(x['share'] for x in w):.0f}% "
            f"| {median(x['epsilon_start'] for x in w):.3g} → {median(x['epsilon_end'] for x in w):.3g} "
            f"| {mean(x['method_start'] for x in w):.1f} → {mean(x['method_end'] for x in w):.1f} "
            f"| {mean(x['baseline_start'] for x in w):.1f} → {mean(x['baseline_end'] for x in w):.1f} "
            f"| {mean(dm) - mean(db):+.1f} | {better}/{len(w)} | {_pv(p)} | {_pv(ph)} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.widening", description=__doc__.splitlines()[0])
    ap.add_argument("results", help="a results directory (read with its read_with siblings)")
    ap.add_argument("--method", default="kl-target", help="the method whose epsilon widens (default kl-target)")
    ap.add_argument("--baseline", default="ppo", help="the method compared over the same window (default ppo)")
    ap.add_argument("--tasks", nargs="+", help="tasks to show (default: every task the method ran)")
    args = ap.parse_args(argv)
    try:
        print(table(args.results, args.method, args.baseline, args.tasks))
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
