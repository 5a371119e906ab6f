"""The benchmark suite: the paper suite at smoke scale end to end, statistics, bad input."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks import suites
from benchmarks.report import build_report
from benchmarks.runner import ResultsMismatchError, run_specs
from ppobr.experiments import stats

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
# every single-agent method but the reference against PPO, and the methods that widen the clip
# early also against the wide constant clip: written out, so a change to Method.versus shows here
GYM_COMPARISONS = ("ppo-wide vs ppo", "ppobr-plateau vs ppo", "ppobr-plateau vs ppo-wide",
                   "ppobr-progress vs ppo", "ppobr-progress vs ppo-wide", "entropy-only vs ppo",
                   "entropy-only vs ppo-wide", "reward-only vs ppo", "anneal vs ppo", "kl-ppo vs ppo")


@pytest.mark.smoke
def test_paper_suite_smoke_runs_and_reports(tmp_path):
    results = tmp_path / "res"
    cmd = [sys.executable, "-m", "benchmarks", "run", "--suite", "paper", "--scale", "smoke",
           "--results", str(results), "--jobs", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=1500)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    summaries = [json.loads(p.read_text()) for p in (results / "summaries").glob("*.json")]
    expected = len(suites.SUITES["paper"].tasks) * len(suites.SUITES["paper"].methods["gym"])
    assert len(summaries) == expected and all(s["status"] == "ok" for s in summaries)
    report = (results / "report.md").read_text()
    for task in suites.SUITES["paper"].tasks:
        assert f"### {task}" in report
        assert (results / "figures" / f"{task}_curves.png").is_file()
        # clip fraction over training (the 64-step Pong smoke runs end no episode, so they have
        # no final return and the report draws only their empty curves)
        if task != "Pong":
            assert (results / "figures" / f"{task}_clip_fraction.png").is_file()
    assert "## The paper's claims" in report and "29.1% faster convergence" in report
    assert "IQM" in report and (results / "figures" / "performance_profiles.png").is_file()
    # the manifest and the report say which package versions and env ids the runs used
    manifest = json.loads((results / "suite.json").read_text())
    for pkg in ("torch", "gymnasium", "mujoco", "pettingzoo", "mpe2", "ale-py", "trl", "transformers"):
        assert pkg in manifest["packages"]
    assert manifest["packages"]["gymnasium"] and f"gymnasium {manifest['packages']['gymnasium']}" in report
    assert all(s["env"] for s in summaries) and "Hopper-v5 = `Hopper-v5`" in report
    table = subprocess.run([sys.executable, "-m", "benchmarks", "summary", str(results)],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert table.returncode == 0, table.stderr[-2000:]
    rows = [ln for ln in table.stdout.splitlines() if ln.startswith("| paper / smoke |")]
    # Pong's smoke runs (64 steps) end no episode: one row says so instead of dropping the task
    n_methods = len(suites.SUITES["paper"].methods["gym"])
    assert [ln for ln in rows if "| Pong |" in ln] == [
        f"| paper / smoke | Pong | 64 | {n_methods} of {n_methods} runs | without a result: 0 crashed, "
        f"{n_methods} finished no episode | – | – | – | – | – | – |"]
    others = [t for t in suites.SUITES["paper"].tasks if t != "Pong"]
    for task in others:  # one row per task and comparison that the methods declare
        for variant in GYM_COMPARISONS:
            assert sum(f"| {task} |" in ln and f"| 1 vs 1 | {variant} |" in ln for ln in rows) == 1
    assert len(rows) == len(GYM_COMPARISONS) * len(others) + 1
    # every run timed its threshold rule, so each row's overhead is the in-run figure
    overhead_cells = [ln.split(" | ")[-2] for ln in rows if "| Pong |" not in ln]
    assert all(c.endswith("%") and c[0] in "+-" for c in overhead_cells), overhead_cells
    assert all(s.get("schedule_share") is not None and 0 <= s["schedule_share"] < 1 for s in summaries)
    assert "Pooled over the 6 gym tasks" in table.stdout and "| anneal | 6 | 6 |" in table.stdout
    # finished runs are skipped the second time
    again = subprocess.run(cmd + ["--no-report"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert f"{expected} runs already finished, 0 to run in 0 processes" in again.stdout


def test_crashed_runs_are_reported_not_dropped(tmp_path):
    good = suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo"])[0]
    bad_task = suites.Task("Broken-v0", "gym", "NoSuchEnv-v0", {"smoke": 512}, {"smoke": 1},
                           smoke_args=good.task.smoke_args)
    bad = suites.RunSpec("control", "smoke", bad_task, good.method, 1)
    out = run_specs([good, bad], tmp_path / "r", jobs=2)
    status = {s["task"]: s["status"] for s in out}
    assert status == {"CartPole-v1": "ok", "Broken-v0": "crashed"}
    crashed = next(s for s in out if s["task"] == "Broken-v0")
    assert "NoSuchEnv-v0" in crashed["error"]
    text = build_report(tmp_path / "r").read_text()
    assert "**crashed**" in text and "Broken-v0" in text
    assert "1 crashed" in text


def test_results_dir_of_another_suite_is_refused(tmp_path):
    spec = suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo"])[0]
    run_specs([spec], tmp_path / "r")
    other = suites.expand("learning", "smoke", tasks=["CartPole-v1"], methods=["ppo"])[0]
    with pytest.raises(ResultsMismatchError, match="another --results"):
        run_specs([other], tmp_path / "r")


def test_lm_task_smoke_runs_with_its_task_settings(tmp_path):
    pytest.importorskip("trl")
    specs = suites.expand("lm", "smoke", tasks=["lm-arith-cold"], methods=["ppobr-ppo-token", "grpo-ppobr"])
    out = run_specs(specs, tmp_path / "r", jobs=2)
    assert [s["status"] for s in out] == ["ok", "ok"], [s.get("error") for s in out]
    for s in out:
        run_dir = tmp_path / "r" / "runs" / "lm-arith-cold" / s["method"] / "seed1"
        cfg = json.loads((run_dir / "config.json").read_text())
        assert (cfg["warmup_steps"], cfg["temperature"], cfg["iterations"]) == (500, 1.0, 2)
        rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        assert len(rows) == 2 and all(0.0 <= r["episode_return_mean"] <= 1.0 for r in rows)
        assert all(r["epsilon"] is not None for r in rows)
    assert "### lm-arith-cold" in build_report(tmp_path / "r").read_text()


@pytest.mark.parametrize("kwargs, needle", [
    ({"warmup_steps": -1}, "--warmup-steps=-1"),
    ({"temperature": 0.0}, "--temperature=0.0"),
    ({"temperature": float("nan")}, "--temperature=nan"),
    ({"grpo_epochs": 0}, "--grpo-epochs=0"),
    ({"grpo_minibatches": 3}, "--grpo-minibatches=3"),
])
def test_lm_task_bad_settings_are_clear_errors(tmp_path, kwargs, needle):
    from benchmarks import lm_task

    with pytest.raises(ValueError, match=re.escape(needle)):
        lm_task.run("grpo", 2, 1, str(tmp_path / "x"), **kwargs)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("args, needle", [
    (["run", "--suite", "nope"], "unknown suite 'nope'"),
    (["run", "--suite", "paper", "--tasks", "Pongg"], "unknown task 'Pongg'"),
    (["run", "--suite", "paper", "--methods", "ppo-br"], "unknown method 'ppo-br'"),
    (["run", "--suite", "paper", "--scale", "huge"], "unknown scale 'huge'"),
    (["report", "/nonexistent/results"], "not a benchmark results directory"),
])
def test_bad_names_are_clear_errors(args, needle):
    res = subprocess.run([sys.executable, "-m", "benchmarks", *args], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr


def test_iqm_and_bootstrap():
    assert stats.iqm([1, 2, 3, 4]) == pytest.approx(2.5)
    assert stats.iqm([0, 1, 2, 3, 100, -100, 4, 5]) == pytest.approx(2.5)
    from scipy.stats import trim_mean

    x = np.random.default_rng(0).normal(size=13)
    assert stats.iqm(x) == pytest.approx(trim_mean(x, 0.25), rel=0.2)
    point, lo, hi = stats.stratified_bootstrap_ci({"a": [1, 2, 3], "b": [4, 5, 6]})
    assert lo <= point <= hi


@pytest.mark.parametrize("stat", [stats.iqm, np.median])
def test_the_bootstrap_is_the_resample_at_a_time_definition(stat):
    # all resamples drawn at once give exactly what one resample at a time (within each task,
    # tasks of different sizes, then pooled) gives from the same seed
    rng = np.random.default_rng(3)
    scores = {"a": list(rng.normal(size=7)), "b": list(rng.normal(size=3) * 100), "c": [], "d": [2.5]}
    tasks = [np.asarray(v, float) for v in scores.values() if len(v)]
    draw = np.random.default_rng(11)
    boots = [stat(np.concatenate([t[draw.integers(0, len(t), len(t))] for t in tasks])) for _ in range(300)]
    want = (stat(np.concatenate(tasks)), np.quantile(boots, 0.05), np.quantile(boots, 0.95))
    assert stats.stratified_bootstrap_ci(scores, stat=stat, reps=300, alpha=0.1, seed=11) == want


def test_probability_of_improvement_and_profiles():
    assert stats.probability_of_improvement({"t": [2, 3]}, {"t": [0, 1]}) == 1.0
    assert stats.probability_of_improvement({"t": [1]}, {"t": [1]}) == 0.5
    assert stats.probability_of_improvement({"t": [0], "u": [5]}, {"t": [1], "u": [1]}) == 0.5
    assert stats.performance_profile([0.1, 0.5, 0.9], [0.0, 0.5, 1.0]) == [1.0, pytest.approx(1 / 3), 0.0]


def test_convergence_step_requires_staying_near_the_threshold():
    curve = [[0, 0], [10, 95], [20, 40], [30, 92], [40, 100]]
    assert stats.convergence_step(curve, 90) == 30  # the early spike to 95 falls back to 40
    assert stats.convergence_step(curve, 200) is None


def _row_runs(task, method, finals, conv_at=300, phase=1.0, share=1e-5, budget=1000, start=0):
    return [_fake_run(task, method, start + i + 1, f, conv_at, phase, share, budget) for i, f in enumerate(finals)]


def _tests(runs, method="ppobr-plateau", base="ppo"):
    from benchmarks.report import TaskStats, adjust, task_tests

    got = task_tests(TaskStats("T", runs), method, base, 1)
    adjust(got)
    return {t.claim: t for t in got}


def test_every_verdict_comes_from_a_test_and_too_few_runs_is_inconclusive():
    from benchmarks.report import CONVERGENCE, OVERHEAD, RETURN, VARIANCE

    # 3 against 3 can never reach p < 0.05 (the smallest p is 0.1): no test, inconclusive
    few = _tests(_row_runs("T", "ppo", [1, 2, 3], 800, 3.0) + _row_runs("T", "ppobr-plateau", [10, 11, 12], 300, 1.0))
    for claim in (RETURN, VARIANCE, CONVERGENCE):
        assert few[claim].p is None and few[claim].verdict == "inconclusive", claim
        assert "smallest attainable p is 0.100" in few[claim].why
    # equal runs: a test ran and found nothing, which is a tie
    same = _tests(_row_runs("T", "ppo", [1, 2, 3, 4, 5]) + _row_runs("T", "ppobr-plateau", [1, 2, 3, 4, 5]))
    assert same[RETURN].p is not None and same[RETURN].verdict == "tie"
    # separated on every claim, in the method's favour and against it
    better = _tests(_row_runs("T", "ppo", [1, 2, 3, 4, 5], 800, 3.0, share=1e-5)
                    + [dict(r, final_phase_std=1.0 + r["seed"] / 100)
                       for r in _row_runs("T", "ppobr-plateau", [10, 11, 12, 13, 14], 300, 1.0, share=2e-5)])
    assert {c: t.verdict for c, t in better.items()} == {RETURN: "win", VARIANCE: "win", CONVERGENCE: "win",
                                                        OVERHEAD: "win"}
    assert better[RETURN].p == pytest.approx(0.00794, abs=1e-5)  # 5 vs 5, complete separation
    small_gain = _tests(_row_runs("T", "ppo", [10] * 5, 800, 1.5)
                        + _row_runs("T", "ppobr-plateau", [10] * 5, 700, 1.0))
    assert small_gain[VARIANCE].verdict == small_gain[CONVERGENCE].verdict == "partial"  # 1.5x, 12.5%
    worse = _tests(_row_runs("T", "ppo", [10, 11, 12, 13, 14], 300, 1.0)
                   + _row_runs("T", "ppobr-plateau", [1, 2, 3, 4, 5], 800, 3.0))
    assert worse[RETURN].verdict == worse[VARIANCE].verdict == worse[CONVERGENCE].verdict == "loss"


def test_a_verdict_needs_the_holm_adjusted_p():
    from benchmarks.report import RETURN, Test, adjust

    family = [Test(RETURN, "T", "m", "b", "", "", p, better=False) for p in (0.03, 0.2, 0.5, 0.9)]
    adjust(family)
    assert [t.p_adj for t in family] == pytest.approx([0.12, 0.6, 1.0, 1.0])
    assert [t.verdict for t in family] == ["tie"] * 4  # raw 0.03 alone would have read as a loss
    adj = stats.holm([0.01, 0.04, None, 0.03])  # None: no test, not in the family (m = 3)
    assert adj[2] is None and adj[0] == pytest.approx(0.03) and adj[1] == adj[3] == pytest.approx(0.06)
    assert stats.mann_whitney_min_p(3, 3) == pytest.approx(0.1) and stats.mann_whitney_min_p(3, 4) > 0.05
    assert stats.mann_whitney_min_p(4, 4) < 0.05


def test_convergence_counts_unconverged_runs_at_the_budget():
    # 3 of 5 converge early, 2 never: the median is a converged run's step; the test sees 5 values
    from benchmarks.report import CONVERGENCE

    runs = _row_runs("T", "ppo", [10] * 5, 900) + _row_runs("T", "ppobr-plateau", [10, 10, 10], 200) + [
        dict(r, seed=s) for s, r in ((4, _fake_run("T", "ppobr-plateau", 4, 10, None, 1.0)),
                                     (5, _fake_run("T", "ppobr-plateau", 5, 10, None, 1.0)))]
    t = _tests(runs)[CONVERGENCE]
    assert t.cell.startswith("200 (3/5) vs 900 (5/5)") and t.p is not None


def test_the_scale_is_fixed_by_the_reference_whatever_else_the_directory_holds():
    from benchmarks.report import TaskStats

    ppo = _row_runs("T", "ppo", [8, 10, 12], 300)
    alone = TaskStats("T", ppo)
    crowded = TaskStats("T", ppo + _row_runs("T", "ppo-wide", [100, 200, 300], 300)
                        + _row_runs("T", "kl-ppo", [-50], 300))
    for ts in (alone, crowded):
        assert (ts.scale_from, ts.r_low, ts.r_ref, ts.threshold) == ("ppo", 0.0, 10.0, 9.0)
        assert ts.norm(10.0) == 1.0
    # without the reference, the first method in declaration order sets the scale
    other = _row_runs("T", "kl-ppo", [4, 6], 300) + _row_runs("T", "anneal", [1, 2], 300)
    assert TaskStats("T", other).scale_from == "anneal"


def test_std_over_seeds_is_the_sample_std():
    from benchmarks.report import TaskStats

    row = TaskStats("T", _row_runs("T", "ppo", [1.0, 2.0, 3.0])).method_row("ppo")
    assert row["final_std"] == pytest.approx(1.0)  # ddof 1; the population std would be 0.816


def test_detrended_std_removes_the_learning_trend():
    steps = np.arange(100) * 2048.0
    noise = np.tile([1.0, -1.0], 50)
    assert stats.detrended_std(steps, 5.0 + 0.01 * steps + noise) == pytest.approx(1.0, rel=1e-3)
    assert stats.detrended_std(steps, 0.01 * steps) == pytest.approx(0.0, abs=1e-9)
    # a summary without it: the identity raw^2 = slope^2 var(steps) + residual^2, with the slope
    # from the smoothed curve, gives the residual back
    from benchmarks.report import detrended_of

    iters, budget = 500, 500 * 2048
    all_steps = np.arange(1, iters + 1) * 2048.0
    raw = 0.001 * all_steps + np.tile([3.0, -3.0, -3.0, 3.0], iters // 4)  # noise uncorrelated with steps
    tail = slice(-(iters // 5), None)
    summary = {"final_phase_std": float(np.std(raw[tail])), "global_step": budget, "iterations": iters,
               "curve": [[s, 0.001 * s] for s in all_steps[::5]]}
    value, exact = detrended_of(summary)
    assert not exact and value == pytest.approx(3.0, rel=0.02)
    assert detrended_of({**summary, "final_phase_detrended_std": 2.5}) == (2.5, True)


def test_seed_start_gives_fresh_seeds():
    specs = suites.expand("marl-paper", "paper", ["simple_spread"], ["mappo"], 5, seed_start=6)
    assert [s.seed for s in specs] == [6, 7, 8, 9, 10]
    assert suites.expand("marl-paper", "paper", ["simple_spread"], ["mappo"], 2)[-1].seed == 2
    with pytest.raises(ValueError, match="seed_start=0"):
        suites.expand("marl-paper", "paper", ["simple_spread"], ["mappo"], 2, seed_start=0)


def test_a_preregistered_retest_is_held_out_and_tested_alone(tmp_path):
    from benchmarks.report import analyse, build_report

    src = RESULTS / "small-control"
    (tmp_path / "summaries").mkdir()
    (tmp_path / "suite.json").write_text((src / "suite.json").read_text())
    for m in ("ppo", "ppobr-plateau"):
        for p in (src / "summaries").glob(f"CartPole-v1__{m}__seed*.json"):
            (tmp_path / "summaries" / p.name).write_text(p.read_text())
        for seed in (6, 7, 8, 9, 10):  # "fresh" seeds: copies of seed 1 with a shifted return
            run = json.loads((src / "summaries" / f"CartPole-v1__{m}__seed1.json").read_text())
            run.update(seed=seed, final_return=run["final_return"] + seed + (100 if m == "ppo" else 0))
            (tmp_path / "summaries" / f"CartPole-v1__{m}__seed{seed}.json").write_text(json.dumps(run))
    before = analyse(tmp_path)
    (tmp_path / "retests.json").write_text(json.dumps({"tests": [
        {"task": "CartPole-v1", "method": "ppobr-plateau", "versus": "ppo", "seeds": [6, 7, 8, 9, 10],
         "claims": ["higher final return (Table III)"], "registered": "2026-12-18", "why": "test"}]}))
    a = analyse(tmp_path)
    assert len(a.held_out) == 10 and a.task_stats["CartPole-v1"].method_row("ppo")["n"] == 5
    assert before.task_stats["CartPole-v1"].method_row("ppo")["n"] == 10
    (rt, got), = a.retests
    assert len(got) == 1 and got[0].p == pytest.approx(0.00794, abs=1e-5) and got[0].p_adj == got[0].p
    assert got[0].verdict == "loss"
    text = build_report(tmp_path).read_text()
    assert "## Pre-registered re-tests" in text
    assert "| CartPole-v1 | ppobr-plateau vs ppo | 6–10 (5 vs 5 of 5 in) |" in text
    # with a registered run missing, the registered test waits rather than run on fewer seeds
    (tmp_path / "summaries" / "CartPole-v1__ppo__seed10.json").unlink()
    (_, got), = analyse(tmp_path).retests
    assert got[0].p is None and got[0].verdict == "inconclusive" and "1 of 10 registered runs" in got[0].why


def test_the_runner_keeps_each_runs_resolved_config(tmp_path):
    from benchmarks import runner

    spec = suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo"])[0]
    run_dir = runner.run_dir_of(tmp_path, spec)
    assert runner.keep_config(tmp_path, spec) is None  # the run wrote none
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text('{"env": "CartPole-v1", "learning_rate": 0.00025}')
    kept = runner.keep_config(tmp_path, spec)
    assert kept == tmp_path / "configs" / "CartPole-v1__ppo__seed1.json"
    assert json.loads(kept.read_text())["learning_rate"] == 0.00025


def test_ray_backend_runs_a_suite_and_skips_finished_runs(tmp_path):
    pytest.importorskip("ray")
    # a relative --results from another working directory: Ray's workers must still write there
    cmd = [sys.executable, "-m", "benchmarks", "run", "--suite", "control", "--scale", "smoke",
           "--tasks", "CartPole-v1", "--methods", "ppobr-plateau", "--backend", "ray",
           "--results", "res", "--no-report"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": str(ROOT)}
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=900, env=env)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    summary = json.loads((tmp_path / "res" / "summaries" / "CartPole-v1__ppobr-plateau__seed1.json").read_text())
    assert summary["status"] == "ok" and summary["global_step"] == 1024
    assert (tmp_path / "res" / "runs" / "CartPole-v1" / "ppobr-plateau" / "seed1" / "metrics.jsonl").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300, env=env)
    assert "1 runs already finished, 0 to run" in again.stdout


def test_marl_suite_records_the_env_version_each_run_resolved(tmp_path):
    from ppobr.marl.envs import resolve_env_path

    results = tmp_path / "res"
    cmd = [sys.executable, "-m", "benchmarks", "run", "--suite", "marl", "--scale", "smoke",
           "--tasks", "simple_spread", "--methods", "ippo", "--results", str(results), "--jobs", "1"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    (summary,) = [json.loads(p.read_text()) for p in (results / "summaries").glob("*.json")]
    assert summary["status"] == "ok" and summary["env"] == resolve_env_path("mpe2.simple_spread")
    assert f"simple_spread = `{summary['env']}`" in (results / "report.md").read_text()
    # how often the clip binds, per agent, over training: in the summary and drawn in the report
    agents = [k for k in summary["clip_fraction_curve"] if k.startswith("clip_fraction/")]
    assert len(agents) == 3 and all(len(summary["clip_fraction_curve"][k]) > 1 for k in agents)
    assert (results / "figures" / "simple_spread_clip_fraction.png").is_file()
    assert "simple_spread_clip_fraction.png" in (results / "report.md").read_text()


def test_every_method_but_the_reference_gets_claim_rows_against_its_baselines(tmp_path):
    from benchmarks.report import summary_table

    # the committed CartPole runs of every single-agent method, as their own results directory
    src = RESULTS / "small-control"
    (tmp_path / "summaries").mkdir()
    (tmp_path / "suite.json").write_text((src / "suite.json").read_text())
    for p in (src / "summaries").glob("CartPole-v1__*.json"):
        (tmp_path / "summaries" / p.name).write_text(p.read_text())
    rows = [ln.split(" | ")[4] for ln in summary_table([tmp_path]).splitlines()
            if ln.startswith("| control / small | CartPole-v1 |")]
    assert rows == list(GYM_COMPARISONS)


@pytest.mark.parametrize("kwargs, needle", [
    ({"role": "treatment"}, "names the method(s) it is compared against"),
    ({"role": "ablation", "versus": ()}, "names the method(s) it is compared against"),
    ({"role": "winner", "versus": ("ppo",)}, "role='winner'"),
    ({"family": "atari", "role": "baseline"}, "family='atari'"),
    ({"role": "treatment", "versus": ("x",)}, "versus names the method itself"),
])
def test_a_method_states_its_meaning(kwargs, needle):
    fields = {"name": "x", "family": "gym", "args": (), **kwargs}
    with pytest.raises(ValueError, match=re.escape(needle)):
        suites.Method(**fields)


def test_comparisons_stay_inside_a_family_with_one_reference():
    for family in suites.FAMILIES:
        ref = suites.reference(family)
        assert suites.METHODS[ref].role == "baseline" and not suites.METHODS[ref].versus
    other_family = {**suites.GYM_METHODS, "grpo-x": suites.Method("grpo-x", "lm", (), versus=("ppo",))}
    with pytest.raises(ValueError, match="'ppo', which is not a lm method"):
        suites._check_comparisons(other_family)
    two_refs = {**suites.GYM_METHODS, "ppo2": suites.Method("ppo2", "gym", (), role="baseline")}
    with pytest.raises(ValueError, match="exactly one baseline with no versus"):
        suites._check_comparisons(two_refs)


def test_power_of_the_report_tests():
    from benchmarks import power

    rng = np.random.default_rng(0)
    # 3 seeds against 3 can never reach p < 0.05 two-sided (the smallest p is 0.1)
    assert stats.mann_whitney_power(3, 3.0, 200, rng) == 0.0
    # under no effect the tests reject about alpha of the time; power rises with the effect
    assert stats.mann_whitney_power(10, 0.0, 2000, rng) < 0.08
    assert stats.pooled_wilcoxon_power(10, 4, 0.0, 2000, rng) < 0.08
    low, high = stats.mann_whitney_power(10, 0.5, 1000, rng), stats.mann_whitney_power(10, 1.5, 1000, rng)
    assert low < 0.3 < 0.75 < high
    assert stats.pooled_wilcoxon_power(10, 4, 0.75, 1000, rng) > stats.mann_whitney_power(10, 0.75, 1000, rng)
    out = power.table([5, 10], 4, 200)
    assert "| Mann-Whitney, one task | 10 |" in out and "Wilcoxon, 4 tasks pooled" in out


def _fake_run(task, method, seed, final, conv_at, phase_std, share=1e-5, budget=1000):
    """A summary whose smoothed return climbs linearly to ``final`` by ``conv_at`` (None: it
    stays at 0 the whole run, never converging)."""
    steps = range(0, budget + 1, 100)
    curve = [[s, 0.0 if conv_at is None else final * min(1.0, s / conv_at)] for s in steps]
    return {"task": task, "task_kind": "gym", "status": "ok", "method": method, "seed": seed,
            "final_return": final if conv_at is not None else 0.0, "initial_return": 0.0,
            "curve": curve, "final_phase_std": phase_std, "final_phase_detrended_std": phase_std,
            "global_step": budget,
            "steps_per_second": 100.0, "schedule_share": share}


def _pooled(runs):
    from benchmarks.report import TaskStats, adjust, pooled_tests

    got = pooled_tests({t: TaskStats(t, rs) for t, rs in runs.items()}, ["ppo", "ppobr-plateau"])
    adjust(got)
    return {t.claim: t for t in got}


def test_pooled_claims_pool_every_task_and_read_each_claim_in_its_direction():
    runs = {t: [] for t in ("A", "B")}
    for t, scale in (("A", 1.0), ("B", 100.0)):
        for seed in range(1, 5):
            runs[t].append(_fake_run(t, "ppo", seed, scale * (1 + seed / 100), 800, 0.3 * scale))
            # better on every claim: higher return, converged at 300 not 800, 3x less fluctuation
            runs[t].append(_fake_run(t, "ppobr-plateau", seed, scale * (2 + seed / 100), 300, 0.1 * scale,
                                     share=2e-5))
    rows = _pooled(runs)
    assert set(rows) == {"higher final return (Table III)", "29.1% faster convergence",
                         "2.3x lower reward variance", "< 2% runtime overhead"}
    for claim, t in rows.items():
        assert (t.tasks, t.runs) == (2, "8 vs 8"), claim  # both tasks, every run
        assert t.verdict == "win", claim
        # every method run beats every baseline run, but the rule's own time is never below none
        assert t.poi == (0.0 if claim.startswith("<") else 1.0), claim
    assert rows["2.3x lower reward variance"].cell == "3.00x lower"  # scale-free: each task's span
    # the threshold (90% of PPO's final) is crossed on the 100-step grid at 200 vs 800 of 1000
    assert rows["29.1% faster convergence"].cell == "+75.0% faster"
    assert rows["higher final return (Table III)"].p == pytest.approx(0.0078125)
    assert rows["higher final return (Table III)"].n_pairs == 8

    # a method that never converges counts as the whole budget; swapped roles read as losses
    worse = {t: [_fake_run(t, "ppo", s, 10.0, 300, 0.1) for s in range(1, 5)]
             + [_fake_run(t, "ppobr-plateau", s, 0.0, None, 0.5) for s in range(1, 5)] for t in ("A", "B")}
    rows = _pooled(worse)
    assert rows["29.1% faster convergence"].method_iqm.startswith("1.00 ")
    for claim in ("higher final return (Table III)", "29.1% faster convergence", "2.3x lower reward variance"):
        assert rows[claim].verdict == "loss", claim
    # too few pairs for the paired test is said, not read as a tie
    few = {t: rs[:1] + rs[4:5] for t, rs in worse.items()}
    t = _pooled(few)["higher final return (Table III)"]
    assert t.p is None and t.verdict == "inconclusive" and t.n_pairs == 2


def test_paper_scale_arguments_reach_only_paper_scale_commands():
    # marl-paper trains 10 epochs per rollout so that the clip binds; smaller scales keep the preset
    for spec in suites.expand("marl-paper", "paper"):
        cmd = spec.command("RUN")
        assert cmd[cmd.index("--update-epochs") + 1] == "10", spec.run_id
    for scale in ("smoke", "small"):  # the smoke scale's own tiny settings, the preset's 4 epochs
        for spec in suites.expand("marl-paper", scale):
            cmd = spec.command("RUN")
            assert cmd.count("--update-epochs") <= 1 and "10" not in cmd, spec.run_id
    assert suites.TASKS["simple_spread"].budgets["paper"] >= 1_000_000


def test_per_agent_epsilon_figure_draws_every_moving_threshold_and_no_constant_clip(tmp_path):
    from benchmarks.report import build_report

    src = ROOT / "benchmarks" / "results" / "marl-paper"
    for name, methods in (("constant", ("ippo",)), ("moving", ("ippo", "ippo-ppobr-per-agent"))):
        dst = tmp_path / name
        (dst / "summaries").mkdir(parents=True)
        shutil.copy(src / "suite.json", dst / "suite.json")
        for m in methods:
            for p in (src / "summaries").glob(f"simple_speaker_listener__{m}__seed*.json"):
                shutil.copy(p, dst / "summaries" / p.name)
        text = build_report(dst).read_text()
        fig = "simple_speaker_listener_agent_epsilon.png"
        # a constant clip is one flat line per agent: no figure for it; PPO-BR's is drawn
        assert ((dst / "figures" / fig).is_file(), fig in text) == ((name == "moving",) * 2)


def test_a_resumed_suite_records_the_machine_when_the_cpu_changes(tmp_path, monkeypatch):
    from ppobr.experiments import results

    (tmp_path / "suite.json").write_text(json.dumps(
        {"suite": "paper", "scale": "smoke", "machine": {"cpu_model": "Some Other CPU"}}))
    monkeypatch.setattr(results, "machine_info", lambda: {"cpu_model": "This CPU", "cpus": 2})
    results.check_manifest(tmp_path, "paper", "smoke")
    results.check_manifest(tmp_path, "paper", "smoke")
    resumed = json.loads((tmp_path / "suite.json").read_text())["resumed"]
    assert [r.get("machine") for r in resumed] == [{"cpu_model": "This CPU", "cpus": 2}] * 2
    monkeypatch.setattr(results, "machine_info", lambda: {"cpu_model": "Some Other CPU"})
    results.check_manifest(tmp_path, "paper", "smoke")
    assert "machine" not in json.loads((tmp_path / "suite.json").read_text())["resumed"][-1]


def test_the_report_lists_every_later_invocation_once_in_its_own_section(tmp_path):
    src = ROOT / "benchmarks" / "results" / "marl-paper"
    (tmp_path / "summaries").mkdir()
    for p in (src / "summaries").glob("simple_speaker_listener__ippo__seed*.json"):
        shutil.copy(p, tmp_path / "summaries" / p.name)
    manifest = json.loads((src / "suite.json").read_text())
    manifest.pop("resumed", None)
    (tmp_path / "suite.json").write_text(json.dumps(manifest))
    text = build_report(tmp_path).read_text()
    assert "## Invocations" not in text and "later `run`" not in text  # run once: nothing more to say
    manifest["resumed"] = [{"time": f"2026-01-0{i} 00:00:00", "commit": f"{i}" * 40, "command": f"resume {i}"}
                           for i in range(1, 4)]
    manifest["resumed"][1]["machine"] = {"cpu_model": "Another CPU"}
    (tmp_path / "suite.json").write_text(json.dumps(manifest))
    text = build_report(tmp_path).read_text()
    header = next(line for line in text.splitlines() if line.startswith("- commit:"))
    assert "3 later `run` invocations" in header and "3" * 40 in header and "`resume" not in header
    section = text.split("## Invocations", 1)[1].split("## Runs behind the rows")[0].splitlines()
    rows = [line for line in section if line.startswith("| ") and not line.startswith("| #")]
    assert [r.split(" | ")[0] for r in rows] == ["| 1", "| 2", "| 3", "| 4"]
    assert f"`{manifest['command']}`" in rows[0] and "`resume 1`" in rows[1] and "`resume 3`" in rows[3]
    assert "Another CPU" in rows[2] and "Another CPU" not in rows[1] + rows[3]
    assert text.count("`resume 2`") == 1


def test_runs_that_start_on_one_results_directory_at_once_each_record_their_invocation(tmp_path, monkeypatch):
    import threading

    from ppobr.experiments import results

    (tmp_path / "suite.json").write_text(json.dumps({"suite": "paper", "scale": "smoke"}))
    started = threading.Barrier(8)
    slow_machine = results.machine_info

    def machine_info():  # every run has read suite.json before any has written it, unless locked
        time.sleep(0.05)
        return slow_machine()

    monkeypatch.setattr(results, "machine_info", machine_info)
    monkeypatch.setattr(results, "_command", lambda: threading.current_thread().name)

    def start():
        started.wait()
        results.check_manifest(tmp_path, "paper", "smoke", read_with=[threading.current_thread().name])

    threads = [threading.Thread(target=start, name=f"run{i}") for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    manifest = json.loads((tmp_path / "suite.json").read_text())
    assert sorted(r["command"] for r in manifest["resumed"]) == [f"run{i}" for i in range(8)]
    assert sorted(manifest["read_with"]) == [f"run{i}" for i in range(8)]
    assert not list(tmp_path.glob("*.tmp"))


def test_every_rule_meets_the_best_constant_per_task_and_pooled():
    from benchmarks.report import BEST_CONSTANT, TaskStats, adjust, best_constant, best_constant_tests

    runs = {}
    for t, scale in (("A", 1.0), ("B", 100.0)):
        runs[t] = (_row_runs(t, "ppo-0.1", [scale * (1 + i / 100) for i in range(5)])
                   + _row_runs(t, "ppo", [scale * (2 + i / 100) for i in range(5)])
                   # the wide clip is the best constant on both tasks
                   + _row_runs(t, "ppo-wide", [scale * (3 + i / 100) for i in range(5)])
                   + _row_runs(t, "kl-target", [scale * (4 + i / 100) for i in range(5)])
                   + _row_runs(t, "dual-clip", [scale * (2.5 + i / 100) for i in range(5)])
                   # an ablation is not a rule: it gets no row
                   + _row_runs(t, "reward-only", [scale * (9 + i / 100) for i in range(5)]))
    stats_ = {t: TaskStats(t, rs) for t, rs in runs.items()}
    assert {t: best_constant(ts) for t, ts in stats_.items()} == {"A": "ppo-wide", "B": "ppo-wide"}
    got = best_constant_tests(stats_, ["ppo", "ppo-wide", "reward-only", "ppo-0.1", "kl-target", "dual-clip"])
    adjust(got)
    rows = {(t.scope, t.method): t for t in got}
    assert set(rows) == {(s, m) for s in ("A", "B", "pooled") for m in ("kl-target", "dual-clip")}
    assert all(t.baseline == BEST_CONSTANT for t in got)
    assert rows["A", "kl-target"].best == "ppo-wide" and rows["A", "kl-target"].verdict == "win"
    assert rows["B", "dual-clip"].verdict == "loss"  # beats ppo, loses to the best constant
    pooled = rows["pooled", "kl-target"]
    assert (pooled.tasks, pooled.runs, pooled.n_pairs) == (2, "10 vs 10", 10)
    assert pooled.verdict == "win" and pooled.poi == 1.0
    assert pooled.cell == "+0.50"  # normalised by ppo's span on each task: (4 - 3) / (2 - 0)
    # one constant is no grid: no best constant, no rows
    lone = {"A": TaskStats("A", runs["A"][5:10] + runs["A"][15:20])}
    assert best_constant(lone["A"]) is None and best_constant_tests(lone, ["ppo", "kl-target"]) == []


def test_a_constant_on_fewer_tasks_is_neither_the_best_single_constant_nor_pooled_over_absent_tasks(tmp_path):
    from benchmarks.report import build_report

    d = tmp_path / "res"
    (d / "summaries").mkdir(parents=True)
    (d / "suite.json").write_text(json.dumps({"suite": "paper-mujoco", "scale": "paper"}))
    runs = []
    for t in ("A", "B"):
        runs += _row_runs(t, "ppo", [1, 2, 3, 4, 5]) + _row_runs(t, "ppo-wide", [2, 3, 4, 5, 6])
        runs += _row_runs(t, "kl-target", [2, 3, 4, 5, 7])
    runs += _row_runs("A", "ppo-0.3", [8, 9, 10, 11, 12])  # far ahead, but on one task of two
    for r in runs:
        (d / "summaries" / f"{r['task']}__{r['method']}__seed{r['seed']}.json").write_text(json.dumps(r))
    text = build_report(d).read_text()
    single = next(line for line in text.splitlines() if line.startswith("One constant for every task"))
    assert "not yet on every task, so not compared: ppo-0.3" in single and "(1 of 2 tasks)" in single
    assert single.endswith("the best single constant over the 2 tasks is ppo-wide.")
    # the aggregate row against ppo-0.3 pools only the task both ran
    row = next(line for line in text.splitlines() if line.startswith("| kl-target vs ppo-0.3 |"))
    assert row.split("|")[2:4] == [" 1 ", " 5 "], row
    own = next(line for line in text.splitlines() if line.startswith("| kl-target | 2 | 10 |"))
    assert own


def test_a_results_directory_reads_a_sibling_with_its_own_runs(tmp_path):
    from benchmarks.report import analyse, build_report, load_summaries

    def write(name, runs, **extra):
        d = tmp_path / name
        (d / "summaries").mkdir(parents=True)
        (d / "suite.json").write_text(json.dumps({"suite": "paper-mujoco", "scale": "paper", **extra}))
        for r in runs:
            (d / "summaries" / f"{r['task']}__{r['method']}__seed{r['seed']}.json").write_text(json.dumps(r))
        return d

    write("base", _row_runs("A", "ppo", [1, 2, 3, 4, 5]) + _row_runs("A", "ppo-wide", [2, 3, 4, 5, 6]))
    rules = write("rules", _row_runs("A", "kl-target", [5, 6, 7, 8, 9]), read_with=["base"])
    _, rows = load_summaries(rules)
    assert sorted({r["method"] for r in rows}) == ["kl-target", "ppo", "ppo-wide"]
    a = analyse(rules)
    assert a.task_stats["A"].scale_from == "ppo"  # the sibling's reference fixes the scale
    assert any(t.method == "kl-target" and t.baseline == "best constant" for t in a.tests)
    text = build_report(rules).read_text()
    assert "## Against the best constant clip" in text
    # steps/s of runs from another directory (machine, load) are not compared unpaired
    row = next(line for line in text.splitlines() if line.startswith("| kl-target |"))
    assert "– (ran in another directory)" in row
    same = next(line for line in text.splitlines() if line.startswith("| ppo-wide |"))
    assert "another directory" not in same and "%" in same  # both from base: compared
    assert {r.get("read_from") for r in rows} == {None, "base"}
    # a run in both directories, a sibling that is not there, or one of another suite: clear errors
    dup = write("dup", _row_runs("A", "ppo", [1]), read_with=["base"])
    with pytest.raises(ValueError, match="seed 1 is in both"):
        load_summaries(dup)
    gone = write("gone", _row_runs("A", "kl-target", [1]), read_with=["nowhere"])
    with pytest.raises(FileNotFoundError, match="not a results directory"):
        load_summaries(gone)
    other = write("other", _row_runs("B", "ppo", [1]))
    (other / "suite.json").write_text(json.dumps({"suite": "control", "scale": "small"}))
    odd = write("odd", _row_runs("A", "kl-target", [1]), read_with=["other"])
    with pytest.raises(ValueError, match="suite 'control' at scale 'small'"):
        load_summaries(odd)
    (tmp_path / "self").mkdir()
    selfish = write("self/x", _row_runs("A", "kl-target", [1]), read_with=["x"])
    with pytest.raises(ValueError, match="cannot be read with itself"):
        load_summaries(selfish)


def test_the_runner_reads_a_sibling_and_does_not_run_its_runs_again(tmp_path):
    from benchmarks.report import load_summaries
    from benchmarks.runner import ResultsMismatchError, run_specs

    def spec(method, seed=1):
        return suites.expand("trust-region", "smoke", tasks=["CartPole-v1"], methods=[method], seeds=1,
                             seed_start=seed)[0]

    base, rules = tmp_path / "base", tmp_path / "rules"
    run_specs([spec("ppo")], base, jobs=1)
    got = run_specs([spec("ppo"), spec("kl-target")], rules, jobs=1, read_with=["base"])
    assert [s["method"] for s in got] == ["ppo", "kl-target"] and all(s["status"] == "ok" for s in got)
    assert not (rules / "summaries" / "CartPole-v1__ppo__seed1.json").exists()  # base's run, not rerun
    assert json.loads((rules / "suite.json").read_text())["read_with"] == ["base"]
    _, rows = load_summaries(rules)
    assert sorted(r["method"] for r in rows) == ["kl-target", "ppo"]
    # resumed without the flag, the manifest still reads the sibling; a resume with nothing to
    # run leaves suite.json (and so the report's header) as it was, one with a run records itself
    before = (rules / "suite.json").read_text()
    run_specs([spec("kl-target")], rules, jobs=1)
    assert (rules / "suite.json").read_text() == before
    run_specs([spec("kl-target", seed=2)], rules, jobs=1)
    manifest = json.loads((rules / "suite.json").read_text())
    assert manifest["read_with"] == ["base"] and len(manifest.get("resumed", [])) == 1
    with pytest.raises(FileNotFoundError, match="not a results directory"):
        run_specs([spec("ppo")], tmp_path / "x", jobs=1, read_with=["nowhere"])
    assert not (tmp_path / "x" / "suite.json").exists()  # nothing recorded that would fail its report
    other = suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo"])[0]
    run_specs([other], tmp_path / "control", jobs=1)
    with pytest.raises(ResultsMismatchError, match="which holds suite 'control'"):
        run_specs([spec("ppo")], tmp_path / "y", jobs=1, read_with=["control"])


def test_widening_finds_the_last_rise_and_measures_the_return_inside_it(tmp_path):
    from benchmarks import widening

    # falls to 0.05, rises, falls again, then widens for good from step 700
    eps = [[0, 0.2], [100, 0.1], [200, 0.05], [300, 0.075], [400, 0.05], [500, 0.05], [600, 0.05],
           [700, 0.05], [800, 0.075], [900, 0.11], [1000, 0.11]]
    assert widening.widening_start(eps) == 700.0
    assert widening.widening_start([[0, 0.2], [100, 0.3], [200, 0.5]]) == 0.0
    assert widening.widening_start([[0, 0.2], [100, 0.2], [200, 0.1]]) is None
    assert widening.value_at([[0, 1.0], [100, 2.0], [200, 3.0]], 150) == 3.0
    with pytest.raises(ValueError, match="empty curve"):
        widening.value_at([], 0)

    (tmp_path / "summaries").mkdir()
    (tmp_path / "suite.json").write_text(json.dumps({"suite": "s", "scale": "paper"}))
    for seed in range(1, 7):
        base = _fake_run("T", "ppo", seed, 100.0, 500, 1.0)
        rule = _fake_run("T", "kl-target", seed, 100.0, 500, 1.0)
        # level with ppo until its widening at step 700, then it loses 10 + seed while ppo holds
        rule["curve"] = [[s, v if s <= 700 else v - (10 + seed) * (s - 700) / 300] for s, v in rule["curve"]]
        rule["epsilon"] = {"epsilon": eps}
        for r in (base, rule):
            (tmp_path / "summaries" / f"T__{r['method']}__seed{seed}.json").write_text(json.dumps(r))
    out = widening.table(tmp_path, "kl-target")
    row = next(line for line in out.splitlines() if line.startswith("| T |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:4] == ["6", "700", "30%"]
    assert cells[5] == "100.0 → 86.5" and cells[6] == "100.0 → 100.0"
    assert cells[7] == "-13.5" and cells[8] == "0/6"
    assert cells[9] == "0.031"  # all six pairs worse: the smallest exact p of 6, 2 / 2**6
    # a method whose epsilon never rises has no window, and one that did not run is an error
    with pytest.raises(ValueError, match="no runs of method 'dual-clip'"):
        widening.table(tmp_path, "dual-clip")
    assert "| T | 0 |" in widening.table(tmp_path, "ppo")
    with pytest.raises(SystemExit, match="no suite.json"):
        widening.main([str(tmp_path / "summaries")])


def test_a_parked_run_resumes_in_a_fresh_checkout_exactly_and_its_archive_goes(tmp_path):
    from benchmarks import runner
    from ppobr.config import cli_config
    from ppobr.ppo import PPOConfig, PPOTrainer
    from ppobr.runlog import read_metrics

    spec = suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppobr-plateau"])[0]
    run_specs([spec], tmp_path / "whole")  # the uninterrupted run
    # the same run, stopped after its second iteration (checkpointed), on "another machine"
    there = tmp_path / "there"
    run_specs([suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo"])[0]], there)
    cmd = spec.command(str(runner.run_dir_of(there, spec)))
    trainer = PPOTrainer(cli_config(PPOConfig, cmd[2:], prog="ppobr train"))
    trainer.train(until_step=trainer.cfg.batch_size * 2)
    trainer.close()
    before = read_metrics(runner.run_dir_of(there, spec))
    parked = runner.park(there)
    assert parked == [runner.parked_path(there, spec)]  # the finished ppo run is not parked
    assert "in flight (parked, resumed by the next `run`; in no table yet): 1 runs, " \
        "`CartPole-v1__ppobr-plateau__seed1`" in build_report(there).read_text()
    # a fresh clone holds what was committed: suite.json, summaries, configs, parked/ (no runs/)
    here = tmp_path / "here"
    shutil.copytree(there, here, ignore=shutil.ignore_patterns("runs"))
    out = run_specs([spec], here)
    assert [s["status"] for s in out if s["method"] == "ppobr-plateau"] == ["ok"]
    assert not runner.parked_path(here, spec).exists()  # spent once the run finished
    rows = read_metrics(runner.run_dir_of(here, spec))
    whole = read_metrics(runner.run_dir_of(tmp_path / "whole", spec))
    time_keys = ("time_s", "steps_per_second", "schedule_time_s")
    assert len(rows) == len(whole) > 2
    assert rows[:2] == before  # continued from the archive (its timings too), not started over
    assert [{k: v for k, v in r.items() if k not in time_keys} for r in rows] == \
        [{k: v for k, v in r.items() if k not in time_keys} for r in whole]
    # nothing left unfinished: park writes nothing, and a corrupt archive is a clear error
    assert runner.park(here) == []
    bad = runner.parked_path(here, spec).parent / "CartPole-v1__ppo-wide__seed1.tar.gz"
    bad.parent.mkdir(exist_ok=True)
    bad.write_bytes(b"not a tar archive")
    wide = suites.expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo-wide"])[0]
    with pytest.raises(runner.ParkedRunError, match="cannot unpack the parked run .*ppo-wide.*delete it"):
        run_specs([wide], here)
    with pytest.raises(FileNotFoundError, match="not a results directory"):
        runner.park(tmp_path / "nothing")


def test_dual_clip_floor_share_reaches_the_summary_and_the_report(tmp_path):
    from benchmarks.report import _clip_binding
    from benchmarks.runner import summarize_run
    from ppobr.ppo import PPOConfig, PPOTrainer

    tr = PPOTrainer(PPOConfig(env="CartPole-v1", objective="dual-clip:c=1.05", total_timesteps=2 * 512,
                              update_epochs=8, run_dir=str(tmp_path / "run"), progress=False, tensorboard=False))
    tr.train()
    tr.close()
    summary = summarize_run(tmp_path / "run")
    floor = summary["clip_fraction"]["dual_clip_fraction"]
    assert 0 < floor["mean"] < 1 and len(summary["clip_fraction_curve"]["dual_clip_fraction"]) == 2
    lines = _clip_binding({"CartPole-v1": [{**summary, "status": "ok", "method": "dual-clip"}]}, ["dual-clip"])
    assert "| method | n | all | dual-clip floor | runs |" in lines and "*dual-clip floor*" in lines[2]
    assert lines[-2].startswith("| dual-clip | 1 | ") and f"{floor['mean']:.3f} / " in lines[-2]
    # a floor that bounded a handful of samples is not shown as one that never acted
    rare = {**summary, "status": "ok", "method": "dual-clip",
            "clip_fraction": {**summary["clip_fraction"], "dual_clip_fraction": {"mean": 7.7e-7, "final": 0.0}}}
    assert _clip_binding({"Hopper-v5": [rare]}, ["dual-clip"])[-2].endswith(
        "| <0.001 / 0.000 | [dual-clip](#runs-hopper-v5-dual-clip) |")


def _benchmark_imports() -> dict[str, set[str]]:
    """Every benchmarks module and the benchmarks modules it imports (inside functions too)."""
    import ast

    mods = {}
    for f in sorted((ROOT / "benchmarks").rglob("*.py")):
        parts = f.relative_to(ROOT).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    edges = {}
    for name, f in mods.items():
        found = set()
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names] \
                if isinstance(node, ast.ImportFrom) else []
            found |= {n for n in names if n in mods}
        # a package re-exporting its own submodules is no circle
        edges[name] = {d for d in found if d != name and not d.startswith(name + ".") and not name.startswith(d + ".")}
    return edges


def test_no_two_benchmark_modules_import_each_other():
    edges = _benchmark_imports()
    assert "benchmarks.lm_common" in edges["benchmarks.lm_pretrained"]

    def reach(a):
        seen, todo = set(), [a]
        while todo:
            for b in edges[todo.pop()]:
                if b not in seen:
                    seen.add(b)
                    todo.append(b)
        return seen

    cycles = sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if a in reach(b)})
    assert not cycles, f"import cycles among benchmarks/ (inside functions included): {cycles}"


# the suites' data table (tasks, methods, suites); 525 lines when this test was written, and
# edited by the generic suites' work at the same time: splitting it is left to that work
LARGE_DATA_TABLES = {"benchmarks/suites.py": 560}


def test_benchmark_modules_are_small():
    big = {str(f.relative_to(ROOT)): n for f in (ROOT / "benchmarks").rglob("*.py")
           if (n := len(f.read_text().splitlines())) > LARGE_DATA_TABLES.get(str(f.relative_to(ROOT)), 500)}
    assert not big, f"split these along their jobs: {big}"


def test_a_record_is_written_where_told_and_read_back(tmp_path, monkeypatch):
    from benchmarks import records

    monkeypatch.chdir(tmp_path)
    rec = records.make_record("demo", [{"kind": "a", "value": 1.5}], machine={"cpu_model": "x"}, note="n")
    assert rec["benchmark"] == "demo" and rec["rows"] == [{"kind": "a", "value": 1.5}] and rec["note"] == "n"
    assert rec["command"] and "commit" in rec and "load" in rec
    js, md = records.write_record(tmp_path / "out" / "demo.json", rec, "| kind | value |\n|---|---|\n| a | 1.5 |")
    assert (js.name, md.name) == ("demo.json", "demo.md") and md.read_text().endswith("| a | 1.5 |\n")
    assert records.read_record(js) == json.loads(js.read_text()) == rec
    assert records.paths("x/speed.2.20GHz") == (Path("x/speed.2.20GHz.json"), Path("x/speed.2.20GHz.md"))
    with pytest.raises(ValueError, match="rows must be dicts"):
        records.make_record("demo", [1.5], machine={})
    with pytest.raises(ValueError, match="may not replace"):
        records.make_record("demo", [], machine={}, commit="abc")
    (tmp_path / "old.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a benchmark record"):
        records.read_record(tmp_path / "old.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.json", "out"]  # nothing else written


def test_marl_speed_merges_records_and_the_older_lists_alike(tmp_path):
    from benchmarks import marl_speed, records

    old = RESULTS / "marl" / "marl_speed_vector_env.json"  # a list of rows, from before records.py
    merged = marl_speed.merge([str(old)])
    rec = records.make_record("marl_speed", merged, machine={})
    js, _ = records.write_record(tmp_path / "r", rec, marl_speed.markdown(merged))
    again = marl_speed.merge([str(js)])
    assert [r["what"] for r in again] == [r["what"] for r in merged]
    assert [r["runs"] for r in again] == [r["runs"] for r in merged] and len(merged[0]["runs"]) >= 1
    both = marl_speed.merge([str(old), str(js)])  # pooled: each kind's runs twice
    assert [len(r["runs"]) for r in both] == [2 * len(r["runs"]) for r in merged]
