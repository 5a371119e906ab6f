"""The report's figures: per task the return and epsilon curves, per-agent epsilon, clip
fraction and (language models) approx KL; over tasks the performance profiles."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.report.formats import _binding_label
from benchmarks.report.measures import TaskStats
from ppobr.experiments import stats


def _plot_task(ts: TaskStats, methods: list[str], fig_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[str] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(fig_dir / name, dpi=110)
        plt.close(fig)
        files.append(name)

    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(11, 4))
    for m in methods:
        runs = ts.by_method.get(m, [])
        if not runs:
            continue
        grid = np.linspace(0, min(r["global_step"] for r in runs), 100)
        ys = np.array([np.interp(grid, [c[0] for c in r["curve"]], [c[1] for c in r["curve"]]) for r in runs])
        mean, sd = ys.mean(0), (ys.std(0, ddof=1) if len(ys) > 1 else np.zeros_like(ys[0]))
        line, = ax_r.plot(grid, mean, label=f"{m} (n={len(runs)})")
        ax_r.fill_between(grid, mean - sd, mean + sd, color=line.get_color(), alpha=0.15)
        eps = [r["epsilon"].get("epsilon") for r in runs if r.get("epsilon", {}).get("epsilon")]
        if eps:
            e = np.array([np.interp(grid, [p[0] for p in s], [p[1] for p in s]) for s in eps])
            ax_e.plot(grid, e.mean(0), color=line.get_color(), label=m)
    ax_r.axhline(ts.threshold, color="grey", ls=":", lw=1, label="convergence threshold")
    ax_r.set(title=f"{ts.task}: return (mean ± 1 sample std over seeds)", xlabel="env steps", ylabel="return")
    ax_e.set(title=f"{ts.task}: epsilon (mean over seeds)", xlabel="env steps", ylabel="epsilon")
    for ax in (ax_r, ax_e):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save(fig, f"{ts.task.replace('/', '_')}_curves.png")

    # per-agent epsilon: every method whose threshold moves, each agent's mean over seeds with
    # the seeds' min-max band (a constant clip is one flat line, so it is left out)
    per_method = defaultdict(list)
    for r in ts.ok:
        agent = {k: s for k, s in r.get("epsilon", {}).items() if k.startswith("epsilon/") and s}
        if agent and any(max(p[1] for p in s) > min(p[1] for p in s) for s in agent.values()):
            per_method[r["method"]].append(agent)
    if per_method:
        shown = [m for m in methods if m in per_method] + sorted(set(per_method) - set(methods))
        fig, axes = plt.subplots(1, len(shown), figsize=(min(4.2 * len(shown), 16), 3.6),
                                 squeeze=False, sharey=True)
        for ax, m in zip(axes[0], shown):
            runs = per_method[m]
            for k in sorted({k for r in runs for k in r}):
                curves = [r[k] for r in runs if k in r]
                grid = np.linspace(0, min(c[-1][0] for c in curves), 100)
                ys = np.array([np.interp(grid, [p[0] for p in c], [p[1] for p in c]) for c in curves])
                line, = ax.plot(grid, ys.mean(0), label=k.split("/", 1)[1])
                ax.fill_between(grid, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
            ax.set(title=f"{m} (n={len(runs)})", xlabel="env steps")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        axes[0][0].set_ylabel("epsilon per agent (mean, min-max over seeds)")
        save(fig, f"{ts.task.replace('/', '_')}_agent_epsilon.png")

    clip_runs = [r for r in ts.ok if r.get("clip_fraction_curve")]
    if clip_runs:
        keys = sorted({k for r in clip_runs for k in r["clip_fraction_curve"]},
                      key=lambda k: (k != "clip_fraction", k))
        fig, axes = plt.subplots(1, len(keys), figsize=(min(4.2 * len(keys), 16), 3.6), squeeze=False)
        for ax, k in zip(axes[0], keys):
            for m in methods:
                curves = [r["clip_fraction_curve"][k] for r in ts.by_method.get(m, [])
                          if r.get("clip_fraction_curve", {}).get(k)]
                if not curves:
                    continue
                grid = np.linspace(0, min(c[-1][0] for c in curves), 100)
                ys = np.array([np.interp(grid, [p[0] for p in c], [p[1] for p in c]) for c in curves])
                ax.plot(grid, ys.mean(0), label=f"{m} (n={len(curves)})")
            who = _binding_label(k, "all samples")
            ax.set(title=f"{ts.task}: clip fraction, {who}", xlabel="env steps", ylabel="share clipped")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        save(fig, f"{ts.task.replace('/', '_')}_clip_fraction.png")

    if ts.kind == "lm":
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for m in methods:
            for r in ts.by_method.get(m, [])[:1]:
                if r.get("approx_kl"):
                    ax.plot([p[0] for p in r["approx_kl"]], [p[1] for p in r["approx_kl"]], label=m)
        ax.set(title=f"{ts.task}: approx KL (seed 1)", xlabel="iteration", ylabel="approx KL")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        save(fig, f"{ts.task}_kl.png")
    return files


def _profile_figure(norm_scores: dict[str, dict[str, list[float]]], fig_dir: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(-0.1, 1.05, 60)
    fig, ax = plt.subplots(figsize=(6, 4))
    for m, by_task in sorted(norm_scores.items()):
        flat = [s for v in by_task.values() for s in v]
        ax.plot(taus, stats.performance_profile(flat, taus), label=m)
    ax.set(xlabel="normalised score tau", ylabel="fraction of runs with score > tau",
           title="Performance profiles")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(fig_dir / "performance_profiles.png", dpi=110)
    plt.close(fig)
    return "performance_profiles.png"
