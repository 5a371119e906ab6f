"""The step's thresholds travel with the batch, from the driver to every actor worker.

Driver (each step, after :meth:`ppobr_verl.PPOBRHook.step`, before the actor update)::

    attach(batch, hook.thresholds())          # batch.meta_info["ppobr_thresholds"]

verl turns ``meta_info`` into non-tensor data of the TensorDict it sends to the actor workers,
and keeps it in every mini- and micro-batch (checked with verl's own conversion and iterator in
``tests/test_verl_ppobr.py``). In the worker, :func:`patch_engine_workers` (run on import of
this module: ``VERL_USE_EXTERNAL_MODULES=ppobr_verl.worker`` makes verl import it in every
process) wraps verl's ``ppo_loss`` so that each loss call first installs the thresholds its own
batch carries (:func:`ppobr_verl.install`): the update clips with the thresholds of the same
step, on every worker, with no second channel.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from verl.utils import tensordict_utils as tu

from ppobr_verl.loss import install

__all__ = ["META_KEY", "attach", "thresholds_in", "with_thresholds", "patch_engine_workers"]

META_KEY = "ppobr_thresholds"
"""The ``meta_info`` / non-tensor key the thresholds travel under."""


def attach(batch: Any, thresholds: dict[str, float]) -> Any:
    """Put the step's thresholds (``PPOBRHook.thresholds()``) into a ``DataProto``'s meta_info."""
    batch.meta_info[META_KEY] = {"low": float(thresholds["low"]), "high": float(thresholds["high"])}
    return batch


def thresholds_in(data: Any) -> dict[str, float] | None:
    """The thresholds a worker's TensorDict carries, or None."""
    return tu.get_non_tensor_data(data, META_KEY, None)


def with_thresholds(loss_fn: Callable[..., Any]) -> Callable[..., Any]:
    """``loss_fn`` (verl's ``ppo_loss(config, model_output, data, dp_group)``) that first installs
    the thresholds its ``data`` carries; a batch without them leaves the installed ones."""
    if getattr(loss_fn, "_ppobr_thresholds", False):
        return loss_fn

    @functools.wraps(loss_fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        data = kwargs["data"] if "data" in kwargs else args[2]
        carried = thresholds_in(data)
        if carried is not None:
            install(carried)
        return loss_fn(*args, **kwargs)

    wrapped._ppobr_thresholds = True  # type: ignore[attr-defined]
    return wrapped


def patch_engine_workers() -> None:
    """Wrap the ``ppo_loss`` verl's engine workers bind at start-up (idempotent)."""
    import verl.workers.engine_workers as workers

    workers.ppo_loss = with_thresholds(workers.ppo_loss)


patch_engine_workers()
