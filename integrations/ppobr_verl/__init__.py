"""verl integration: PPO-BR's threshold as a verl policy loss (issue 50, item 4; partial).

* :mod:`ppobr_verl.loss` — the ``ppobr`` policy loss, registered in verl's registry
  (``actor_rollout_ref.actor.policy_loss.loss_mode=ppobr``): verl's clipped surrogate with
  dual-clip (``clip_ratio_c``) and its aggregation, with the lower and upper thresholds (numbers,
  or per token from the old token probabilities) installed in the process by :func:`install`.
* :mod:`ppobr_verl.hook` — :class:`PPOBRHook`, the driver's side: each step it turns the
  actor's token entropy, the rewards and the step into the next thresholds through an
  ``EpsilonSchedule``, and keeps the schedule state in verl's checkpoint folder.

Not done yet: carrying the hook's thresholds to the actor workers on the same step inside a
running verl trainer (verl 0.9.1 hands a policy loss only tensors and the frozen
``ActorConfig``, so each worker process must call :func:`install` before its update; see
docs/verl.md), the example launch and an end-to-end run.

verl pins ``transformers>=5.5.3,<5.11``: it lives in an environment of its own (``.ci/verl``).
"""

from __future__ import annotations

from ppobr_verl.hook import PPOBRHook
from ppobr_verl.loss import LOSS_NAME, Thresholds, compute_policy_loss_ppobr, install, installed

__all__ = ["LOSS_NAME", "Thresholds", "compute_policy_loss_ppobr", "install", "installed", "PPOBRHook"]
