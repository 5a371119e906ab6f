"""What the language-model benchmark tasks share: the completions per iteration, a method's
schedule, and how TRL's log history becomes the rows of a run's ``metrics.jsonl`` (and GRPO's
optimizer steps). benchmarks/lm_task.py, lm_pretrained.py and rlhf_task.py each import these
from here, so none of them imports another for its helpers."""

from __future__ import annotations

import math
from typing import Any

BATCH = 16


def method_schedule(method: str) -> tuple[Any, bool]:
    """A method's schedule (None: the trainer's constant clip) and whether it clips per token."""
    from ppobr.schedules import PPOBRSchedule, TokenProbabilitySchedule

    schedule = TokenProbabilitySchedule() if method.endswith("token-prob") else \
        PPOBRSchedule() if "ppobr" in method else None
    return schedule, method.endswith(("-token", "token-prob"))


def _get(h: dict[str, Any], k: str) -> Any:
    return h.get(k, h.get(f"train/{k}"))


def _mean(xs: list[Any]) -> float | None:
    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return sum(xs) / len(xs) if xs else None


def optimizer_steps(logs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """GRPO's clip fraction at every optimizer step (``logging_steps=1``), by generation batch.

    A step's log carries the batch's ``reward`` only at the batch's first optimizer step (TRL
    logs generation metrics once); the steps after it, up to the next such log, reuse the batch.
    GRPOBRTrainer files each step's clip fraction as ``clip_fraction/on_policy`` (the policy
    that generated the batch, ratio 1: nothing can clip) or ``clip_fraction/off_policy``.
    """
    out: list[dict[str, Any]] = []
    iteration = within = 0
    for h in logs:
        if _get(h, "clip_ratio/region_mean") is None and _get(h, "reward") is None:
            continue  # the end-of-training summary
        if _get(h, "reward") is not None:
            iteration += 1
            within = 0
        else:
            within += 1
        on, off = _get(h, "clip_fraction/on_policy"), _get(h, "clip_fraction/off_policy")
        out.append({"iteration": iteration, "step": len(out) + 1, "step_in_batch": within,
                    "on_policy": on is not None and off is None,
                    "clip_fraction": _get(h, "clip_ratio/region_mean"),
                    "clip_fraction_low": _get(h, "clip_ratio/low_mean"),
                    "clip_fraction_high": _get(h, "clip_ratio/high_mean"),
                    "clip_fraction_on_policy": on, "clip_fraction_off_policy": off})
    return out


def rows_from_logs(logs: list[dict[str, Any]], grpo: bool, t0: float) -> list[dict[str, Any]]:
    """One ``metrics.jsonl`` row per iteration from TRL's log history (GRPO's or PPO's keys)."""
    rows = []
    get = _get
    steps = optimizer_steps(logs) if grpo else []
    for h in logs:
        score = get(h, "reward") if grpo else get(h, "objective/scores")
        if score is None:
            continue
        i = len(rows) + 1
        eps = get(h, "epsilon")
        if eps is None:
            eps = get(h, "epsilon_mean")
        rows.append({
            "iteration": i,
            "global_step": i * BATCH,
            "time_s": None,
            "epsilon": eps,
            "epsilon_min": get(h, "epsilon_min"),
            "epsilon_max": get(h, "epsilon_max"),
            # an asymmetric clip's upper threshold (clip-higher, token-prob), where one is logged
            "epsilon_high": next((v for v in (get(h, "epsilon_high"), get(h, "epsilon_high_mean")) if v is not None),
                                 None),
            "epsilon_high_max": get(h, "epsilon_high_max"),
            "entropy": get(h, "entropy") if grpo else get(h, "policy/entropy_avg"),
            "episode_return_mean": score,
            "episodes": BATCH,
            "approx_kl": get(h, "kl") if grpo else get(h, "policy/approxkl_avg"),
            # every optimizer step of the iteration, as TRL's PPO averages policy/clipfrac_avg
            # (GRPO's own log row holds only the batch's first, on-policy step)
            "clip_fraction": (_mean([s["clip_fraction"] for s in steps if s["iteration"] == i])
                              if grpo else get(h, "policy/clipfrac_avg")),
            "clip_fraction_on_policy": (_mean([s["clip_fraction_on_policy"] for s in steps if s["iteration"] == i])
                                        if grpo else get(h, "clip_fraction/on_policy")),
            "clip_fraction_off_policy": (_mean([s["clip_fraction_off_policy"] for s in steps if s["iteration"] == i])
                                         if grpo else get(h, "clip_fraction/off_policy")),
            "policy_loss": get(h, "loss") if grpo else get(h, "loss/policy_avg"),
            "value_loss": None if grpo else get(h, "loss/value_avg"),
            "explained_variance": None,
            "steps_per_second": None,
        })
    return rows
