"""The multi-agent trainer: smoke runs per env and mode, masking, per-agent thresholds,
save -> stop -> resume, the CLI end to end, and one short learning check."""

import json
import math

import numpy as np
import pytest

from ppobr.cli import main as ppobr_main
from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.marl.trainer import TIMING_KEYS
from ppobr.runlog import read_metrics

REQUIRED_KEYS = ("iteration", "global_step", "time_s", "entropy", "episode_return_mean", "episodes",
                 "approx_kl", "clip_fraction", "policy_loss", "value_loss", "explained_variance",
                 "steps_per_second", "epsilon", "episode_return_last100")


def small(**kw):
    base = dict(num_envs=2, num_steps=32, num_minibatches=2, update_epochs=2, hidden_size=32,
                progress=False, tensorboard=False, seed=3)
    base.update(kw)
    return MARLConfig(**base)


CASES = {
    "spread-ippo-shared": dict(env="mpe2.simple_spread", algo="ippo"),
    "spread-mappo-separate-sharedsched": dict(env="mpe2.simple_spread", algo="mappo",
                                              share_parameters=False, per_agent=False),
    "multiwalker-mappo-separate": dict(env="pettingzoo.sisl.multiwalker", algo="mappo",
                                       share_parameters=False),
    "kaz-mappo-shared": dict(env="pettingzoo.butterfly.knights_archers_zombies", algo="mappo",
                             env_kwargs='{"max_cycles": 40}'),
    "toy-mappo-no-state": dict(env="ppobr.marl.toy", algo="mappo",
                               env_kwargs='{"n_actions": [2, 3], "has_state": false}'),
    "toy-mixed-spaces-shared": dict(env="ppobr.marl.toy", env_kwargs='{"n_actions": [2, 5], "obs_dims": [3, 7]}'),
    "toy-mixed-spaces-separate": dict(env="ppobr.marl.toy", share_parameters=False, schedule="constant",
                                      env_kwargs='{"n_actions": [2, 5], "obs_dims": [3, 7]}'),
}


@pytest.mark.smoke
@pytest.mark.parametrize("name", CASES)
def test_smoke_every_env_and_mode(name):
    cfg = small(total_timesteps=2 * 64, **CASES[name])
    tr = MARLTrainer(cfg)
    rows = tr.train()
    tr.close()
    assert [r["iteration"] for r in rows] == [1, 2]
    assert rows[-1]["global_step"] == 128
    for key in REQUIRED_KEYS:
        assert key in rows[-1], key
    for a in tr.spec.agents:
        assert f"epsilon/{a}" in rows[-1] and f"entropy/{a}" in rows[-1]
        assert f"episode_return_mean/{a}" in rows[-1]
    for key in ("entropy", "policy_loss", "value_loss", "approx_kl", "epsilon"):
        assert math.isfinite(rows[-1][key]), key
    if cfg.per_agent is False or cfg.schedule == "constant":
        assert len({rows[-1][f"epsilon/{a}"] for a in tr.spec.agents}) == 1
    if cfg.schedule == "ppobr":
        phi = [rows[-1][f"epsilon_phi/{a}"] for a in tr.spec.agents] if cfg.per_agent else [rows[-1]["epsilon_phi"]]
        assert all(0.0 <= p <= 1.0 for p in phi)


def test_dead_steps_count_nowhere():
    # agent_1 acts once per 8-step episode, then is dead for 7 steps
    cfg = small(env="ppobr.marl.toy", num_steps=16, total_timesteps=64,
                env_kwargs='{"n_actions": [2, 4], "max_cycles": 8, "die_at": {"agent_1": 1}}')
    tr = MARLTrainer(cfg)
    row = tr.iteration_step()
    assert row["agent_steps"] == 2 * 16 + 2 * 2  # agent_0 every step, agent_1 once per episode
    assert row["episodes"] == 4 and row["episode_length_mean"] == 8
    # agent_1 only ever faces uniform 4-way choices once: its entropy is of those steps alone
    assert row["entropy/agent_1"] == pytest.approx(math.log(4), abs=0.01)


def test_garbage_in_dead_rows_changes_nothing(monkeypatch):
    """Dead agents' rows are masked out of every loss and statistic: filling them with
    garbage instead of zeros must leave the whole run bit-identical."""
    from ppobr.marl import vecenv

    kw = dict(env="ppobr.marl.toy", num_steps=16, total_timesteps=3 * 32, algo="ippo",
              env_kwargs='{"n_actions": [3, 4], "max_cycles": 8, "die_at": {"agent_1": 2}}')
    ref = MARLTrainer(small(**kw)).train()

    original = vecenv.MultiAgentVecEnv._write_obs

    def noisy(self, e, obs, alive_names, out):
        original(self, e, obs, alive_names, out)
        for i, a in enumerate(self.spec.agents):
            if a not in alive_names:
                out[e, i] = 7.5  # what a fake "black death" transition might contain
    monkeypatch.setattr(vecenv.MultiAgentVecEnv, "_write_obs", noisy)
    got = MARLTrainer(small(**kw)).train()
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]  # noqa: E731
    assert strip(got) == strip(ref)


def test_per_agent_thresholds_follow_each_agents_entropy():
    # two agents in different phases: a 2-way cue (learned fast) and a 12-way cue (slow)
    kw = dict(env="ppobr.marl.toy", share_parameters=False, num_steps=64, num_envs=4,
              learning_rate=3e-3, ent_coef=0.0, total_timesteps=15 * 256, schedule="ppobr",
              env_kwargs='{"n_actions": [2, 12], "max_cycles": 16}')
    rows = MARLTrainer(small(per_agent=True, **kw)).train()
    last = rows[-1]
    # the easy agent has become confident: lower normalised entropy, tighter threshold
    assert last["entropy/agent_0"] / math.log(2) < last["entropy/agent_1"] / math.log(12) - 0.1
    assert last["epsilon/agent_0"] < last["epsilon/agent_1"] - 0.005
    shared = MARLTrainer(small(per_agent=False, **kw)).train()[-1]
    assert shared["epsilon/agent_0"] == shared["epsilon/agent_1"]


RESUME_CASES = {
    "spread-mappo": dict(env="mpe2.simple_spread", algo="mappo"),
    "multiwalker-ippo-separate": dict(env="pettingzoo.sisl.multiwalker", share_parameters=False),
    "kaz-ippo-deaths": dict(env="pettingzoo.butterfly.knights_archers_zombies",
                            env_kwargs='{"max_cycles": 50}'),
}


@pytest.mark.parametrize("name", RESUME_CASES)
def test_stop_and_resume_gives_identical_metrics(name, tmp_path):
    kw = dict(total_timesteps=4 * 64, checkpoint_every=1, **RESUME_CASES[name])
    full = small(run_dir=str(tmp_path / "full"), **kw)
    tr = MARLTrainer(full)
    tr.train()
    tr.close()

    part = small(run_dir=str(tmp_path / "part"), **kw)
    tr = MARLTrainer(part)
    tr.train(max_iterations=2)  # "killed" after two iterations
    tr.close()
    resumed = MARLTrainer(small(run_dir=str(tmp_path / "part"), resume=True, **kw))
    assert resumed.iteration == 2
    resumed.train()
    resumed.close()

    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]  # noqa: E731
    a, b = strip(read_metrics(tmp_path / "full")), strip(read_metrics(tmp_path / "part"))
    assert len(a) == 4 and a == b


def test_resume_with_another_config_is_refused(tmp_path, capsys):
    args = ["train-marl", "--env", "ppobr.marl.toy", "--total-timesteps", "64", "--num-envs", "2",
            "--num-steps", "16", "--no-progress", "--no-tensorboard", "--run-dir", str(tmp_path / "r")]
    assert ppobr_main(args) == 0
    assert ppobr_main([*args, "--resume", "--learning-rate", "0.1"]) == 2
    assert "another config" in capsys.readouterr().err


@pytest.mark.smoke
def test_cli_train_evaluate_and_plot(tmp_path, capsys):
    run = tmp_path / "spread"
    rc = ppobr_main(["train-marl", "--env", "mpe2.simple_spread", "--schedule", "ppobr", "--per-agent",
                     "--algo", "mappo", "--no-share-parameters", "--total-timesteps", "256",
                     "--num-envs", "2", "--num-steps", "64", "--no-progress", "--run-dir", str(run),
                     "--env-kwargs", '{"N": 3}'])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["iterations"] == 2 and set(summary["epsilon"]) == {"agent_0", "agent_1", "agent_2"}
    config = json.loads((run / "config.json").read_text())
    assert config["kind"] == "marl" and config["algo"] == "mappo" and config["share_parameters"] is False
    assert (run / "checkpoints" / "latest.pt").is_file()
    assert list(run.glob("events.out.tfevents.*"))
    rows = read_metrics(run)
    assert len(rows) == 2 and "epsilon/agent_2" in rows[0]

    assert ppobr_main(["evaluate", str(run), "--episodes", "3"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 3 and result["mean_length"] == 25
    assert -80 < result["mean_return"] < 0 and result["std_return"] >= 0
    assert set(k for k in result if k.startswith("mean_return/")) == {f"mean_return/agent_{i}" for i in range(3)}

    plot = pytest.importorskip("ppobr.plot")
    out = tmp_path / "curves.png"
    assert plot.main([str(run), "-o", str(out)]) in (0, None)
    assert out.stat().st_size > 0


def test_evaluate_a_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"kind": "marl", "env": "ppobr.marl.toy"}))
    assert ppobr_main(["evaluate", str(run)]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_learns_simple_spread_quickly():
    """Fixed seed, 24k env steps (~12 s): clearly better than random (about -27 per agent)."""
    cfg = MARLConfig(env="mpe2.simple_spread", total_timesteps=24 * 1024, gamma=0.95, seed=1,
                     progress=False, tensorboard=False)
    rows = MARLTrainer(cfg).train()
    first = rows[0]["episode_return_mean"]
    last = float(np.mean([r["episode_return_mean"] for r in rows[-4:]]))
    assert first < -26.0
    assert last > -23.0, [round(r["episode_return_mean"], 1) for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_learns_simple_spread_to_sb3_level(algo):
    """200k env steps: at least as good as SB3 + SuperSuit's -22 per agent (ANCHORS.md)."""
    cfg = MARLConfig(env="mpe2.simple_spread", algo=algo, total_timesteps=200_000, gamma=0.95,
                     seed=1, progress=False, tensorboard=False)
    rows = MARLTrainer(cfg).train()
    last = float(np.mean([r["episode_return_mean"] for r in rows[-10:]]))
    assert last > -22.0, last


def test_same_seed_same_metrics():
    kw = dict(env="mpe2.simple_spread", total_timesteps=2 * 64)
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]  # noqa: E731
    a = strip(MARLTrainer(small(**kw)).train())
    assert a == strip(MARLTrainer(small(**kw)).train())
    assert a != strip(MARLTrainer(small(seed=4, **kw)).train())


def test_mpe_preset_reuses_env_instances_with_identical_metrics():
    """The mpe preset turns fresh_env_per_episode off: an MPE reset rebuilds the world from the
    seed, so reusing an instance across episodes gives exactly the run new instances give."""
    kw = dict(env="mpe2.simple_spread", num_steps=40, total_timesteps=3 * 80)  # 4+ episode ends
    assert small(**kw).resolved().fresh_env_per_episode is False
    assert small(env="pettingzoo.butterfly.knights_archers_zombies").resolved().fresh_env_per_episode is True
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]  # noqa: E731
    reused = strip(MARLTrainer(small(**kw)).train())
    fresh = strip(MARLTrainer(small(fresh_env_per_episode=True, **kw)).train())
    assert sum(r["episodes"] for r in reused) >= 4
    assert reused == fresh


def test_fresh_env_flags_and_resume_keep_the_runs_setting(tmp_path):
    from ppobr.marl.cli import parse_config

    assert parse_config([]).fresh_env_per_episode is None
    assert parse_config(["--fresh-env-per-episode"]).fresh_env_per_episode is True
    assert parse_config(["--no-fresh-env-per-episode"]).fresh_env_per_episode is False
    assert parse_config(["--fresh-env-per-episode", "False"]).fresh_env_per_episode is False
    # a run started with fresh instances (as every run before the mpe preset) resumes with them
    kw = dict(env="mpe2.simple_spread", total_timesteps=2 * 64, run_dir=str(tmp_path / "run"))
    tr = MARLTrainer(small(fresh_env_per_episode=True, **kw))
    tr.train(max_iterations=1)
    tr.close()
    resumed = MARLTrainer(small(resume=True, **kw))
    assert resumed.cfg.fresh_env_per_episode is True and resumed.vec.fresh_env_per_episode is True
    resumed.train()
    resumed.close()
