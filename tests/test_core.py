"""The shared core: both trainers get the same objectives, checks, cadence, resume and extension."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import pytest

from ppobr.cli import main as ppobr_main
from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.marl.trainer import TIMING_KEYS
from ppobr.ppo import PPOConfig, PPOTrainer
from ppobr.runlog import read_metrics
from ppobr.schedules import Schedule

QUIET = dict(progress=False, tensorboard=False)


def strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


class StepDown(Schedule):
    """A user's own schedule: eps0 until the entropy falls below a level, then eps0 / 2; it keeps
    a counter in its state, so an inexact resume would show."""

    name = "stepdown"

    def __init__(self, eps0: float = 0.2, level: float = 1.0) -> None:
        super().__init__()
        self.eps0, self.level, self.updates = float(eps0), float(level), 0
        self._value = self.eps0

    def params(self):
        return {"eps0": self.eps0, "level": self.level}

    def update(self, signals):
        self.updates += 1
        self._value = self.eps0 * (0.5 if signals.entropy < self.level or self.updates % 3 == 0 else 1.0)
        return self._value

    def _dynamic_state(self):
        return {"updates": self.updates}

    def _load_dynamic_state(self, state):
        self.updates = int(state["updates"])


def marl(tmp_path, name, **kw):
    base = dict(env="mpe2.simple_spread", num_envs=2, num_steps=32, num_minibatches=2, update_epochs=2,
                hidden_size=32, seed=3, total_timesteps=4 * 64, checkpoint_every=1,
                run_dir=str(tmp_path / name), **QUIET)
    base.update(kw)
    return MARLConfig(**base)


def test_marl_user_schedule_subclass_trains_is_killed_and_resumes_exactly(tmp_path):
    factory = lambda: StepDown(level=1.5)  # noqa: E731  (one per agent)
    full = MARLTrainer(marl(tmp_path, "full"), schedule=factory)
    full.train()
    full.close()
    part = MARLTrainer(marl(tmp_path, "part"), schedule=factory)
    part.train(max_iterations=2)  # killed after iteration 2 (its checkpoint is on disk)
    part.close()
    resumed = MARLTrainer(marl(tmp_path, "part", resume=True), schedule=factory)
    assert resumed.iteration == 2 and all(s.updates == 2 for s in resumed.schedules)
    resumed.train()
    resumed.close()
    a, b = strip(read_metrics(tmp_path / "full")), strip(read_metrics(tmp_path / "part"))
    assert len(a) == 4 and a == b
    assert sorted({round(r["epsilon/agent_0"], 6) for r in a}) == [0.1, 0.2]  # it acted on the clip


def test_marl_schedule_arguments_are_checked(tmp_path):
    cfg = marl(tmp_path, "x", run_dir=None)
    with pytest.raises(ValueError, match="one per agent"):
        MARLTrainer(cfg, schedule=StepDown())
    with pytest.raises(ValueError, match=r"got 2 schedules for 3 threshold\(s\)"):
        MARLTrainer(cfg, schedule=[StepDown(), StepDown()])
    shared = MARLTrainer(marl(tmp_path, "y", run_dir=None, per_agent=False), schedule=0.15)
    assert [s.value for s in shared.schedules] == [0.15]


def test_marl_cli_kl_objective_target_kl_and_checkpoint_every(tmp_path, capsys):
    run = tmp_path / "kl"
    rc = ppobr_main(["train-marl", "--env", "mpe2.simple_spread", "--schedule", "kl", "--target-kl", "0.02",
                     "--checkpoint-every", "1", "--torch-threads", "1", "--num-envs", "2", "--num-steps", "32",
                     "--total-timesteps", "128", "--no-progress", "--no-tensorboard", "--run-dir", str(run)])
    assert rc == 0, capsys.readouterr().err
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["objective"], cfg["schedule"], cfg["target_kl"], cfg["checkpoint_every"]) == ("kl", "constant", 0.02, 1)
    rows = read_metrics(run)
    assert len(rows) == 2 and all(r["epsilon"] is None and r["kl_beta"] > 0 for r in rows)
    assert all(r["epsilon/agent_0"] is None for r in rows)
    # the old flag name still works
    rc = ppobr_main(["train-marl", "--env", "ppobr.marl.toy", "--checkpoint-interval", "3", "--num-envs", "2",
                     "--num-steps", "16", "--total-timesteps", "64", "--no-progress", "--no-tensorboard",
                     "--run-dir", str(tmp_path / "alias")])
    assert rc == 0 and json.loads((tmp_path / "alias" / "config.json").read_text())["checkpoint_every"] == 3


def test_marl_target_kl_stops_epochs_early(tmp_path):
    rows_tight = MARLTrainer(marl(tmp_path, "t", run_dir=None, target_kl=1e-9, update_epochs=4)).train()
    rows_free = MARLTrainer(marl(tmp_path, "f", run_dir=None, update_epochs=4)).train()
    # after the first epoch every later one is skipped: the losses differ from the full run's
    assert rows_tight[0]["policy_loss"] != rows_free[0]["policy_loss"]


def test_marl_refuses_minibatches_that_do_not_divide_the_batch():
    with pytest.raises(ValueError, match="not divisible by num_minibatches=3"):
        MARLConfig(num_envs=2, num_steps=32, num_minibatches=3)


@pytest.mark.parametrize("cls", [PPOConfig, MARLConfig])
def test_unknown_fields_in_a_saved_config_are_refused_by_name(cls):
    data = cls().to_dict()
    cls.from_dict(data)
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['warp_drive'\]"):
        cls.from_dict({**data, "warp_drive": True})


def test_presets_are_data_and_config_json_records_them(tmp_path):
    lunar = PPOConfig(env="LunarLander-v3").resolved("box2d")
    assert lunar.to_dict()["schedule_defaults"] == {"lambda1": 0.7} and lunar.build_schedule().lambda1 == 0.7
    assert PPOConfig(env="LunarLander-v3", schedule="reward").resolved("box2d").build_schedule().lambda1 == 0.0
    assert MARLConfig(env="mpe2.simple_spread").resolved().gamma == 0.95
    walker = MARLConfig(env="pettingzoo.sisl.multiwalker").resolved()
    assert (walker.preset, walker.gamma, walker.num_envs) == ("sisl", 0.99, 8)
    assert MARLConfig(env="mpe2.simple_spread", gamma=0.9).resolved().gamma == 0.9  # a set field wins
    tr = MARLTrainer(marl(tmp_path, "p", total_timesteps=64))
    tr.close()
    rec = json.loads((tmp_path / "p" / "config.json").read_text())
    assert rec["preset"] == "mpe" and rec["gamma"] == 0.95


def test_divergence_before_the_first_checkpoint_says_there_is_none(tmp_path, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # numpy's overflow warning must not leak
        rc = ppobr_main(["train", "--env", "Pendulum-v1", "--learning-rate", "1e9", "--no-progress",
                         "--no-tensorboard", "--run-dir", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert "no checkpoint had been written yet" in err and "is kept" not in err
    assert not (tmp_path / "d" / "checkpoints" / "latest.pt").exists()


def test_a_finished_run_is_extended_by_resuming_with_a_larger_budget(tmp_path):
    kw = dict(env="CartPole-v1", num_envs=2, num_steps=64, num_minibatches=2, update_epochs=1,
              checkpoint_every=1, run_dir=str(tmp_path / "e"), **QUIET)
    tr = PPOTrainer(PPOConfig(total_timesteps=2 * 128, **kw))
    tr.train()
    tr.close()
    with pytest.raises(ValueError, match="may only raise it"):
        PPOTrainer(PPOConfig(total_timesteps=128, resume=True, **kw))
    with pytest.raises(ValueError, match="another config"):  # anything else stays refused
        PPOTrainer(PPOConfig(total_timesteps=4 * 128, resume=True, **{**kw, "update_epochs": 2}))
    tr = PPOTrainer(PPOConfig(total_timesteps=4 * 128, resume=True, **kw))
    assert tr.iteration == 2
    rows = tr.train()
    tr.close()
    assert [r["iteration"] for r in rows] == [3, 4]
    # the annealing is re-anchored to the new budget: lr0 * (1 - 2/4) at the first new iteration
    assert rows[0]["learning_rate"] == pytest.approx(2.5e-4 * 0.5)
    rec = json.loads((tmp_path / "e" / "config.json").read_text())
    assert rec["total_timesteps"] == 512 and rec["extensions"] == [
        {"from_total_timesteps": 256, "to_total_timesteps": 512}]
    assert [r["iteration"] for r in read_metrics(tmp_path / "e")] == [1, 2, 3, 4]


def test_atari_preset_has_no_sticky_actions_and_fire_reset_presses_fire_then_2():
    pytest.importorskip("ale_py")
    from ppobr.ppo.envs import FireOnReset, make_env

    env = make_env("ALE/Pong-v5")
    assert env.unwrapped.ale.getFloat("repeat_action_probability") == 0.0
    env.close()
    sticky = make_env("ALE/Pong-v5", sticky_actions=True)
    assert sticky.unwrapped.ale.getFloat("repeat_action_probability") == pytest.approx(0.25)
    sticky.close()

    class Recorder(gym.Env):
        observation_space = gym.spaces.Discrete(1)
        action_space = gym.spaces.Discrete(3)

        def __init__(self):
            self.actions = []

        def reset(self, **kw):
            return 0, {}

        def step(self, a):
            self.actions.append(a)
            return 0, 0.0, False, False, {}

    rec = Recorder()
    FireOnReset(rec).reset()
    assert rec.actions == [1, 2]


def test_dead_agents_zero_state_keeps_dead_agents_in_the_value_loss(tmp_path):
    # the toy env kills agent_1 at step 3 of every 12-step episode: masked (the default) drops
    # its later rows, MAPPO's zero-state rule keeps them for the critic with the team's reward
    toy = dict(env="ppobr.marl.toy", env_kwargs='{"n_actions": [3, 3], "max_cycles": 12, "die_at": {"agent_1": 3}}',
               num_envs=2, num_steps=24, num_minibatches=2, update_epochs=2, hidden_size=16, seed=2,
               total_timesteps=4 * 48, **QUIET)
    masked = MARLTrainer(MARLConfig(**toy)).train()
    zero = MARLTrainer(MARLConfig(dead_agents="zero-state", **toy)).train()
    assert all(r["agent_steps"] < 2 * 48 for r in masked)  # agent_1 really is dead most of the time
    assert [r["policy_loss"] for r in zero] != [r["policy_loss"] for r in masked]
    assert zero[0]["episode_return_mean"] == masked[0]["episode_return_mean"]  # same first rollout


def test_dead_agents_zero_state_on_kaz_trains_and_resumes_exactly(tmp_path):
    kw = dict(env="pettingzoo.butterfly.knights_archers_zombies", env_kwargs='{"max_cycles": 60}',
              num_envs=2, num_steps=48, num_minibatches=2, update_epochs=1, hidden_size=32, seed=2,
              total_timesteps=4 * 96, checkpoint_every=1, dead_agents="zero-state", **QUIET)
    full = MARLTrainer(MARLConfig(run_dir=str(tmp_path / "z"), **kw))
    full.train()
    full.close()
    part = MARLTrainer(MARLConfig(run_dir=str(tmp_path / "p"), **kw))
    part.train(max_iterations=2)
    part.close()
    resumed = MARLTrainer(MARLConfig(run_dir=str(tmp_path / "p"), resume=True, **kw))
    resumed.train()
    resumed.close()
    a, b = strip(read_metrics(tmp_path / "z")), strip(read_metrics(tmp_path / "p"))
    assert len(a) == 4 and a == b
    with pytest.raises(ValueError, match="dead_agents='sometimes' is invalid"):
        MARLConfig(dead_agents="sometimes")


@pytest.mark.parametrize("kind", ["ppo", "marl"])
def test_runs_written_before_the_shared_core_evaluate_resume_and_extend(kind, tmp_path, capsys):
    # tests/data/format1/: tiny runs written by ppobr at 5610989 (separate trainers, format 1)
    import shutil
    from pathlib import Path

    run = tmp_path / kind
    shutil.copytree(Path(__file__).parent / "data" / "format1" / kind, run)
    assert ppobr_main(["evaluate", str(run), "--episodes", "2"]) == 0
    old = json.loads((run / "config.json").read_text())
    if kind == "ppo":
        args = ["train", "--env", "CartPole-v1", "--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2",
                "--update-epochs", "1", "--hidden-sizes", "8", "--total-timesteps", "256"]
    else:
        assert "checkpoint_interval" in old  # the old field name
        args = ["train-marl", "--env", "ppobr.marl.toy", "--num-envs", "2", "--num-steps", "16",
                "--hidden-size", "8", "--total-timesteps", "128"]
    rc = ppobr_main([*args, "--run-dir", str(run), "--resume", "--no-progress", "--no-tensorboard"])
    assert rc == 0, capsys.readouterr().err
    rows = read_metrics(run)
    assert [r["iteration"] for r in rows] == [3, 4]  # continued after the old run's two iterations


def _patch_checkpoint_temperature(run, value):
    from ppobr.checkpoint import load_checkpoint, save_checkpoint

    path = run / "checkpoints" / "latest.pt"
    ck = load_checkpoint(path)
    ck["schedules"][0]["params"]["temperature"] = value
    save_checkpoint(path, ck)


@pytest.mark.parametrize("spec,keeps", [("ppobr", True), ("ppobr:temperature=0.2", False)])
def test_resume_keeps_the_schedule_a_run_was_trained_with(spec, keeps, tmp_path):
    # a run written when a schedule default was different (tau was 0.05 before the sweep) resumes
    # with its own parameters; a parameter the user set on the command line is never overridden
    from ppobr.checkpoint import CheckpointError
    from ppobr.ppo import PPOConfig, PPOTrainer

    kw = dict(env="CartPole-v1", schedule=spec, num_envs=2, num_steps=32, num_minibatches=2, update_epochs=1,
              hidden_sizes=(8,), run_dir=str(tmp_path / "r"), progress=False, tensorboard=False, seed=1)
    first = PPOTrainer(PPOConfig(total_timesteps=128, **kw))
    first.train()
    first.close()
    _patch_checkpoint_temperature(tmp_path / "r", 0.05)
    cfg = PPOConfig(total_timesteps=256, resume=True, **kw)
    if keeps:
        with pytest.warns(RuntimeWarning, match=r"trained with schedule parameters temperature=0\.05 "
                                                r"\(today's defaults: temperature=0\.2\)"):
            resumed = PPOTrainer(cfg)
        assert resumed.schedule.params()["temperature"] == 0.05
        resumed.train()
        assert resumed.global_step == 256
        resumed.close()
    else:
        with pytest.raises(CheckpointError, match="schedule state was saved with params"):
            PPOTrainer(cfg)
