"""Clipping-threshold schedules: the ``EpsilonSchedule`` protocol, PPO-BR and its baselines.

Everything here is plain Python (numpy/torch only touched lazily by the element-wise form), so
any trainer — ours, Stable-Baselines3's, TRL's — can drive its clip range with it.

A schedule is updated once per PPO iteration, after the rollout and before the update epochs,
with a :class:`TrainingSignals`; the threshold it returns stays fixed for that iteration.
Its state (``state_dict``) is JSON-able numbers, so checkpoints resume it exactly.

PPO-BR (Eq. 6 of the paper)::

    eps_t = eps0 * (1 + lambda1 * tanh(phi(H_t)) - lambda2 * tanh(rho_t)),  clipped to
            [eps_min, eps_max]  (default: Lemma 1's [eps0 (1 - lambda2), eps0 (1 + lambda1)])

where ``rho_t`` is the contraction signal. The paper contradicts itself about it:

* ``contraction="plateau"`` (default) — the behaviour the prose and Fig. 2 describe: the trust
  region contracts *as reward progress stalls*. ``rho_t = 1 - psi(dR_t)``.
* ``contraction="progress"`` — Eq. 6 taken literally with the suggested
  ``psi(x) = 1 - exp(-x / tau)``: it contracts *while reward rises fast* and relaxes at a
  plateau. ``rho_t = psi(dR_t)``.

Before ``2 * window`` iterations of reward history exist, ``rho_t = 0`` in both modes (no
evidence, no contraction). Note that ``tanh`` of a value in ``[0, 1]`` is at most
``tanh(1) ~ 0.762``, so with the literal formula the threshold spans
``[eps0 (1 - 0.762 lambda2), eps0 (1 + 0.762 lambda1)]`` inside Lemma 1's bounds.
See :mod:`ppobr.signals` for phi, psi, tau and how returns are scaled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ppobr.protocol import (
    ElementwiseSchedule,
    EpsilonSchedule,
    Schedule,
    ScheduleError,
    TrainingSignals,
    checked_update,
    require,
    schedule_diagnostics,
    thresholds,
)
from ppobr.ranges import POSITIVE, ParamRange
from ppobr.signals import (
    NonFiniteSignalError,
    RewardTracker,
    check_finite,
    normalized_entropy,
    ppobr_threshold,
    reward_progress,
)
from ppobr.trust_region import ClipHigherSchedule, KLTargetSchedule, TokenProbabilitySchedule

__all__ = [
    "TrainingSignals",
    "EpsilonSchedule",
    "ElementwiseSchedule",
    "Schedule",
    "ScheduleSpec",
    "ScheduleError",
    "ParamRange",
    "declared_ranges",
    "checked_update",
    "schedule_diagnostics",
    "register_schedule",
    "ConstantSchedule",
    "PPOBRSchedule",
    "EntropyOnlySchedule",
    "RewardOnlySchedule",
    "LinearAnnealSchedule",
    "KLTargetSchedule",
    "ClipHigherSchedule",
    "TokenProbabilitySchedule",
    "thresholds",
    "NonFiniteSignalError",
    "SCHEDULES",
    "make_schedule",
    "parse_schedule",
    "as_schedule",
    "schedule_from_state",
    "ppobr_threshold",
]


def declared_ranges(name: str) -> dict[str, ParamRange]:
    """The parameter ranges the registry schedule ``name`` declares (its class's ``ranges``);
    a schedule that declares none (its validation is code only) gives ``{}``."""
    if name not in SCHEDULES:
        raise ValueError(f"unknown schedule {name!r}; choose one of {sorted(SCHEDULES)}")
    return dict(getattr(SCHEDULES[name], "ranges", {}))


class ConstantSchedule(Schedule):
    """Plain PPO: the threshold never changes."""

    name = "constant"
    ranges: ClassVar[dict[str, ParamRange]] = {"epsilon": ParamRange(0, low_open=True, search=(0.05, 0.4))}

    def __init__(self, epsilon: float | None = None, eps0: float = 0.2) -> None:
        """``epsilon`` is the threshold; left out, it is the trainer's ``eps0``."""
        super().__init__()
        epsilon = eps0 if epsilon is None else epsilon
        self.ranges["epsilon"].check("epsilon", epsilon)
        self.epsilon = float(epsilon)
        self._value = self.epsilon

    def params(self) -> dict[str, Any]:
        return {"epsilon": self.epsilon}

    def update(self, signals: TrainingSignals) -> float:
        return self._value


class LinearAnnealSchedule(Schedule):
    """Annealed PPO: epsilon decays linearly with training progress from ``eps0`` to ``eps_end``.

    The default ``eps_end=0`` is the PPO paper's Atari rule (``eps = 0.1 * alpha``, alpha 1 -> 0).
    """

    name = "anneal"
    ranges: ClassVar[dict[str, ParamRange]] = {"eps0": POSITIVE}

    def __init__(self, eps0: float = 0.2, eps_end: float = 0.0) -> None:
        super().__init__()
        self.ranges["eps0"].check("eps0", eps0)
        require(0 <= eps_end <= eps0, "eps_end", eps_end, f"in [0, eps0={eps0}]")
        self.eps0 = float(eps0)
        self.eps_end = float(eps_end)
        self._value = self.eps0

    def params(self) -> dict[str, Any]:
        return {"eps0": self.eps0, "eps_end": self.eps_end}

    def update(self, signals: TrainingSignals) -> float:
        p = min(1.0, max(0.0, check_finite("progress", signals.progress)))
        self._value = self.eps0 + (self.eps_end - self.eps0) * p
        return self._value


class PPOBRSchedule(Schedule):
    """PPO-BR's dual-signal threshold (Eq. 6) with Lemma 1's bounds as defaults.

    Args:
        eps0: base threshold.
        lambda1: weight of entropy-driven expansion (paper: 0.5; 0.7 for LunarLander).
        lambda2: weight of reward-guided contraction (paper: 0.3).
        window: k, the reward-smoothing window in PPO iterations (paper: 10); the change
            compares the mean of the last k iterations' returns with the k before.
        eps_min / eps_max: hard bounds; default ``eps0 (1 - lambda2)`` and ``eps0 (1 + lambda1)``.
        contraction: ``"plateau"`` (contract as progress stalls, the described behaviour) or
            ``"progress"`` (Eq. 6 literally: contract while returns rise).
        temperature: tau of ``psi(x) = 1 - exp(-x / tau)`` on the range-normalised change
            ``x``; 0.2 means a rise of 20% of the observed return range over ``window``
            iterations counts as ~63% of full progress. Chosen by the tau x window sweep
            (``benchmarks/results/sweep``): at 0.05 (the first default) psi saturates and rho
            is bang-bang, 0 or 1; at 0.2 it is graded; at 0.5 or more it stays near 1.
        return_scale_floor: smallest return range used to normalise ``dR`` (avoids 0/0 on
            constant returns).
    """

    name = "ppobr"
    contraction_modes: ClassVar[tuple[str, ...]] = ("plateau", "progress")
    ranges: ClassVar[dict[str, ParamRange]] = {
        "eps0": POSITIVE,
        "lambda1": ParamRange(0, search=(0.0, 1.0)),
        "lambda2": ParamRange(0, 1, high_open=True, search=(0.0, 0.9),
                              note="lambda2 >= 1 lets the threshold reach 0"),
        "window": ParamRange(1, integer=True),
        "temperature": ParamRange(0, low_open=True, search=(0.02, 1.0), log=True),
        "return_scale_floor": POSITIVE,
    }
    """What each numeric parameter may be; lambda1, lambda2 and tau (temperature) are tuned."""

    def __init__(
        self,
        eps0: float = 0.2,
        lambda1: float = 0.5,
        lambda2: float = 0.3,
        window: int = 10,
        eps_min: float | None = None,
        eps_max: float | None = None,
        contraction: str = "plateau",
        temperature: float = 0.2,
        return_scale_floor: float = 1e-8,
    ) -> None:
        super().__init__()
        # the checks every parameter's declared range makes (ppobr tune searches the same ranges)
        for key, val in (("eps0", eps0), ("lambda1", lambda1), ("lambda2", lambda2), ("window", window),
                         ("temperature", temperature), ("return_scale_floor", return_scale_floor)):
            PPOBRSchedule.ranges[key].check(key, val)
        require(contraction in self.contraction_modes, "contraction", contraction,
                 f"one of {self.contraction_modes}")
        lo = eps0 * (1 - lambda2) if eps_min is None else eps_min
        hi = eps0 * (1 + lambda1) if eps_max is None else eps_max
        require(math.isfinite(lo) and lo > 0, "eps_min", eps_min, "a finite number > 0")
        require(math.isfinite(hi) and hi >= lo, "eps_max", eps_max,
                 f"a finite number >= eps_min={lo}")
        self.eps0 = float(eps0)
        self.lambda1 = float(lambda1)
        self.lambda2 = float(lambda2)
        self.window = window
        self._eps_min_arg = eps_min
        self._eps_max_arg = eps_max
        self.eps_min = float(lo)
        self.eps_max = float(hi)
        self.contraction = contraction
        self.temperature = float(temperature)
        self.return_scale_floor = float(return_scale_floor)
        self.rewards = RewardTracker(window, return_scale_floor)
        self.reference_entropy: float | None = None
        self.phi = 0.0
        self.rho = 0.0
        self._value = min(self.eps_max, max(self.eps_min, self.eps0))

    def params(self) -> dict[str, Any]:
        return {
            "eps0": self.eps0,
            "lambda1": self.lambda1,
            "lambda2": self.lambda2,
            "window": self.window,
            "eps_min": self._eps_min_arg,
            "eps_max": self._eps_max_arg,
            "contraction": self.contraction,
            "temperature": self.temperature,
            "return_scale_floor": self.return_scale_floor,
        }

    def contraction_signal(self) -> float:
        """rho_t: 0 until ``2 * window`` iterations of history exist, then psi or 1 - psi."""
        x = self.rewards.relative_change()
        if x is None:
            return 0.0
        psi = reward_progress(x, self.temperature)
        return psi if self.contraction == "progress" else 1.0 - psi

    def update(self, signals: TrainingSignals) -> float:
        # every signal is checked before any state changes: a bad one leaves the schedule as it was
        h = check_finite("entropy", signals.entropy)
        if signals.max_entropy is not None:
            check_finite("max_entropy", signals.max_entropy)
        returns = [check_finite("episode_return", r) for r in signals.episode_returns]
        if signals.max_entropy is None and self.reference_entropy is None:
            self.reference_entropy = h
        self.rewards.push(returns)
        self.phi = normalized_entropy(
            h,
            max_entropy=signals.max_entropy,
            reference_entropy=self.reference_entropy,
            action_dims=signals.action_dims,
        )
        self.rho = self.contraction_signal()
        self._value = ppobr_threshold(self.phi, self.rho, **self._formula())
        return self._value

    def diagnostics(self) -> dict[str, float]:
        return {"phi": float(self.phi), "rho": float(self.rho)}

    def _formula(self) -> dict[str, float]:
        return {
            "eps0": self.eps0,
            "lambda1": self.lambda1,
            "lambda2": self.lambda2,
            "eps_min": self.eps_min,
            "eps_max": self.eps_max,
        }

    def elementwise(self, entropy: Any, max_entropy: float | None = None, action_dims: int = 1) -> Any:
        """Per-token (or per-state) thresholds for a tensor/array of entropies.

        Each element gets its own phi from its own entropy (normalised as in ``update``), and
        shares the schedule's current reward term rho_t. The result lies in
        ``[eps_min, eps_max]`` and has the shape of ``entropy``.
        """
        phi = normalized_entropy(entropy, max_entropy=max_entropy,
                                 reference_entropy=self.reference_entropy, action_dims=action_dims)
        return ppobr_threshold(phi, self.rho, **self._formula())

    def _dynamic_state(self) -> dict[str, Any]:
        return {
            "rewards": self.rewards.state_dict(),
            "reference_entropy": self.reference_entropy,
            "phi": self.phi,
            "rho": self.rho,
        }

    def _load_dynamic_state(self, state: dict[str, Any]) -> None:
        self.rewards.load_state_dict(state["rewards"])
        ref = state["reference_entropy"]
        self.reference_entropy = None if ref is None else float(ref)
        self.phi = float(state["phi"])
        self.rho = float(state["rho"])


class EntropyOnlySchedule(PPOBRSchedule):
    """Ablation: PPO-BR without reward-guided contraction (lambda2 = 0)."""

    name = "entropy"
    ranges: ClassVar[dict[str, ParamRange]] = {  # lambda2 is fixed at 0, so tau has no effect
        k: v for k, v in PPOBRSchedule.ranges.items() if k not in ("lambda2", "temperature")}

    def __init__(self, eps0: float = 0.2, lambda1: float = 0.5, **kwargs: Any) -> None:
        if kwargs.get("lambda2", 0.0) != 0.0:
            raise ValueError("lambda2 is fixed at 0 for the entropy-only schedule; use 'ppobr'")
        kwargs.pop("lambda2", None)
        super().__init__(eps0=eps0, lambda1=lambda1, lambda2=0.0, **kwargs)


class RewardOnlySchedule(PPOBRSchedule):
    """Ablation: PPO-BR without entropy-driven expansion (lambda1 = 0)."""

    name = "reward"
    ranges: ClassVar[dict[str, ParamRange]] = {k: v for k, v in PPOBRSchedule.ranges.items() if k != "lambda1"}

    def __init__(self, eps0: float = 0.2, lambda2: float = 0.3, **kwargs: Any) -> None:
        if kwargs.get("lambda1", 0.0) != 0.0:
            raise ValueError("lambda1 is fixed at 0 for the reward-only schedule; use 'ppobr'")
        kwargs.pop("lambda1", None)
        super().__init__(eps0=eps0, lambda1=0.0, lambda2=lambda2, **kwargs)


SCHEDULES: dict[str, type[Schedule]] = {
    "ppobr": PPOBRSchedule,
    "constant": ConstantSchedule,
    "entropy": EntropyOnlySchedule,
    "reward": RewardOnlySchedule,
    "anneal": LinearAnnealSchedule,
    "kl-target": KLTargetSchedule,
    "clip-higher": ClipHigherSchedule,
    "token-prob": TokenProbabilitySchedule,
}


def register_schedule(cls: type[Schedule]) -> type[Schedule]:
    """Class decorator: make ``cls`` buildable as ``--schedule <cls.name>``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} needs a class attribute `name` to be registered")
    SCHEDULES[cls.name] = cls
    return cls


def make_schedule(name: str, **params: Any) -> EpsilonSchedule:
    """Build a schedule by registry name (``ppobr|constant|entropy|reward|anneal|kl-target|clip-higher``)."""
    if name not in SCHEDULES:
        raise ValueError(f"unknown schedule {name!r}; choose one of {sorted(SCHEDULES)}")
    cls = SCHEDULES[name]
    try:
        return cls(**params)  # type: ignore[return-value]
    except TypeError as exc:
        raise ValueError(f"bad parameters for schedule {name!r}: {exc}") from None


def _parse_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("none", "null"):
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text.strip()


def split_spec(spec: str, what: str) -> tuple[str, dict[str, Any]]:
    """``"name:key=value,key=value"`` -> (lower-case name, {key: value}), values read as int,
    float, None or text: the one syntax of ``--schedule`` and ``--objective``."""
    name, _, rest = spec.strip().partition(":")
    params: dict[str, Any] = {}
    if rest:
        for item in rest.split(","):
            key, eq, val = item.partition("=")
            if not eq or not key.strip():
                raise ValueError(f"bad {what} parameter {item!r} in {spec!r}; expected key=value")
            params[key.strip()] = _parse_value(val)
    return name.strip().lower(), params


KL_SHORTCUTS = ("kl", "klppo", "kl-ppo")
"""``--schedule kl`` is a shortcut for ``--objective kl`` (KL-PPO), not a schedule."""


@dataclass(frozen=True)
class ScheduleSpec:
    """A ``--schedule`` string, parsed once: ``name`` and its ``key=value`` parameters."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def parse(cls, spec: str) -> ScheduleSpec:
        """``"ppobr"``, ``"ppobr:lambda1=0.7,contraction=progress"``, or a number (constant)."""
        if not isinstance(spec, str) or not spec.strip():
            raise ValueError(f"schedule {spec!r} is empty; name one of {sorted(SCHEDULES)} or a number")
        spec = spec.strip()
        try:
            return cls("constant", {"epsilon": float(spec)})
        except ValueError:
            pass
        return cls(*split_spec(spec, "schedule"))

    @property
    def is_kl_shortcut(self) -> bool:
        return self.name in KL_SHORTCUTS

    def build(self, **defaults: Any) -> EpsilonSchedule:
        """The schedule, with ``defaults`` (a trainer's ``eps0``, a preset's ``lambda1``) applied
        unless the spec sets them. Defaults a schedule does not take are dropped only if they
        are preset suggestions; ``eps0`` is part of the contract."""
        if self.is_kl_shortcut:
            raise ValueError("'kl' selects the KL-PPO objective (--objective kl), not a schedule")
        cls = SCHEDULES.get(self.name)
        if cls is None:
            raise ValueError(f"unknown schedule {self.name!r}; choose one of {sorted(SCHEDULES)}, "
                             "a number, or kl (the KL-PPO objective)")
        return make_schedule(self.name, **{**defaults, **self.params})


def parse_schedule(spec: str, **defaults: Any) -> EpsilonSchedule:
    """Parse ``"name"`` or ``"name:key=value,key=value"``, e.g. ``"ppobr:lambda1=0.7"``.

    ``defaults`` (e.g. ``eps0`` from a trainer config) apply unless the spec overrides them.
    A bare number (``"0.2"``) means a constant schedule.
    """
    return ScheduleSpec.parse(spec).build(**defaults)


def as_schedule(epsilon: float | str | EpsilonSchedule | type) -> EpsilonSchedule:
    """A float means a constant schedule (PPO); a string is a ``--schedule`` spec
    (``"ppobr"``, ``"ppobr:lambda1=0.7"``, ``"kl-target"``, ``"0.2"``: what a YAML file such as
    rl-zoo3's can carry); a schedule is returned as it is; a schedule class is built with its
    defaults (``schedule=PPOBRSchedule``)."""
    if isinstance(epsilon, str):
        return parse_schedule(epsilon)
    if isinstance(epsilon, type):
        if not isinstance(epsilon, type) or not all(hasattr(epsilon, a) for a in ("update", "state_dict")):
            raise TypeError(f"{epsilon.__name__} is not an EpsilonSchedule class")
        epsilon = epsilon()
    if isinstance(epsilon, bool):
        raise TypeError("clip threshold must be a float or an EpsilonSchedule, got a bool")
    if isinstance(epsilon, (int, float)):
        return ConstantSchedule(float(epsilon))
    if isinstance(epsilon, EpsilonSchedule):
        return epsilon
    raise TypeError(
        f"clip threshold must be a float or an EpsilonSchedule (value, update, state_dict, "
        f"load_state_dict), got {type(epsilon).__name__}"
    )


def schedule_from_state(state: dict[str, Any]) -> EpsilonSchedule:
    """Rebuild a registry schedule from its ``state_dict()`` (type + params + dynamic state)."""
    sched = make_schedule(state["type"], **state["params"])
    sched.load_state_dict(state)
    return sched
