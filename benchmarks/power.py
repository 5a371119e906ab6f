"""How much power the paper-scale comparisons have: Monte Carlo power of the report's tests.

    python -m benchmarks.power [--reps 4000] [--seeds 3 5 10] [--tasks 4]

The report compares two methods per task with a two-sided Mann-Whitney U test over seeds, and
pools tasks with a Wilcoxon signed-rank test over (task, seed) pairs. This script draws final
returns from normal distributions whose means differ by ``d`` seed standard deviations (the
effect size; the seed std of a task is what its runs measure) and counts how often each test
rejects at alpha = 0.05. So "10 seeds" can be read as "a difference of about 1.3 seed stds on
one task, or 0.45 pooled over 4 tasks, is found 80% of the time" rather than as a hope.

Pairs in the pooled test are (task, seed) with the same seed for both methods; seeds of two
methods are independent here (they share nothing but the seed number), so the pooled test's
pairs are as noisy as unpaired draws.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import stats

EFFECTS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)


def mann_whitney_power(n: int, d: float, reps: int, rng: np.random.Generator, alpha: float = 0.05) -> float:
    a = rng.standard_normal((reps, n))
    b = rng.standard_normal((reps, n)) + d
    p = stats.mannwhitneyu(b, a, alternative="two-sided", axis=1).pvalue
    return float(np.mean(p < alpha))


def pooled_wilcoxon_power(n: int, tasks: int, d: float, reps: int, rng: np.random.Generator,
                          alpha: float = 0.05) -> float:
    # per pair: (method - baseline) / seed std, the same effect on every task
    diff = rng.standard_normal((reps, n * tasks)) + d - rng.standard_normal((reps, n * tasks))
    p = stats.wilcoxon(diff, alternative="two-sided", axis=1).pvalue
    return float(np.mean(p < alpha))


def smallest_effect(power_of, target: float = 0.8) -> float | None:
    """The smallest effect on a 0.05 grid up to 3 seed stds that reaches ``target`` power."""
    for d in np.arange(0.05, 3.0001, 0.05):
        if power_of(float(d)) >= target:
            return float(round(d, 2))
    return None


def table(seeds: list[int], tasks: int, reps: int, seed: int = 0) -> str:
    rng = np.random.default_rng(seed)
    lines = [f"Power at alpha = 0.05 ({reps} Monte Carlo draws per cell); effect d = difference of means "
             "in seed standard deviations.", "",
             "| test | seeds | " + " | ".join(f"d = {d}" for d in EFFECTS) + " | d for 80% power |",
             "|---|---|" + "---|" * (len(EFFECTS) + 1)]
    for n in seeds:
        row = [f"{mann_whitney_power(n, d, reps, rng):.2f}" for d in EFFECTS]
        d80 = smallest_effect(lambda d, n=n: mann_whitney_power(n, d, reps // 4, rng))
        lines.append(f"| Mann-Whitney, one task | {n} | " + " | ".join(row) + f" | {d80} |")
    for n in seeds:
        row = [f"{pooled_wilcoxon_power(n, tasks, d, reps, rng):.2f}" for d in EFFECTS]
        d80 = smallest_effect(lambda d, n=n: pooled_wilcoxon_power(n, tasks, d, reps // 4, rng))
        lines.append(f"| Wilcoxon, {tasks} tasks pooled | {n} | " + " | ".join(row) + f" | {d80} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=4000)
    p.add_argument("--seeds", type=int, nargs="+", default=[3, 5, 10])
    p.add_argument("--tasks", type=int, default=4)
    args = p.parse_args(argv)
    if args.reps < 100 or any(n < 2 for n in args.seeds) or args.tasks < 1:
        raise SystemExit("error: --reps must be >= 100, --seeds >= 2 each, --tasks >= 1")
    print(table(args.seeds, args.tasks, args.reps), end="")


if __name__ == "__main__":
    main()
