"""``python -m benchmarks report RESULTS``: the Markdown report, section by section, from the
analysis (:func:`benchmarks.report.tests.analyse`) and its figures."""

from __future__ import annotations

import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

from benchmarks.report.figures import _plot_task, _profile_figure
from benchmarks.report.formats import _binding_label, _digits, _fmt, _pv, _sample_share, _share, _steps
from benchmarks.report.links import runs_cell, runs_lines
from benchmarks.report.load import _baseline
from benchmarks.report.measures import _POOLED_HOW, TaskStats, _sd, best_constant, detrended_of
from benchmarks.report.summary import _aggregate_table
from benchmarks.report.tests import ALPHA, Analysis, BestConstantTest, PooledTest, Test, analyse
from benchmarks.suites import CONSTANT_GRID
from ppobr.experiments import stats

PAPER_TABLE3 = {"CartPole": (195.0, 200.0), "LunarLander": (180.0, 230.0), "Hopper": (2200.0, 2600.0),
                "HalfCheetah": (2500.0, 3000.0), "Walker2d": (2100.0, 2450.0), "Humanoid": (1600.0, 2100.0),
                "Pong": (18.2, 20.1)}
"""The PPO-BR paper's Table III (PPO, PPO-BR), by env family: its claimed gain in our seed stds."""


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
             "| effect | P(better) | test | p | p (Holm) | verdict | runs |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in pooled:
        test = f"{t.test} (n={t.n_pairs})" if t.test == "Wilcoxon" else t.test
        if t.p is None:
            test = f"n={t.n_pairs} too small"
        lines.append(f"| {t.claim} | {t.method} vs {t.baseline} | {t.tasks} | {t.runs} | {t.method_iqm} | "
                     f"{t.base_iqm} | {t.cell} | {t.poi:.2f} | {test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict} | "
                     f"{runs_cell((None, t.method), (None, t.baseline))} |")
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
             "(runs) | difference | test | p | p (Holm) | verdict | runs |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in tests:
        if t.scope != "pooled":
            lines.append(f"| {t.scope} | {t.grid} | {t.best} | {t.method} | {t.text} | {t.cell} | "
                         f"{t.test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict}"
                         + (f" ({t.why})" if t.why else "")
                         + f" | {runs_cell((t.scope, t.method), (t.scope, t.best))} |")
    pooled = [t for t in tests if t.scope == "pooled"]
    if pooled:
        lines += ["", "| rule | tasks | runs | rule: IQM [95% CI] | best constant per task: IQM [95% CI] | "
                  "effect | P(better) | test | p | p (Holm) | verdict | runs |", "|---" * 12 + "|"]
        for t in pooled:
            test = f"Wilcoxon (n={t.n_pairs})" if t.p is not None else f"n={t.n_pairs} too small"
            lines.append(f"| {t.method} | {t.tasks} | {t.runs} | {t.method_iqm} | {t.base_iqm} | {t.cell} | "
                         f"{t.poi:.2f} | {test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict} | "
                         f"{runs_cell((None, t.method), *(tuple(b.split(': ', 1)) for b in t.best.split(', ')))} |")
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
             "Definitions: the docstring of `benchmarks/report/measures.py`. In short: *std* over seeds is the "
             "sample std (ddof 1); *raw* final-phase std = std of the per-iteration mean return over "
             "the last 20% of iterations; *detrended* = the RMS residual of the same iterations around "
             "a least-squares line (the 2.3x claim is judged on it); convergence = first step reaching "
             "90% of the way from R_low to R_ref and staying within 10% of it, unconverged runs at the "
             "budget; every verdict from a test, Holm-adjusted over this report's family.", "",
             "| task | final return is | scale method | runs | R_low (mean initial) | R_ref (median final) "
             "| convergence threshold | runs |", "|---|---|---|---|---|---|---|---|"]
    for task, ts in a.task_stats.items():
        dg = _digits(ts.r_low, ts.r_ref)
        how = "; ".join(what.get(k, k) for k in sorted(keys.get(task, ()))) or "–"
        lines.append(f"| {task} | {how} | {ts.scale_from} | {len(ts.by_method.get(ts.scale_from or '', []))} | "
                     f"{_fmt(ts.r_low, dg)} | {_fmt(ts.r_ref, dg)} | {_fmt(ts.threshold, dg)} | "
                     f"{runs_cell((task, ts.scale_from)) if ts.scale_from else '–'} |")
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
             "| task | method vs baseline | seeds | registered | claim | measured | test | p | p (Holm) | verdict "
             "| runs |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for rt, got in a.retests:
        done = [r for r in a.held_out if r["task"] == rt["task"] and r["status"] == "ok"
                and r.get("final_return") is not None]
        have = {r["seed"] for r in done if r["method"] == rt["method"]}
        base = {r["seed"] for r in done if r["method"] == rt["versus"]}
        seeds = f"{min(rt['seeds'])}–{max(rt['seeds'])} ({len(have)} vs {len(base)} of {len(rt['seeds'])} in)"
        for t in got:
            lines.append(f"| {rt['task']} | {t.method} vs {t.baseline} | {seeds} | {rt['registered']} | {t.claim} | "
                         f"{t.text} | {t.test} | {_pv(t.p)} | {_pv(t.p_adj)} | {t.verdict}"
                         + (f" ({t.why})" if t.why else "")
                         + f" | {runs_cell((rt['task'], t.method), (rt['task'], t.baseline))} |")
        if not got:
            lines.append(f"| {rt['task']} | {rt['method']} vs {rt['versus']} | {seeds} | {rt['registered']} | "
                         f"{', '.join(rt['claims'])} | not all of its runs are in yet | – | – | – | inconclusive | "
                         f"{runs_cell((rt['task'], rt['method']), (rt['task'], rt['versus']))} |")
    return lines + [""]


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
             "| # | time | commit | command | machine (where the CPU changed) | record |", "|---|---|---|---|---|---|"]
    for i, r in enumerate(rows, 1):
        machine = r["machine"].get("cpu_model", r["machine"]) if r.get("machine") else ""
        command = f"`{r['command']}`" if r.get("command") else ""
        lines.append(f"| {i} | {r.get('time', '')} | `{r['commit'][:12]}` | {command} | {machine} | "
                     "[suite.json](suite.json) |")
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
                  "epsilon range | jump rate |" + extra_head + " runs |",
                  "|---|---|---|---|---|---|" + extra_rule + "---|"]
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
                         + (_rho_cells(mr) if rho_cols else "") + f" {runs_cell((task, m))} |")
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
             "run / over its last 20%, averaged over seeds; per agent where the trainer logs it."
             + (" *dual-clip floor*: the share of samples whose objective dual-clip's floor c A bounds "
                "(a ratio above c on a negative advantage)."
                if any("dual_clip_fraction" in r["clip_fraction"] for rs in ok.values() for r in rs) else ""), ""]
    for task, rs in ok.items():
        if not rs:
            continue
        keys = sorted({k for r in rs for k in r["clip_fraction"]}, key=lambda k: (k != "clip_fraction", k))
        names = [_binding_label(k, "all") for k in keys]
        lines += [f"### {task}", "", "| method | n | " + " | ".join(names) + " | runs |",
                  "|---|---|" + "---|" * (len(keys) + 1)]
        for m in [m for m in order if any(r["method"] == m for r in rs)]:
            mr = [r for r in rs if r["method"] == m]
            cells = []
            for k in keys:
                vals = [r["clip_fraction"][k] for r in mr if k in r["clip_fraction"]]
                cells.append(f"{_sample_share(statistics.fmean(v['mean'] for v in vals))} / "
                             f"{_sample_share(statistics.fmean(v['final'] for v in vals))}" if vals else "–")
            lines.append(f"| {m} | {len(mr)} | " + " | ".join(cells) + f" | {runs_cell((task, m))} |")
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
                  "| steps/s | time vs baseline | threshold rule's share of time (in-run) | runs |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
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
                f"{_fmt(row['sps'], 0)} | {overhead} | {_share(row['share'])} | {runs_cell((task, m))} |")
            norm_scores[m][task] = [ts.norm(f) for f in row["finals"]]
        for cr in ts.crashed:
            lines.append(f"| {cr['method']} seed {cr['seed']} | **crashed** | {cr.get('error', '')[:150]} "
                         f"| | | | | | | {runs_cell((task, cr['method']))} |")
        if any(base_rows[m]["detr_estimated"] for m in methods):
            lines += ["", "\\* estimated from the summaries (raw std and the smoothed curve's slope), "
                      "not recorded by the run."]
        lines += [""]
        for fname in _plot_task(ts, methods, fig_dir):
            lines += [f"![{fname}](figures/{fname})", ""]

    lines += ["## The paper's claims, one row per task and comparison", "",
              "| claim | task | method | measured | test | p | p (Holm) | verdict | runs |",
              "|---|---|---|---|---|---|---|---|---|"]
    for t in a.tests:
        if isinstance(t, PooledTest):
            continue
        lines.append(f"| {t.claim} | {t.scope} | {t.method} | {t.text} | {t.test} | {_pv(t.p)} | "
                     f"{_pv(t.p_adj)} | {t.verdict}" + (f" ({t.why})" if t.why else "")
                     + f" | {runs_cell((t.scope, t.method), (t.scope, t.baseline))} |")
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
    lines += _aggregate_table(task_stats, norm_scores, method_order, links=True)
    prof = _profile_figure(norm_scores, fig_dir)
    lines += ["", f"![performance profiles](figures/{prof})", ""]
    lines += _pooled_lines(a.tests)
    lines += _best_constant_lines(a)
    lines += _invocation_lines(manifest)
    lines += runs_lines(rows)
    out_path = Path(out) if out else results / "report.md"
    out_path.write_text("\n".join(lines) + "\n")
    return out_path
