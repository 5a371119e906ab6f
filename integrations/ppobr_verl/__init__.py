"""verl integration: PPO-BR's threshold as a verl policy loss (issue 50, item 4; partial).

* :mod:`ppobr_verl.loss` — the ``ppobr`` policy loss, registered in verl's registry
  (``actor_rollout_ref.actor.policy_loss.loss_mode=ppobr``): verl's clipped surrogate with
  dual-clip (``clip_ratio_c``) and its aggregation, with the lower and upper thresholds (numbers,
  or per token from the old token probabilities) installed in the process by :func:`install`.
* :mod:`ppobr_verl.hook` — :class:`PPOBRHook`, the driver's side: each step it turns the
  actor's token entropy, the rewards and the step into the next thresholds through an
  ``EpsilonSchedule``, and keeps the schedule state in verl's checkpoint folder;
* :mod:`ppobr_verl.worker` — the thresholds travel with the batch to every actor worker
  (``attach``; the worker wraps verl's ``ppo_loss`` to install them on each call);
* :mod:`ppobr_verl.trainer` — ``PPOBRTrainerMixin`` for verl's ``RayPPOTrainer``.

Not done: an end-to-end run (verl 0.9.1 generates only through vLLM, SGLang or TensorRT-LLM
servers, none of which runs on a CPU-only machine), the GPU example launch; see docs/verl.md.

verl pins ``transformers>=5.5.3,<5.11``: it lives in an environment of its own (``.ci/verl``).
"""

from __future__ import annotations

from ppobr_verl.hook import PPOBRHook
from ppobr_verl.loss import LOSS_NAME, Thresholds, compute_policy_loss_ppobr, install, installed

__all__ = ["LOSS_NAME", "Thresholds", "compute_policy_loss_ppobr", "install", "installed", "PPOBRHook"]
