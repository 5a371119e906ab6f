"""``DIR/report.md`` of ``ppobr compare``, from the run summaries alone (so it regenerates, and a
resumed comparison writes the same report).

Per env, each schedule against the first (the baseline), on three measures, each with a
two-sided Mann-Whitney U test over the seeds:

* **final return**: the smoothed return at the run's last iteration (higher is better);
* **convergence step**: the first env step at which the smoothed return reaches 90% of the way
  from the baseline's mean initial return to its median final return and stays there
  (:func:`ppobr.experiments.stats.convergence_step`); a run that never gets there counts as its
  whole budget (lower is better);
* **variance**: the detrended std of the per-iteration return over the last 20% of iterations,
  the fluctuation around its least-squares line (lower is better).

With several envs, a pooled row per schedule: the final returns normalised per env on the
baseline's scale (:class:`ppobr.experiments.stats.ReturnScale`), paired by (env, seed), with a
Wilcoxon signed-rank test. Every p is shown raw and Holm-adjusted over the report's whole family.
The verdict is *win* / *loss* when the adjusted p is below 0.05, *tie* when it is not, and
*inconclusive* when too few seeds let the test reach p < 0.05 at all. A power line per env says
what difference the seeds can find.
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ppobr.experiments import stats

__all__ = ["build_compare_report", "MeasureTest"]

ALPHA = 0.05
POWER_REPS = 2000
MEASURES = (("final return", True), ("convergence step", False), ("variance", False))
"""(measure, higher is better)."""


@dataclass
class MeasureTest:
    """One schedule against the baseline on one measure of one env (or pooled)."""

    env: str
    method: str
    measure: str
    x: list[float]
    y: list[float]
    higher_is_better: bool
    p: float | None = None
    why: str = ""
    test: str = "Mann-Whitney"
    p_adj: float | None = None

    @property
    def better(self) -> bool:
        centre = statistics.median if self.measure == "convergence step" else statistics.fmean
        d = centre(self.x) - centre(self.y)
        return d > 0 if self.higher_is_better else d < 0

    @property
    def verdict(self) -> str:
        if self.p is None:
            return "inconclusive"
        if self.p_adj is None or self.p_adj >= ALPHA:
            return "tie"
        return "win" if self.better else "loss"


def _load(out: Path, envs: list[str], methods: list[str], seeds: list[int]) -> dict[str, dict[str, list[dict]]]:
    """env -> method -> summaries of the seeds asked for (finished or crashed), seed order."""
    got: dict[str, dict[str, list[dict]]] = {}
    for env in envs:
        for m in methods:
            runs = []
            for seed in seeds:
                path = out / "summaries" / f"{env}__{m}__seed{seed}.json"
                if path.is_file():
                    runs.append(json.loads(path.read_text()))
            got.setdefault(env, {})[m] = runs
    return got


def _ok(runs: list[dict]) -> list[dict]:
    return [r for r in runs if r.get("status") == "ok" and r.get("final_return") is not None]


def _measures(runs: list[dict], scale: stats.ReturnScale) -> dict[str, list[float]]:
    conv = [stats.convergence_step(r["curve"], scale.threshold) for r in runs]
    return {"final return": [r["final_return"] for r in runs],
            "convergence step": [c if c is not None else float(r["global_step"]) for c, r in zip(conv, runs)],
            "converged": [float(c is not None) for c in conv],
            "variance": [r["final_phase_detrended_std"] for r in runs]}


def _fmt(x: float | None, digits: int = 1) -> str:
    return "–" if x is None or x != x else f"{x:,.{digits}f}"


def _p(p: float | None) -> str:
    return "–" if p is None else ("<0.001" if p < 0.001 else f"{p:.3f}")


def _steps(x: float) -> str:
    return f"{x:,.0f}"


def _env_table(env: str, methods: list[tuple[str, str]], ok: dict[str, list[dict]],
               meas: dict[str, dict[str, list[float]]]) -> list[str]:
    lines = ["| schedule | runs | final return (mean ± std) | IQM [95% CI] | converged | convergence step "
             "(median) | variance (detrended std, mean) |", "|---|---|---|---|---|---|---|"]
    for name, spec in methods:
        runs = ok[name]
        if not runs:
            lines.append(f"| `{spec}` | 0 | – | – | – | – | – |")
            continue
        v = meas[name]
        fin = v["final return"]
        std = statistics.stdev(fin) if len(fin) > 1 else None
        point, lo, hi = stats.stratified_bootstrap_ci({env: fin})
        lines.append(f"| `{spec}` | {len(runs)} | {_fmt(statistics.fmean(fin))} ± {_fmt(std)} | {_fmt(point)} "
                     f"[{_fmt(lo)}, {_fmt(hi)}] | {int(sum(v['converged']))}/{len(runs)} | "
                     f"{_steps(statistics.median(v['convergence step']))} | "
                     f"{_fmt(statistics.fmean(v['variance']), 2)} |")
    return lines


def _test_rows(tests: list[MeasureTest], specs: dict[str, str], base: str) -> list[str]:
    lines = [f"| schedule vs `{specs[base]}` | measure | schedule | `{specs[base]}` | test | p | Holm p | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for t in tests:
        centre = statistics.median if t.measure == "convergence step" else statistics.fmean
        word = "median" if t.measure == "convergence step" else "mean"
        digits = 0 if t.measure == "convergence step" else (3 if t.env == "pooled" else 2)
        verdict = t.verdict + (f" ({t.why})" if t.why else "")
        x, y = (_fmt(centre(v), digits) if v else "–" for v in (t.x, t.y))
        lines.append(f"| `{specs[t.method]}` | {t.measure} ({word}) | {x} | {y} | {t.test} | {_p(t.p)} | "
                     f"{_p(t.p_adj)} | {verdict} |")
    return lines


def _power_line(n_x: int, n_y: int, seed_std: float | None, family: int) -> str:
    """What the seeds can find: the effect (in seed stds, and in return) found 80% of the time."""
    n = min(n_x, n_y)
    if n < 2:
        return "Power: too few finished runs for any test."
    min_p = stats.mann_whitney_min_p(n, n)
    if min_p >= ALPHA:
        return (f"Power: {n} vs {n} seeds cannot reach p < {ALPHA} whatever the difference (the smallest "
                f"Mann-Whitney p is {min_p:.3f}); run again with more seeds (--seeds 5 or more), which "
                "adds runs without repeating these.")
    rng = np.random.default_rng(0)  # fixed draws: the report regenerates exactly
    d80 = stats.smallest_effect(lambda d: stats.mann_whitney_power(n, d, POWER_REPS, rng))
    strict = ALPHA / max(1, family)
    d80_holm = stats.smallest_effect(lambda d: stats.mann_whitney_power(n, d, POWER_REPS, rng, alpha=strict))

    def said(d: float | None) -> str:
        if d is None:
            return "no difference up to 3 seed stds"
        return f"{d:.2f} seed stds" + (f" (about {d * seed_std:,.1f} in return here)" if seed_std else "")

    return (f"Power: with {n} seeds a side, a Mann-Whitney test at p < {ALPHA} finds a difference in final "
            f"return of {said(d80)} 80% of the time; the smallest p of the Holm family ({family} tests) must "
            f"clear {strict:.4f}, which needs {said(d80_holm)}. The seed std is the baseline's.")


def _figure(env: str, methods: list[tuple[str, str]], ok: dict[str, list[dict]], fig_dir: Path) -> str:
    """``figures/<env>.png``: return (mean ± one std over seeds) and the clip threshold against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(11, 4))
    for name, spec in methods:
        runs = ok[name]
        curves = [dict((float(s), v) for s, v in r["curve"]) for r in runs]
        eps = [_mean_epsilon(r) for r in runs]
        for ax, series in ((ax_r, curves), (ax_e, [e for e in eps if e])):
            steps = sorted(set.intersection(*(set(c) for c in series))) if series else []
            if not steps:
                continue
            vals = np.array([[c[x] for x in steps] for c in series])
            mean, std = vals.mean(0), vals.std(0)
            (line,) = ax.plot(steps, mean, label=f"{spec} ({len(series)} seeds)")
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax_r.set(xlabel="environment steps", ylabel="smoothed training return", title=f"{env}: return")
    ax_e.set(xlabel="environment steps", ylabel="clip threshold epsilon", title=f"{env}: epsilon")
    for ax in (ax_r, ax_e):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig_dir.mkdir(parents=True, exist_ok=True)
    path = fig_dir / f"{env}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return f"figures/{path.name}"


def _mean_epsilon(run: dict[str, Any]) -> dict[float, float]:
    """step -> the run's epsilon (the mean over agents for a multi-agent run with one per agent)."""
    keys = [k for k in run.get("epsilon") or {} if run["epsilon"][k]]
    by_step: dict[float, list[float]] = {}
    for k in keys:
        for s, v in run["epsilon"][k]:
            by_step.setdefault(float(s), []).append(v)
    return {s: statistics.fmean(v) for s, v in by_step.items() if len(v) == len(keys)}


def _pooled_tests(envs: list[str], methods: list[str], ok: dict[str, dict[str, list[dict]]],
                  scales: dict[str, stats.ReturnScale]) -> list[MeasureTest]:
    base = methods[0]
    tests = []
    for m in methods[1:]:
        xs, ys = [], []
        for env in envs:
            theirs = {r["seed"]: scales[env].norm(r["final_return"]) for r in ok[env][base]}
            for r in ok[env][m]:
                if r["seed"] in theirs:
                    xs.append(scales[env].norm(r["final_return"]))
                    ys.append(theirs[r["seed"]])
        p, n = stats.paired_wilcoxon(xs, ys) if xs else (None, 0)
        why = "" if p is not None else f"{n} (env, seed) pairs that differ; the test needs 6"
        tests.append(MeasureTest("pooled", m, "final return", xs, ys, True, p, why, "Wilcoxon, paired"))
    return tests


def build_compare_report(out: str | Path, envs: list[str], methods: list[tuple[str, str]],
                         seeds: list[int]) -> Path:
    """Write ``out/report.md`` and ``out/figures/`` for the runs of ``envs`` x ``methods``
    (``[(name, spec), ...]``, the first the baseline) x ``seeds``. Returns the report's path."""
    out = Path(out)
    names = [n for n, _ in methods]
    runs = _load(out, envs, names, seeds)
    ok = {env: {m: _ok(runs[env][m]) for m in names} for env in envs}
    scales = {env: stats.ReturnScale.of([r.get("initial_return") for r in ok[env][names[0]]],
                                        [r["final_return"] for r in ok[env][names[0]]]) for env in envs}
    meas = {env: {m: _measures(ok[env][m], scales[env]) for m in names} for env in envs}
    tests: dict[str, list[MeasureTest]] = {}
    for env in envs:
        tests[env] = []
        for m in names[1:]:
            for measure, higher in MEASURES:
                x, y = meas[env][m][measure], meas[env][names[0]][measure]
                p, why = stats.mann_whitney_test(x, y, ALPHA)
                tests[env].append(MeasureTest(env, m, measure, x, y, higher, p, why))
    pooled = _pooled_tests(envs, names, ok, scales) if len(envs) > 1 else []
    family = [t for env in envs for t in tests[env]] + pooled
    for t, q in zip(family, stats.holm([t.p for t in family])):
        t.p_adj = q
    n_tests = sum(t.p is not None for t in family)
    return _write(out, envs, methods, seeds, runs, ok, meas, tests, pooled, scales, n_tests)


def _write(out: Path, envs: list[str], methods: list[tuple[str, str]], seeds: list[int],
           runs: dict, ok: dict, meas: dict, tests: dict, pooled: list[MeasureTest],
           scales: dict[str, stats.ReturnScale], n_tests: int) -> Path:
    names, specs = [n for n, _ in methods], dict(methods)
    settings_file = out / "compare.json"
    settings = json.loads(settings_file.read_text()) if settings_file.is_file() else {}
    base = names[0]
    lines = ["# ppobr compare", "",
             f"Schedules {', '.join(f'`{s}`' for _, s in methods)} (each against `{specs[base]}`), "
             f"seeds {seeds[0]}-{seeds[-1]}, on {', '.join(f'`{e}`' for e in envs)}; "
             f"trainer `ppobr {settings.get('trainer', 'train')}`, "
             f"total timesteps {settings.get('total_timesteps') or 'the preset'}"
             + (f", every run with `{' '.join(settings['passthrough'])}`" if settings.get("passthrough") else "")
             + ".", "",
             f"Tests: two-sided Mann-Whitney U over seeds per env (pooled: Wilcoxon signed-rank, paired by env "
             f"and seed, on returns normalised per env by `{specs[base]}`'s scale); p raw and Holm-adjusted over "
             f"the {n_tests} tests that ran; win / loss at Holm p < {ALPHA}, tie above, inconclusive where the seeds "
             "cannot reach p < 0.05. Convergence: 90% of the way from the baseline's start to its median final "
             "return, for good (never there: the budget). Variance: detrended std of the return over the last "
             "20% of iterations."]
    if pooled:
        lines += ["", "## Pooled over envs", "", *_test_rows(pooled, specs, base)]
    for env in envs:
        crashed = sum(len(runs[env][m]) - len(ok[env][m]) for m in names)
        missing = sum(len(seeds) - len(runs[env][m]) for m in names)
        sc = scales[env]
        lines += ["", f"## {env}", "", *_env_table(env, methods, ok[env], meas[env]), "",
                  *_test_rows(tests[env], specs, base), ""]
        finals = meas[env][base]["final return"]
        lines.append(_power_line(len(finals), min(len(ok[env][m]) for m in names),
                                 statistics.stdev(finals) if len(finals) > 1 else None, n_tests))
        lines += ["", f"Scale (`{specs[base]}`'s runs): initial {_fmt(sc.low)}, median final {_fmt(sc.ref)}; "
                      f"convergence threshold {_fmt(sc.threshold)}."]
        if crashed or missing:
            lines += ["", f"Not counted: {crashed} crashed and {missing} not run (see summaries/)."]
        if any(ok[env][m] for m in names):
            lines += ["", f"![{env}]({_figure(env, methods, ok[env], out / 'figures')})"]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
