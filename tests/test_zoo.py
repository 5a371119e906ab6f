"""rl-baselines3-zoo drives PPO-BR: its own ``train.py`` with ``PPOBRCallback`` named by a spec
string, from a hyperparameter YAML file (``-conf``) and from the command line (``-params``), as the
README shows. The callback ran if every PPO iteration logged a threshold that SB3 then clipped
with, inside PPO-BR's bounds and above the constant 0.2 (CartPole's near-maximal entropy
widens it). About a minute each on a loaded CPU: slow."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytest.importorskip("rl_zoo3")
pytestmark = pytest.mark.slow

YAML = """\
CartPole-v1:
  n_envs: 2
  policy: 'MlpPolicy'
  n_timesteps: !!float 2048
  n_steps: 128
  batch_size: 64
  n_epochs: 2
  callback:
    - ppobr_sb3.PPOBRCallback:
        schedule: "ppobr:lambda1=0.7"
"""


def _scalars(tb_dir, key: str) -> list[float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = [os.path.join(r, f) for r, _, fs in os.walk(tb_dir) for f in fs if f.startswith("events.")]
    acc = EventAccumulator(events)
    acc.Reload()
    return [e.value for e in acc.Scalars(key)]


@pytest.mark.parametrize("how", ["conf", "params"])
def test_rl_zoo3_train_runs_the_callback(tmp_path, how):
    if how == "conf":
        (tmp_path / "ppobr.yml").write_text(YAML)
        extra = ["-conf", "ppobr.yml"]
    else:  # the command line: the zoo's own CartPole hyperparameters, our callback
        extra = ["-n", "2048", "-params", "n_envs:2", "n_steps:128",
                 "callback:[{'ppobr_sb3.PPOBRCallback': {'schedule': 'ppobr:lambda1=0.7'}}]"]
    proc = subprocess.run([sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "CartPole-v1",
                           "-f", "logs", "--seed", "1", "--tensorboard-log", "tb", "--vec-env", "dummy", *extra],
                          cwd=tmp_path, capture_output=True, text=True, timeout=900,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    eps = _scalars(tmp_path / "tb", "train/epsilon")
    clip = _scalars(tmp_path / "tb", "train/clip_range")
    assert len(eps) == 2048 // (2 * 128)  # one threshold per PPO iteration
    # SB3 clipped with the callback's threshold: its clip_range of an iteration's train() reaches the
    # logger one dump later (learn() dumps between the rollout and train()), so the last is not dumped
    assert clip == pytest.approx(eps[:-1])
    assert all(0.2 * (1 - 0.3) <= e <= 0.2 * (1 + 0.7) for e in eps)  # Lemma 1's bounds
    assert max(eps) > 0.25  # widened by the entropy term: not the constant 0.2
