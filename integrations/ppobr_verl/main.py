"""``python -m ppobr_verl.main``: verl's PPO entry point with PPO-BR's threshold in the loop.

    VERL_USE_EXTERNAL_MODULES=ppobr_verl.worker python -m ppobr_verl.main \\
        trainer.use_v1=False actor_rollout_ref.actor.policy_loss.loss_mode=ppobr \\
        +ppobr.schedule=ppobr [+ppobr.entropy_normaliser=initial] [verl's own overrides ...]

It is ``verl.trainer.main_ppo`` with one change: the driver's trainer is verl's
``RayPPOTrainer`` with :class:`~ppobr_verl.trainer.PPOBRTrainerMixin` in front, built with a
:class:`~ppobr_verl.PPOBRHook` from the ``ppobr`` group. The config (verl's ``ppo_trainer.yaml``
and every override it takes), its validation, the workers, datasets, rewards, loggers and
checkpoints are verl's own.

The ``ppobr`` group (Hydra's ``+`` adds it):

* ``schedule``: what ``ppobr train --schedule`` takes (``ppobr``, ``ppobr:lambda1=0.7``,
  ``clip-higher``, ``0.2``); default ``ppobr``;
* ``entropy_normaliser``: ``initial`` (the first step's mean token entropy) or ``log_vocab``;
* ``vocab_size``: the policy's vocabulary, which ``log_vocab`` needs.

The mixin extends the ``RayPPOTrainer`` loop (``trainer.use_v1=False``); verl 0.9.1's default
v1 trainer has other methods, which the mixin does not hook, so it is refused with a message.
Everything is checked before Ray starts (:func:`check_config`).
"""

from __future__ import annotations

import functools
import os
from typing import Any

from ppobr_verl.hook import PPOBRHook
from ppobr_verl.loss import LOSS_NAME
from ppobr_verl.trainer import PPOBRTrainerMixin

__all__ = ["GROUP_KEYS", "check_config", "make_hook", "trainer_class", "forward_worker_module", "config_dir", "main"]

GROUP_KEYS = ("schedule", "entropy_normaliser", "vocab_size")
"""The keys of the ``ppobr`` config group."""

WORKER_MODULE = "ppobr_verl.worker"


def _group(config: Any) -> dict[str, Any]:
    group = config.get("ppobr") if hasattr(config, "get") else None
    if group is None:
        return {}
    items = dict(group.items())
    unknown = sorted(set(items) - set(GROUP_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) in the ppobr group: {', '.join(unknown)}; it takes {', '.join(GROUP_KEYS)}")
    return items


def make_hook(config: Any) -> PPOBRHook:
    """The :class:`PPOBRHook` that the config's ``ppobr`` group describes."""
    group = _group(config)
    vocab = group.get("vocab_size")
    return PPOBRHook(str(group.get("schedule", "ppobr")), entropy_normaliser=str(group.get("entropy_normaliser",
                                                                                          "initial")),
                     vocab_size=int(vocab) if vocab is not None else None)


def check_config(config: Any, environ: dict[str, str] | None = None) -> PPOBRHook:
    """What PPO-BR needs of a verl config, each failure one message naming the setting to change;
    returns the hook (so a bad schedule spec fails here too, before Ray starts)."""
    environ = os.environ if environ is None else environ
    if bool(config.trainer.get("use_v1", True)):
        raise ValueError("PPO-BR hooks verl's RayPPOTrainer loop: set trainer.use_v1=False")
    mode = config.actor_rollout_ref.actor.policy_loss.get("loss_mode")
    if mode != LOSS_NAME:
        raise ValueError(f"actor_rollout_ref.actor.policy_loss.loss_mode={mode}: set it to {LOSS_NAME}, or the "
                         "actor clips with verl's own constant threshold")
    modules = [m.strip() for m in environ.get("VERL_USE_EXTERNAL_MODULES", "").split(",") if m.strip()]
    if WORKER_MODULE not in modules:
        raise ValueError(f"set VERL_USE_EXTERNAL_MODULES={WORKER_MODULE} (comma-separated with any others), so "
                         "that every worker installs the thresholds its batch carries")
    correction = config.get("algorithm", {}).get("rollout_correction") or {}
    if correction.get("bypass_mode"):
        raise ValueError("algorithm.rollout_correction.bypass_mode skips the old-log-prob pass whose entropy "
                         "PPO-BR steps on: set it to False")
    return make_hook(config)


@functools.cache
def trainer_class() -> type:
    """verl's ``RayPPOTrainer`` with :class:`PPOBRTrainerMixin` in front."""
    from verl.trainer.ppo.ray_trainer import RayPPOTrainer

    return type("PPOBRRayPPOTrainer", (PPOBRTrainerMixin, RayPPOTrainer), {"__module__": __name__})


def _task_runner() -> Any:
    """verl's legacy ``TaskRunner`` (Ray actor), whose ``run`` builds the trainer with PPO-BR's."""
    import ray
    from verl.trainer import main_ppo_v0

    base = main_ppo_v0.TaskRunner.__ray_actor_class__

    class PPOBRTaskRunner(base):  # type: ignore[misc, valid-type]
        """verl's ``TaskRunner.run``, with the trainer it constructs swapped for
        :func:`trainer_class` carrying the config's hook (in this actor's process only)."""

        def run(self, config: Any) -> Any:
            hook = make_hook(config)  # the driver checked the rest (check_config)
            original = main_ppo_v0.RayPPOTrainer
            main_ppo_v0.RayPPOTrainer = functools.partial(trainer_class(), ppobr_hook=hook)
            try:
                return super().run(config)
            finally:
                main_ppo_v0.RayPPOTrainer = original

    return PPOBRTaskRunner, ray.remote(PPOBRTaskRunner)


def __getattr__(name: str) -> Any:  # the runner classes import verl and Ray only when asked for
    if name in ("PPOBRTaskRunner", "RemotePPOBRTaskRunner"):
        plain, remote = _task_runner()
        globals().update(PPOBRTaskRunner=plain, RemotePPOBRTaskRunner=remote)
        return globals()[name]
    raise AttributeError(name)


def forward_worker_module(config: Any) -> None:
    """Put ``VERL_USE_EXTERNAL_MODULES`` into Ray's runtime environment as well, so the workers
    of every node import :mod:`ppobr_verl.worker` (a local Ray inherits the variable; a cluster's
    nodes get it only this way)."""
    from omegaconf import OmegaConf

    value = os.environ.get("VERL_USE_EXTERNAL_MODULES", WORKER_MODULE)
    OmegaConf.update(config, "ray_kwargs.ray_init.runtime_env.env_vars.VERL_USE_EXTERNAL_MODULES", value,
                     force_add=True)


def config_dir() -> str:
    """verl's own Hydra config folder (``verl/trainer/config``)."""
    import verl.trainer

    return os.path.join(os.path.dirname(verl.trainer.__file__), "config")


def main(argv: list[str] | None = None) -> None:
    """Hydra's command line on verl's ``ppo_trainer`` config, then verl's ``run_ppo``."""
    import sys

    import hydra
    from verl.trainer.main_ppo import run_ppo
    from verl.trainer.ppo.utils import need_critic, need_reference_policy
    from verl.utils.config import validate_config
    from verl.utils.device import auto_set_device

    @hydra.main(config_path=config_dir(), config_name="ppo_trainer", version_base=None)
    def _main(config: Any) -> None:
        auto_set_device(config)
        try:
            check_config(config)
        except (ValueError, TypeError) as e:
            raise SystemExit(f"ppobr_verl: {e}") from None
        validate_config(config=config, use_reference_policy=need_reference_policy(config),
                        use_critic=need_critic(config))
        forward_worker_module(config)
        from ppobr_verl.main import RemotePPOBRTaskRunner

        run_ppo(config, task_runner_class=RemotePPOBRTaskRunner)

    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    _main()


if __name__ == "__main__":
    main()
