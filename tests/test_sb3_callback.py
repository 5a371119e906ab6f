"""The Stable-Baselines3 callback: the clip range SB3's loss uses is the schedule's, each update."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import A2C, PPO  # noqa: E402
from stable_baselines3.common.logger import configure  # noqa: E402

from ppobr.schedules import ConstantSchedule, PPOBRSchedule  # noqa: E402
from ppobr_sb3 import PPOBRCallback, max_entropy_of, policy_entropy  # noqa: E402

torch.set_num_threads(1)


class Traced(PPOBRSchedule):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.outputs, self.signals = [], []

    def update(self, signals):
        self.signals.append(signals)
        self.outputs.append(super().update(signals))
        return self.outputs[-1]


class ClampSpy:
    """Records the bounds of the ratio clamp inside SB3's PPO.train."""

    def __init__(self, monkeypatch):
        self.bounds = []
        real = torch.clamp

        def spy(*args, **kw):
            code = sys._getframe(1).f_code
            if code.co_name == "train" and code.co_filename.endswith("ppo.py") and len(args) == 3:
                self.bounds.append((args[1], args[2]))
            return real(*args, **kw)

        monkeypatch.setattr(torch, "clamp", spy)


def small_ppo(env="CartPole-v1", seed=0, algo=PPO):
    kw = dict(n_steps=128, batch_size=64, n_epochs=2) if algo is PPO else dict(n_steps=8)
    return algo("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **kw)


def test_sb3_loss_uses_the_schedules_threshold_each_update(monkeypatch):
    spy = ClampSpy(monkeypatch)
    sched = Traced(window=1, temperature=0.5)
    model = small_ppo()
    model.learn(128 * 5, callback=PPOBRCallback(sched))
    per_update = 2 * 2  # epochs x minibatches
    assert len(sched.outputs) == 5 and len(spy.bounds) == 5 * per_update
    for i, eps in enumerate(sched.outputs):
        for lo, hi in spy.bounds[i * per_update:(i + 1) * per_update]:
            assert (lo, hi) == (1 - eps, 1 + eps)
    assert len(set(sched.outputs)) > 1
    # Signals: entropy of a 2-action policy in (0, log 2], progress rising, returns seen.
    assert all(0 < s.entropy <= np.log(2) + 1e-6 and s.max_entropy == pytest.approx(np.log(2))
               for s in sched.signals)
    assert [s.progress for s in sched.signals] == sorted(s.progress for s in sched.signals)
    assert sum(len(s.episode_returns) for s in sched.signals) > 0


def test_episode_returns_are_the_new_episodes_only():
    sched = Traced(window=2)
    model = small_ppo()
    model.learn(128 * 4, callback=PPOBRCallback(sched))
    # CartPole episodes end at most once per step; all returns over the run add up to 128*4 steps
    # at most, and no episode is counted twice (each return is also in SB3's buffer once).
    returns = [r for s in sched.signals for r in s.episode_returns]
    assert sum(returns) <= 128 * 4
    assert sorted(returns[-len(model.ep_info_buffer):]) == sorted(ep["r"] for ep in model.ep_info_buffer)


def test_threshold_is_logged_to_sb3_logger(tmp_path):
    model = small_ppo()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    cb = PPOBRCallback(PPOBRSchedule(window=1))
    model.learn(128 * 3, callback=cb)
    import csv

    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    logged = [float(r["train/epsilon"]) for r in rows if r.get("train/epsilon")]
    assert logged == pytest.approx(cb.history[1:])


def test_gaussian_policy_gets_reference_normalised_entropy():
    model = small_ppo("Pendulum-v1")
    # SB3 starts a diagonal Gaussian at log std 0: entropy 0.5 * log(2 pi e) per dimension.
    obs = np.zeros((5, 1, 3), dtype=np.float32)
    assert policy_entropy(model.policy, obs) == pytest.approx(0.5 * np.log(2 * np.pi * np.e), rel=1e-6)
    assert policy_entropy(model.policy, obs[:, 0], leading_dims=1) == pytest.approx(1.4189385, rel=1e-6)
    sched = Traced()
    model.learn(128 * 2, callback=PPOBRCallback(sched))
    first = sched.signals[0]
    assert first.max_entropy is None and first.action_dims == 1
    assert first.entropy == pytest.approx(0.5 * np.log(2 * np.pi * np.e), rel=1e-6)
    assert sched.reference_entropy == first.entropy


def test_state_round_trip_and_save_load(tmp_path):
    cb = PPOBRCallback(PPOBRSchedule(window=1))
    small_ppo().learn(128 * 3, callback=cb)
    cb.save(tmp_path / "cb.json")
    back = PPOBRCallback.load(tmp_path / "cb.json")
    assert back.state_dict() == cb.state_dict() and back.iteration == 3
    model = small_ppo()
    model.learn(128, callback=back)
    assert back.iteration == 4 and back.schedule.state_dict()["rewards"]["history"]


def test_saved_model_loads_without_the_callback(tmp_path):
    model = small_ppo()
    model.learn(128 * 2, callback=PPOBRCallback(PPOBRSchedule(window=1)))
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded.clip_range(1.0) == pytest.approx(model.clip_range(1.0))


def test_bad_inputs():
    with pytest.raises(TypeError, match="EpsilonSchedule"):
        PPOBRCallback(["ppobr"])
    with pytest.raises(ValueError, match="unknown schedule 'ppobrr'"):
        PPOBRCallback("ppobrr")  # a spec string is parsed as --schedule's
    with pytest.raises(TypeError, match="clip range"):
        small_ppo(algo=A2C).learn(16, callback=PPOBRCallback(0.2))
    assert PPOBRCallback(0.1).schedule.value == 0.1
    assert isinstance(PPOBRCallback(0.1).schedule, ConstantSchedule)
    from gymnasium import spaces

    assert max_entropy_of(spaces.MultiDiscrete([2, 3])) == (pytest.approx(np.log(6)), 1)
    assert max_entropy_of(spaces.Box(-1, 1, (3, 2))) == (None, 6)
