"""How much power the paper-scale comparisons have: Monte Carlo power of the report's tests.

    python -m benchmarks.power [--reps 4000] [--seeds 3 5 10] [--tasks 4] [--alpha 0.05]
    python -m benchmarks.power --from-results benchmarks/results/paper-mujoco --task HalfCheetah-v5

The report compares two methods per task with a two-sided Mann-Whitney U test over seeds, and
pools tasks with a Wilcoxon signed-rank test over (task, seed) pairs. This script draws final
returns from normal distributions whose means differ by ``d`` seed standard deviations (the
effect size; the seed std of a task is what its runs measure) and counts how often each test
rejects at ``alpha`` (the power functions are ``ppobr.experiments.stats``'s). At alpha = 0.05
and 4,000 draws (the table in benchmarks/results/paper-scale.md), 10 seeds find a difference of 1.45 seed stds on
one task 80% of the time, or 0.7 pooled over 4 tasks; 5 seeds need 2.35 on one task; 3 seeds
never reject (the smallest p of 3 vs 3 is 0.1).

The report's verdicts use Holm-adjusted p over a family of tens of tests, so a single test
must clear roughly ``0.05 / m`` for the smallest p: ``--alpha`` gives the power there.

Returns are not always normal (HalfCheetah-v5's PPO runs are bimodal: most end near 1,700, a
few break away above 3,500). ``--from-results DIR --task T [--method ppo]`` draws both arms from
that method's measured final returns instead (resampled, in units of their sample std), one
arm shifted by ``d``: the power the measured distribution gives.

Pairs in the pooled test are (task, seed) with the same seed for both methods; seeds of two
methods are independent here (they share nothing but the seed number), so the pooled test's
pairs are as noisy as unpaired draws.
"""

from __future__ import annotations

import argparse

import numpy as np

from ppobr.experiments.stats import (
    empirical_mann_whitney_power,
    mann_whitney_power,
    pooled_wilcoxon_power,
    smallest_effect,
)

EFFECTS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)


def _d80(d: float | None) -> str:
    return "never" if d is None else f"{d}"


def table(seeds: list[int], tasks: int, reps: int, seed: int = 0, alpha: float = 0.05) -> str:
    rng = np.random.default_rng(seed)
    lines = [f"Power at alpha = {alpha:g} ({reps} Monte Carlo draws per cell); effect d = difference of means "
             "in seed standard deviations.", "",
             "| test | seeds | " + " | ".join(f"d = {d}" for d in EFFECTS) + " | d for 80% power |",
             "|---|---|" + "---|" * (len(EFFECTS) + 1)]
    for n in seeds:
        row = [f"{mann_whitney_power(n, d, reps, rng, alpha):.2f}" for d in EFFECTS]
        d80 = smallest_effect(lambda d, n=n: mann_whitney_power(n, d, reps // 4, rng, alpha))
        lines.append(f"| Mann-Whitney, one task | {n} | " + " | ".join(row) + f" | {_d80(d80)} |")
    for n in seeds:
        row = [f"{pooled_wilcoxon_power(n, tasks, d, reps, rng, alpha):.2f}" for d in EFFECTS]
        d80 = smallest_effect(lambda d, n=n: pooled_wilcoxon_power(n, tasks, d, reps // 4, rng, alpha))
        lines.append(f"| Wilcoxon, {tasks} tasks pooled | {n} | " + " | ".join(row) + f" | {_d80(d80)} |")
    return "\n".join(lines) + "\n"


def empirical_table(results: str, task: str, method: str, seeds: list[int], reps: int, seed: int = 0,
                    alpha: float = 0.05) -> str:
    """The Mann-Whitney rows of :func:`table`, drawn from a method's measured final returns."""
    import json
    from pathlib import Path

    sample = [s["final_return"] for p in sorted((Path(results) / "summaries").glob(f"{task}__{method}__seed*.json"))
              if (s := json.loads(p.read_text())).get("status") == "ok" and s.get("final_return") is not None]
    if len(sample) < 3:
        raise SystemExit(f"error: {results} has {len(sample)} finished runs of {task} / {method}; need 3 or more")
    rng = np.random.default_rng(seed)
    lines = [f"Power at alpha = {alpha:g} ({reps} draws per cell), both arms resampled from the {len(sample)} "
             f"final returns of {method} on {task} (sample std {np.std(sample, ddof=1):.1f}); d in those stds.", "",
             "| test | seeds | " + " | ".join(f"d = {d}" for d in EFFECTS) + " | d for 80% power |",
             "|---|---|" + "---|" * (len(EFFECTS) + 1)]
    for n in seeds:
        row = [f"{empirical_mann_whitney_power(sample, n, d, reps, rng, alpha):.2f}" for d in EFFECTS]
        d80 = smallest_effect(lambda d, n=n: empirical_mann_whitney_power(sample, n, d, reps // 4, rng, alpha))
        lines.append(f"| Mann-Whitney, {task} {method} draws | {n} | " + " | ".join(row) + f" | {_d80(d80)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=4000)
    p.add_argument("--seeds", type=int, nargs="+", default=[3, 5, 10])
    p.add_argument("--tasks", type=int, default=4)
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--from-results", default=None, help="draw from a results directory's measured final returns")
    p.add_argument("--task", default=None)
    p.add_argument("--method", default="ppo")
    args = p.parse_args(argv)
    if args.reps < 100 or any(n < 2 for n in args.seeds) or args.tasks < 1 or not 0 < args.alpha < 1:
        raise SystemExit("error: --reps must be >= 100, --seeds >= 2 each, --tasks >= 1, 0 < --alpha < 1")
    if args.from_results:
        if not args.task:
            raise SystemExit("error: --from-results needs --task (e.g. --task HalfCheetah-v5)")
        print(empirical_table(args.from_results, args.task, args.method, args.seeds, args.reps,
                              alpha=args.alpha), end="")
        return
    print(table(args.seeds, args.tasks, args.reps, alpha=args.alpha), end="")


if __name__ == "__main__":
    main()
