"""PPOBRHook: the driver's side of PPO-BR in verl — the schedule step and its checkpoint.

Once per training step, after the rollout and the old-log-prob pass and before the actor
update (Algorithm 1's place), :meth:`PPOBRHook.step` takes

* ``entropy`` — the mean token entropy of the policy that generated the batch (verl's
  ``actor/entropy`` from the old-log-prob pass), divided by the first step's
  (``entropy_normaliser="initial"``) or by ``log V`` (``"log_vocab"``), as ``ppobr_trl`` does;
* ``rewards`` — the batch's sequence scores, PPO-BR's "episode returns";
* ``step`` / ``total_steps`` — the iteration and the progress,

and returns the thresholds the update must clip with (:meth:`thresholds`, the dict
:func:`ppobr_verl.install` takes). :meth:`save` / :meth:`load` keep the schedule, the
normaliser and the step counter in ``ppobr_schedule.json`` inside verl's checkpoint folder
(``global_step_N``), so a resumed run continues the same thresholds.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any

from ppobr.functional import upper_threshold
from ppobr.schedules import EpsilonSchedule, TrainingSignals, as_schedule, checked_update, thresholds
from ppobr_trl._common import SCHEDULE_FILE, TokenEntropyNormaliser

__all__ = ["PPOBRHook", "SCHEDULE_FILE"]


class PPOBRHook:
    """An ``EpsilonSchedule`` stepped once per verl training step.

    Args:
        schedule: the threshold rule (``PPOBRSchedule()``, ``ClipHigherSchedule(...)``, ...); a
            float means a constant threshold.
        entropy_normaliser: ``"initial"`` or ``"log_vocab"`` (``ppobr_trl.TokenEntropyNormaliser``).
        vocab_size: the policy's vocabulary, needed by ``"log_vocab"``.
    """

    def __init__(self, schedule: float | EpsilonSchedule, entropy_normaliser: str = "initial",
                 vocab_size: int | None = None) -> None:
        self.schedule = as_schedule(schedule)
        self.normaliser = TokenEntropyNormaliser(entropy_normaliser)
        if entropy_normaliser == "log_vocab" and not vocab_size:
            raise ValueError("entropy_normaliser='log_vocab' needs vocab_size (the policy's vocabulary)")
        self.vocab_size = int(vocab_size or 0)
        self.iteration = 0

    def step(self, *, entropy: float, rewards: Sequence[float], step: int, total_steps: int) -> dict[str, float]:
        """Algorithm 1's update from this step's signals; returns :meth:`thresholds`."""
        if not (math.isfinite(entropy) and entropy >= 0):
            raise ValueError(f"entropy={entropy!r}: the batch's mean token entropy must be finite and >= 0")
        if total_steps < 1:
            raise ValueError(f"total_steps={total_steps!r} must be >= 1")
        scale = self.normaliser.scale(float(entropy), self.vocab_size)
        signals = TrainingSignals(iteration=self.iteration, progress=min(1.0, max(0.0, step / total_steps)),
                                  entropy=float(entropy), max_entropy=scale,
                                  episode_returns=tuple(float(r) for r in rewards))
        checked_update(self.schedule, signals)
        self.iteration += 1
        return self.thresholds()

    def thresholds(self) -> dict[str, float]:
        """``{"low", "high"}``: what the next actor update clips with."""
        low, high = thresholds(self.schedule)
        return {"low": low, "high": upper_threshold(low, high)}

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {"schedule": self.schedule.state_dict(), "normaliser": self.normaliser.state_dict(),
                "iteration": self.iteration}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.schedule.load_state_dict(state["schedule"])
        self.normaliser.load_state_dict(state["normaliser"])
        self.iteration = int(state["iteration"])

    def save(self, folder: str) -> str:
        """Write the state into ``folder`` (verl's ``global_step_N``); returns the file."""
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, SCHEDULE_FILE)
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.state_dict(), f)
        return path

    def load(self, folder: str) -> None:
        path = os.path.join(folder, SCHEDULE_FILE)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{folder} has no {SCHEDULE_FILE}: it was not saved by PPOBRHook.save, so "
                                    "the schedule cannot resume; start the schedule afresh instead")
        with open(path, encoding="utf-8") as f:
            self.load_state_dict(json.load(f))
