"""TRL integration: PPO and GRPO with PPO-BR's adaptive clipping threshold.

* :class:`PPOBRTrainer` — ``trl.experimental.ppo.PPOTrainer`` (TRL 1.12.x) driven by an
  ``EpsilonSchedule``, with an optional per-token threshold (``token_level=True``).
* :class:`GRPOBRTrainer` — ``trl.GRPOTrainer`` whose low/high clip follows the schedule
  (scalar or per token).
* :class:`RewardFunctionModel` — a Python reward function where TRL's PPO wants a reward model;
  :func:`grpo_reward` gives GRPO the same function.

Importing this package checks that the installed TRL carries PPO, and says which versions do.
"""

from __future__ import annotations

from ppobr_trl._compat import SUPPORTED as SUPPORTED_TRL
from ppobr_trl._compat import load_grpo, load_ppo

load_ppo()  # fail at import with the versions that carry PPO, not deep inside a subclass

from ppobr_trl.grpo import GRPOBRTrainer  # noqa: E402
from ppobr_trl.ppo import PPOBRTrainer, token_entropy  # noqa: E402
from ppobr_trl.rewards import (  # noqa: E402
    RewardFunctionError,
    RewardFunctionModel,
    call_reward_function,
    check_rewards,
    grpo_reward,
)

__all__ = [
    "PPOBRTrainer",
    "GRPOBRTrainer",
    "RewardFunctionModel",
    "RewardFunctionError",
    "grpo_reward",
    "check_rewards",
    "call_reward_function",
    "token_entropy",
    "SUPPORTED_TRL",
    "load_ppo",
    "load_grpo",
]
