"""``ppobr tune``: the search space comes from the schedules' declared ranges, the median pruner
prunes on a synthetic objective, two workers share one SQLite study, a study resumes, best.json
reproduces its trial, and bad input is one line (tiny CartPole-v1 budgets)."""

from __future__ import annotations

import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from ppobr.cli import main  # noqa: E402
from ppobr.experiments import tune  # noqa: E402
from ppobr.schedules import ConstantSchedule, ParamRange, PPOBRSchedule, declared_ranges  # noqa: E402

# a few iterations of a small rollout: the PPO settings that cost time are fixed, the rest searched
TINY = ["--total-timesteps", "512", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
        "--update-epochs", "1", "--torch-threads", "1"]


def _tune(tmp_path: Path, *extra: str, trials: int = 2, study: str = "s") -> int:
    return main(["tune", "--env", "CartPole-v1", "--schedule", "ppobr", "--trials", str(trials),
                 "--storage", f"sqlite:///{tmp_path / 'tune.db'}", "--out", str(tmp_path / "out"),
                 "--study-name", study, *TINY, *extra])


def _trials(tmp_path: Path, study: str = "s") -> list:
    return optuna.load_study(study_name=study, storage=f"sqlite:///{tmp_path / 'tune.db'}").get_trials()


# ------------------------------------------------------------------------------ search space
def test_search_space_is_the_schedules_declared_ranges(monkeypatch):
    space = tune.SearchSpace.build("ppobr", [], num_envs=4, total_timesteps=100_000, num_steps=128)
    declared = declared_ranges("ppobr")
    assert set(space.schedule_space) == {"lambda1", "lambda2", "temperature"}
    assert all(space.schedule_space[k] is declared[k] for k in space.schedule_space)
    assert set(tune.SearchSpace.build("ppo", [], 4, 100_000, 128).schedule_space) == {"epsilon"}
    # what the user fixes leaves the search: a spec parameter, a train flag
    fixed = tune.SearchSpace.build("ppobr:lambda1=0.7", ["--gamma", "0.99"], 4, 100_000, 128)
    assert "lambda1" not in fixed.schedule_space and "gamma" not in fixed.ppo_space
    # a rollout longer than the budget is no choice
    assert max(tune.SearchSpace.build("ppobr", [], 4, 1024, 128).ppo_space["num_steps"]) == 256
    # every sampled point passes the schedule's own validation, inside its search window
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(30):
        params = space.sample(study.ask())
        PPOBRSchedule(**{k: params[k] for k in space.schedule_space})
        for k, r in space.schedule_space.items():
            assert r.search[0] <= params[k] <= r.search[1]
    # one source: a changed declaration changes both the validation and the search
    monkeypatch.setitem(ConstantSchedule.ranges, "epsilon", ParamRange(0.1, 0.3, search=(0.1, 0.3)))
    assert tune.SearchSpace.build("ppo", [], 4, 100_000, 128).schedule_space["epsilon"].search == (0.1, 0.3)
    with pytest.raises(ValueError, match=r"epsilon.*in \[0.1, 0.3\]"):
        ConstantSchedule(0.35)


def test_search_windows_lie_inside_the_valid_ranges():
    with pytest.raises(ValueError, match="search window"):
        ParamRange(0, 1, high_open=True, search=(0.0, 1.0))
    for name in ("ppobr", "constant", "entropy", "reward"):
        for r in declared_ranges(name).values():
            if r.search is not None:
                assert r.contains(r.search[0]) and r.contains(r.search[1])


def test_minibatches_fit_the_sampled_batch():
    space = tune.SearchSpace.build("ppo", [], num_envs=3, total_timesteps=100_000, num_steps=128)
    argv = space.argv({"epsilon": 0.2, "learning_rate": 1e-3, "ent_coef": 0.0, "num_steps": 8,
                       "num_minibatches": 32, "update_epochs": 1, "gamma": 0.99, "gae_lambda": 0.95},
                      "CartPole-v1", [])
    nmb = int(argv[argv.index("--num-minibatches") + 1])
    assert 24 % nmb == 0 and 24 // nmb >= 2 and nmb == 12


# ------------------------------------------------------------------------------ pruning
def _synthetic(argv: list[str], report) -> float:
    """A learning curve whose slope is the trial's learning rate: report 40 points of it."""
    slope = float(argv[argv.index("--learning-rate") + 1])
    for i in range(1, 41):
        report(i * 25, slope * i)
    return slope * 40


@pytest.mark.parametrize("pruner", ["median", "none"])
def test_median_pruner_prunes_a_synthetic_objective(tmp_path, pruner):
    # in memory: the pruning is Optuna's and ours, the storage is tested below
    study = optuna.create_study(direction="maximize", sampler=tune.make_sampler("random", seed=0),
                                pruner=tune.make_pruner(pruner))
    space = tune.SearchSpace.build("ppobr", [], num_envs=1, total_timesteps=1000, num_steps=128)
    tune.run_worker(study, space, "CartPole-v1", [], 16, tmp_path, train=_synthetic)
    trials = study.get_trials()
    pruned = [t for t in trials if t.state == optuna.trial.TrialState.PRUNED]
    done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(pruned) + len(done) == 16 == len(trials)
    if pruner == "none":
        assert not pruned
        return
    assert pruned, "the median pruner pruned nothing"
    for t in pruned:  # pruned past the warm-up, below the median of the trials that completed before it
        step = max(t.intermediate_values)
        assert step >= tune.REPORT_POINTS // 3
        before = [o.intermediate_values[step] for o in done if o.number < t.number]
        assert len(before) >= 5 and t.intermediate_values[step] < statistics.median(before)


# ------------------------------------------------------------------------------ shared studies
def _paced(argv: list[str], report) -> float:
    """The synthetic curve, slowly enough that two workers' trials overlap."""
    slope = float(argv[argv.index("--learning-rate") + 1])
    for i in range(1, 11):
        time.sleep(0.03)
        report(i * 100, slope * i)
    return slope * 10


def _worker(url: str, k: int, out: str) -> None:
    study = tune.open_study(url, "w", sampler="random", pruner="none")
    space = tune.SearchSpace.build("ppobr", [], num_envs=1, total_timesteps=1000, num_steps=128)
    tune.run_worker(study, space, "CartPole-v1", [], 6, Path(out), train=_paced, worker=str(k))


def test_two_worker_processes_on_one_sqlite_study_finish_n_trials_once_each(tmp_path):
    url = f"sqlite:///{tmp_path / 'w.db'}"
    tune.open_study(url, "w", sampler="random", pruner="none")  # created once, as ppobr tune does
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_worker, args=(url, k, str(tmp_path))) for k in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    trials = optuna.load_study(study_name="w", storage=url).get_trials()
    finished = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(finished) == 6 and all(t.user_attrs.get("surplus") for t in trials if t not in finished)
    records = [json.loads(p.read_text()) for p in sorted((tmp_path / "trials").glob("trial-*.json"))]
    assert sorted(r["number"] for r in records) == sorted(t.number for t in finished)  # each number once
    assert {r["worker"] for r in records} == {"0", "1"} and len({r["pid"] for r in records}) == 2


# ------------------------------------------------------------------------------ real trials
@pytest.mark.slow  # three interpreters and real trials: about 20 s idle, minutes on a loaded machine
def test_two_workers_share_one_sqlite_study(tmp_path):
    n = 6
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-m", "ppobr.cli", "tune", "--env", "CartPole-v1", "--schedule", "ppo",
                           "--trials", str(n), "--storage", f"sqlite:///{tmp_path / 'tune.db'}",
                           "--out", str(tmp_path / "out"), "--study-name", "s", "--jobs", "2", *TINY],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    trials = _trials(tmp_path)
    finished = [t for t in trials if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)]
    assert len(finished) == n
    assert all(t.user_attrs.get("surplus") for t in trials if t not in finished)
    records = [json.loads(p.read_text()) for p in sorted((tmp_path / "out" / "trials").glob("trial-*.json"))]
    numbers = [r["number"] for r in records]
    assert sorted(numbers) == sorted(t.number for t in finished) and len(set(numbers)) == n
    assert {r["worker"] for r in records} == {"0", "1"}  # both workers took trials
    assert len({r["pid"] for r in records}) == 2
    assert (tmp_path / "out" / "best.json").is_file()


def test_a_study_resumes_and_grows(tmp_path, capsys):
    assert _tune(tmp_path, trials=2) == 0
    first = {t.number: t.params for t in _trials(tmp_path)}
    assert len(first) == 2
    assert _tune(tmp_path, trials=3) == 0  # one more trial, the first two untouched
    after = {t.number: t.params for t in _trials(tmp_path)}
    assert len(after) == 3 and all(after[k] == v for k, v in first.items())
    capsys.readouterr()
    assert _tune(tmp_path, trials=3) == 0  # complete: nothing runs
    assert len(_trials(tmp_path)) == 3
    assert "3 of 3 trials finished" in capsys.readouterr().out
    # other settings are refused: their trials would not compare
    assert _tune(tmp_path, "--gamma", "0.9", trials=4) == 2
    assert "other settings" in capsys.readouterr().err


def test_best_json_is_the_command_that_reproduces_the_trial(tmp_path):
    assert _tune(tmp_path, "--seed", "3", trials=2) == 0
    best = json.loads((tmp_path / "out" / "best.json").read_text())
    values = {t.number: t.value for t in _trials(tmp_path) if t.value is not None}
    assert best["value"] == max(values.values()) and best["trial"] in values
    argv = best["argv"]
    assert argv[:2] == ["ppobr", "train"] and best["command"].startswith("ppobr train --env CartPole-v1")
    run = tmp_path / "run"
    assert main([*argv[1:], "--run-dir", str(run), "--no-progress"]) == 0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    last = [r["episode_return_last100"] for r in rows if r.get("episode_return_last100") is not None][-1]
    assert last == pytest.approx(best["value"], rel=1e-9)


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("args, said", [
    (["--schedule", "nope"], "unknown schedule 'nope'"),
    (["--trials", "0"], "--trials 0 must be 1 or more"),
    (["--storage", "tune.db"], "not a database URL"),
    (["--storage", "nosuchdb://x/y"], "cannot be opened"),
    (["--run-dir", "x"], "--run-dir is not a tune setting"),
])
def test_bad_input_is_one_line(tmp_path, capsys, args, said):
    base = {"--env": "CartPole-v1", "--schedule": "ppobr", "--trials": "2",
            "--storage": f"sqlite:///{tmp_path / 't.db'}", "--out": str(tmp_path / "o")}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    argv = ["tune", *[x for kv in base.items() for x in kv]]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and said in err[0], err
    assert not (tmp_path / "o").exists()


def test_without_optuna_it_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "optuna", None)
    assert main(["tune", "--env", "CartPole-v1", "--schedule", "ppobr", "--trials", "2", "--storage",
                 f"sqlite:///{tmp_path / 't.db'}", "--out", str(tmp_path / "o")]) == 2
    assert "pip install 'ppobr[tune]'" in capsys.readouterr().err
