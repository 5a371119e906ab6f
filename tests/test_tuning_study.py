"""``python -m benchmarks.tuning``: the stages on a tiny CartPole-v1 study (resumed after an
interrupted stage, nothing run twice, the re-runs on fresh seeds, ``ppobr-default`` = PPO-BR's
defaults with study ppo's best hyperparameters), and the report's two tests on synthetic returns
with a known answer."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from benchmarks import tuning  # noqa: E402
from benchmarks.tuning_report import build_tuning_report  # noqa: E402
from ppobr.experiments import stats, tune  # noqa: E402

TINY = ["--total-timesteps", "1024", "--trials", "2", "--seeds", "2", "--num-steps", "64", "--update-epochs", "1",
        "--torch-threads", "1", "--no-tensorboard"]
FLAGS = TINY[6:]  # the ppobr train flags every trial and run gets


def _run(out: Path, *stage: str) -> int:
    chosen = ["--stage", *stage] if stage else []
    return tuning.main(["run", "--env", "CartPole-v1", "--out", str(out), *TINY, *chosen])


def _trials(out: Path, study: str) -> list:
    return optuna.load_study(study_name=f"CartPole-v1__{study}",
                             storage=f"sqlite:///{out / f'tune-{study}' / 'study.db'}").get_trials()


def _summaries(out: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in sorted((out / "rerun" / "summaries").glob("*.json"))}


def test_the_stages_resume_after_an_interruption_and_never_run_twice(tmp_path, capsys, monkeypatch):
    out = tmp_path / "t"
    assert _run(out, "rerun-ppo") == 1  # nothing tuned yet: it waits, and says so
    assert "rerun-ppo: cannot start before tune-ppo has finished" in capsys.readouterr().out
    # tune-ppo interrupted in its second trial (Ctrl-C): the first is kept, the second failed
    real, calls = tune.run_worker, []

    def interrupted(*args, **kw):
        def train(argv, report):
            calls.append(argv)
            if len(calls) == 2:
                raise KeyboardInterrupt
            return tune.train_trial(argv, report)
        return real(*args, **{**kw, "train": train})

    monkeypatch.setattr(tune, "run_worker", interrupted)
    assert _run(out, "tune-ppo") == 130
    monkeypatch.setattr(tune, "run_worker", real)
    assert [t.state.name for t in _trials(out, "ppo")] == ["COMPLETE", "FAIL"]
    assert "tune-ppo             to do  1 of 2 trials finished (1 complete, 1 fail)" in capsys.readouterr().out
    # the same command again finishes only the missing trial
    assert _run(out, "tune-ppo") == 0
    assert [t.state.name for t in _trials(out, "ppo")] == ["COMPLETE", "FAIL", "COMPLETE"]
    assert "tune-ppo             done   2 of 2 trials finished (2 complete, 1 fail)" in capsys.readouterr().out
    # every other stage
    assert _run(out) == 0
    printed = capsys.readouterr().out
    assert "tune-ppo: done, nothing to run" in printed and "0 runs already finished, 6 to run" in printed
    assert len(_trials(out, "ppo")) == 3 and len(_trials(out, "ppobr")) == 2
    summaries = {n: json.loads(t) for n, t in _summaries(out).items()}
    assert sorted(summaries) == sorted(f"CartPole-v1__{a}__seed{s}.json" for a in ("ppo", "ppobr", "ppobr-default")
                                       for s in (1001, 1002))  # fresh seeds: the trials ran at seed 1
    assert all(s["status"] == "ok" and s["global_step"] == 1024 for s in summaries.values())
    # ppobr-default: PPO-BR's defaults with study ppo's best PPO hyperparameters
    best = {st: json.loads((out / f"tune-{st}" / "best.json").read_text()) for st in ("ppo", "ppobr")}
    tail = ["--total-timesteps", "1024", "--seed", "1", *FLAGS]
    hp = {st: b["argv"][6:len(b["argv"]) - len(tail)] for st, b in best.items()}
    assert best["ppo"]["argv"][-len(tail):] == tail and "--learning-rate" in hp["ppo"]
    commands = {a: summaries[f"CartPole-v1__{a}__seed1001.json"]["command"] for a in ("ppo", "ppobr", "ppobr-default")}
    assert f"--schedule {best['ppo']['argv'][5]} " in commands["ppo"]
    assert f"--schedule {best['ppobr']['argv'][5]} " in commands["ppobr"]
    assert " --schedule ppobr " in commands["ppobr-default"]
    for arm, st in (("ppo", "ppo"), ("ppobr-default", "ppo"), ("ppobr", "ppobr")):
        assert commands[arm].endswith(" ".join([*hp[st], *FLAGS])), (arm, commands[arm])
    cfg = json.loads((out / "rerun" / "configs" / "CartPole-v1__ppobr-default__seed1001.json").read_text())
    assert all(cfg[k] == best["ppo"]["params"][k] for k in ("learning_rate", "gamma", "gae_lambda", "ent_coef"))
    assert (cfg["schedule"], cfg["schedule_defaults"]) == ("ppobr", {}) and "epsilon" not in commands["ppobr-default"]
    report = (out / "report.md").read_text()
    shown = report.replace("--seed N", "--seed 1001")
    for cmd in commands.values():  # the report's command of each arm is the one its runs ran
        run_dir = cmd.split(" --run-dir ")[1].split()[0]
        assert f"`{cmd.replace(f' --run-dir {run_dir} --no-progress', '')}`" in shown
    assert "| `ppobr-default` | `ppobr` |" in report and "Does tuning PPO-BR beat tuning the constant?" in report
    # an interrupted re-run (its summary lost): the same command finishes only that run
    (out / "rerun" / "summaries" / "CartPole-v1__ppobr__seed1002.json").unlink()
    before = _summaries(out)
    assert _run(out) == 0
    printed = capsys.readouterr().out
    assert "1 runs already finished, 1 to run" in printed and "[ok] CartPole-v1/ppobr/seed1002" in printed
    after = _summaries(out)
    assert {n: t for n, t in after.items() if n in before} == before and len(after) == 6
    # done: the same command runs nothing, and writes the same report
    report = (out / "report.md").read_text()
    assert _run(out) == 0
    printed = capsys.readouterr().out
    assert "rerun-ppo, rerun-ppobr-default, rerun-ppobr: done, nothing to run" in printed
    assert "runs already finished" not in printed and _summaries(out) == after
    assert len(_trials(out, "ppo")) == 3 and (out / "report.md").read_text() == report
    assert tuning.main(["status", str(out)]) == 0 and tuning.main(["report", str(out)]) == 0
    assert (out / "report.md").read_text() == report


@pytest.mark.parametrize("args, said", [
    (["--seed-start", "0"], "re-runs seed 1, the trials' seed"),
    (["--seed", "3"], "--seed is set by benchmarks.tuning"),
    (["--seeds", "1"], "--seeds 1 must be 2 or more"),
])
def test_bad_input_is_one_line(tmp_path, capsys, args, said):
    assert tuning.main(["run", "--env", "CartPole-v1", "--out", str(tmp_path / "t"), *TINY, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err


def test_a_directory_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "t"
    settings = {"env": "CartPole-v1", "total_timesteps": 1024, "trials": 2, "seeds": 2, "trial_seed": 1,
                "seed_start": 1001, "sampler": "tpe", "pruner": "median", "extra": []}
    tuning._save(out, tuning.open_state(out, settings))
    grown = tuning.open_state(out, {**settings, "trials": 5, "seeds": 4})  # a larger budget: the same study
    assert (grown["settings"]["trials"], grown["settings"]["seeds"]) == (5, 4)
    with pytest.raises(ValueError, match="total_timesteps 1024, not 2048"):
        tuning.open_state(out, {**settings, "total_timesteps": 2048})


# ------------------------------------------------------------------------------ known answers
def _synthetic(out: Path, finals: dict[str, list[float]]) -> None:
    """A finished study directory whose re-runs end at ``finals`` (seeds 1001 on)."""
    seeds = len(finals["ppo"])
    (out / "rerun" / "summaries").mkdir(parents=True)
    settings = {"env": "E-v0", "total_timesteps": 1000, "trials": 30, "seeds": seeds, "trial_seed": 1,
                "seed_start": 1001, "sampler": "tpe", "pruner": "median", "extra": []}
    arms = {"ppo": {"schedule": "constant:epsilon=0.3", "passthrough": ["--learning-rate", "0.001"], "study": "ppo",
                    "trial": 7},
            "ppobr-default": {"schedule": "ppobr", "passthrough": ["--learning-rate", "0.001"], "study": "ppo",
                              "trial": 7},
            "ppobr": {"schedule": "ppobr:lambda1=0.9", "passthrough": ["--learning-rate", "0.0003"],
                      "study": "ppobr", "trial": 12}}
    (out / "tuning.json").write_text(json.dumps({"settings": settings, "task": "E-v0", "arms": arms}))
    for study, trial, counts in (("ppo", 7, {"complete": 21, "pruned": 9}), ("ppobr", 12, {"complete": 18,
                                                                                          "pruned": 12})):
        (out / f"tune-{study}").mkdir()
        (out / f"tune-{study}" / "best.json").write_text(json.dumps({"trial": trial, "value": 500.0 + trial,
                                                                     "trials": counts}))
    for arm, values in finals.items():
        for k, final in enumerate(values):
            curve = [[s, final * min(1.0, s / 500)] for s in range(0, 1001, 10)]
            summary = {"task": "E-v0", "method": arm, "seed": 1001 + k, "status": "ok", "final_return": final,
                       "initial_return": 0.0, "curve": curve, "global_step": 1000,
                       "final_phase_detrended_std": 1.0, "epsilon": {"epsilon": [[0, 0.2], [1000, 0.2]]}}
            (out / "rerun" / "summaries" / f"E-v0__{arm}__seed{1001 + k}.json").write_text(json.dumps(summary))


def _tests(out: Path) -> list[dict]:
    build_tuning_report(out)
    return json.loads((out / "report.json").read_text())["tests"]


def test_the_reports_tests_give_the_known_answer_on_synthetic_returns(tmp_path):
    ppo = [100.0 + s for s in range(10)]
    _synthetic(tmp_path / "a", {"ppo": ppo, "ppobr-default": list(ppo), "ppobr": [200.0 + s for s in range(10)]})
    default, tuned = _tests(tmp_path / "a")
    # 10 vs 10, complete separation (U = 100): scipy's normal approximation with its continuity
    # correction (exact only below 8 a side), z = (100 - 50 - 0.5) / sqrt(10 * 10 * 21 / 12)
    p_sep = math.erfc((100 - 50 - 0.5) / math.sqrt(10 * 10 * 21 / 12) / math.sqrt(2))
    assert stats.mann_whitney([200.0 + s for s in range(10)], ppo) == pytest.approx(p_sep)
    assert (default["p"], default["p_holm"], default["verdict"]) == (1.0, 1.0, "tie")
    assert tuned["p"] == pytest.approx(p_sep) and tuned["p_holm"] == pytest.approx(2 * p_sep)
    assert tuned["verdict"] == "win"
    report = (tmp_path / "a" / "report.md").read_text()
    assert "| Does PPO-BR at its defaults match a tuned constant? | `ppobr-default` | 104.50 | 104.50 | 1.000 | " \
           "1.000 | tie |" in report
    assert "| Does tuning PPO-BR beat tuning the constant? | `ppobr` | 204.50 | 104.50 | <0.001 | <0.001 | win | " \
           "tuning PPO-BR beats tuning the constant |" in report
    assert "| `ppo` | `constant:epsilon=0.3` | `--learning-rate 0.001` | tune-ppo trial 7 | 21 / 9 / 0 | 507.0 |" \
           in report
    assert "| `ppobr-default` | `ppobr` | `--learning-rate 0.001` | tune-ppo trial 7 | none of its own | – |" in report
    record = json.loads((tmp_path / "a" / "report.json").read_text())
    assert record["arms"]["ppobr"]["mean"] == pytest.approx(204.5) and record["arms"]["ppo"]["iqm"] == pytest.approx(
        stats.iqm(ppo))
    # PPO-BR at its defaults below the tuned constant: a loss; 3 seeds: inconclusive
    _synthetic(tmp_path / "b", {"ppo": ppo, "ppobr-default": [s - 50 for s in ppo], "ppobr": ppo})
    assert [t["verdict"] for t in _tests(tmp_path / "b")] == ["loss", "tie"]
    _synthetic(tmp_path / "c", {"ppo": ppo[:3], "ppobr-default": ppo[:3], "ppobr": [200.0, 201.0, 202.0]})
    assert [t["verdict"] for t in _tests(tmp_path / "c")] == ["inconclusive"] * 2
