"""``ppobr compare``: its statistics on synthetic runs with a known answer, bad input as one line
before anything starts, and tiny real comparisons (CartPole-v1) that resume and add seeds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from ppobr.cli import main
from ppobr.experiments import stats
from ppobr.experiments.compare_report import build_compare_report

# ------------------------------------------------------------------------------ known answers
SEEDS = list(range(1, 7))
METHODS = [("ppo", "ppo"), ("ppobr", "ppobr"), ("same", "constant:epsilon=0.2")]


def _summary(env: str, method: str, seed: int, final: float, conv_at: float, detrended: float) -> dict:
    """A finished run whose smoothed return climbs linearly from 0 to ``final`` by ``conv_at``."""
    curve = [[s, final * min(1.0, s / conv_at)] for s in range(0, 1001)]
    return {"task": env, "task_kind": "gym", "method": method, "seed": seed, "status": "ok",
            "final_return": final, "initial_return": 0.0, "curve": curve, "global_step": 1000,
            "final_phase_detrended_std": detrended,
            "epsilon": {"epsilon": [[s, 0.2 if method != "ppobr" else 0.25] for s in range(0, 1001, 100)]}}


def _synthetic(out: Path) -> None:
    """On both envs: ``ppobr`` ends 100 higher than ``ppo`` on every seed, gets there sooner and
    fluctuates less, every seed a different value (so each test is exact); ``same`` is ``ppo``
    run for run."""
    (out / "summaries").mkdir(parents=True)
    for env, offset in (("a", 0.0), ("b", 50.0)):
        for seed in SEEDS:
            base = offset + 100.0 + seed
            runs = {"ppo": (base, 400.0 + 50 * seed, 2.0 + 0.1 * seed),
                    "ppobr": (base + 100.0, 100.0 + 20 * seed, 1.0 + 0.1 * seed),
                    "same": (base, 400.0 + 50 * seed, 2.0 + 0.1 * seed)}
            for m, (final, conv_at, det) in runs.items():
                s = _summary(env, m, seed, final, conv_at, det)
                (out / "summaries" / f"{env}__{m}__seed{seed}.json").write_text(json.dumps(s))


def _rows(text: str, section: str) -> list[list[str]]:
    """The test table's rows of one section of the report, split into cells."""
    part = text.split(f"## {section}\n", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in part.splitlines()
            if ln.startswith("| `") and ("Mann-Whitney" in ln or "Wilcoxon" in ln)]


def test_the_report_gives_the_known_answer_on_synthetic_runs(tmp_path):
    _synthetic(tmp_path)
    report = build_compare_report(tmp_path, ["a", "b"], METHODS, SEEDS).read_text()
    # 6 vs 6, complete separation: the exact two-sided Mann-Whitney p is 2 / C(12, 6)
    p_sep = 2 / math.comb(12, 6)
    assert stats.mann_whitney([100.0 + i for i in range(6)], list(range(6))) == pytest.approx(p_sep)
    # the family: per env, ppobr's 3 separated tests and same's 3 at p = 1; pooled, ppobr's
    # Wilcoxon over 12 positive pairs (p = 2 / 2^12); same's pairs all tie, so no pooled test: 13
    p_pool = 2 / 2 ** 12
    holm_sep = 12 * p_sep  # the 6 separated tests rank 2-7: Holm's running max is the first, 12 p
    assert "the 13 tests that ran" in report
    for env in ("a", "b"):
        rows = _rows(report, env)
        assert [(r[0], r[1]) for r in rows] == [
            ("`ppobr`", "final return (mean)"), ("`ppobr`", "convergence step (median)"),
            ("`ppobr`", "variance (mean)"), ("`constant:epsilon=0.2`", "final return (mean)"),
            ("`constant:epsilon=0.2`", "convergence step (median)"), ("`constant:epsilon=0.2`", "variance (mean)")]
        for r in rows[:3]:
            assert (r[5], r[6], r[7]) == (f"{p_sep:.3f}", f"{holm_sep:.3f}", "win"), r
        for r in rows[3:]:
            assert (r[5], r[6], r[7]) == ("1.000", "1.000", "tie"), r
        assert "Power: with 6 seeds a side" in report
    pooled = _rows(report, "Pooled over envs")
    assert pooled[0][:2] == ["`ppobr`", "final return (mean)"]
    assert (pooled[0][5], pooled[0][6], pooled[0][7]) == ("<0.001", f"{13 * p_pool:.3f}", "win")
    assert pooled[1][7].startswith("inconclusive (0 (env, seed) pairs that differ")
    assert (tmp_path / "figures" / "a.png").is_file() and "![a](figures/a.png)" in report


def test_a_loss_is_a_loss_and_too_few_seeds_are_inconclusive(tmp_path):
    _synthetic(tmp_path)
    report = build_compare_report(tmp_path, ["a"], [("ppobr", "ppobr"), ("ppo", "ppo")], SEEDS).read_text()
    assert [r[7] for r in _rows(report, "a")] == ["loss"] * 3  # ppo against ppobr: lower, slower, noisier
    report = build_compare_report(tmp_path, ["a"], METHODS[:2], SEEDS[:3]).read_text()
    rows = _rows(report, "a")
    assert all(r[7].startswith("inconclusive (3 vs 3 runs: the smallest attainable p is 0.100") for r in rows)
    assert "3 vs 3 seeds cannot reach p < 0.05" in report


def test_crashed_runs_are_counted_not_tested(tmp_path):
    _synthetic(tmp_path)
    for seed in SEEDS:  # every ppobr run on env a crashed
        path = tmp_path / "summaries" / f"a__ppobr__seed{seed}.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "status": "crashed", "error": "diverged"}))
    report = build_compare_report(tmp_path, ["a"], METHODS[:2], SEEDS).read_text()
    assert "| `ppobr` | 0 | – |" in report and "Not counted: 6 crashed and 0 not run" in report
    assert [r[7] for r in _rows(report, "a")] == ["inconclusive (no runs)"] * 3


# ------------------------------------------------------------------------------ bad input
TINY = ["--total-timesteps", "512", "--num-envs", "1", "--num-steps", "128", "--num-minibatches", "2",
        "--update-epochs", "2", "--no-tensorboard"]


@pytest.mark.parametrize("args, needle", [
    (["--schedules", "ppo", "bogus"], "unknown schedule 'bogus'"),
    (["--schedules", "ppo", "ppobr:nope=1"], "unexpected keyword argument 'nope'"),
    (["--schedules", "ppo", "ppo"], "schedule 'ppo' is given twice"),
    (["--schedules", "ppo"], "name at least two schedules"),
    (["--seeds", "1"], "--seeds 1: a comparison needs at least 2 seeds"),
    (["--seed-start", "-1"], "--seed-start -1 must be 0 or more"),
    (["--env", "NoSuchEnv-v0"], "unknown Gymnasium env 'NoSuchEnv-v0'"),
    (["--env", "no_such_module:Foo-v0"], "no_such_module"),
    (["--frobnicate", "3"], "ppobr train does not take these flags: Unrecognized options: --frobnicate"),
    (["--seed", "3"], "--seed is set by ppobr compare for each run; use --seeds N"),
    (["--gamma", "1.5"], "gamma=1.5 is invalid"),
    (["--marl", "--env", "no_such_module.env"], "--env no_such_module.env does not build"),
])
def test_bad_input_is_one_line_before_anything_starts(tmp_path, capsys, args, needle):
    out = tmp_path / "cmp"
    env = [] if "--env" in args else ["--env", "CartPole-v1"]
    rc = main(["compare", *env, "--out", str(out), *TINY, *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and err.count("\n") == 1 and needle in err, err
    assert not out.exists()


def test_a_directory_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "compare.json").write_text(json.dumps({"trainer": "train", "total_timesteps": 512,
                                                  "passthrough": TINY[2:], "envs": [], "schedules": []}))
    rc = main(["compare", "--env", "CartPole-v1", "--out", str(out), *TINY[2:], "--total-timesteps", "1024"])
    err = capsys.readouterr().err
    assert rc == 2 and "holds a comparison run with total_timesteps 512, not 1024" in err
    assert not (out / "summaries").exists()


# ------------------------------------------------------------------------------ real runs
def _compare(out: Path, seeds: int, *extra: str) -> int:
    return main(["compare", "--env", "CartPole-v1", "--schedules", "ppo", "ppobr:lambda1=0.7", "--seeds", str(seeds),
                 "--out", str(out), "--jobs", "2", *TINY, "--learning-rate", "0.01", *extra])


def test_a_tiny_comparison_runs_reports_and_resumes_to_the_same_report(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert _compare(out, 2) == 0
    printed = capsys.readouterr().out
    assert "0 runs already finished, 4 to run in 1 processes" in printed  # one population of 4
    report = (out / "report.md").read_text()
    names = sorted(p.name for p in (out / "summaries").glob("*.json"))
    assert names == [f"CartPole-v1__{m}__seed{s}.json" for m in ("ppo", "ppobr_lambda1_0.7") for s in (1, 2)]
    summaries = [json.loads((out / "summaries" / n).read_text()) for n in names]
    assert all(s["status"] == "ok" and s["global_step"] == 512 and s["population"] == 4 for s in summaries)
    assert {s["schedule"] for s in summaries} == {"ppo", "ppobr:lambda1=0.7"}
    assert "--learning-rate 0.01" in summaries[0]["command"]  # passed through to every run
    assert "| `ppobr:lambda1=0.7` | final return (mean) |" in report and "Power: 2 vs 2 seeds" in report
    assert (out / "figures" / "CartPole-v1.png").is_file()
    assert _compare(out, 2) == 0  # again: nothing to run, the same report
    assert "4 runs already finished, 0 to run" in capsys.readouterr().out
    assert (out / "report.md").read_text() == report


def test_seed_start_runs_fresh_seeds(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert _compare(out, 2, "--seed-start", "1001") == 0
    names = sorted(p.name for p in (out / "summaries").glob("*.json"))
    assert names == [f"CartPole-v1__{m}__seed{s}.json" for m in ("ppo", "ppobr_lambda1_0.7") for s in (1001, 1002)]
    summaries = [json.loads((out / "summaries" / n).read_text()) for n in names]
    assert all(s["status"] == "ok" and f"--seed {s['seed']} " in s["command"] for s in summaries)
    assert "seeds 1001-1002" in (out / "report.md").read_text()


@pytest.mark.slow
def test_more_seeds_and_envs_add_runs_and_an_interrupted_run_resumes(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert _compare(out, 2) == 0
    first = {p.name: p.read_text() for p in (out / "summaries").glob("*.json")}
    # interrupted: one run's summary gone, its directory holding a checkpoint
    stem = "CartPole-v1__ppo__seed2.json"
    (out / "summaries" / stem).unlink()
    assert (out / "runs" / "CartPole-v1" / "ppo" / "seed2" / "checkpoints" / "latest.pt").is_file()
    assert main(["compare", "--env", "CartPole-v1", "Acrobot-v1", "--schedules", "ppo", "ppobr:lambda1=0.7",
                 "--seeds", "3", "--out", str(out), "--jobs", "2", *TINY, "--learning-rate", "0.01"]) == 0
    printed = capsys.readouterr().out
    assert "3 runs already finished, 9 to run" in printed  # the lost one, seed 3, and Acrobot's six
    resumed = json.loads((out / "summaries" / stem).read_text())
    # continued from its last checkpoint (the end): its metrics hold each iteration once
    assert resumed["status"] == "ok" and resumed["global_step"] == 512 and resumed["iterations"] == 4
    for name, text in first.items():  # the finished runs were not run again
        if name != stem:
            assert (out / "summaries" / name).read_text() == text
    report = (out / "report.md").read_text()
    assert "## Pooled over envs" in report and "## Acrobot-v1" in report and "3 vs 3 seeds cannot reach" in report


@pytest.mark.slow
def test_a_multi_agent_comparison_and_a_module_env_id(tmp_path, capsys):
    out = tmp_path / "marl"
    assert main(["compare", "--marl", "--env", "ppobr.marl.toy", "--schedules", "ppo", "ppobr", "--seeds", "2",
                 "--out", str(out), "--total-timesteps", "128", "--num-steps", "16", "--no-tensorboard"]) == 0
    summaries = [json.loads(p.read_text()) for p in (out / "summaries").glob("*.json")]
    assert len(summaries) == 4 and all(s["status"] == "ok" and s["task_kind"] == "marl" for s in summaries)
    assert all(s["command"].startswith("ppobr train-marl --env ppobr.marl.toy") for s in summaries)
    assert "## ppobr.marl.toy" in (out / "report.md").read_text()
    # module:EnvId: the module is imported first; the files are named by a file-safe form
    out = tmp_path / "module"
    assert main(["compare", "--env", "gymnasium.envs.classic_control:CartPole-v1", "--seeds", "2",
                 "--out", str(out), *TINY]) == 0
    assert (out / "summaries" / "gymnasium.envs.classic_control_CartPole-v1__ppobr__seed2.json").is_file()


@pytest.mark.slow
def test_the_ray_backend_runs_a_comparison(tmp_path, capsys, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    out = tmp_path / "ray"
    import ray

    try:
        assert main(["compare", "--env", "CartPole-v1", "--seeds", "2", "--out", str(out), "--backend", "ray",
                     *TINY]) == 0
    finally:
        ray.shutdown()
    summaries = [json.loads(p.read_text()) for p in (out / "summaries").glob("*.json")]
    assert len(summaries) == 4 and all(s["status"] == "ok" and s["population"] == 4 for s in summaries)


def test_add_compare_parser_puts_compare_under_another_command():
    import argparse

    from ppobr.experiments.compare import add_compare_parser, run_compare

    parser = argparse.ArgumentParser(prog="mytool")
    add_compare_parser(parser.add_subparsers(dest="cmd"))
    args, rest = parser.parse_known_args(["compare", "--env", "CartPole-v1", "--out", "d", "--seeds", "3",
                                          "--learning-rate", "0.01"])
    assert (args.handler, args.env, args.seeds, args.schedules) == (run_compare, ["CartPole-v1"], 3, ["ppo", "ppobr"])
    assert rest == ["--learning-rate", "0.01"]
