"""A Stable-Baselines3 callback that drives SB3 PPO's clip range with an ``EpsilonSchedule``.

SB3 reads ``model.clip_range(progress_remaining)`` once at the top of ``PPO.train()``, and
``train()`` runs right after the rollout is collected. ``_on_rollout_end`` fires between the two,
which is exactly where Algorithm 1 of the paper updates epsilon: after the rollout, before the
epochs. So the callback

1. measures the mean entropy of the *current* policy on the rollout's observations (the ones
   stored in ``rollout_buffer``, already normalised if ``VecNormalize`` is used),
2. takes the returns of the episodes that ended during this rollout from SB3's
   ``ep_info_buffer`` (filled by the ``Monitor`` wrapper),
3. asks the schedule for the next threshold and installs it as a constant clip range for the
   coming ``train()`` call, and records it as ``train/epsilon`` in SB3's logger.

The installed clip range is SB3's own ``ConstantSchedule`` (not a lambda), so ``model.save``
still pickles and ``PPO.load`` works without ppobr installed.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ppobr.schedules import (
    EpsilonSchedule,
    TrainingSignals,
    as_schedule,
    checked_update,
    schedule_diagnostics,
    schedule_from_state,
    thresholds,
)

try:  # SB3 >= 2.4 ships a picklable constant schedule class; older ones only had a closure.
    from stable_baselines3.common.utils import ConstantSchedule as _SB3Constant
except ImportError:  # pragma: no cover - depends on the installed SB3
    _SB3Constant = None  # type: ignore[assignment,misc]
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["PPOBRCallback", "policy_entropy", "max_entropy_of"]


class _FixedClipRange:
    """Picklable constant schedule, used only when SB3 has no ``ConstantSchedule``."""

    def __init__(self, val: float) -> None:
        self.val = val

    def __call__(self, _progress_remaining: float) -> float:
        return self.val


def _logged(model: Any, key: str) -> float | None:
    """A value the last ``train()`` recorded, if the logger still holds it."""
    value = getattr(model.logger, "name_to_value", {}).get(key)
    return None if value is None else float(value)


def max_entropy_of(action_space: spaces.Space) -> tuple[float | None, int]:
    """(max_entropy, action_dims) for TrainingSignals: log|A| for discrete spaces, None for boxes."""
    if isinstance(action_space, spaces.Discrete):
        return math.log(int(action_space.n)), 1
    if isinstance(action_space, spaces.MultiDiscrete):
        return float(np.log(action_space.nvec).sum()), 1
    if isinstance(action_space, spaces.MultiBinary):
        return float(np.prod(action_space.shape)) * math.log(2.0), 1
    if isinstance(action_space, spaces.Box):
        return None, int(np.prod(action_space.shape))
    raise TypeError(
        f"PPOBRCallback does not know the entropy scale of {type(action_space).__name__} action "
        "spaces; use Discrete, MultiDiscrete, MultiBinary or Box"
    )


@torch.no_grad()
def policy_entropy(policy: Any, observations: np.ndarray | dict[str, np.ndarray],
                   batch_size: int = 4096, *, leading_dims: int = 2) -> float:
    """Mean entropy (nats) of ``policy``'s action distribution over a batch of observations.

    ``observations`` has the rollout buffer's layout ``[n_steps, n_envs, ...]`` (or a dict of
    such arrays; ``leading_dims=1`` for an already flat ``[n, ...]`` batch); it is flattened
    and evaluated in chunks to bound memory.
    """
    if leading_dims not in (1, 2):
        raise ValueError(f"leading_dims={leading_dims!r} must be 1 (flat) or 2 (steps, envs)")

    def flatten(v: np.ndarray) -> np.ndarray:
        n = int(np.prod(v.shape[:leading_dims]))
        return v.reshape(n, *v.shape[leading_dims:])

    if isinstance(observations, dict):
        flat = {k: flatten(v) for k, v in observations.items()}
        n = next(iter(flat.values())).shape[0]
    else:
        flat = flatten(observations)
        n = flat.shape[0]
    total = 0.0
    for start in range(0, n, batch_size):
        if isinstance(flat, dict):
            chunk = {k: v[start:start + batch_size] for k, v in flat.items()}
        else:
            chunk = flat[start:start + batch_size]
        obs_t, _ = policy.obs_to_tensor(chunk)
        ent = policy.get_distribution(obs_t).entropy()
        if ent is None:
            raise ValueError("the policy's action distribution has no closed-form entropy; "
                             "PPO-BR needs one (use a Categorical or diagonal Gaussian policy)")
        total += float(ent.sum())
    return total / max(n, 1)


class PPOBRCallback(BaseCallback):
    """Drive SB3 PPO's clip range with any ``EpsilonSchedule`` (or a float for plain PPO).

    Example::

        from stable_baselines3 import PPO
        from ppobr import PPOBRSchedule
        from ppobr_sb3 import PPOBRCallback

        model = PPO("MlpPolicy", "CartPole-v1")
        model.learn(100_000, callback=PPOBRCallback(PPOBRSchedule()))

    Args:
        schedule: the threshold schedule; a float means SB3's constant clip range.
        entropy_batch_size: chunk size of the extra no-grad forward pass that measures entropy.
    """

    def __init__(self, schedule: float | str | EpsilonSchedule, entropy_batch_size: int = 4096,
                 verbose: int = 0) -> None:
        super().__init__(verbose)
        self.schedule: EpsilonSchedule = as_schedule(schedule)
        if thresholds(self.schedule)[1] is not None:
            raise ValueError(f"{type(self.schedule).__name__} clips asymmetrically (an upper threshold of its "
                             "own), but SB3's PPO has one symmetric clip_range; use a symmetric schedule here, "
                             "or ppobr train for clip-higher")
        if not (isinstance(entropy_batch_size, int) and entropy_batch_size >= 1):
            raise ValueError(f"entropy_batch_size={entropy_batch_size!r} must be an integer >= 1")
        self.entropy_batch_size = entropy_batch_size
        self.iteration = 0
        self.history: list[float] = []
        """The threshold installed before each ``train()`` call, in order."""
        self._last_episode: dict[str, Any] | None = None

    # -- SB3 hooks ------------------------------------------------------------------------------
    def _init_callback(self) -> None:
        from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

        if not isinstance(self.model, OnPolicyAlgorithm) or not hasattr(self.model, "clip_range"):
            raise TypeError(
                f"PPOBRCallback drives PPO's clip range; {type(self.model).__name__} has none. "
                "Use it with stable_baselines3.PPO (or a subclass)."
            )
        self._max_entropy, self._action_dims = max_entropy_of(self.model.action_space)
        # Install the schedule's current value before the first train() too, so the very first
        # update already uses the schedule's threshold and never SB3's constructor argument.
        self._install(self.schedule.value)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        buffer = model.rollout_buffer
        # SB3 flattens the buffer to [n_steps * n_envs, ...] only when train() starts sampling.
        entropy = policy_entropy(model.policy, buffer.observations, self.entropy_batch_size,
                                 leading_dims=1 if getattr(buffer, "generator_ready", False) else 2)
        total = max(int(getattr(model, "_total_timesteps", 0)), 1)
        signals = TrainingSignals(
            iteration=self.iteration,
            progress=min(1.0, model.num_timesteps / total),
            entropy=entropy,
            max_entropy=self._max_entropy,
            action_dims=self._action_dims,
            episode_returns=tuple(self._new_episode_returns()),
            # the last train()'s diagnostics, still in the logger (SB3 dumps after the rollout)
            approx_kl=_logged(model, "train/approx_kl"),
            clip_fraction=_logged(model, "train/clip_fraction"),
        )
        eps = checked_update(self.schedule, signals)
        self._install(eps)
        self.iteration += 1
        self.logger.record("train/epsilon", eps)
        for k, v in schedule_diagnostics(self.schedule).items():
            self.logger.record(f"train/epsilon_{k}", v)
        self.logger.record("train/ppobr_entropy", entropy)

    # -- helpers --------------------------------------------------------------------------------
    def _install(self, eps: float) -> None:
        self.model.clip_range = _SB3Constant(eps) if _SB3Constant is not None else _FixedClipRange(eps)
        self.history.append(eps)

    def _new_episode_returns(self) -> list[float]:
        """Returns of the episodes SB3's Monitor reported since the previous rollout.

        ``ep_info_buffer`` is a bounded deque of per-episode dicts; each dict is a new object,
        so the ones after the last one seen are new. If that one has been evicted (more
        episodes than the deque holds in one rollout), every entry in the deque is new.
        """
        buf: Sequence[dict[str, Any]] = list(self.model.ep_info_buffer or ())
        start = 0
        if self._last_episode is not None:
            for i in range(len(buf) - 1, -1, -1):
                if buf[i] is self._last_episode:
                    start = i + 1
                    break
        if buf:
            self._last_episode = buf[-1]
        return [float(ep["r"]) for ep in buf[start:]]

    # -- persistence ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """JSON-able state: the schedule's state plus this callback's iteration counter."""
        return {"schedule": self.schedule.state_dict(), "iteration": self.iteration}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.schedule.load_state_dict(state["schedule"])
        self.iteration = int(state["iteration"])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`state_dict` as JSON (next to ``model.save``, to resume exactly)."""
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.state_dict(), f)

    @classmethod
    def load(cls, path: str | os.PathLike[str], **kwargs: Any) -> PPOBRCallback:
        """Rebuild a callback (registry schedules only) from a file written by :meth:`save`."""
        with open(path, encoding="utf-8") as f:
            state = json.load(f)
        cb = cls(schedule_from_state(state["schedule"]), **kwargs)
        cb.iteration = int(state["iteration"])
        return cb
