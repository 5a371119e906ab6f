"""Stable-Baselines3 plug-in: drive SB3 PPO's clip range with a ppobr ``EpsilonSchedule``.

    model.learn(100_000, callback=PPOBRCallback(PPOBRSchedule()))
"""

from __future__ import annotations

try:
    import stable_baselines3 as _sb3  # noqa: F401
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        "ppobr_sb3 needs Stable-Baselines3; install it with `pip install 'ppobr[sb3]'` "
        "(stable-baselines3 >= 2.4)"
    ) from exc

from ppobr_sb3.callback import PPOBRCallback, max_entropy_of, policy_entropy

__all__ = ["PPOBRCallback", "policy_entropy", "max_entropy_of"]
