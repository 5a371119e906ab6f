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
* :mod:`ppobr_verl.trainer` — ``PPOBRTrainerMixin`` for verl's ``RayPPOTrainer``;
* :mod:`ppobr_verl.main` — ``python -m ppobr_verl.main``: verl's ``main_ppo`` with that trainer
  (``examples/verl/`` launches it on one GPU).

Not done: an end-to-end run. On a CPU-only machine verl's resource pool stops it (no GPU to
place a worker on), and verl 0.9.1 generates only through vLLM, SGLang or TensorRT-LLM servers;
the example launch is untested on GPU. See docs/verl.md.

verl pins ``transformers>=5.5.3,<5.11``: it lives in an environment of its own (``.ci/verl``).
"""

from __future__ import annotations

# verl first: with VERL_USE_EXTERNAL_MODULES=ppobr_verl.worker set (as every PPO-BR run sets it),
# ``import verl`` imports ppobr_verl.worker, which needs ppobr_verl.loss whole; importing verl
# from inside ppobr_verl.loss instead would find this package half-initialised.
import verl  # noqa: F401  # isort: skip

from ppobr_verl.hook import PPOBRHook
from ppobr_verl.loss import LOSS_NAME, Thresholds, compute_policy_loss_ppobr, install, installed

__all__ = ["LOSS_NAME", "Thresholds", "compute_policy_loss_ppobr", "install", "installed", "PPOBRHook"]
