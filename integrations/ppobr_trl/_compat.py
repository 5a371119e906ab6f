"""Which TRL this integration runs on, and a clear error when it is the wrong one."""

from __future__ import annotations

from typing import Any

SUPPORTED = ">=1.12,<1.13"
"""TRL shipped ``trl.experimental.ppo.PPOTrainer`` up to the 1.12.x line and removed it in 1.13."""

_FIX = (
    "ppobr_trl subclasses TRL's PPOTrainer, which TRL ships as trl.experimental.ppo.PPOTrainer "
    "in the 1.12.x releases (it was removed in TRL 1.13). Install a TRL that carries it: "
    "`pip install 'trl>=1.12,<1.13'` (or `pip install 'ppobr[trl]'`)."
)


def trl_version() -> str:
    try:
        import trl
    except ImportError as exc:
        raise ImportError(f"TRL is not installed. {_FIX}") from exc
    return str(getattr(trl, "__version__", "unknown"))


def load_ppo() -> tuple[Any, Any]:
    """Return ``(PPOTrainer, PPOConfig)`` from TRL, or raise ImportError naming the versions."""
    version = trl_version()
    try:
        from trl.experimental.ppo import PPOConfig, PPOTrainer
    except ImportError as exc:
        raise ImportError(f"TRL {version} has no PPOTrainer. {_FIX}") from exc
    return PPOTrainer, PPOConfig


def load_grpo() -> tuple[Any, Any]:
    """Return ``(GRPOTrainer, GRPOConfig)`` from TRL."""
    version = trl_version()
    try:
        from trl import GRPOConfig, GRPOTrainer
    except ImportError as exc:
        raise ImportError(f"TRL {version} has no GRPOTrainer; GRPO needs TRL >= 0.14. {_FIX}") from exc
    return GRPOTrainer, GRPOConfig
