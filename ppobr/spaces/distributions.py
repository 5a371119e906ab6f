"""Action spaces -> distributions: one product distribution over an action space's factors.

==============  ====================================  ==================  ===================
space           distribution                          head (logits/mean)  max entropy
==============  ====================================  ==================  ===================
Discrete(n)     categorical                           n                   log n
MultiDiscrete   a categorical per entry               sum(nvec)           sum of log n_i
MultiBinary(n)  n Bernoullis                          n                   n log 2
Box (d values)  diagonal Gaussian, state-independent  d (the means)       none (unbounded)
                log-std
Dict / Tuple    the product of its entries' factors   their concatenation the sum
==============  ====================================  ==================  ===================

The factors are independent given the state, so the log-probability and the entropy of an action
are the sums over factors of theirs (the entropy of a product distribution is the sum of its
factors' entropies). PPO-BR's phi divides the mean entropy by the *maximum* entropy, and the
maximum of a sum of independent factors' entropies is the sum of their maxima (each is reached
by its own uniform factor, and they can all be uniform at once): :meth:`ActionDistribution.max_entropy`.
A space with any Box factor has no maximum (a Gaussian's entropy grows without bound with its
std): phi then takes the reference rule of :mod:`ppobr.signals` over the whole sum, with
``action_dims`` counting every factor's dimensions.

With an action mask, the maximum is per state: ``log(k)`` for an entry with ``k`` legal actions
(:func:`ppobr.functional.masked_max_entropy`), summed the same way.

Every formula is a function of :mod:`ppobr.functional`; this module only lays them out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ppobr.errors import UnsupportedSpaceError
from ppobr.functional import (
    LOG_2,
    bernoulli_log_prob_entropy,
    categorical_log_prob_entropy,
    gaussian_entropy,
    gaussian_log_prob,
    masked_logits,
    masked_max_entropy,
)
from ppobr.spaces.tree import Path, build_nested, is_composite, key_of, leaves

__all__ = ["ActionFactor", "ActionDistribution", "action_distribution"]


@dataclass(frozen=True)
class ActionFactor:
    """One factor of an action space: its place in the raw action, its kind (``categorical``,
    ``multi``, ``bernoulli``, ``gaussian``), and its columns in the head, the stored action and
    the mask."""

    key: str
    path: Path
    space: spaces.Space
    kind: str
    head: slice
    act: slice
    blocks: tuple[int, ...]
    """Categorical entries' sizes (one for Discrete, one per entry for MultiDiscrete)."""
    mask: slice | None


def _factor_sizes(space: spaces.Space) -> tuple[str, int, int, tuple[int, ...]]:
    """(kind, head width, action width, categorical blocks)."""
    if isinstance(space, spaces.Discrete):
        return "categorical", int(space.n), 1, (int(space.n),)
    if isinstance(space, spaces.MultiDiscrete):
        nvec = tuple(int(n) for n in space.nvec.reshape(-1))
        return "multi", sum(nvec), len(nvec), nvec
    if isinstance(space, spaces.MultiBinary):
        n = math.prod(np.atleast_1d(space.shape))
        return "bernoulli", n, n, ()
    if isinstance(space, spaces.Box):
        d = max(1, math.prod(space.shape))
        return "gaussian", d, d, ()
    raise UnsupportedSpaceError(f"action space {type(space).__name__} has no distribution; use Discrete, Box, "
                                "MultiDiscrete, MultiBinary, or a Dict or Tuple of these")


class ActionDistribution:
    """The product distribution of an action space: heads in, log-probs, entropies, samples out.

    A *head* ``[*batch, head_size]`` is what a network outputs (logits of the categorical and
    Bernoulli factors, means of the Gaussian ones, in the factors' order); ``logstd
    [gaussian_dims]`` is the Gaussian factors' state-independent log-std. A stored action has
    :attr:`store_shape` and :attr:`store_dtype`: an index (Discrete), the vector itself (Box,
    MultiDiscrete indices from 0, MultiBinary bits), or for a Dict or Tuple every factor's columns
    in one float32 vector. :meth:`env_action` turns a stored action into the env's.
    """

    def __init__(self, space: spaces.Space) -> None:
        self.space = space
        self.composite = is_composite(space)
        factors = []
        h = a = m = 0
        for path, sub in leaves(space):
            if is_composite(sub):  # an empty Dict or Tuple
                continue
            kind, hw, aw, blocks = _factor_sizes(sub)
            mw = sum(blocks)
            factors.append(ActionFactor(key_of(path, "action"), path, sub, kind, slice(h, h + hw), slice(a, a + aw),
                                        blocks, slice(m, m + mw) if mw else None))
            h, a, m = h + hw, a + aw, m + mw
        if not factors:
            raise UnsupportedSpaceError(f"action space {space} has no entry to act on")
        self.factors: tuple[ActionFactor, ...] = tuple(factors)
        self.head_size, self.act_width, self.mask_width = h, a, m
        self.gaussian_dims = sum(f.head.stop - f.head.start for f in factors if f.kind == "gaussian")
        self._gauss = [(f, sum(g.head.stop - g.head.start for g in factors[:i] if g.kind == "gaussian"))
                       for i, f in enumerate(factors) if f.kind == "gaussian"]

    # ---- layout ---------------------------------------------------------------------------
    @property
    def action_dims(self) -> int:
        """Dimensions of an action, for phi's reference rule: 1 per categorical entry, 1 per bit,
        1 per Box value."""
        return self.act_width

    @property
    def store_shape(self) -> tuple[int, ...]:
        if self.composite:
            return (self.act_width,)
        f = self.factors[0]
        return () if f.kind == "categorical" else (self.act_width,)

    @property
    def store_dtype(self) -> type[np.generic]:
        if self.composite or self.factors[0].kind == "gaussian":
            return np.float32
        return np.int64

    def describe(self) -> list[str]:
        names = {"categorical": "categorical", "multi": "a categorical per entry", "bernoulli": "Bernoullis",
                 "gaussian": "diagonal Gaussian"}
        return [f"{f.key}: {f.space} -> {names[f.kind]}" for f in self.factors]

    # ---- the distribution ----------------------------------------------------------------
    def _flat(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.unsqueeze(-1) if self.store_shape == () else actions

    def _logstd(self, logstd: torch.Tensor | None, f: ActionFactor, off: int, like: torch.Tensor) -> torch.Tensor:
        assert logstd is not None, "a Box action factor needs the policy's log-std"
        return logstd[..., off:off + like.shape[-1]].expand_as(like)

    def log_prob_entropy(self, head: torch.Tensor, logstd: torch.Tensor | None, actions: torch.Tensor,
                         mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(log-prob of ``actions``, entropy), each ``[*batch]``: the sums over factors, illegal
        actions masked out when ``mask`` is given."""
        a = self._flat(actions)
        logp = entropy = None
        goff = dict((id(f), off) for f, off in self._gauss)
        for f in self.factors:
            x = head[..., f.head]
            if f.kind == "gaussian":
                ls = self._logstd(logstd, f, goff[id(f)], x)
                lp, ent = gaussian_log_prob(x, ls, a[..., f.act].to(x.dtype)), gaussian_entropy(ls)
            elif f.kind == "bernoulli":
                lp, ent = bernoulli_log_prob_entropy(x, a[..., f.act])
            else:
                lp = ent = 0
                start = 0
                for j, n in enumerate(f.blocks):
                    logits = x[..., start:start + n]
                    if mask is not None:
                        logits = masked_logits(logits, mask[..., f.mask.start + start:f.mask.start + start + n])
                    lpj, entj = categorical_log_prob_entropy(logits, a[..., f.act.start + j])
                    lp, ent = lp + lpj, ent + entj
                    start += n
            logp = lp if logp is None else logp + lp
            entropy = ent if entropy is None else entropy + ent
        return logp, entropy

    def sample(self, head: torch.Tensor, logstd: torch.Tensor | None, mask: torch.Tensor | None = None,
               deterministic: bool = False) -> torch.Tensor:
        """Actions ``[*batch, *store_shape]`` (the most likely ones if ``deterministic``), never an
        illegal one. Draws from torch's global generator."""
        cols = []
        goff = dict((id(f), off) for f, off in self._gauss)
        for f in self.factors:
            x = head[..., f.head]
            if f.kind == "gaussian":
                if deterministic:
                    cols.append(x)
                else:
                    cols.append(x + torch.randn_like(x) * self._logstd(logstd, f, goff[id(f)], x).exp())
            elif f.kind == "bernoulli":
                cols.append((x > 0).to(head.dtype) if deterministic else
                            (torch.rand_like(x) < torch.sigmoid(x)).to(head.dtype))
            else:
                start = 0
                for n in f.blocks:
                    logits = x[..., start:start + n]
                    if mask is not None:
                        logits = masked_logits(logits, mask[..., f.mask.start + start:f.mask.start + start + n])
                    if deterministic:
                        idx = logits.argmax(-1)
                    else:
                        probs = torch.softmax(logits, -1)
                        idx = torch.multinomial(probs.reshape(-1, n), 1).reshape(probs.shape[:-1])
                    cols.append(idx.to(head.dtype).unsqueeze(-1))
                    start += n
        flat = torch.cat(cols, -1)
        if self.store_shape == ():
            return flat[..., 0].long()
        return flat if self.store_dtype == np.float32 else flat.long()

    def max_entropy(self, mask: torch.Tensor | None = None) -> float | torch.Tensor | None:
        """The largest entropy the policy can have: the sum of the factors' maxima (a float); per
        state ``[*batch]`` with a ``mask`` (over the legal actions); None with a Box factor."""
        if self.gaussian_dims:
            return None
        const = sum(f.head.stop - f.head.start for f in self.factors if f.kind == "bernoulli") * LOG_2
        if mask is None:
            return sum(math.log(n) for f in self.factors for n in f.blocks) + const
        total = torch.full(mask.shape[:-1], const, device=mask.device)
        start = 0
        for n in (n for f in self.factors for n in f.blocks):
            total = total + masked_max_entropy(mask[..., start:start + n])
            start += n
        return total

    # ---- the env's side ------------------------------------------------------------------
    def _leaf_action(self, f: ActionFactor, cols: np.ndarray) -> Any:
        sp = f.space
        if f.kind == "categorical":
            return np.asarray(cols[..., 0]).astype(np.int64) + int(sp.start)
        if f.kind == "multi":
            return (cols.astype(np.int64).reshape(*cols.shape[:-1], *sp.nvec.shape) + sp.start).astype(sp.dtype)
        if f.kind == "bernoulli":
            return cols.reshape(*cols.shape[:-1], *np.atleast_1d(sp.shape)).astype(sp.dtype)
        # the env gets the clipped action; the buffer keeps the sampled one (its log-prob)
        out = cols.reshape(*cols.shape[:-1], *sp.shape)
        return np.minimum(np.maximum(out, sp.low), sp.high)

    def env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Stored actions ``[N, *store_shape]`` of a space that is one factor -> the env's
        actions ``[N, ...]`` (shifted by ``start``, reshaped, Box values clipped to the bounds)."""
        f = self.factors[0]
        if f.kind == "categorical":
            return actions if int(f.space.start) == 0 else actions + int(f.space.start)
        return self._leaf_action(f, actions)

    def env_action(self, action: np.ndarray) -> Any:
        """One stored action of a Dict or Tuple space (a flat vector) -> the env's action."""
        action = np.asarray(action)
        return build_nested(self.space, {f.path: self._leaf_action(f, action[f.act]) for f in self.factors})


def action_distribution(space: spaces.Space) -> ActionDistribution:
    """The distribution of an action space (:class:`ActionDistribution`)."""
    return ActionDistribution(space)
