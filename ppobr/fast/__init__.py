"""The fast update: one minibatch's PPO loss and its gradient with no autograd at all.

A minibatch step of two 64-64 MLPs on 64 samples is almost all per-op overhead, and autograd
adds a node per op and per parameter slice. For the stacked tanh MLPs of
:class:`ppobr.learners.StackedActorCritic` and the built-in objectives, :func:`loss_and_grad`
runs the forward without recording, keeps the activations, and computes the gradient of each
member's whole parameter row in a few batched matmuls per layer.

It is an optimisation only: ``PPOConfig.fast_update`` (``--fast-update`` / ``--no-fast-update``)
turns it off, and the update engine takes autograd through the reference math
(:mod:`ppobr.functional`) for anything it does not cover (other objectives, other networks,
masked batches). Its tests compare it with autograd through the reference functions.
"""

from ppobr.fast.update import COVERED, covers, loss_and_grad, objective_grad

__all__ = ["COVERED", "covers", "loss_and_grad", "objective_grad"]
