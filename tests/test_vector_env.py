"""--vector-env sync | async | envpool: same steps, same metrics, exact resume where it can be,
clean worker shutdown, clear errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from ppobr.ppo import PPOConfig, PPOTrainer
from ppobr.ppo.envs import UnknownEnvError, env_factory
from ppobr.ppo.vecenv import EnvPool
from ppobr.ppo.vecenv_async import AsyncEnvPool, EnvWorkerError
from ppobr.ppo.vector import make_vector_env
from ppobr.runlog import read_metrics

QUIET = dict(progress=False, tensorboard=False)
TIME_KEYS = ("time_s", "steps_per_second", "schedule_time_s")
REPO = Path(__file__).resolve().parents[1]


def tiny(tmp_path, name, **kw) -> PPOConfig:
    base = dict(env="CartPole-v1", num_envs=3, num_steps=64, num_minibatches=2, update_epochs=2,
                total_timesteps=64 * 3 * 6, checkpoint_every=2, run_dir=str(tmp_path / name), **QUIET)
    base.update(kw)
    return PPOConfig(**base)


def strip_time(rows):
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def gone(pid: int) -> bool:
    """Exited (a zombie left for a non-reaping init counts as exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def wait_gone(pids, timeout=10.0) -> list[int]:
    deadline = time.time() + timeout
    while time.time() < deadline and not all(gone(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if not gone(p)]


# ---- config ------------------------------------------------------------------------------
def test_bad_vector_env_is_one_clear_error():
    with pytest.raises(ValueError, match=r"vector_env='threads' is invalid: choose one of sync, async, envpool"):
        PPOConfig(vector_env="threads").validate(partial=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="choose one of sync, async, envpool"):
        make_vector_env("threads", "CartPole-v1", 2, 0)


# ---- async against sync --------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_async_steps_exactly_the_envs_sync_steps(env_id):
    # 3 envs over 2 workers: uneven blocks; Pendulum truncates at 200 steps, CartPole terminates
    make = env_factory(env_id)
    sync, asyn = EnvPool(make, 3, seed=5), AsyncEnvPool(make, 3, seed=5, num_workers=2)
    try:
        assert asyn.single_observation_space == sync.single_observation_space
        np.testing.assert_array_equal(sync.reset(), asyn.reset())
        space = sync.single_action_space
        space.seed(0)
        ended = 0
        for _ in range(250):
            actions = np.stack([space.sample() for _ in range(3)])
            a, b = sync.step(actions), asyn.step(actions)
            for field in ("obs", "rewards", "terminated", "truncated"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            assert a.final_obs.keys() == b.final_obs.keys()
            for i in a.final_obs:
                np.testing.assert_array_equal(a.final_obs[i], b.final_obs[i])
            assert a.episodes == b.episodes
            ended += len(a.episodes)
        assert ended > 0
        sa, sb = sync.state_dict(), asyn.state_dict()
        assert [s["num_actions"] for s in sa["slots"]] == [s["num_actions"] for s in sb["slots"]]
        for x, y in zip(sa["slots"], sb["slots"]):
            np.testing.assert_array_equal(x["actions"], y["actions"])
            assert (x["episode_seed"], x["episode_rng"]) == (y["episode_seed"], y["episode_rng"])
    finally:
        sync.close()
        asyn.close()
    assert wait_gone(asyn.worker_pids) == []


def test_sync_and_async_runs_of_one_seed_give_identical_metrics(tmp_path):
    rows = {}
    for kind in ("sync", "async"):
        t = PPOTrainer(tiny(tmp_path, kind, vector_env=kind, seed=3))
        try:
            rows[kind] = strip_time(t.train())
        finally:
            t.close()
    assert len(rows["sync"]) == 6 and any(r["episodes"] for r in rows["sync"])
    assert rows["async"] == rows["sync"]


@pytest.mark.parametrize("first,then", [("async", "async"), ("sync", "async"), ("async", "sync")])
def test_async_resume_is_exact_and_may_switch_backend(tmp_path, first, then):
    full = PPOTrainer(tiny(tmp_path, "full"))
    try:
        rows_full = full.train()
    finally:
        full.close()
    part = PPOTrainer(tiny(tmp_path, "part", vector_env=first))
    part.train(until_step=part.cfg.batch_size * 3)
    part.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # exact: no fresh-episode warning
        resumed = PPOTrainer(tiny(tmp_path, "part", vector_env=then, resume=True))
    try:
        assert resumed.iteration == 3
        resumed.train()
    finally:
        resumed.close()
    assert strip_time(read_metrics(tmp_path / "part")) == strip_time(rows_full)


# ---- workers: errors and shutdown ----------------------------------------------------------
class ExplodingEnv(gym.Env):
    """Raises on its 5th step, in the env whose reset seed is 101."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.bomb = 0, seed == 101
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.bomb and self.t == 5:
            raise RuntimeError("the reactor melted")
        return np.zeros(2, np.float32), 0.0, False, False, {}


def test_an_env_raising_in_a_worker_names_the_env_and_closes_the_pool():
    pool = AsyncEnvPool(ExplodingEnv, 3, seed=100, num_workers=3)
    pids = pool.worker_pids
    pool.reset()
    for _ in range(4):
        pool.step(np.zeros(3, np.int64))
    with pytest.raises(EnvWorkerError, match=r"env 1 \(ExplodingEnv\) raised in its worker process: "
                                             r"RuntimeError: the reactor melted"):
        pool.step(np.zeros(3, np.int64))
    assert wait_gone(pids) == []
    with pytest.raises(EnvWorkerError, match="closed"):
        pool.step(np.zeros(3, np.int64))
    pool.close()  # idempotent


def test_an_env_failing_to_build_in_a_worker_is_reported():
    calls = []

    def make():
        calls.append(1)
        if len(calls) > 1:  # the parent's probe builds; the workers' builds fail
            raise ValueError("no such level")
        return ExplodingEnv()

    with pytest.raises(EnvWorkerError, match=r"env 0 \(ExplodingEnv\) raised .*ValueError: no such level"):
        AsyncEnvPool(make, 2, seed=0, num_workers=1)


def test_close_and_with_exit_stop_every_worker():
    with AsyncEnvPool(env_factory("CartPole-v1"), 4, seed=0) as pool:
        pids = pool.worker_pids
        pool.reset()
        assert not any(gone(p) for p in pids)
    assert wait_gone(pids) == []


_SCRIPT = textwrap.dedent("""
    import faulthandler, sys, numpy as np
    faulthandler.dump_traceback_later(20, exit=True)  # a hang shows where it is, then ends

    from ppobr.ppo.envs import env_factory
    from ppobr.ppo.vecenv_async import AsyncEnvPool
    with AsyncEnvPool(env_factory("CartPole-v1"), 4, seed=0, num_workers=2) as pool:
        pool.reset()
        print(*pool.worker_pids, flush=True)
        while True:
            pool.step(np.zeros(4, np.int64))
""")


def _start_script():
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    line = proc.stdout.readline()
    assert line, proc.stderr.read()
    return proc, [int(p) for p in line.split()]


# Once, in a fresh-clone CI run on a loaded 2-core machine (load ~6), the parent did not exit
# within 30 s of the Ctrl-C; not reproduced in later runs under load 4. Behind the slow marker
# until the cause is found; the dump above prints where a hang sits.
@pytest.mark.slow
def test_ctrl_c_leaves_no_worker_behind():
    proc, pids = _start_script()
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
    _, err = proc.communicate(timeout=60)
    assert "KeyboardInterrupt" in err
    assert err.count("Traceback") == 1, err  # the parent's only: the workers ignore SIGINT
    assert wait_gone(pids) == []


def test_workers_of_a_killed_parent_exit_on_their_own():
    proc, pids = _start_script()
    proc.kill()
    proc.wait(timeout=10)
    assert wait_gone(pids, timeout=15) == []


# ---- envpool ---------------------------------------------------------------------------------
def test_missing_envpool_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "envpool", None)  # import envpool now raises ImportError
    with pytest.raises(ImportError, match=r"needs the envpool package: pip install -e '\.\[envpool\]'"):
        make_vector_env("envpool", "CartPole-v1", 2, 0)


def test_envpool_maps_only_the_same_env():
    pytest.importorskip("envpool")
    from ppobr.ppo.vecenv_envpool import envpool_task

    assert envpool_task("ALE/Pong-v5") == "Pong-v5"
    assert envpool_task("Hopper-v5") == "Hopper-v5"
    with pytest.raises(UnknownEnvError, match=r"use ALE/Pong-v5"):
        envpool_task("PongNoFrameskip-v4")
    with pytest.raises(UnknownEnvError, match=r"envpool has only Hopper-v3, Hopper-v4, Hopper-v5.*does not swap"):
        envpool_task("Hopper-v9")
    with pytest.raises(UnknownEnvError, match=r"does not support 'MyEnv-v0'.*CartPole-v1.*ALE/<Game>-v5"):
        envpool_task("MyEnv-v0")
    with pytest.raises(ValueError, match="env-kwargs"):
        make_vector_env("envpool", "CartPole-v1", 2, 0, env_kwargs={"sutton_barto_reward": True})


def test_envpool_autoresets_on_the_same_step():
    pytest.importorskip("envpool")
    with make_vector_env("envpool", "CartPole-v1", 3, seed=1) as pool:
        obs = pool.reset()
        assert obs.shape == (3, 4)
        lengths, steps = np.zeros(3, int), 0
        rng = np.random.default_rng(0)
        while steps < 400:
            res = pool.step(rng.integers(0, 2, 3))
            steps += 1
            lengths += 1
            done = res.terminated | res.truncated
            assert sorted(res.final_obs) == list(np.flatnonzero(done))
            for i in np.flatnonzero(done):
                assert np.all(np.abs(res.obs[i]) <= 0.05)  # CartPole's reset state, not the end
                assert not np.array_equal(res.final_obs[i], res.obs[i])
            # CartPole pays 1 a step: an episode's return is its length
            assert sorted(res.episodes) == sorted((float(lengths[i]), int(lengths[i]))
                                                  for i in np.flatnonzero(done))
            lengths[done] = 0
        assert pool.state_dict()["backend"] == "envpool"


def test_envpool_atari_frames_match_ours_in_shape():
    pytest.importorskip("envpool")
    pytest.importorskip("ale_py")
    with make_vector_env("envpool", "ALE/Pong-v5", 2, seed=0) as pool, \
            make_vector_env("sync", "ALE/Pong-v5", 2, seed=0) as ours:
        assert pool.single_observation_space == ours.single_observation_space
        assert pool.single_action_space == ours.single_action_space
        obs = pool.reset()
        assert obs.dtype == np.uint8 and obs.shape == (2, 4, 84, 84)
        res = pool.step(np.array([2, 3]))
        assert set(np.unique(res.rewards)) <= {-1.0, 0.0, 1.0}


def test_envpool_resume_starts_fresh_episodes_with_one_warning(tmp_path):
    pytest.importorskip("envpool")
    part = PPOTrainer(tiny(tmp_path, "ep", vector_env="envpool"))
    part.train(until_step=part.cfg.batch_size * 2)
    part.close()
    for expected, kind in enumerate(("envpool", "sync"), start=2):
        # envpool's checkpoint has nothing to replay, on any backend
        with pytest.warns(RuntimeWarning, match="envpool.*start fresh episodes") as rec:
            t = PPOTrainer(tiny(tmp_path, "ep", vector_env=kind, resume=True))
        assert len([w for w in rec if issubclass(w.category, RuntimeWarning)]) == 1
        try:
            assert t.iteration == expected
            assert len(t.train(max_iterations=1)) == 1
        finally:
            t.close()
