"""ppobr: PPO with PPO-BR's adaptive clipping threshold.

``import ppobr`` stays light (no torch): the schedules are re-exported here, and the trainers
are imported from their own modules (``ppobr.ppo``, ``ppobr.marl``).
"""

from ppobr.schedules import (
    SCHEDULES,
    ClipHigherSchedule,
    ConstantSchedule,
    EntropyOnlySchedule,
    EpsilonSchedule,
    KLTargetSchedule,
    LinearAnnealSchedule,
    PPOBRSchedule,
    RewardOnlySchedule,
    TokenProbabilitySchedule,
    TrainingSignals,
    as_schedule,
    make_schedule,
    parse_schedule,
    schedule_from_state,
)

__version__ = "0.1.0"


def __getattr__(name: str):
    # ppobr.load_policy(path): a run directory, a checkpoint or an exported folder (ppobr export),
    # imported on first use so that ``import ppobr`` stays free of torch
    if name == "load_policy":
        from ppobr.ppo.evaluate import load_policy

        return load_policy
    raise AttributeError(f"module 'ppobr' has no attribute {name!r}")


__all__ = [
    "SCHEDULES",
    "ClipHigherSchedule",
    "ConstantSchedule",
    "EntropyOnlySchedule",
    "EpsilonSchedule",
    "KLTargetSchedule",
    "LinearAnnealSchedule",
    "PPOBRSchedule",
    "RewardOnlySchedule",
    "TokenProbabilitySchedule",
    "TrainingSignals",
    "as_schedule",
    "load_policy",
    "make_schedule",
    "parse_schedule",
    "schedule_from_state",
    "__version__",
]
