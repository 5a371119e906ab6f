"""Running statistics for observation normalisation and reward scaling (numpy, float64).

Kept in the trainer rather than in env wrappers so that their state goes into checkpoints and
the final observation of a truncated episode is normalised with the same statistics.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["RunningMeanStd", "ObsNormalizer", "RewardScaler"]


class RunningMeanStd:
    """Mean and variance over a stream of batches (parallel Welford / Chan et al.)."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4) -> None:
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = float(epsilon)

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, np.float64)
        b_count = batch.shape[0]
        # the same arithmetic as batch.mean(0) / batch.var(0), without numpy's Python-level
        # wrappers (this runs once per env step, where they cost more than the env)
        if b_count == 1:
            b_mean, b_var = batch[0], 0.0
        else:
            b_mean = np.add.reduce(batch, 0) / b_count
            dev = batch - b_mean
            b_var = np.add.reduce(dev * dev, 0) / b_count
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var = m2 / total
        self.count = total

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.mean = np.asarray(state["mean"], np.float64)
        self.var = np.asarray(state["var"], np.float64)
        self.count = float(state["count"])


def _clip(x: np.ndarray, c: float) -> np.ndarray:
    """``np.clip(x, -c, c)`` (NaN stays NaN) without its Python-level wrapper."""
    return np.minimum(np.maximum(x, -c), c)


class ObsNormalizer:
    """``clip((obs - mean) / sqrt(var + eps), -clip, clip)``, statistics updated on demand."""

    def __init__(self, shape: tuple[int, ...], clip: float = 10.0, eps: float = 1e-8) -> None:
        self.rms = RunningMeanStd(shape)
        self.clip = float(clip)
        self.eps = float(eps)

    def __call__(self, obs: np.ndarray, update: bool = False) -> np.ndarray:
        if update:
            self.rms.update(obs)
        out = (obs - self.rms.mean) / np.sqrt(self.rms.var + self.eps)
        return _clip(out, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return self.rms.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rms.load_state_dict(state)


class RewardScaler:
    """Divides rewards by the std of a running discounted return (as Gymnasium's
    NormalizeReward and CleanRL do), then clips. One discounted return per env."""

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.rms = RunningMeanStd(())
        self.ret = np.zeros(num_envs, np.float64)
        self.gamma = float(gamma)
        self.clip = float(clip)
        self.eps = float(eps)

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.ret = self.ret * self.gamma + reward
        self.rms.update(self.ret)
        scaled = reward / np.sqrt(self.rms.var + self.eps)
        if done.any():
            self.ret = np.where(done, 0.0, self.ret)
        return _clip(scaled, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"rms": self.rms.state_dict(), "ret": self.ret.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rms.load_state_dict(state["rms"])
        self.ret = np.asarray(state["ret"], np.float64)
