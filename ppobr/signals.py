"""The two behavioural signals PPO-BR reads: normalised entropy (phi) and reward progress (psi).

Pure Python, no torch at import: the signals are scalars computed once per PPO iteration, and
the same ``normalized_entropy`` maps a numpy array or torch tensor of per-token (per-state)
entropies element-wise for token-level thresholds.

Choices the paper leaves open, and what ppobr does
--------------------------------------------------
phi (entropy -> [0, 1])
    * Discrete actions (the trainer passes ``max_entropy = log(n_actions)``): ``phi = H / H_max``.
      A uniform policy gives 1, a deterministic one 0. Language models: the TRL trainers pass
      the first rollout's mean token entropy as ``max_entropy`` by default (``log(vocab)`` makes
      the term inert on real vocabularies: 1 nat / log 151k = 0.08), or ``log(vocab)`` on request.
    * Continuous actions (Gaussian policies, ``max_entropy`` is ``None``): a Gaussian's entropy
      is unbounded below and depends on the action dimension, so a ratio is meaningless.
      ppobr uses ``phi = min(1, exp((H - H_ref) / d))`` where ``d`` is the action dimension and
      ``H_ref`` the entropy first observed (the initial policy). Because
      ``H = sum(log sigma_i) + const``, this is the geometric-mean standard deviation relative to
      the initial one: 1 at the start, shrinking towards 0 as the policy sharpens, whatever the
      dimension. ``H_ref`` is part of the schedule state, so resume keeps it.

psi (reward progress -> [0, 1])
    ``r_t`` is the mean return of the episodes that ended during iteration ``t``; an iteration
    in which none ended adds no evidence (the window then spans the last ``2k`` iterations that
    did end episodes). The paper asks for a *smoothed* change over a
    window of ``k``: ppobr smooths with a moving average, ``R_t = mean(r_{t-k+1} .. r_t)``, and
    takes ``dR_t = R_t - R_{t-k}`` (the last ``k`` iterations against the ``k`` before them),
    because per-iteration means are too noisy to difference directly.
    To make one temperature work on CartPole (returns 10..500) and Humanoid (100..6000) the
    change is divided by the range of per-iteration mean returns seen so far
    (``max - min``, floored at ``return_scale_floor``), giving a dimensionless ``x`` in
    ``[-1, 1]``. Then ``psi(x) = 1 - exp(-max(x, 0) / tau)`` (the paper's suggested form);
    falling returns count as no progress, as Lemma 1 assumes ``dR >= 0``.

Before ``2 * window`` iterations of history exist, there is no evidence either way, so the reward
term is neutral (no contraction) in both contraction modes; see :class:`PPOBRSchedule`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any


class NonFiniteSignalError(ValueError):
    """A training signal (entropy, a return) was NaN or infinite."""


def check_finite(name: str, value: float) -> float:
    """Return ``value`` as float, or raise :class:`NonFiniteSignalError` naming the signal."""
    v = float(value)
    if not math.isfinite(v):
        raise NonFiniteSignalError(
            f"training signal {name!r} is not finite ({v}); the policy or the environment "
            "produced NaN/inf, so no clipping threshold can be computed from it"
        )
    return v


def normalized_entropy(
    entropy: Any,
    *,
    max_entropy: float | None,
    reference_entropy: float | None,
    action_dims: int = 1,
) -> Any:
    """phi(H) in [0, 1]; see the module docstring for the two cases.

    ``entropy`` is a float (one PPO iteration's mean entropy) or a numpy array / torch tensor
    (per-token or per-state entropies, for element-wise thresholds): the same formula either way,
    and a float in gives a float out.
    """
    if max_entropy is not None:
        if max_entropy <= 0:
            return _like(entropy, 0.0)  # a one-action space is always deterministic
        return _clip(entropy / max_entropy, 0.0, 1.0)
    if reference_entropy is None:
        return _like(entropy, 1.0)
    z = (entropy - reference_entropy) / max(1, int(action_dims))
    return _exp_nonpositive(z)


def _like(x: Any, value: float) -> Any:
    return value if isinstance(x, (int, float)) else x * 0.0 + value


def _clip(x: Any, lo: float, hi: float) -> Any:
    if isinstance(x, (int, float)):
        return min(hi, max(lo, x))
    if type(x).__module__.startswith("torch"):
        return x.clamp(lo, hi)
    import numpy as np

    return np.clip(x, lo, hi)


def _exp_nonpositive(z: Any) -> Any:
    """exp(min(z, 0)): 1 while the entropy is at or above the reference, shrinking below it."""
    if isinstance(z, (int, float)):
        return 1.0 if z >= 0 else math.exp(z)
    if type(z).__module__.startswith("torch"):
        return z.clamp(max=0.0).exp()
    import numpy as np

    return np.exp(np.minimum(z, 0.0))


def reward_progress(x: float, temperature: float) -> float:
    """psi(x) = 1 - exp(-x / tau) for x > 0, else 0. Maps relative progress to [0, 1)."""
    if x <= 0:
        return 0.0
    return 1.0 - math.exp(-x / temperature)


class RewardTracker:
    """Keeps the per-iteration mean returns PPO-BR needs for ``dR_t = R_t - R_{t-k}``.

    State is plain numbers (JSON-able). ``relative_change()`` is ``None`` until ``2 * window``
    points of history exist.
    """

    def __init__(self, window: int, return_scale_floor: float = 1e-8) -> None:
        self.window = int(window)
        self.return_scale_floor = float(return_scale_floor)
        self.history: deque[float] = deque(maxlen=2 * self.window)
        self.low: float | None = None
        self.high: float | None = None

    def push(self, returns: Iterable[float]) -> None:
        """Add one iteration's evidence: the mean of the returns of the episodes that ended.

        An iteration in which no episode ended adds nothing. (Repeating the last mean instead
        would, after ``2 * window`` such iterations, read as dR = 0: a plateau seen with no
        evidence at all, which fully contracts the threshold on every env whose episodes
        outlast a rollout.)
        """
        vals = [check_finite("episode_return", r) for r in returns]
        if not vals:
            return
        mean = sum(vals) / len(vals)
        self.history.append(mean)
        self.low = mean if self.low is None else min(self.low, mean)
        self.high = mean if self.high is None else max(self.high, mean)

    def relative_change(self) -> float | None:
        k = self.window
        if len(self.history) < 2 * k:
            return None
        assert self.low is not None and self.high is not None
        scale = max(self.high - self.low, self.return_scale_floor)
        hist = list(self.history)
        return (sum(hist[k:]) - sum(hist[:k])) / k / scale

    def state_dict(self) -> dict[str, Any]:
        return {"history": list(self.history), "low": self.low, "high": self.high}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        hist: Sequence[float] = state["history"]
        self.history = deque((float(h) for h in hist), maxlen=2 * self.window)
        self.low = None if state["low"] is None else float(state["low"])
        self.high = None if state["high"] is None else float(state["high"])


def ppobr_threshold(
    phi: Any,
    rho: Any,
    *,
    eps0: float,
    lambda1: float,
    lambda2: float,
    eps_min: float,
    eps_max: float,
) -> Any:
    """Eq. 6, element-wise: works on floats, numpy arrays and torch tensors alike."""
    if isinstance(phi, (int, float)) and isinstance(rho, (int, float)):
        eps = eps0 * (1.0 + lambda1 * math.tanh(phi) - lambda2 * math.tanh(rho))
        return min(eps_max, max(eps_min, eps))
    lead = rho if isinstance(phi, (int, float)) else phi
    if type(lead).__module__.startswith("torch"):
        import torch

        def tanh(x: Any) -> Any:
            return math.tanh(x) if isinstance(x, (int, float)) else torch.tanh(x)

        eps = eps0 * (1.0 + lambda1 * tanh(phi) - lambda2 * tanh(rho))
        return torch.as_tensor(eps).clamp(eps_min, eps_max)
    import numpy as np

    eps = eps0 * (1.0 + lambda1 * np.tanh(phi) - lambda2 * np.tanh(rho))
    return np.clip(eps, eps_min, eps_max)
