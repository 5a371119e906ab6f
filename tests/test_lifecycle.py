"""One run lifecycle for every trainer: a directory that holds a run is refused without
--resume (one line, exit 2, no file touched), ``run_dir=None`` is a run without files, a schedule
class works as the factory, and flags that contradict each other are refused."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from ppobr import PPOBRSchedule
from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.ppo import PPOConfig, PPOTrainer, RunExistsError

QUIET = dict(progress=False, tensorboard=False)


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ppobr.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "PPOBR_DEBUG": ""})


def _one_error_line(res, needle):
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], res.stderr


def _snapshot(root):
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


MARL_ARGS = ["train-marl", "--env", "mpe2.simple_spread", "--total-timesteps", "256", "--num-envs", "2",
             "--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "1", "--no-progress",
             "--no-tensorboard"]
PPO_ARGS = ["train", "--env", "CartPole-v1", "--total-timesteps", "512", "--num-envs", "2", "--num-steps",
            "64", "--no-progress", "--no-tensorboard"]


@pytest.mark.parametrize("args", [PPO_ARGS, MARL_ARGS], ids=["train", "train-marl"])
def test_a_second_run_in_a_finished_run_dir_is_refused_and_touches_nothing(tmp_path, args):
    run = tmp_path / "R"
    first = _cli(*args, "--run-dir", str(run), cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    before = _snapshot(run)
    assert any(p.name == "metrics.jsonl" for p in before)
    _one_error_line(_cli(*args, "--run-dir", str(run), cwd=tmp_path), "already holds a run")
    assert _snapshot(run) == before


def test_run_dir_none_is_a_run_without_files_in_both_trainers(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ppo = PPOTrainer(PPOConfig(env="CartPole-v1", total_timesteps=256, num_envs=2, num_steps=64, **QUIET))
    try:
        assert ppo.run is None and len(ppo.train()) == 2
        with pytest.raises(ValueError, match="no run directory"):
            ppo.save()
    finally:
        ppo.close()
    marl = MARLTrainer(MARLConfig(env="mpe2.simple_spread", total_timesteps=128, num_envs=2, num_steps=32,
                                  num_minibatches=2, update_epochs=1, **QUIET))
    try:
        assert marl.run is None and len(marl.train()) == 2
    finally:
        marl.close()
    assert list(tmp_path.iterdir()) == []


def test_the_command_lines_name_a_run_dir_when_none_is_given(tmp_path):
    res = _cli(*PPO_ARGS, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    (run,) = (tmp_path / "runs").iterdir()
    assert run.name.startswith("CartPole-v1__ppobr__1__") and (run / "config.json").is_file()


def test_a_schedule_class_is_taken_as_the_factory(tmp_path):
    cfg = MARLConfig(env="mpe2.simple_spread", total_timesteps=64, num_envs=2, num_steps=32, num_minibatches=2,
                     update_epochs=1, per_agent=True, **QUIET)
    tr = MARLTrainer(cfg, schedule=PPOBRSchedule)
    try:
        assert len(tr.schedules) == tr.spec.num_agents
        assert all(isinstance(s, PPOBRSchedule) for s in tr.schedules)
        assert len({id(s) for s in tr.schedules}) == tr.spec.num_agents
        tr.train()
    finally:
        tr.close()
    ppo = PPOTrainer(PPOConfig(env="CartPole-v1", total_timesteps=128, num_envs=2, num_steps=64, **QUIET),
                     schedule=PPOBRSchedule)
    try:
        assert isinstance(ppo.schedule, PPOBRSchedule)
    finally:
        ppo.close()


def test_the_api_refuses_an_existing_run_before_writing(tmp_path):
    cfg = PPOConfig(env="CartPole-v1", total_timesteps=128, num_envs=2, num_steps=64,
                    run_dir=str(tmp_path / "r"), **QUIET)
    tr = PPOTrainer(cfg)
    tr.train()
    tr.close()
    before = _snapshot(tmp_path / "r")
    with pytest.raises(RunExistsError, match="--resume"):
        PPOTrainer(cfg)
    assert _snapshot(tmp_path / "r") == before


@pytest.mark.parametrize("args, needle", [
    (["train", "--seed", "3", "--seeds", "1", "2"], "--seed and --seeds contradict each other"),
    (["train-marl", "--env", "mpe2.simple_spread", "--checkpoint-interval", "5", "--checkpoint-every", "10"],
     "contradict each other"),
    (["train", "--gamma", "0.9", "--gamma", "0.99"], "contradict each other"),
])
def test_contradicting_flags_are_refused_in_one_line(tmp_path, args, needle):
    _one_error_line(_cli(*args, cwd=tmp_path), needle)
    assert list(tmp_path.iterdir()) == []


def test_an_old_flag_spelling_with_the_same_value_is_fine():
    from ppobr.config import check_flags

    assert check_flags(["--checkpoint-interval", "5", "--checkpoint-every=5"]) == \
        ["--checkpoint-every", "5", "--checkpoint-every=5"]
