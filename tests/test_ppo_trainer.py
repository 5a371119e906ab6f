"""Single-agent trainer: learning, exact resume, truncation bootstrapping, families, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from ppobr.checkpoint import CheckpointError
from ppobr.errors import TrainingDivergedError
from ppobr.ppo import PPOConfig, PPOTrainer, load_policy
from ppobr.ppo.trainer import RunExistsError
from ppobr.runlog import ConfigMismatchError, read_metrics
from ppobr.schedules import ConstantSchedule, PPOBRSchedule

QUIET = dict(progress=False, tensorboard=False)
TIME_KEYS = ("time_s", "steps_per_second", "schedule_time_s")


def tiny(tmp_path, name="run", **kw) -> PPOConfig:
    base = dict(env="CartPole-v1", num_envs=2, num_steps=64, num_minibatches=2, update_epochs=2,
                total_timesteps=64 * 2 * 8, checkpoint_every=2, run_dir=str(tmp_path / name), **QUIET)
    base.update(kw)
    return PPOConfig(**base)


def strip_time(rows):
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def test_cartpole_learns_within_150k_steps(tmp_path):
    # four seeds in one population (about the cost of one run alone); a random policy scores ~22
    from ppobr.ppo import PPOPopulation

    pop = PPOPopulation([PPOConfig(env="CartPole-v1", seed=s, total_timesteps=500_000,
                                   run_dir=str(tmp_path / f"cp{s}"), **QUIET) for s in (1, 2, 3, 4)])
    rows = pop.train(until_step=150_000)
    pop.close()
    best = sorted(max(r["episode_return_last100"] or 0 for r in member) for member in rows)
    assert all(len(member) == 150_000 // 512 + 1 for member in rows)
    assert best[0] >= 300 and np.median(best) >= 350, f"best mean returns of the last 100 episodes: {best}"


@pytest.mark.parametrize("env", ["CartPole-v1", "Pendulum-v1"])
@pytest.mark.parametrize("schedule", ["ppobr", "kl"])
def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path, env, schedule):
    kw = dict(env=env, schedule=schedule)
    if env == "Pendulum-v1":  # mujoco preset: obs + reward normalisation, 200-step truncation
        kw.update(num_steps=160, total_timesteps=2 * 160 * 8)
    full = PPOTrainer(tiny(tmp_path, "full", **kw))
    rows_full = full.train()
    full.close()

    part = PPOTrainer(tiny(tmp_path, "part", **kw))
    part.train(until_step=part.cfg.batch_size * 3)  # stops after iteration 3, checkpoint written
    part.close()
    resumed = PPOTrainer(tiny(tmp_path, "part", resume=True, **kw))
    assert resumed.iteration == 3
    resumed.train()
    resumed.close()
    rows_resumed = read_metrics(tmp_path / "part")
    assert len(rows_resumed) == len(rows_full) == 8
    assert strip_time(rows_resumed) == strip_time(rows_full)


def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    args = ["--env", "CartPole-v1", "--num-envs", "2", "--num-steps", "128", "--num-minibatches", "2",
            "--update-epochs", "2", "--total-timesteps", str(256 * 120), "--checkpoint-every", "3",
            "--no-progress", "--no-tensorboard", "--seed", "3"]
    cmd = [sys.executable, "-m", "ppobr.cli", "train"]
    ref = subprocess.run(cmd + args + ["--run-dir", str(tmp_path / "ref")], capture_output=True, text=True)
    assert ref.returncode == 0, ref.stderr

    killed_dir = tmp_path / "killed"
    proc = subprocess.Popen(cmd + args + ["--run-dir", str(killed_dir)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        if (killed_dir / "checkpoints" / "latest.pt").exists() and len(read_metrics(killed_dir)) >= 10:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, "the run finished before it could be killed"
    assert len(read_metrics(killed_dir)) < 120
    res = subprocess.run(cmd + args + ["--run-dir", str(killed_dir), "--resume"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert strip_time(read_metrics(killed_dir)) == strip_time(read_metrics(tmp_path / "ref"))


class _CountEnv(gym.Env):
    """obs = [t]; reward 1; truncated after 3 steps (never terminated)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)], np.float32), 1.0, False, self.t >= 3, {}


gym.register("PPOBRCount-v0", entry_point=_CountEnv)


def test_truncated_steps_bootstrap_from_the_final_observation(tmp_path):
    t = PPOTrainer(tiny(tmp_path, env="PPOBRCount-v0", num_envs=1, num_steps=6, num_minibatches=1,
                        total_timesteps=6, preset="classic"))
    buf, episodes = t.collect()
    assert buf.truncated[:, 0].tolist() == [False, False, True, False, False, True]
    final_value = t._value(np.array([[3.0]], np.float32))[0]
    assert buf.next_values[2, 0] == pytest.approx(final_value, abs=1e-6)
    assert buf.next_values[5, 0] == pytest.approx(final_value, abs=1e-6)
    # the step after the truncation starts a new episode from obs 0
    assert buf.obs[3, 0, 0] == 0.0
    assert buf.next_values[0, 0] == pytest.approx(buf.values[1, 0])
    assert [e[1] for e in episodes] == [3, 3]


def test_python_api_schedule_object_predict_and_save(tmp_path):
    sched = PPOBRSchedule(lambda1=0.7)
    t = PPOTrainer(tiny(tmp_path), schedule=sched)
    rows = t.train()
    assert t.schedule is sched
    assert [r["epsilon"] for r in rows][-1] == pytest.approx(sched.value)
    assert all(sched.eps_min <= r["epsilon"] <= sched.eps_max for r in rows)
    path = t.save(tmp_path / "copy.pt")
    t.close()
    policy = load_policy(path)
    obs, _ = gym.make("CartPole-v1").reset(seed=0)
    a = policy.predict(obs)
    assert a in (0, 1)
    assert policy.predict(np.stack([obs, obs])).shape == (2,)
    t2 = PPOTrainer(tiny(tmp_path, "const"), schedule=0.1)
    assert isinstance(t2.schedule, ConstantSchedule)
    assert {r["epsilon"] for r in t2.train()} == {0.1}


def test_metrics_have_the_published_keys(tmp_path):
    t = PPOTrainer(tiny(tmp_path, tensorboard=True))
    t.train()
    rows = read_metrics(tmp_path / "run")
    for key in ("iteration", "global_step", "time_s", "epsilon", "entropy", "episode_return_mean",
                "episodes", "approx_kl", "clip_fraction", "policy_loss", "value_loss",
                "explained_variance", "steps_per_second", "schedule_time_s"):
        assert key in rows[0], key
    assert [r["iteration"] for r in rows] == list(range(1, 9))
    assert rows[-1]["global_step"] == 1024
    assert list((tmp_path / "run").glob("events.out.tfevents.*"))
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["env"] == "CartPole-v1" and cfg["kind"] == "ppo" and cfg["preset"] == "classic"


def test_kl_ppo_logs_beta_and_no_epsilon(tmp_path):
    rows = PPOTrainer(tiny(tmp_path, schedule="kl")).train()
    assert all(r["epsilon"] is None and r["clip_fraction"] == 0.0 for r in rows)
    assert all(r["kl_beta"] > 0 for r in rows)


def test_nan_loss_stops_and_keeps_last_checkpoint(tmp_path):
    t = PPOTrainer(tiny(tmp_path, checkpoint_every=1))
    t.train(until_step=256)
    ckpt = tmp_path / "run" / "checkpoints" / "latest.pt"
    before = ckpt.read_bytes()
    with torch.no_grad():
        t.net.critic[0].weight.fill_(float("nan"))
    with pytest.raises(TrainingDivergedError, match="loss became nan"):
        t.train()
    assert ckpt.read_bytes() == before


@pytest.mark.smoke
def test_mujoco_and_atari_smoke(tmp_path):
    t = PPOTrainer(tiny(tmp_path, "hop", env="Hopper-v5", num_envs=1, num_steps=64, total_timesteps=128))
    assert t.cfg.preset == "mujoco" and t.cfg.normalize_obs and t.cfg.normalize_reward
    rows = t.train()
    assert len(rows) == 2 and np.isfinite(rows[-1]["value_loss"])
    t.close()
    pytest.importorskip("ale_py")
    a = PPOTrainer(tiny(tmp_path, "pong", env="ALE/Pong-v5", num_envs=2, num_steps=16, update_epochs=1,
                        total_timesteps=32))
    assert a.cfg.preset == "atari" and a.cfg.clip_coef == 0.1
    assert a.obs_space.shape == (4, 84, 84) and a.next_obs.dtype == np.uint8
    assert len(a.train()) == 1
    a.close()


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="not divisible by num_minibatches=3"):
        PPOTrainer(tiny(tmp_path, num_minibatches=3))
    with pytest.raises(ValueError, match="learning_rate"):
        PPOTrainer(tiny(tmp_path, learning_rate=-1.0))
    with pytest.raises(ValueError, match="gamma"):
        PPOTrainer(tiny(tmp_path, gamma=1.5))
    with pytest.raises(ValueError, match="unknown schedule"):
        PPOTrainer(tiny(tmp_path, schedule="ppo-br"))
    with pytest.raises(ValueError, match="did you mean CartPole-v1"):
        PPOTrainer(tiny(tmp_path, env="CartPole-v2"))
    with pytest.raises(ValueError, match="picks entries of a Dict or Tuple observation"):
        PPOTrainer(tiny(tmp_path, obs_keys="image"))  # Blackjack's Tuple observation trains now (test_spaces)


def test_run_dir_and_resume_errors(tmp_path):
    PPOTrainer(tiny(tmp_path)).train()
    with pytest.raises(RunExistsError, match="--resume"):
        PPOTrainer(tiny(tmp_path))
    with pytest.raises(ConfigMismatchError, match="learning_rate"):
        PPOTrainer(tiny(tmp_path, learning_rate=1e-3, resume=True))
    with pytest.raises(CheckpointError, match="does not exist"):
        PPOTrainer(tiny(tmp_path, "nothing", resume=True))
    (tmp_path / "run" / "checkpoints" / "latest.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        PPOTrainer(tiny(tmp_path, resume=True))
    with pytest.raises(CheckpointError, match="corrupt"):
        load_policy(tmp_path / "run")


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ppobr.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "PPOBR_DEBUG": ""})


@pytest.mark.parametrize(
    "args, needle",
    [
        (["train", "--env", "CartPol-v1"], "did you mean CartPole-v1"),
        (["train", "--obs-keys", "image"], "--obs-keys picks entries of a Dict or Tuple"),
        (["train", "--num-minibatches", "3"], "inconsistent batch settings"),
        (["train", "--schedule", "ppobr:lambda1=-1"], "lambda1"),
        (["train", "--run-dir", "nowhere", "--resume"], "cannot resume"),
        (["evaluate", "no/such/run"], "not a ppobr run directory"),
        (["trian"], "did you mean 'train'"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    res = _cli(*args, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], res.stderr


@pytest.mark.smoke
def test_cli_train_evaluate_plot_and_corrupt_resume(tmp_path):
    run = tmp_path / "r"
    res = _cli("train", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
               "--total-timesteps", "512", "--run-dir", str(run), "--no-progress", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    ev = _cli("evaluate", str(run), "--episodes", "3", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr
    out = json.loads(ev.stdout)
    assert out["episodes"] == 3 and len(out["returns"]) == 3
    assert out["mean_return"] == pytest.approx(np.mean(out["returns"]))
    png = tmp_path / "p.png"
    pl = _cli("plot", str(run), str(run), "-o", str(png), cwd=tmp_path)
    assert pl.returncode == 0, pl.stderr
    assert png.stat().st_size > 1000
    (run / "checkpoints" / "latest.pt").write_bytes(b"\x00" * 10)
    bad = _cli("train", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
               "--total-timesteps", "512", "--run-dir", str(run), "--no-progress", "--resume", cwd=tmp_path)
    assert bad.returncode == 2 and "corrupt" in bad.stderr and "Traceback" not in bad.stderr


def test_atari_cnn_in_nhwc_gives_the_nchw_values_and_gradients():
    import copy

    import torch
    from gymnasium import spaces

    from ppobr.ppo.networks import NatureCNNActorCritic

    torch.manual_seed(0)
    net = NatureCNNActorCritic(spaces.Discrete(6))
    assert net.trunk[0].weight.is_contiguous(memory_format=torch.channels_last)
    ref = copy.deepcopy(net).to(memory_format=torch.contiguous_format)
    obs = torch.randint(0, 256, (16, 4, 84, 84), dtype=torch.uint8)
    actions = torch.randint(0, 6, (16,))
    outs = []
    for n in (net, ref):
        logp, ent, v = n.evaluate(obs, actions)
        (logp.sum() + ent.sum() + v.sum()).backward()
        outs.append([logp, ent, v] + [p.grad for p in n.parameters()])
    for a, b in zip(*outs):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
    # a checkpoint round trip keeps the values (the layout is the module's own)
    fresh = NatureCNNActorCritic(spaces.Discrete(6))
    fresh.load_state_dict(ref.state_dict())
    with torch.no_grad():
        assert torch.allclose(fresh.value(obs), ref.value(obs), atol=1e-5)
