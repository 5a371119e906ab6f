"""``ppobr plot RUN_DIR [RUN_DIR ...] -o out.png``: return and epsilon against env steps.

The two panels of the paper's Fig. 2, several runs overlaid. Multi-agent runs also get one
epsilon curve per agent (every ``epsilon/<agent>`` key in metrics.jsonl). A population
directory (``ppobr train --seeds ...``) stands for all its members: one curve each, or with
``--band`` their mean with a band of +- one standard deviation.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ppobr.runlog import RunDir, population_members, read_metrics

__all__ = ["plot_runs", "main"]


def _series(rows: list[dict], key: str) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    for r in rows:
        v = r.get(key)
        if v is not None:
            xs.append(r["global_step"])
            ys.append(v)
    return xs, ys


def _rows(d: str | Path) -> list[dict]:
    run = RunDir(d)
    run.read_config()  # a clear error for a directory that is not a run
    rows = read_metrics(run.metrics_path)
    if not rows:
        raise ValueError(f"{d} has no metrics yet (metrics.jsonl is empty)")
    return rows


def _band(ax, members: list[list[dict]], key: str, label: str) -> None:
    """Mean and +- one std over the members, at the steps every member has reached."""
    import numpy as np

    series = [dict(zip(*_series(rows, key))) for rows in members]
    steps = sorted(set.intersection(*(set(s) for s in series)))
    if not steps:
        return
    vals = np.array([[s[x] for x in steps] for s in series])
    mean, std = vals.mean(0), vals.std(0)
    (line,) = ax.plot(steps, mean, label=f"{label} (mean of {len(members)})")
    ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)


def plot_runs(run_dirs: Sequence[str], out: str, labels: Sequence[str] | None = None,
              return_key: str = "episode_return_last100", band: bool = False) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, (ax_r, ax_e) = plt.subplots(1, 2, figsize=(11, 4))
    for i, d in enumerate(run_dirs):
        label = labels[i] if labels else Path(d).name
        members = population_members(d)
        if members is not None:
            member_rows = [_rows(m) for m in members]
            if band:
                key = return_key if any(r.get(return_key) is not None for r in member_rows[0]) \
                    else "episode_return_mean"
                _band(ax_r, member_rows, key, label)
                _band(ax_e, member_rows, "epsilon", label)
                continue
            for m, rows in zip(members, member_rows):
                _plot_one(ax_r, ax_e, rows, f"{label}/{m.name}", return_key)
            continue
        _plot_one(ax_r, ax_e, _rows(d), label, return_key)
    ax_r.set_xlabel("environment steps")
    ax_r.set_ylabel("episode return (training, last 100)")
    ax_r.set_title("Return")
    ax_e.set_xlabel("environment steps")
    ax_e.set_ylabel("clip threshold epsilon")
    ax_e.set_title("Epsilon")
    for ax in (ax_r, ax_e):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return out_path


def _plot_one(ax_r, ax_e, rows: list[dict], label: str, return_key: str) -> None:
    key = return_key if any(r.get(return_key) is not None for r in rows) else "episode_return_mean"
    ax_r.plot(*_series(rows, key), label=label)
    agent_keys = sorted({k for r in rows for k in r if k.startswith("epsilon/")})
    if agent_keys:
        for k in agent_keys:
            ax_e.plot(*_series(rows, k), label=f"{label} {k.split('/', 1)[1]}")
    else:
        ax_e.plot(*_series(rows, "epsilon"), label=label)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ppobr plot", description=__doc__.splitlines()[0])
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("-o", "--output", default="ppobr_plot.png")
    p.add_argument("--labels", nargs="*", default=None)
    p.add_argument("--band", action="store_true",
                   help="a population directory as its members' mean +- one std, not one curve each")
    args = p.parse_args(argv)
    if args.labels and len(args.labels) != len(args.run_dirs):
        raise ValueError(f"--labels has {len(args.labels)} names for {len(args.run_dirs)} runs")
    path = plot_runs(args.run_dirs, args.output, args.labels, band=args.band)
    print(f"wrote {path}")
    return 0
