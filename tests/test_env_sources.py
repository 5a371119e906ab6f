"""Envs from anywhere: Gymnasium's ``module:EnvId``, factories (``env_fn=``), what config.json
records so that ``ppobr evaluate`` and ``--resume`` rebuild the env in a process that never made
the user's import, and the one line a missing package gets. On real third-party envs: popgym
(registers its envs on import), minigrid (a Dict observation), mpe2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from ppobr.cli import main as ppobr_main
from ppobr.env_sources import EnvSourceError, callable_path, importable
from ppobr.ppo import PPOConfig
from ppobr.ppo.envs import UnknownEnvError, check_env_id, qualified_env, split_env
from ppobr.ppo.evaluate import evaluate_run
from ppobr.ppo.trainer import PPOTrainer
from ppobr.runlog import read_metrics

popgym = pytest.importorskip("popgym")  # the envs extra
pytest.importorskip("minigrid")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
POPGYM = "popgym-PositionOnlyCartPoleEasy-v0"  # a Box observation (position only: needs memory)
TINY = dict(total_timesteps=256, num_envs=2, num_steps=64, num_minibatches=2, update_epochs=1,
            progress=False, tensorboard=False, seed=5)
TINY_FLAGS = ["--total-timesteps", "256", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
              "--update-epochs", "1", "--no-progress", "--no-tensorboard", "--seed", "5"]


class TinyEnv(gym.Env):
    """A user's own env: a 2-D Box observation, two actions, reward for matching the sign of
    the first coordinate, 8 steps an episode."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.obs, {}

    def step(self, action):
        reward = float(int(action) == int(self.obs[0] > 0))
        self.t += 1
        self.obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.obs, reward, False, self.t >= 8, {}


def make_tiny() -> gym.Env:
    return TinyEnv()


def make_spread():
    from mpe2 import simple_spread_v4

    return simple_spread_v4.parallel_env(N=2, max_cycles=25)


def _cli(*args: str, pythonpath: str | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join([pythonpath, env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "ppobr.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=120)


def _fresh_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)


# ---- resolution -------------------------------------------------------------------------
def test_module_syntax_imports_the_module_first_in_a_fresh_process():
    res = _fresh_python(
        "import sys\nfrom ppobr.ppo.envs import check_env_id, make_env\n"
        "assert 'minigrid' not in sys.modules\n"
        "print(check_env_id('minigrid:MiniGrid-Empty-5x5-v0').id)\n"
        "env = make_env('minigrid:MiniGrid-Empty-5x5-v0')\n"
        "print(sorted(env.observation_space.spaces), env.action_space)\n")
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == ["MiniGrid-Empty-5x5-v0", "['direction', 'image', 'mission'] Discrete(7)"]


def test_a_bare_third_party_id_says_which_import_registers_it_in_a_fresh_process():
    res = _fresh_python(f"from ppobr.ppo.envs import check_env_id\ncheck_env_id({POPGYM!r})")
    assert res.returncode != 0
    assert f"popgym registers it on import: --env popgym:{POPGYM}" in res.stderr.strip().splitlines()[-1]


def test_names_split_and_record_with_the_package_that_registers_them():
    assert split_env("minigrid:MiniGrid-Empty-5x5-v0") == ("minigrid", "MiniGrid-Empty-5x5-v0")
    assert split_env("ALE/Pong-v5") == (None, "ALE/Pong-v5")
    assert qualified_env(POPGYM) == f"popgym:{POPGYM}"  # registered by our `import popgym` above
    assert qualified_env("minigrid:MiniGrid-Empty-5x5-v0") == "minigrid:MiniGrid-Empty-5x5-v0"
    # Gymnasium's own envs keep their bare id, also when a module was named
    assert qualified_env("CartPole-v1") == "CartPole-v1"
    assert qualified_env("gymnasium.envs.classic_control:CartPole-v1") == "CartPole-v1"


def test_a_module_that_registers_no_such_id_names_its_close_ones():
    with pytest.raises(UnknownEnvError, match=r"importing minigrid registered no env 'MiniGrid-Empty-5x5-v9'; "
                                              r"did you mean MiniGrid-Empty-5x5-v0"):
        check_env_id("minigrid:MiniGrid-Empty-5x5-v9")


# ---- a missing module: one line naming the pip package ---------------------------------------
def test_a_missing_env_module_names_its_pip_package(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)  # as if not installed
    rc = ppobr_main(["train", "--env", "gymnasium_robotics:PointMaze_UMaze-v3", "--run-dir", "unused"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0] == ("error: --env gymnasium_robotics:PointMaze_UMaze-v3 needs the module 'gymnasium_robotics', "
                      "which is not installed: pip install gymnasium-robotics")
    assert not Path("unused").exists()


def test_a_module_whose_own_dependency_is_missing_names_that_package(monkeypatch, tmp_path):
    (tmp_path / "my_grid_envs.py").write_text("import minigrid  # registers MiniGrid envs\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(sys.modules, "minigrid", None)
    with pytest.raises(EnvSourceError,
                       match=r"importing 'my_grid_envs' failed, it needs 'minigrid': pip install minigrid$"):
        check_env_id("my_grid_envs:MiniGrid-Empty-5x5-v0")


def test_a_missing_pettingzoo_package_names_its_pip_package(monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "mpe2" or m.startswith("mpe2.")] + ["mpe2"]:
        monkeypatch.setitem(sys.modules, name, None)  # as if never installed, whatever ran before
    assert ppobr_main(["train-marl", "--env", "mpe2.simple_spread", "--run-dir", "unused"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot import env module 'mpe2.simple_spread' ("), err
    assert err[0].endswith("); pip install mpe2"), err


# ---- env_fn: a user's own factory --------------------------------------------------------
def test_env_fn_trains_records_its_path_and_the_cli_evaluates_and_resumes_it(tmp_path):
    run = tmp_path / "tiny"
    trainer = PPOTrainer(PPOConfig(run_dir=str(run), **TINY), env_fn=make_tiny)
    trainer.train()
    trainer.close()
    saved = json.loads((run / "config.json").read_text())
    assert saved["env_fn"] == "test_env_sources:make_tiny" and saved["env"] == "TinyEnv"
    assert importable(make_tiny)

    res = _cli("evaluate", str(run), "--episodes", "2", pythonpath=str(HERE))
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["env"] == "TinyEnv" and len(out["returns"]) == 2 and all(0 <= r <= 8 for r in out["returns"])

    res = _cli("train", "--env-fn", "test_env_sources:make_tiny", "--run-dir", str(run), "--resume",
               *TINY_FLAGS[:1], "512", *TINY_FLAGS[2:], pythonpath=str(HERE))
    assert res.returncode == 0, res.stderr
    rows = read_metrics(run)
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]


def test_a_lambda_factory_resumes_from_python_and_the_cli_says_why_it_cannot(tmp_path, capsys):
    run = tmp_path / "lam"

    def factory():  # a local function: no importable path
        return TinyEnv()

    part = PPOTrainer(PPOConfig(run_dir=str(run), **TINY), env_fn=factory)
    part.train(max_iterations=1)
    part.close()
    saved = json.loads((run / "config.json").read_text())
    assert saved["env_fn"] == callable_path(factory) and "<locals>" in saved["env_fn"]

    assert ppobr_main(["evaluate", str(run), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no importable path" in err[0] and "env_fn=" in err[0]
    with pytest.raises(EnvSourceError, match="no importable path"):
        PPOTrainer(PPOConfig(run_dir=str(run), resume=True, **TINY))

    assert evaluate_run(str(run), episodes=2, env_fn=factory)["episodes"] == 2
    resumed = PPOTrainer(PPOConfig(run_dir=str(run), resume=True, **TINY), env_fn=factory)
    assert resumed.iteration == 1
    resumed.train()
    resumed.close()
    assert [r["iteration"] for r in read_metrics(run)] == [1, 2]


def test_a_factory_of_the_wrong_kind_is_one_clear_error(capsys, tmp_path):
    from ppobr.marl import MARLConfig, MARLTrainer

    with pytest.raises(EnvSourceError, match=r"env_fn test_env_sources:make_spread returned a "
                                             r"pettingzoo\..*; PPOTrainer needs a gymnasium.Env \(a PettingZoo env "
                                             r"trains with ppobr.marl.MARLTrainer\)"):
        PPOTrainer(PPOConfig(**TINY), env_fn=make_spread)
    with pytest.raises(EnvSourceError, match=r"returned a gymnasium\.vector\..*SyncVectorEnv; PPOTrainer needs a "
                                             r"gymnasium.Env \(a vector env: return one env"):
        PPOTrainer(PPOConfig(**TINY), env_fn=lambda: gym.make_vec("CartPole-v1", 2, vectorization_mode="sync"))
    with pytest.raises(ValueError, match=r"env_fn test_env_sources:make_tiny built a test_env_sources.TinyEnv, a "
                                         r"single-agent env; MARLTrainer needs a PettingZoo ParallelEnv"):
        MARLTrainer(MARLConfig(total_timesteps=64, num_envs=2, num_steps=32, progress=False), env_fn=make_tiny)
    # from the command line: the same, one line, exit 2, nothing written
    assert ppobr_main(["train", "--env-fn", "test_env_sources:make_spread", "--run-dir", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "PPOTrainer needs a gymnasium.Env" in err[0]
    assert not (tmp_path / "x").exists()


# ---- a run whose env was registered by the user's own import -------------------------------
def test_a_run_on_an_env_registered_by_an_import_evaluates_and_resumes_without_it(tmp_path):
    run = tmp_path / "popgym"
    trainer = PPOTrainer(PPOConfig(env=POPGYM, run_dir=str(run), **TINY))  # after `import popgym` (top)
    trainer.train()
    trainer.close()
    assert json.loads((run / "config.json").read_text())["env"] == f"popgym:{POPGYM}"

    # fresh processes, which never import popgym themselves
    res = _cli("evaluate", str(run), "--episodes", "2")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["env"] == f"popgym:{POPGYM}"
    # --env as the user typed it in Python: the run's recorded module is used
    res = _cli("train", "--env", POPGYM, "--run-dir", str(run), "--resume", *TINY_FLAGS[:1], "512", *TINY_FLAGS[2:])
    assert res.returncode == 0, res.stderr
    assert [r["iteration"] for r in read_metrics(run)] == [1, 2, 3, 4]


def test_the_cli_trains_and_evaluates_minigrid_by_module_syntax(tmp_path):
    run = tmp_path / "grid"
    res = _cli("train", "--env", "minigrid:MiniGrid-Empty-5x5-v0", "--obs-keys", "image,direction",
               "--run-dir", str(run), *TINY_FLAGS)
    assert res.returncode == 0, res.stderr
    assert json.loads((run / "config.json").read_text())["env"] == "minigrid:MiniGrid-Empty-5x5-v0"
    res = _cli("evaluate", str(run), "--episodes", "1")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["episodes"] == 1


# ---- multi-agent -----------------------------------------------------------------------------
def test_marl_env_fn_is_recorded_by_path_and_evaluates(tmp_path, capsys):
    from ppobr.marl import MARLConfig, MARLTrainer
    from ppobr.marl.evaluate import evaluate_run as marl_evaluate

    kw = dict(total_timesteps=64, num_envs=2, num_steps=32, num_minibatches=2, update_epochs=1,
              hidden_size=16, progress=False, tensorboard=False)
    run = tmp_path / "spread"
    tr = MARLTrainer(MARLConfig(run_dir=str(run), **kw), env_fn=make_spread)
    tr.train()
    tr.close()
    saved = json.loads((run / "config.json").read_text())
    assert saved["env"] == "test_env_sources:make_spread" and saved["agents"] == ["agent_0", "agent_1"]
    assert saved["preset"] == "default"  # a user's module: the default family (--preset picks another)
    assert marl_evaluate(str(run), episodes=1)["episodes"] == 1  # rebuilt from the recorded path

    lam = tmp_path / "lam"
    tr = MARLTrainer(MARLConfig(run_dir=str(lam), **kw), env_fn=lambda: make_spread())
    tr.train()
    tr.close()
    assert ppobr_main(["evaluate", str(lam), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no importable path" in err[0]
    assert marl_evaluate(str(lam), episodes=1, env_fn=make_spread)["episodes"] == 1


def test_marl_accepts_gymnasium_style_module_syntax(tmp_path):
    from ppobr.marl.envs import resolve_env_path

    assert resolve_env_path("mpe2:simple_spread") == resolve_env_path("mpe2.simple_spread")
    assert resolve_env_path("pettingzoo.sisl:multiwalker").startswith("pettingzoo.sisl.multiwalker_v")
    assert resolve_env_path("ppobr.marl.toy:parallel_env") == "ppobr.marl.toy:parallel_env"  # a function


def test_a_named_module_is_recorded_as_named():
    """``benchmarks.generic_envs:MaskedChoice-v0``: the module the user named registers the env;
    its top-level package (``benchmarks``) would not."""
    from ppobr.ppo.envs import qualified_env

    assert qualified_env("benchmarks.generic_envs:MaskedChoice-v0") == "benchmarks.generic_envs:MaskedChoice-v0"
    assert qualified_env("CartPole-v1") == "CartPole-v1"
