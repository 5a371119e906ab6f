"""Which TRL this integration runs on, and a clear error when it is the wrong one."""

from __future__ import annotations

from typing import Any

SUPPORTED = {"grpo": ">=1.12,<1.21", "ppo": ">=1.12,<1.21"}
"""TRL lines tested: GRPO and PPO on 1.12 to 1.20. PPOBRTrainer subclasses TRL's PPOTrainer on
1.12.x (the last line that ships ``trl.experimental.ppo``; TRL removed it in 1.13) and stands on
transformers + accelerate beyond it (:class:`ppobr_trl.ppo.StandalonePPOBRTrainer`)."""

_PPO_FIX = ("TRL's own PPOTrainer ships only in TRL 1.12.x (removed in TRL 1.13): pip install "
            "'trl>=1.12,<1.13' (or 'ppobr[trl-ppo]') for it; ppobr_trl.PPOBRTrainer works without it")
_GRPO_FIX = "install TRL: pip install 'ppobr[trl]' (newest TRL, GRPO) or 'ppobr[trl-ppo]' (1.12.x, PPO and GRPO)"


def trl_version() -> str:
    try:
        import trl
    except ImportError as exc:
        raise ImportError(f"TRL is not installed; {_GRPO_FIX}") from exc
    return str(getattr(trl, "__version__", "unknown"))


def load_ppo() -> tuple[Any, Any]:
    """Return ``(PPOTrainer, PPOConfig)`` from TRL, or raise ImportError naming the version."""
    version = trl_version()
    try:
        from trl.experimental.ppo import PPOConfig, PPOTrainer
    except ImportError:
        # `from None`: the user needs the one line saying what to install, not TRL's traceback
        raise ImportError(f"TRL {version} has no PPOTrainer. {_PPO_FIX}") from None
    return PPOTrainer, PPOConfig


def trl_ppo() -> tuple[Any, Any] | None:
    """``(PPOTrainer, PPOConfig)`` from TRL 1.12.x, or None on a TRL that has deleted them."""
    try:
        return load_ppo()
    except ImportError:
        trl_version()  # no TRL at all is still an error
        return None


def load_grpo() -> tuple[Any, Any]:
    """Return ``(GRPOTrainer, GRPOConfig)`` from TRL."""
    version = trl_version()
    try:
        from trl import GRPOConfig, GRPOTrainer
    except ImportError as exc:
        raise ImportError(f"TRL {version} has no GRPOTrainer; {_GRPO_FIX}") from exc
    return GRPOTrainer, GRPOConfig
