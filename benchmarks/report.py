"""``python -m benchmarks report RESULTS``: the Markdown report and its figures, from the run
summaries alone (so committed summaries regenerate every number).

Definitions (the same for every method):

* **final return** — the mean return of the last 100 training episodes at the end of training
  (multi-agent / language-model runs: a moving average over the last 10% of iterations).
* **final-phase std** — standard deviation of the per-iteration mean episode return over the
  last 20% of iterations, averaged over seeds: the paper's "reward variance" (fluctuation).
* **convergence step** — the first env step at which the smoothed return reaches
  ``R_low + 0.9 (R_ref - R_low)`` and never falls more than 10% below it afterwards, where
  ``R_low`` is the mean initial return of the task's runs and ``R_ref`` the median final return
  of the task's reference method (PPO; IPPO; TRL PPO: ``suites.reference``). Runs that never get there are "not converged"
  and shown as such (k/n converged), never dropped.
* **normalised score** — ``(R - R_low) / (R_high - R_low)``, ``R_high`` the best final return of
  any run of the task; aggregates (IQM, probability of improvement, profiles) use it.
* **runtime overhead** — every run times the threshold rule's own code inside the run
  (``schedule_time_s`` per iteration: the schedule's ``update()``, KL-PPO's penalty step, the
  TRL trainers' per-token thresholds); with ``share`` its fraction of the run's training time,
  the overhead is ``(share_m - share_base) / (1 - share_m)``, the extra time per iteration over
  the baseline. The methods' iterations are otherwise the same code, so this is immune to what
  else the machine was doing. Steps/s of runs that shared the machine at different times are
  shown too, but are not paired; runs from before the trainers timed the rule fall back to them.
"""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from benchmarks import stats
from benchmarks.suites import METHODS, comparisons, reference

__all__ = ["load_summaries", "build_report", "summary_table"]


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
    return manifest, rows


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


def _steps(x: float | None) -> str:
    if x is None:
        return "n/c"
    if x < 1e3:
        return f"{x:.0f}"
    return f"{x / 1e3:.0f}k" if x < 1e6 else f"{x / 1e6:.2f}M"


class TaskStats:
    """Everything the tables need for one task."""

    def __init__(self, task: str, runs: list[dict[str, Any]]) -> None:
        self.task = task
        self.kind = runs[0]["task_kind"]
        self.ok = [r for r in runs if r["status"] == "ok" and r.get("final_return") is not None]
        self.crashed = [r for r in runs if r not in self.ok]
        self.by_method: dict[str, list[dict]] = defaultdict(list)
        for r in self.ok:
            self.by_method[r["method"]].append(r)
        finals = [r["final_return"] for r in self.ok]
        inits = [r["initial_return"] for r in self.ok if r.get("initial_return") is not None]
        self.r_low = statistics.fmean(inits) if inits else 0.0
        self.r_high = max(finals) if finals else 1.0
        base = self.by_method.get(reference(self.kind) or "", []) or self.ok
        self.r_ref = statistics.median(r["final_return"] for r in base) if base else self.r_high
        self.threshold = self.r_low + 0.9 * (self.r_ref - self.r_low)

    def norm(self, r: float) -> float:
        span = self.r_high - self.r_low
        return (r - self.r_low) / span if span > 0 else 0.0

    def conv(self, run: dict) -> float | None:
        return stats.convergence_step(run["curve"], self.threshold)

    def method_row(self, method: str) -> dict[str, Any]:
        runs = self.by_method.get(method, [])
        finals = [r["final_return"] for r in runs]
        convs = [self.conv(r) for r in runs]
        reached = [c for c in convs if c is not None]
        return {
            "n": len(runs),
            "final_mean": statistics.fmean(finals) if finals else None,
            "final_std": statistics.pstdev(finals) if len(finals) > 1 else (0.0 if finals else None),
            "phase_std": statistics.fmean(r["final_phase_std"] for r in runs) if runs else None,
            "conv_median": statistics.median(reached) if reached else None,
            "conv_reached": len(reached),
            "sps": statistics.median(r["steps_per_second"] for r in runs) if runs else None,
            # share of training time in the threshold rule's own code, timed inside each run;
            # None unless every run recorded it (runs from before the trainers timed it do not)
            "share": (statistics.median(r["schedule_share"] for r in runs)
                      if runs and all(r.get("schedule_share") is not None for r in runs) else None),
            "finals": finals,
        }


UNTIMED = "not timed in-run"
"""The overhead cell of runs that predate the in-run timing (their unpaired steps/s cannot tell)."""


def _share(x: float | None) -> str:
    return "–" if x is None else f"{x * 100:.3f}%"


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
        mean, sd = ys.mean(0), ys.std(0)
        line, = ax_r.plot(grid, mean, label=f"{m} (n={len(runs)})")
        ax_r.fill_between(grid, mean - sd, mean + sd, color=line.get_color(), alpha=0.15)
        eps = [r["epsilon"].get("epsilon") for r in runs if r.get("epsilon", {}).get("epsilon")]
        if eps:
            e = np.array([np.interp(grid, [p[0] for p in s], [p[1] for p in s]) for s in eps])
            ax_e.plot(grid, e.mean(0), color=line.get_color(), label=m)
    ax_r.axhline(ts.threshold, color="grey", ls=":", lw=1, label="convergence threshold")
    ax_r.set(title=f"{ts.task}: return (mean ± 1 std over seeds)", xlabel="env steps", ylabel="return")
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
            who = "all samples" if k == "clip_fraction" else k.split("/", 1)[1]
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


class Claim(NamedTuple):
    name: str
    text: str
    """What we measured, in words (the report's column)."""
    verdict: str
    cell: str
    """The measurement in a few characters (the summary table's column)."""


def _claims(r: dict[str, Any], br: dict[str, Any], b: str, dg: int) -> list[Claim]:
    """The paper's claims for one method row ``r`` against its baseline ``br``."""
    out = []
    if r["final_mean"] is not None and br["final_mean"] is not None:
        d = r["final_mean"] - br["final_mean"]
        p = stats.mann_whitney(r["finals"], br["finals"])
        verdict = "win" if d > 0 and p is not None and p < 0.05 else (
            "loss" if d < 0 and p is not None and p < 0.05 else "tie (not significant)")
        out.append(Claim("higher final return (Table III)",
                         f"{_fmt(r['final_mean'], dg)} vs {_fmt(br['final_mean'], dg)} ({b}), "
                         f"Mann-Whitney {_p(p)}", verdict, _fmt(p, 2)))
    if r["phase_std"] and br["phase_std"]:
        ratio = br["phase_std"] / r["phase_std"]
        how = f"{ratio:.2f}x lower" if ratio >= 1 else f"{1 / ratio:.2f}x higher"
        out.append(Claim("2.3x lower reward variance",
                         f"final-phase std {_fmt(r['phase_std'], dg)} vs {_fmt(br['phase_std'], dg)}: {how}",
                         "win" if ratio >= 2.3 else ("tie" if abs(ratio - 1) < 0.005 else
                                                    "partial" if ratio > 1 else "loss"), how))
    if br["conv_median"] is not None or r["conv_median"] is not None:
        if r["conv_median"] is not None and br["conv_median"] is not None:
            faster = (br["conv_median"] - r["conv_median"]) / br["conv_median"] * 100
            cell = f"{_steps(r['conv_median'])} vs {_steps(br['conv_median'])}"
            text = f"{cell}: {faster:+.1f}% faster"
            verdict = "win" if faster >= 29.1 else ("tie" if abs(faster) < 0.5 else
                                                    "partial" if faster > 0 else "loss")
        else:
            text = (f"{_steps(r['conv_median'])} ({r['conv_reached']}/{r['n']}) vs "
                    f"{_steps(br['conv_median'])} ({br['conv_reached']}/{br['n']})")
            cell = text
            verdict = "win" if r["conv_median"] is not None else "loss"
        out.append(Claim("29.1% faster convergence", text, verdict, cell))
    if r.get("share") is not None and br.get("share") is not None:
        # the methods' iterations differ only in the threshold rule, so its in-run time is the
        # overhead: extra time over the baseline's iteration, immune to machine load
        ov = (r["share"] - br["share"]) / max(1e-12, 1 - r["share"]) * 100
        out.append(Claim("< 2% runtime overhead", f"{ov:+.3f}% time per iteration (threshold rule timed "
                         f"inside each run: {_share(r['share'])} of training time vs "
                         f"{_share(br['share'])})", "win" if ov < 2 else "loss", f"{ov:+.3f}%"))
    elif r["sps"] and br["sps"]:
        ov = (br["sps"] / r["sps"] - 1) * 100
        # runs of one suite share the machine at different times with different
        # neighbours, so only a small difference is readable; benchmarks/speed.py
        # measures the overhead properly (paired, interleaved, same conditions)
        out.append(Claim("< 2% runtime overhead", f"{ov:+.2f}% wall time per step "
                         "(median steps/s over iterations, runs not paired)",
                         "win" if abs(ov) < 2 else "inconclusive (timing noise; see benchmarks/speed.py)",
                         UNTIMED))
    return out


def _aggregate_table(task_stats: dict[str, TaskStats], norm_scores: dict[str, dict[str, list[float]]],
                     method_order: list[str]) -> list[str]:
    """IQM with stratified-bootstrap CI, P(improvement) and paired Wilcoxon, one row per method."""
    lines = ["| method | tasks | runs | IQM [95% stratified bootstrap CI] | P(method > baseline) | "
             "Wilcoxon vs baseline (paired by task, seed) |", "|---|---|---|---|---|---|"]
    # one row per method against its own baseline, then its further comparisons
    rows = [(m, _baseline(m), m) for m in method_order if m in norm_scores]
    rows += [(m, b, f"{m} vs {b}") for m, b in comparisons([m for m in method_order if m in norm_scores])
             if b != _baseline(m)]
    for m, b, label in rows:
        sc = norm_scores[m]
        point, lo, hi = stats.stratified_bootstrap_ci(sc)
        poi, wil = "–", "–"
        if b in norm_scores:
            poi = _fmt(stats.probability_of_improvement(sc, norm_scores[b]), 2)
            pairs_x, pairs_y = [], []
            for task in sc:
                ts = task_stats[task]
                xs = {r["seed"]: ts.norm(r["final_return"]) for r in ts.by_method.get(m, [])}
                ys = {r["seed"]: ts.norm(r["final_return"]) for r in ts.by_method.get(b, [])}
                for seed in sorted(set(xs) & set(ys)):
                    pairs_x.append(xs[seed])
                    pairs_y.append(ys[seed])
            p, n = stats.paired_wilcoxon(pairs_x, pairs_y)
            wil = f"{_p(p)} (n={n})" if p is not None else f"n={n} too small"
        lines.append(f"| {label} | {len(sc)} | {sum(len(v) for v in sc.values())} | "
                     f"{_fmt(point, 2)} [{_fmt(lo, 2)}, {_fmt(hi, 2)}] | {poi} | {wil} |")
    return lines


# the four claims pooled over tasks: what each run contributes, and which direction is better
_POOLED = (
    ("higher final return (Table III)", "normalised final return", +1),
    ("29.1% faster convergence", "convergence step / budget (not converged = 1)", -1),
    ("2.3x lower reward variance", "final-phase std / (R_high - R_low)", -1),
    ("< 2% runtime overhead", "threshold rule's share of training time", -1),
)


def _run_measures(ts: TaskStats, run: dict) -> dict[str, float | None]:
    """One run's number for each pooled claim, on a scale comparable across tasks."""
    span = ts.r_high - ts.r_low
    conv = ts.conv(run)
    budget = run.get("global_step") or 0
    return {
        _POOLED[0][0]: ts.norm(run["final_return"]),
        # a run that never converges counts as the whole budget: censored, so conservative
        _POOLED[1][0]: (min(1.0, conv / budget) if conv is not None else 1.0) if budget else None,
        _POOLED[2][0]: run["final_phase_std"] / span if span > 0 else None,
        _POOLED[3][0]: run.get("schedule_share"),
    }


def _pooled_verdict(claim: str, effect: float, p: float | None) -> str:
    """win / partial / loss only when the paired test separates the methods (p < 0.05)."""
    if p is None:
        return "inconclusive (too few pairs)"
    if p >= 0.05:
        return "tie (not significant)"
    if claim.startswith("higher"):
        return "win" if effect > 0 else "loss"
    target = 2.3 if claim.startswith("2.3x") else 29.1
    better = effect > 1 if claim.startswith("2.3x") else effect > 0
    return "win" if effect >= target else "partial" if better else "loss"


def _pooled_claims(task_stats: dict[str, TaskStats], method_order: list[str]) -> list[str]:
    """The paper's four claims pooled over every task: per method and baseline, IQM with
    stratified-bootstrap CI of each side, the effect, P(method better) and the paired Wilcoxon."""
    measures: dict[str, dict[str, dict[str, dict[int, float]]]] = defaultdict(lambda: defaultdict(dict))
    for task, ts in task_stats.items():
        for m, runs in ts.by_method.items():
            for r in runs:
                for claim, value in _run_measures(ts, r).items():
                    if value is not None:
                        measures[claim][m].setdefault(task, {})[r["seed"]] = value
    present = [m for m in method_order if m in measures[_POOLED[0][0]]]
    pairs = [(m, _baseline(m)) for m in present if _baseline(m) in present]
    pairs += [(m, b) for m, b in comparisons(present) if b != _baseline(m)]
    if not pairs:
        return []
    lines = ["## The paper's claims, pooled over tasks", "",
             "Each run gives one number per claim, on a scale that pools across tasks: "
             + "; ".join(f"*{c.split(' (')[0]}*: {how} ({'higher' if s > 0 else 'lower'} is better)"
                         for c, how, s in _POOLED)
             + ". IQM with a 95% stratified bootstrap CI per method; *P(better)* is the probability "
             "that a run of the method beats a run of the baseline (rliable's probability of "
             "improvement, taken in the claim's direction); Wilcoxon pairs runs by task and seed. "
             "A verdict other than tie needs p < 0.05; *win* also needs the paper's size (2.3x, "
             "29.1%); overhead is judged on the slowest run.", "",
             "| claim | method vs baseline | tasks | runs | method: IQM [95% CI] | baseline: IQM [95% CI] "
             "| effect | P(better) | Wilcoxon (paired by task, seed) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for claim, _how, sign in _POOLED:
        for m, b in pairs:
            xs, ys = measures[claim].get(m, {}), measures[claim].get(b, {})
            tasks = sorted(set(xs) & set(ys))
            if not tasks:
                continue
            sx = {t: [sign * v for v in xs[t].values()] for t in tasks}
            sy = {t: [sign * v for v in ys[t].values()] for t in tasks}
            raw_x = {t: list(xs[t].values()) for t in tasks}
            raw_y = {t: list(ys[t].values()) for t in tasks}
            (px, lx, hx), (py, ly, hy) = (stats.stratified_bootstrap_ci(raw_x), stats.stratified_bootstrap_ci(raw_y))
            poi = stats.probability_of_improvement(sx, sy)
            a = [xs[t][s] for t in tasks for s in sorted(set(xs[t]) & set(ys[t]))]
            c = [ys[t][s] for t in tasks for s in sorted(set(xs[t]) & set(ys[t]))]
            p, n = stats.paired_wilcoxon(a, c)
            wil = f"{_p(p)} (n={n})" if p is not None else f"n={n} too small"
            digits = 2
            if claim.startswith("higher"):
                effect, cell = px - py, f"{px - py:+.2f}"
            elif claim.startswith("29.1"):
                effect = (py - px) / py * 100 if py > 0 else 0.0
                cell = f"{effect:+.1f}% faster"
            elif claim.startswith("2.3x"):
                effect = py / px if px > 0 else float("inf")
                cell = f"{effect:.2f}x lower" if effect >= 1 else f"{1 / effect:.2f}x higher"
                digits = 3
            else:
                worst = max(v for t in tasks for v in xs[t].values())
                effect = (worst - py) / max(1e-12, 1 - worst) * 100
                cell = f"{effect:+.3f}% (slowest run)"
                px, lx, hx, py, ly, hy = (v * 100 for v in (px, lx, hx, py, ly, hy))
                digits = 3
            verdict = ("win" if effect < 2 else "loss") if claim.startswith("<") else _pooled_verdict(claim, effect, p)
            unit = "%" if claim.startswith("<") else ""
            lines.append(f"| {claim} | {m} vs {b} | {len(tasks)} | {sum(len(xs[t]) for t in tasks)} vs "
                         f"{sum(len(ys[t]) for t in tasks)} | {px:.{digits}f}{unit} [{lx:.{digits}f}, {hx:.{digits}f}] "
                         f"| {py:.{digits}f}{unit} [{ly:.{digits}f}, {hy:.{digits}f}] | {cell} | {poi:.2f} | {wil} | {verdict} |")
    return lines + [""]


def summary_table(results_dirs: list[str | Path]) -> str:
    """One Markdown table over several results directories: each method vs what it is compared
    against (``Method.versus``).

    ``python -m benchmarks summary DIR [DIR ...]``; the results table of docs/results.md is its output.
    """
    head = ["| suite / scale | task | steps | seeds | method vs baseline | final return | "
            "Mann-Whitney p | convergence (median step) | final-phase std | overhead (in-run) | "
            "verdicts: return · variance · convergence · overhead |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines = []
    pooled: dict[str, TaskStats] = {}
    for d in results_dirs:
        manifest, rows = load_summaries(d)
        by_task: dict[str, list[dict]] = defaultdict(list)
        for r in rows:
            by_task[r["task"]].append(r)
        for task, runs in by_task.items():
            ts = TaskStats(task, runs)
            if task in pooled:
                raise ValueError(f"task {task!r} appears in more than one results directory")
            pooled[task] = ts
            base_rows = {m: ts.method_row(m) for m in _ordered(ts.by_method)}
            dg = _digits(ts.r_low, ts.r_ref)
            steps = statistics.median(r.get("global_step") or 0 for r in (ts.ok or runs))
            if ts.crashed:  # never silently dropped: say how many runs have no result to compare
                crashed = sum(r["status"] != "ok" for r in ts.crashed)
                lines.append(f"| {manifest['suite']} / {manifest['scale']} | {task} | {_steps(steps)} | "
                             f"{len(ts.crashed)} of {len(runs)} runs | without a result: {crashed} crashed, "
                             f"{len(ts.crashed) - crashed} finished no episode | – | – | – | – | – | – |")
            for m, b in comparisons(list(base_rows)):
                r, br = base_rows[m], base_rows[b]
                none = Claim("", "–", "–", "–")
                got = {c.name: c for c in _claims(r, br, b, dg)}
                ret = got.get("higher final return (Table III)", none)
                var = got.get("2.3x lower reward variance", none)
                conv = got.get("29.1% faster convergence", none)
                ovh = got.get("< 2% runtime overhead", none)
                ovh_verdict = "inconclusive" if ovh.cell == UNTIMED else ovh.verdict
                lines.append(
                    f"| {manifest['suite']} / {manifest['scale']} | {task} | {_steps(steps)} | "
                    f"{r['n']} vs {br['n']} | {m} vs {b} | "
                    f"{_fmt(r['final_mean'], dg)} ± {_fmt(r['final_std'], dg)} vs "
                    f"{_fmt(br['final_mean'], dg)} ± {_fmt(br['final_std'], dg)} | {ret.cell} | "
                    f"{conv.cell} | {var.cell} | {ovh.cell} | "
                    f"{ret.verdict.split(' ')[0]} · {var.verdict} · {conv.verdict} · {ovh_verdict} |")
    if not lines:
        raise ValueError("no method with its baseline in these results directories")
    out = head + lines
    for kind in ("gym", "marl", "lm"):  # pooled over every directory given, per trainer family
        family = {t: ts for t, ts in pooled.items() if ts.kind == kind and ts.ok}
        if len(family) < 2:
            continue
        norm = defaultdict(dict)
        for t, ts in family.items():
            for m, runs in ts.by_method.items():
                norm[m][t] = [ts.norm(r["final_return"]) for r in runs]
        out += ["", f"Pooled over the {len(family)} {kind} tasks above (normalised score per task; "
                "IQM, probability of improvement, Wilcoxon):", ""]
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
            std = statistics.pstdev(finals) if len(finals) > 1 else 0.0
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


def _clip_binding(by_task: dict[str, list[dict]], order: list[str]) -> list[str]:
    """How often the clip binds, per agent where runs log it (summaries with ``clip_fraction``)."""
    ok = {t: [r for r in rs if r["status"] == "ok" and r.get("clip_fraction")] for t, rs in by_task.items()}
    if not any(ok.values()):
        return []
    lines = ["## How often the clip binds", "",
             "Clip fraction: the share of samples whose ratio left [1 - eps, 1 + eps], mean over the "
             "run / over its last 20%, averaged over seeds; per agent where the trainer logs it.", ""]
    for task, rs in ok.items():
        if not rs:
            continue
        keys = sorted({k for r in rs for k in r["clip_fraction"]}, key=lambda k: (k != "clip_fraction", k))
        names = ["all" if k == "clip_fraction" else k.split("/", 1)[1] for k in keys]
        lines += [f"### {task}", "", "| method | n | " + " | ".join(names) + " |",
                  "|---|---|" + "---|" * len(keys)]
        for m in [m for m in order if any(r["method"] == m for r in rs)]:
            mr = [r for r in rs if r["method"] == m]
            cells = []
            for k in keys:
                vals = [r["clip_fraction"][k] for r in mr if k in r["clip_fraction"]]
                cells.append(f"{statistics.fmean(v['mean'] for v in vals):.3f} / "
                             f"{statistics.fmean(v['final'] for v in vals):.3f}" if vals else "–")
            lines.append(f"| {m} | {len(mr)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def build_report(results: str | Path, out: str | Path | None = None) -> Path:
    results = Path(results)
    manifest, rows = load_summaries(results)
    fig_dir = results / "figures"
    fig_dir.mkdir(exist_ok=True)
    by_task: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_task[r["task"]].append(r)
    method_order = _ordered({r["method"] for r in rows})
    lines = [
        f"# Benchmark report: suite `{manifest['suite']}`, scale `{manifest['scale']}`",
        "",
        f"- command: `{manifest.get('command', '')}`",
        f"- commit: `{manifest.get('commit', 'unknown')}`"
        + "".join(f", resumed at `{r['commit']}`" + (f" with `{r['command']}`" if r.get("command") else "")
                  + (f" on {r['machine'].get('cpu_model', r['machine'])}" if r.get("machine") else "")
                  for r in manifest.get("resumed", [])),
        f"- machine: {manifest.get('machine', {})}",
        *_commit_lines(rows),
        *_version_lines(manifest, rows),
        f"- runs: {sum(r['status'] == 'ok' for r in rows)} finished, "
        f"{sum(r['status'] != 'ok' for r in rows)} crashed, over {len(by_task)} tasks",
        "",
        "Definitions: see the docstring of `benchmarks/report.py` (final return = mean of the last "
        "100 training episodes; final-phase std = std of per-iteration returns over the last 20% of "
        "training; convergence = first step reaching 90% of the way from the initial return to the "
        "baseline's median final return, and staying within 10% of it).",
        "",
    ]
    task_stats = {t: TaskStats(t, rs) for t, rs in by_task.items()}
    norm_scores: dict[str, dict[str, list[float]]] = defaultdict(dict)
    claims: list[tuple[str, str, str, str, str]] = []
    lines += ["## Table III, measured", ""]
    for task, ts in task_stats.items():
        methods = [m for m in method_order if m in ts.by_method]
        dg = _digits(ts.r_low, ts.r_ref)
        lines += [f"### {task}", "",
                  f"Convergence threshold: {_fmt(ts.threshold, dg)} (initial {_fmt(ts.r_low, dg)}, "
                  f"baseline median final {_fmt(ts.r_ref, dg)}).", "",
                  "| method | n | final return (mean ± std over seeds) | final-phase std | "
                  "convergence step (median, converged/n) | steps/s | time vs baseline | "
                  "threshold rule's share of time (in-run) |",
                  "|---|---|---|---|---|---|---|---|"]
        base_rows = {m: ts.method_row(m) for m in methods}
        for m in methods:
            row = base_rows[m]
            base = base_rows.get(_baseline(m) or "", None)
            overhead = "–"
            if base and base["sps"] and row["sps"]:
                overhead = f"{(base['sps'] / row['sps'] - 1) * 100:+.1f}%"
            lines.append(
                f"| {m} | {row['n']} | {_fmt(row['final_mean'], dg)} ± {_fmt(row['final_std'], dg)} | "
                f"{_fmt(row['phase_std'], dg)} | {_steps(row['conv_median'])} ({row['conv_reached']}/{row['n']}) | "
                f"{_fmt(row['sps'], 0)} | {overhead} | {_share(row['share'])} |")
            norm_scores[m][task] = [ts.norm(f) for f in row["finals"]]
        for cr in ts.crashed:
            lines.append(f"| {cr['method']} seed {cr['seed']} | **crashed** | {cr.get('error', '')[:150]} | | | | | |")
        lines += [""]
        for fname in _plot_task(ts, methods, fig_dir):
            lines += [f"![{fname}](figures/{fname})", ""]
        # the paper's claims, task by task, for each method against what it is compared with
        for m, b in comparisons(methods):
            claims += [(c.name, task, m, c.text, c.verdict) for c in _claims(base_rows[m], base_rows[b], b, dg)]

    lines += ["## The paper's claims, one row per task and comparison", "",
              "| claim | task | method | measured | verdict |", "|---|---|---|---|---|"]
    lines += [f"| {c} | {t} | {m} | {x} | {v} |" for c, t, m, x, v in claims]
    lines += ["", "Verdicts: *win* = the claim holds at the paper's size; *partial* = same direction, "
              "smaller effect; *tie* = no significant difference at this n; *loss* = the opposite; "
              "*inconclusive* = the measurement cannot tell.", ""]

    lines += _threshold_dynamics(by_task, method_order)
    lines += _clip_binding(by_task, method_order)
    lines += ["## Aggregates over tasks (normalised scores)", ""]
    lines += _aggregate_table(task_stats, norm_scores, method_order)
    prof = _profile_figure(norm_scores, fig_dir)
    lines += ["", f"![performance profiles](figures/{prof})", ""]
    lines += _pooled_claims(task_stats, method_order)
    out_path = Path(out) if out else results / "report.md"
    out_path.write_text("\n".join(lines) + "\n")
    return out_path
