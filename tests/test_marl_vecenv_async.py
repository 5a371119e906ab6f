"""``--vector-env async`` for multi-agent envs: the same steps, resets, deaths, final observations
and snapshots as the in-process vectoriser, seed for seed; errors that name the env; no worker
left behind (close, a failed start, an exception, Ctrl-C, a killed parent)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from ppobr.checkpoint import CheckpointError
from ppobr.cli import main as ppobr_main
from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.marl.envs import describe_env, load_env_factory
from ppobr.marl.toy import CueEnv
from ppobr.marl.trainer import TIMING_KEYS
from ppobr.marl.vecenv import MultiAgentVecEnv
from ppobr.marl.vecenv_async import AsyncMultiAgentVecEnv, EnvWorkerError, EnvWorkerValueError
from ppobr.runlog import read_metrics

REPO = Path(__file__).resolve().parents[1]
FIELDS = ("obs", "alive", "state", "reward", "terminated", "truncated", "final_obs", "final_state",
          "reset_mask")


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


def same_step(x, y) -> None:
    for name in FIELDS:
        a, b = getattr(x, name), getattr(y, name)
        if a is None or b is None:
            assert a is None and b is None, name
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
            assert a.dtype == b.dtype, name
    assert [(e.returns, e.length) for e in x.episodes] == [(e.returns, e.length) for e in y.episodes]


CASES = {
    # agent_1 dies mid-episode; truncation at 7 steps; a new env per episode; env.state()
    "toy-deaths": ("ppobr.marl.toy", {"n_actions": [2, 3], "max_cycles": 7, "die_at": {"agent_1": 3}},
                   dict(with_state=True, fresh_env_per_episode=True)),
    # the lean AEC step, a reused instance, a centralised state, 25-step episodes
    "spread": ("mpe2.simple_spread", {"max_cycles": 9}, dict(with_state=True, fresh_env_per_episode=False)),
    # continuous actions (clipped in the parent), falls that end episodes at different steps
    "multiwalker": ("pettingzoo.sisl.multiwalker", {"max_cycles": 30}, dict(with_state=False)),
}


def actions_for(spec, rng, n, num_envs):
    if spec.discrete:
        return rng.integers(0, np.asarray(spec.action_dims), size=(n, num_envs, spec.num_agents))
    return rng.uniform(-1.5, 1.5, size=(n, num_envs, spec.num_agents, spec.max_action_dim)).astype(np.float32)


@pytest.mark.parametrize("name", CASES)
def test_async_equals_sync_seed_for_seed(name):
    path, kwargs, opts = CASES[name]
    make = load_env_factory(path, kwargs)
    spec = describe_env(make())
    E = 5  # blocks of 2, 2, 1: uneven, and the first one stepped in this process
    actions = actions_for(spec, np.random.default_rng(0), 40, E)
    sync = MultiAgentVecEnv(make, E, spec, seed=11, **opts)
    with AsyncMultiAgentVecEnv(make, E, spec, seed=11, num_workers=3, **opts) as vec:
        assert len(vec.worker_pids) == 2
        same_step(sync.reset(), vec.reset())
        resets = 0
        for a in actions:
            x, y = sync.step(a), vec.step(a)
            same_step(x, y)
            resets += int(x.reset_mask.sum())
        assert resets >= E  # every copy went through at least one autoreset
        assert vec.snapshot()["rng"] == sync.snapshot()["rng"]  # the same seeds were drawn
    sync.close()


@pytest.mark.parametrize("first,second", [("sync", "async"), ("async", "sync")])
def test_a_snapshot_of_either_backend_restores_on_the_other(first, second):
    make = load_env_factory("ppobr.marl.toy", {"n_actions": [2, 3], "max_cycles": 6, "die_at": {"agent_1": 2}})
    spec = describe_env(make())

    def build(kind, seed):
        if kind == "sync":
            return MultiAgentVecEnv(make, 3, spec, seed=seed, with_state=True)
        return AsyncMultiAgentVecEnv(make, 3, spec, seed=seed, with_state=True, num_workers=2)

    rng = np.random.default_rng(1)
    a = build(first, 4)
    a.reset()
    for act in actions_for(spec, rng, 9, 3):  # mid-episode, after a reset and a death
        a.step(act)
    snap = a.snapshot()
    future = actions_for(spec, rng, 12, 3)
    ref = [a.step(act) for act in future]
    a.close()
    b = build(second, 999)  # another seed: everything must come from the snapshot
    b.restore(snap)
    for act, r in zip(future, ref):
        same_step(b.step(act), r)
    b.close()


def test_a_snapshot_that_does_not_replay_is_a_checkpoint_error_and_closes_the_workers():
    make = load_env_factory("ppobr.marl.toy", {"n_actions": [2, 3]})
    spec = describe_env(make())
    sync = MultiAgentVecEnv(make, 2, spec, seed=0)
    sync.reset()
    sync.step(np.zeros((2, 2), np.int64))
    snap = sync.snapshot()
    snap["copies"][1]["obs"] = snap["copies"][1]["obs"] + 1.0
    vec = AsyncMultiAgentVecEnv(make, 2, spec, seed=0, num_workers=2)
    pids = vec.worker_pids
    with pytest.raises(CheckpointError, match="replaying env copy 1 from its seed"):
        vec.restore(snap)
    assert wait_gone(pids) == []


# ---- errors -------------------------------------------------------------------------------------
class Exploding(CueEnv):
    """Raises ``error`` on its 4th step, in a worker process only (never in the test's own)."""

    def __init__(self, error: Exception | None = None, **kw):
        super().__init__(**kw)
        self.error, self.steps = error or RuntimeError("the reactor melted"), 0

    def step(self, actions):
        self.steps += 1
        if self.steps == 4 and os.getpid() != PARENT:
            raise self.error
        return super().step(actions)


PARENT = os.getpid()


def exploding(error=None):
    kw = {} if error is None else {"error": error}
    make = lambda: Exploding(n_actions=[2, 3], max_cycles=50, **kw)  # noqa: E731
    return make, describe_env(make())


def test_an_env_raising_in_a_worker_names_the_env_and_the_copy_and_closes_the_vectoriser():
    make, spec = exploding()
    vec = AsyncMultiAgentVecEnv(make, 4, spec, seed=0, num_workers=2)  # copies 2 and 3 in a worker
    pids = vec.worker_pids
    vec.reset()
    for _ in range(3):
        vec.step(np.zeros((4, 2), np.int64))
    with pytest.raises(EnvWorkerError, match=r"env copy 2 \(cue_v0\) raised RuntimeError in its worker "
                                             r"process: the reactor melted") as info:
        vec.step(np.zeros((4, 2), np.int64))
    assert not isinstance(info.value, ValueError)  # a bug in the env, not bad input
    assert "worker traceback" in str(info.value) and "in step" in str(info.value)
    assert wait_gone(pids) == []
    with pytest.raises(EnvWorkerError, match="closed"):
        vec.step(np.zeros((4, 2), np.int64))
    vec.close()  # idempotent


def test_a_value_error_in_a_worker_stays_a_value_error_the_cli_shows_in_one_line():
    make, spec = exploding(ValueError("agent 'x' is in env.agents but got no observation"))
    with AsyncMultiAgentVecEnv(make, 2, spec, seed=0, num_workers=2, env_name="my.env") as vec:
        vec.reset()
        for _ in range(3):
            vec.step(np.zeros((2, 2), np.int64))
        with pytest.raises(EnvWorkerValueError, match=r"^env copy 1 \(my.env\) raised ValueError in its "
                                                      r"worker process: agent 'x'"):
            vec.step(np.zeros((2, 2), np.int64))


def test_an_env_failing_to_build_in_a_worker_is_reported():
    def make():
        if os.getpid() != PARENT:
            raise ImportError("no module named 'box2d'")
        return CueEnv()

    spec = describe_env(make())
    with pytest.raises(EnvWorkerError, match=r"env copy 2 \(cue_v0\) raised ImportError .*no module named 'box2d'"):
        AsyncMultiAgentVecEnv(make, 3, spec, seed=0, num_workers=2)


def test_a_worker_that_dies_is_reported():
    class Dying(CueEnv):
        def step(self, actions):
            if os.getpid() != PARENT:
                os._exit(3)
            return super().step(actions)

    make = lambda: Dying(n_actions=[2, 3])  # noqa: E731
    vec = AsyncMultiAgentVecEnv(make, 2, describe_env(make()), seed=0, num_workers=2)
    vec.reset()
    with pytest.raises(EnvWorkerError, match=r"worker process of env copies 1\.\.1 \(cue_v0\) died \(exit code 3\)"):
        vec.step(np.zeros((2, 2), np.int64))


def test_bad_worker_count_and_backend_are_one_clear_error():
    make = load_env_factory("ppobr.marl.toy", {})
    with pytest.raises(ValueError, match=r"num_workers=0: use an integer >= 1"):
        AsyncMultiAgentVecEnv(make, 2, describe_env(make()), seed=0, num_workers=0)
    with pytest.raises(ValueError, match=r"vector_env='threads' is invalid: choose one of sync, async, auto"):
        MARLConfig(vector_env="threads").validate(partial=True)  # type: ignore[arg-type]


# ---- the trainer ----------------------------------------------------------------------------------
def small(**kw):
    base = dict(env="ppobr.marl.toy", env_kwargs='{"n_actions": [2, 3], "max_cycles": 9, "die_at": {"agent_1": 4}}',
                num_envs=3, num_steps=16, num_minibatches=2, update_epochs=2, hidden_size=16,
                total_timesteps=4 * 48, algo="mappo", progress=False, tensorboard=False, seed=5)
    base.update(kw)
    return MARLConfig(**base)


def strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def test_trainer_async_gives_the_sync_metrics_and_resumes_across_backends(tmp_path):
    ref = strip(MARLTrainer(small(vector_env="sync")).train())
    tr = MARLTrainer(small(vector_env="async"))
    assert isinstance(tr.vec, AsyncMultiAgentVecEnv)
    assert strip(tr.train()) == ref
    tr.close()

    run = str(tmp_path / "run")
    tr = MARLTrainer(small(vector_env="sync", run_dir=run, checkpoint_every=1))
    tr.train(max_iterations=2)
    tr.close()
    tr = MARLTrainer(small(vector_env="async", run_dir=run, resume=True, checkpoint_every=1))
    assert tr.iteration == 2
    tr.train(max_iterations=1)
    tr.close()
    tr = MARLTrainer(small(vector_env="sync", run_dir=run, resume=True, checkpoint_every=1))
    tr.train()
    tr.close()
    assert strip(read_metrics(run)) == ref
    assert json.loads((tmp_path / "run" / "config.json").read_text())["vector_env"] == "sync"


@pytest.mark.parametrize("cores,num_envs,expected", [(2, 3, "async"), (1, 3, "sync"), (8, 1, "sync")])
def test_auto_resolves_from_the_cores_and_copies_and_config_json_records_it(tmp_path, monkeypatch,
                                                                            cores, num_envs, expected):
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    tr = MARLTrainer(small(vector_env="auto", num_envs=num_envs, run_dir=str(tmp_path / "r")))
    assert tr.cfg.vector_env == expected and tr.vec.backend == expected
    tr.close()
    assert json.loads((tmp_path / "r" / "config.json").read_text())["vector_env"] == expected


@pytest.fixture
def async_instances(monkeypatch):
    """Every AsyncMultiAgentVecEnv built during the test."""
    made = []
    original = AsyncMultiAgentVecEnv.__init__

    def record(self, *a, **kw):
        made.append(self)
        original(self, *a, **kw)

    monkeypatch.setattr(AsyncMultiAgentVecEnv, "__init__", record)
    return made


def test_a_trainer_that_fails_to_start_leaves_no_worker(tmp_path, async_instances):
    run = str(tmp_path / "run")
    MARLTrainer(small(vector_env="sync", run_dir=run, total_timesteps=48)).train()
    with pytest.raises(ValueError, match="another config"):  # the resume check, after the envs are built
        MARLTrainer(small(vector_env="async", run_dir=run, resume=True, learning_rate=0.5))
    assert len(async_instances) == 1 and async_instances[0].worker_pids
    assert wait_gone(async_instances[0].worker_pids) == []


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_an_exception_in_training_leaves_no_worker(tmp_path, monkeypatch, async_instances, capsys, error):
    def boom(self, work):
        raise error("stop")

    monkeypatch.setattr(MARLTrainer, "update", boom)
    args = ["train-marl", "--env", "ppobr.marl.toy", "--num-envs", "3", "--num-steps", "8",
            "--total-timesteps", "48", "--vector-env", "async", "--no-progress", "--no-tensorboard",
            "--run-dir", str(tmp_path / "r")]
    if error is KeyboardInterrupt:
        assert ppobr_main(args) == 130
    else:
        with pytest.raises(RuntimeError, match="stop"):
            ppobr_main(args)
    [vec] = async_instances
    assert vec.worker_pids and wait_gone(vec.worker_pids) == []


_SCRIPT = textwrap.dedent("""
    import faulthandler, signal, sys, numpy as np
    # Ctrl-C as a terminal delivers it, even when this test runs under a shell that started it in
    # the background (such a shell ignores SIGINT, and Python then keeps it ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # a hang shows where it is, then ends; counted from the start, so it leaves room for a slow
    # start on a loaded machine (CI at load 15 spent most of 30 s importing and spawning)
    faulthandler.dump_traceback_later(150, exit=True)

    from ppobr.marl.envs import describe_env, load_env_factory
    from ppobr.marl.vecenv_async import AsyncMultiAgentVecEnv
    make = load_env_factory("mpe2.simple_spread", {})
    with AsyncMultiAgentVecEnv(make, 4, describe_env(make()), seed=0, num_workers=3) as vec:
        vec.reset()
        print(*vec.worker_pids, flush=True)
        while True:
            vec.step(np.zeros((4, 3), np.int64))
""")


def _start_script():
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    line = proc.stdout.readline()
    assert line, proc.stderr.read()
    return proc, [int(p) for p in line.split()]


def test_ctrl_c_leaves_no_worker_behind():
    proc, pids = _start_script()
    assert len(pids) == 2
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
    _, err = proc.communicate(timeout=180)
    assert "KeyboardInterrupt" in err, err[-2000:]
    assert err.count("Traceback") == 1, err  # the parent's only: the workers ignore SIGINT
    assert wait_gone(pids) == []


def test_workers_of_a_killed_parent_exit_on_their_own():
    proc, pids = _start_script()
    proc.kill()
    proc.wait(timeout=10)
    assert wait_gone(pids, timeout=15) == []
