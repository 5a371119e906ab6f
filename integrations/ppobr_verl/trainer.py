"""PPO-BR in verl's driver loop: a mixin for ``verl.trainer.ppo.ray_trainer.RayPPOTrainer``.

    class Trainer(PPOBRTrainerMixin, RayPPOTrainer): ...
    trainer = Trainer(config=..., ..., ppobr_hook=PPOBRHook(PPOBRSchedule()))

It changes three of verl's steps and nothing else:

* ``_compute_old_log_prob`` — keeps the mean token entropy of the generating policy (over the
  response mask) from the pass verl runs anyway;
* ``_update_actor`` — Algorithm 1's place: steps the hook with that entropy, the batch's
  sequence scores (``token_level_scores`` summed) and the step, attaches the thresholds to the
  batch (:func:`ppobr_verl.worker.attach`) so the workers clip with them on this same step, and
  logs them (``ppobr/epsilon_low``, ``ppobr/epsilon_high``);
* ``_save_checkpoint`` / ``_load_checkpoint`` — the hook's state in ``global_step_N``.

The workers need ``actor_rollout_ref.actor.policy_loss.loss_mode=ppobr`` and
``VERL_USE_EXTERNAL_MODULES=ppobr_verl.worker`` (docs/verl.md).
"""

from __future__ import annotations

import os
from typing import Any

from ppobr_verl.hook import PPOBRHook
from ppobr_verl.worker import attach

__all__ = ["PPOBRTrainerMixin"]


class PPOBRTrainerMixin:
    """Put before ``RayPPOTrainer`` in the bases; pass ``ppobr_hook=PPOBRHook(...)``."""

    def __init__(self, *args: Any, ppobr_hook: PPOBRHook, **kwargs: Any) -> None:
        if not isinstance(ppobr_hook, PPOBRHook):
            raise TypeError(f"ppobr_hook must be a ppobr_verl.PPOBRHook, got {type(ppobr_hook).__name__}")
        self.ppobr_hook = ppobr_hook
        self._ppobr_entropy: float | None = None
        super().__init__(*args, **kwargs)

    def _compute_old_log_prob(self, batch: Any) -> Any:
        old_log_prob, mfu = super()._compute_old_log_prob(batch)
        mask = batch.batch["response_mask"].float()
        entropy = old_log_prob.batch["entropys"].float()
        self._ppobr_entropy = float((entropy * mask).sum() / mask.sum().clamp(min=1.0))
        return old_log_prob, mfu

    def _update_actor(self, batch: Any) -> Any:
        if self._ppobr_entropy is None:
            raise RuntimeError("PPO-BR needs the generating policy's entropy from verl's old-log-prob pass; "
                               "it did not run this step (rollout_correction bypass_mode skips it): turn "
                               "bypass_mode off")
        rewards = batch.batch["token_level_scores"].sum(-1).float().cpu().tolist()
        thresholds = self.ppobr_hook.step(entropy=self._ppobr_entropy, rewards=rewards, step=int(self.global_steps),
                                          total_steps=int(self.total_training_steps))
        self._ppobr_entropy = None  # one update per entropy: the next step must bring its own
        output = super()._update_actor(attach(batch, thresholds))
        metrics = getattr(output, "meta_info", {}).get("metrics") if output is not None else None
        if isinstance(metrics, dict):
            metrics.update({"ppobr/epsilon_low": thresholds["low"], "ppobr/epsilon_high": thresholds["high"]})
        return output

    def _step_folder(self) -> str:
        return os.path.join(self.config.trainer.default_local_dir, f"global_step_{self.global_steps}")

    def _save_checkpoint(self) -> None:
        super()._save_checkpoint()
        self.ppobr_hook.save(self._step_folder())

    def _load_checkpoint(self) -> Any:
        out = super()._load_checkpoint()
        if int(getattr(self, "global_steps", 0)) > 0:  # verl resumed from global_step_N
            self.ppobr_hook.load(self._step_folder())
        return out
