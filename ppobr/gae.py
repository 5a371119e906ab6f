"""Generalized advantage estimation as a pure function, with termination and truncation apart.

Arrays are time-major, shape ``[T, ...]`` (any trailing batch shape: envs, agents). Step ``t``
is the transition ``(s_t, a_t, r_t, s_{t+1})``:

* ``values[t] = V(s_t)``;
* ``next_values[t] = V(s_{t+1})`` where ``s_{t+1}`` is the observation the step *really*
  reached — for a truncated step, the final observation of the episode (not the reset one);
* ``terminated[t]``: ``s_{t+1}`` is terminal, its value is 0;
* ``truncated[t]``: the episode was cut by a time limit; ``V(s_{t+1})`` is bootstrapped, but
  the advantage recursion stops there, because step ``t + 1`` belongs to a new episode.

    delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
    A_t     = delta_t + gamma * lam * (1 - (terminated_t or truncated_t)) * A_{t+1}

Works on numpy arrays and torch tensors.
"""

from __future__ import annotations

from typing import Any

__all__ = ["compute_gae"]


def compute_gae(
    rewards: Any,
    values: Any,
    next_values: Any,
    terminated: Any,
    truncated: Any,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> tuple[Any, Any]:
    """Return ``(advantages, returns)`` with ``returns = advantages + values``."""
    if not (0.0 <= gamma <= 1.0):
        raise ValueError(f"gamma={gamma!r} must be in [0, 1]")
    if not (0.0 <= lam <= 1.0):
        raise ValueError(f"lam={lam!r} must be in [0, 1]")
    shapes = {name: tuple(x.shape) for name, x in
              (("rewards", rewards), ("values", values), ("next_values", next_values),
               ("terminated", terminated), ("truncated", truncated))}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"compute_gae needs arrays of one shape, got {shapes}")
    is_torch = type(rewards).__module__.startswith("torch")
    if is_torch:
        import torch

        term = terminated.to(rewards.dtype)
        done = (terminated.bool() | truncated.bool()).to(rewards.dtype)
        adv = torch.zeros_like(rewards)
        last = torch.zeros_like(rewards[0])
    else:
        import numpy as np

        term = np.asarray(terminated, dtype=rewards.dtype)
        done = np.logical_or(terminated, truncated).astype(rewards.dtype)
        adv = np.zeros_like(rewards)
        last = np.zeros_like(rewards[0])
    deltas = rewards + gamma * (1.0 - term) * next_values - values
    for t in range(rewards.shape[0] - 1, -1, -1):
        last = deltas[t] + gamma * lam * (1.0 - done[t]) * last
        adv[t] = last
    return adv, adv + values
