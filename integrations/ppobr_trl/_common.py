"""What PPOBRTrainer and GRPOBRTrainer share, free of TRL's PPO so GRPO works on any TRL.

* :func:`token_entropy` — the entropy of a categorical distribution at every position;
* :class:`TokenEntropyNormaliser` — what a token's entropy is divided by to give PPO-BR's phi;
* :func:`clip_sides` — where the low bound, the high bound and dual-clip's floor are the active
  term of the clipped objective (the ``clip_fraction_low|high`` and ``dual_clip_fraction`` logs);
* :class:`ClipSteps` — those fractions at every optimizer step, filed on- or off-policy;
* :func:`one_writer_update` — the schedule step on the main process, broadcast to the others;
* checkpoint helpers for the schedule state (``SCHEDULE_FILE``).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import torch

from ppobr.functional import categorical_entropy, clipped_objective, dual_clip_floor_binds
from ppobr.schedules import TrainingSignals, checked_update

__all__ = ["SCHEDULE_FILE", "NORMALISERS", "TokenEntropyNormaliser", "token_entropy",
           "restore_schedule", "write_schedule", "save_schedule_with_checkpoint", "check_threshold",
           "clip_sides", "ClipSteps", "CLIP_SIDES", "check_dual_clip", "one_writer_update"]

CLIP_SIDES = ("clip_fraction_low", "clip_fraction_high", "dual_clip_fraction")
"""The names of :func:`clip_sides`' three shares, as logged and as kept per optimizer step."""

SCHEDULE_FILE = "ppobr_schedule.json"
"""Name of the schedule-state file inside each TRL checkpoint folder."""

NORMALISERS = ("initial", "log_vocab")


def token_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy (nats) of the categorical distribution at every position: ``[..., V] -> [...]``.

    Logits of ``-inf`` (tokens a logits processor suppressed) count as probability 0, not NaN.
    """
    return categorical_entropy(logits.float())


class TokenEntropyNormaliser:
    """The scale a token entropy is divided by before PPO-BR's ``tanh(phi)``.

    * ``"initial"`` (default): the mean per-token entropy of the first rollout, i.e. of the
      policy training starts from; ``phi = min(1, H / H_0)``. A language model's entropy sits far
      below ``log V`` (about 1 nat against 11.9 for V = 151k), so dividing by ``log V`` keeps
      ``phi`` under 0.1 and the entropy term inert; relative to the start, ``phi`` is 1 at the
      start and falls as the policy sharpens, whatever the vocabulary. Tokens have
      non-negative entropy, so the plain ratio is used (the Gaussian case needs
      ``exp(H - H_0)`` because a density's entropy can be negative).
    * ``"log_vocab"``: ``log V``, the uniform next-token distribution (PPO-BR's discrete-action
      reading, kept for comparison).

    The reference is saved in every checkpoint (``state_dict``), so a resumed run keeps it.
    """

    def __init__(self, kind: str = "initial") -> None:
        if kind not in NORMALISERS:
            raise ValueError(f"entropy_normaliser={kind!r}; choose one of {NORMALISERS}")
        self.kind = kind
        self.reference: float | None = None

    def scale(self, mean_entropy: float, vocab_size: int) -> float:
        """The divisor for this iteration; the first call fixes the ``"initial"`` reference."""
        if self.kind == "log_vocab":
            return math.log(int(vocab_size))
        if self.reference is None:
            if not math.isfinite(mean_entropy) or mean_entropy < 0:
                raise ValueError(f"the first rollout's mean token entropy is {mean_entropy!r}; "
                                 "it must be finite and >= 0 to serve as the reference")
            # A deterministic start has no entropy to be relative to: phi is then 0 throughout
            # (the schedule treats a non-positive scale as a one-action space).
            self.reference = float(mean_entropy)
        return self.reference

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "reference": self.reference}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("kind", self.kind) != self.kind:
            raise ValueError(f"checkpoint was trained with entropy_normaliser={state['kind']!r}, "
                             f"this trainer has {self.kind!r}; construct it with the same one")
        ref = state.get("reference")
        self.reference = None if ref is None else float(ref)


def clip_sides(ratio: torch.Tensor, adv: torch.Tensor, low: float | torch.Tensor,
               high: float | torch.Tensor, dual_clip_c: float | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Boolean masks of where each bound of PPO's clipped objective is the active term.

    ``low`` and ``high`` are the ratio's bounds (``1 - eps_low``, ``1 + eps_high``; numbers or
    tensors that broadcast). The three masks are disjoint:

    * low: ``ratio < low`` on a negative advantage (the clip stops the ratio falling further);
    * high: ``ratio > high`` on a positive advantage (clip-higher's side);
    * floor: dual-clip's ``c * A`` bound is the objective (a negative advantage with
      ``ratio > c``; :func:`ppobr.functional.dual_clip_floor_binds`); all false without ``c``.

    ``low | high`` is TRL's clip fraction (PPO's ``pg_clipfrac``, GRPO's
    ``clip_ratio/region_mean``); low and high are GRPO's ``clip_ratio/low_mean|high_mean``.
    """
    low_side = (ratio < low) & (adv < 0)
    high_side = (ratio > high) & (adv > 0)
    if dual_clip_c is None:
        floor = torch.zeros_like(low_side)
    else:
        floor = dual_clip_floor_binds(clipped_objective(ratio, adv, low, high), adv, dual_clip_c)
    return low_side, high_side, floor


def check_dual_clip(c: float | None) -> float | None:
    """``dual_clip_c`` as given, or a ValueError naming the fix (dual-clip needs ``c > 1``)."""
    if c is None:
        return None
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) or c <= 1:
        raise ValueError(f"dual_clip_c={c!r} is invalid: use a number > 1 (3 is verl's default), "
                         "or None for PPO's clip alone")
    return float(c)


class ClipSteps:
    """The clip fractions at every optimizer step, in order (:attr:`steps`, one dict a step).

    Each step holds ``iteration`` (the PPO iteration / GRPO generation batch, from 0),
    ``step_in_iteration`` (0 is the first optimizer step on that batch), ``on_policy`` (the step
    ran on the parameters that generated the batch: the ratio is 1 and nothing can clip, so these
    steps are kept apart from the rest), ``clip_fraction`` (low or high) and the three shares of
    :data:`CLIP_SIDES`, each the mean over the step's micro-batches. This process's steps only: a
    resumed run starts a new record.
    """

    def __init__(self) -> None:
        self.steps: list[dict[str, Any]] = []
        self._key: Any = None
        self._n = 0

    def add(self, iteration: int, step_key: Any, on_policy: bool, fractions: dict[str, float]) -> None:
        """File one micro-batch's fractions; consecutive micro-batches with the same
        ``(iteration, step_key)`` belong to one optimizer step and are averaged."""
        last = self.steps[-1] if self.steps else None
        if last is not None and (last["iteration"], self._key) == (iteration, step_key):
            self._n += 1
            for k, v in fractions.items():
                last[k] += (v - last[k]) / self._n
            return
        within = last["step_in_iteration"] + 1 if last is not None and last["iteration"] == iteration else 0
        self.steps.append({"iteration": int(iteration), "step_in_iteration": within,
                           "on_policy": bool(on_policy), **{k: float(v) for k, v in fractions.items()}})
        self._key, self._n = step_key, 1


def one_writer_update(trainer: Any, signals: TrainingSignals) -> float:
    """``checked_update(trainer.schedule, signals)`` with one writer: on several processes the
    main one updates the schedule, and its state (with the entropy normaliser's) is broadcast and
    loaded everywhere else, so every process clips with the same thresholds at every step even
    where its own inputs or arithmetic would differ (a per-process reward, a schedule that is not
    deterministic). An error on the main process is raised on every process, none left waiting."""
    acc = trainer.accelerator
    if acc.num_processes == 1:
        return checked_update(trainer.schedule, signals)
    from accelerate.utils import broadcast_object_list

    message: list[Any] = [None]
    error: Exception | None = None
    if acc.is_main_process:
        try:
            eps = checked_update(trainer.schedule, signals)
            message = [{"eps": eps, "schedule": trainer.schedule.state_dict(),
                        "normaliser": trainer.normaliser.state_dict()}]
        except Exception as exc:  # noqa: BLE001  (re-raised below, after telling the others)
            error = exc
            message = [{"error": f"{type(exc).__name__}: {exc}"}]
    broadcast_object_list(message, from_process=0)
    if error is not None:
        raise error
    if "error" in message[0]:
        raise RuntimeError(f"the main process's schedule update failed: {message[0]['error']}")
    if not acc.is_main_process:
        trainer.schedule.load_state_dict(message[0]["schedule"])
        trainer.normaliser.load_state_dict(message[0]["normaliser"])
    return float(message[0]["eps"])


def check_threshold(eps: float) -> float:
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"the schedule returned clip threshold {eps!r}; it must be finite > 0")
    return float(eps)


def save_schedule_with_checkpoint(trainer: Any, trial: Any, **extra: Any) -> str | None:
    """After TRL's own ``_save_checkpoint``: the schedule's file next to that checkpoint.
    Returns the checkpoint folder (None on a process that does not save)."""
    if not trainer.args.should_save:
        return None
    from transformers.trainer_utils import PREFIX_CHECKPOINT_DIR

    folder = os.path.join(trainer._get_output_dir(trial=trial),
                          f"{PREFIX_CHECKPOINT_DIR}-{trainer.state.global_step}")
    write_schedule(trainer, folder, **extra)
    return folder


def write_schedule(trainer: Any, folder: str, **extra: Any) -> None:
    """Write the schedule, the iteration counter and the normaliser into ``folder``."""
    state = {"schedule": trainer.schedule.state_dict(), "iteration": trainer.ppobr_iteration,
             "token_level": trainer.token_level, "normaliser": trainer.normaliser.state_dict(),
             **extra}
    with open(os.path.join(folder, SCHEDULE_FILE), "w", encoding="utf-8") as f:
        json.dump(state, f)


def restore_schedule(trainer: Any, checkpoint: str) -> dict[str, Any]:
    """Load ``SCHEDULE_FILE`` from a checkpoint into ``trainer.schedule``, its iteration
    counter and its normaliser; return the saved dict."""
    path = os.path.join(checkpoint, SCHEDULE_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"{checkpoint} has no {SCHEDULE_FILE}: it was not written by {type(trainer).__name__}, "
            "so the schedule state cannot be restored; start a fresh run instead")
    with open(path, encoding="utf-8") as f:
        saved = json.load(f)
    trainer.schedule.load_state_dict(saved["schedule"])
    trainer.ppobr_iteration = int(saved["iteration"])
    if "normaliser" in saved:
        trainer.normaliser.load_state_dict(saved["normaliser"])
    return saved
