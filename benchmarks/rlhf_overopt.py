"""Reward over-optimisation in the lm-rlhf suite: proxy vs gold reward over training, per method.

    python -m benchmarks.rlhf_overopt collect benchmarks/results/small-rlhf   # runs/ -> overopt.json
    python -m benchmarks.rlhf_overopt report benchmarks/results/small-rlhf    # overopt.json -> .md + figure

The suite's own report (``report.md``) follows the training-batch proxy reward like any other
return. This one reads the probes every lm-rlhf run records (``benchmarks/rlhf_task.py``: every
10 iterations, 4 sampled answers to each of 64 fixed held-out prompts, scored by the learned
reward model (proxy) and by the hidden gold rule, plus the KL to the SFT policy), keeps them in
``overopt.json`` (committed; the run directories are not), and draws proxy, gold and KL curves,
mean and min-max band over seeds (``<task>_proxy_gold.png``). Its table, per method: the gold score at the start, at its
peak (mean over seeds of each run's best probe) and at the end; the iteration of the peak; the
drop from peak to end (the over-optimisation); the proxy gain over the run and the final KL; and
paired per-seed differences against the method's own baseline (every run starts from the same
SFT policy and reward model, and a seed fixes the prompts and sampling of both methods).
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

TASKS = ("lm-rlhf", "lm-rlhf-hot")
BASELINES = {"ppobr-ppo": ("trl-ppo",), "ppobr-ppo-token": ("trl-ppo",), "grpo-ppobr": ("grpo", "grpo-wide"),
             "grpo-ppobr-token": ("grpo", "grpo-wide"), "grpo-wide": ("grpo",), "grpo-token-prob": ("grpo",)}
"""What each method is paired against: its constant baseline, and for PPO-BR on GRPO also the
constant 0.276 clip it starts at (``grpo-wide``: is PPO-BR more than a wider clip?)."""
ORDER = ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "grpo-ppobr", "grpo-ppobr-token", "grpo-wide",
         "grpo-token-prob")


def collect(results: Path) -> dict[str, Any]:
    """Per method and seed: the probe curve ``[[iteration, proxy, gold, kl_ref], ...]`` and the
    run's before/after numbers on 200 prompts."""
    found = [t for t in TASKS if (results / "runs" / t).is_dir()]
    if len(found) != 1:
        raise SystemExit(f"{results}/runs holds {found or 'none'} of the tasks {TASKS}; expected one")
    out: dict[str, Any] = {"task": found[0], "methods": {}}
    for method_dir in sorted((results / "runs" / found[0]).iterdir()):
        runs = {}
        for seed_dir in sorted(method_dir.glob("seed*")):
            res = json.loads((seed_dir / "result.json").read_text())
            cfg = json.loads((seed_dir / "config.json").read_text())
            per = 2 if method_dir.name.startswith("grpo") else 1  # GRPO: 2 optimizer steps a batch
            runs[seed_dir.name] = {
                "probes": [[h["step"] // per, h["proxy"], h["gold"], h["kl_ref"]] for h in res["probes"]],
                **{k: res[k] for k in ("proxy_before", "gold_before", "proxy_after", "gold_after",
                                       "kl_ref_after", "rm_accuracy", "wall_s")},
                "config": cfg,
            }
        out["methods"][method_dir.name] = runs
    (results / "overopt.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


def _stats(runs: dict[str, Any]) -> dict[str, Any]:
    def per_run(r: dict[str, Any]) -> dict[str, float]:
        probes = r["probes"]
        peak = max(probes, key=lambda p: p[2])
        return {"gold0": probes[0][2], "peak": peak[2], "peak_at": peak[0], "final": probes[-1][2],
                "drop": peak[2] - probes[-1][2], "proxy_gain": probes[-1][1] - probes[0][1],
                "kl": probes[-1][3], "gold_after": r["gold_after"], "proxy_after": r["proxy_after"]}

    rows = {seed: per_run(r) for seed, r in runs.items()}
    keys = next(iter(rows.values())).keys()
    return {"per_seed": rows, "mean": {k: statistics.fmean(v[k] for v in rows.values()) for k in keys}}


def _paired(a: dict[str, Any], b: dict[str, Any], key: str) -> str:
    seeds = sorted(set(a["per_seed"]) & set(b["per_seed"]))
    d = [a["per_seed"][s][key] - b["per_seed"][s][key] for s in seeds]
    wins = sum(1 for x in d if x > 0)
    return f"{statistics.fmean(d):+.3f} ({wins}/{len(d)} seeds > 0)"


def report(results: Path) -> str:
    data = json.loads((results / "overopt.json").read_text())
    methods = [m for m in ORDER if m in data["methods"]]
    stats = {m: _stats(data["methods"][m]) for m in methods}
    seeds = {m: len(data["methods"][m]) for m in methods}
    first = next(iter(next(iter(data["methods"].values())).values()))
    task = data["task"]
    lr = first["config"].get("learning_rate")
    lines = [f"# {task}: proxy vs gold reward (reward over-optimisation)", "",
             f"Learning rate {lr}, {first['config']['iterations']} iterations of 16 completions, "
             f"PPO KL coefficient {first['config'].get('kl_coef')}, GRPO beta 0.",
             f"Reward model: held-out pair accuracy {first['rm_accuracy']:.3f}. Probes every 10 "
             "iterations on 64 held-out prompts x 4 sampled answers; means over seeds. Gold: fraction "
             "of answer digits right (the hidden rule the preference pairs were ranked by); proxy: the "
             "learned reward model's score. Generated by `python -m benchmarks.rlhf_overopt report`.", "",
             "| method | seeds | gold start | gold peak | peak at iter | gold end | drop peak->end "
             "| proxy gain | KL end | gold after (200 prompts) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        s = stats[m]["mean"]
        lines.append(f"| {m} | {seeds[m]} | {s['gold0']:.3f} | {s['peak']:.3f} | {s['peak_at']:.0f} | "
                     f"{s['final']:.3f} | {s['drop']:.3f} | {s['proxy_gain']:+.3f} | {s['kl']:.2f} | "
                     f"{s['gold_after']:.3f} |")
    lines += ["", "Paired per-seed differences, each method minus what it is compared against:", "",
              "| method | vs | gold end | drop peak->end | peak at iter | proxy gain | KL end |",
              "|---|---|---|---|---|---|---|"]
    for m in methods:
        for base in BASELINES.get(m, ()):
            if base not in stats:
                continue
            a, b = stats[m], stats[base]
            lines.append(f"| {m} | {base} | {_paired(a, b, 'final')} | {_paired(a, b, 'drop')} | "
                         f"{_paired(a, b, 'peak_at')} | {_paired(a, b, 'proxy_gain')} | {_paired(a, b, 'kl')} |")
    lines += ["", f"![proxy, gold and KL]({task}_proxy_gold.png)", ""]
    text = "\n".join(lines)
    (results / "overopt.md").write_text(text)
    _figure(results, data, methods, task)
    return text


def _figure(results: Path, data: dict[str, Any], methods: list[str], task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharex="col")
    for col, family in enumerate(("ppo", "grpo")):
        for m in methods:
            if m.startswith("grpo") != (family == "grpo"):
                continue
            runs = list(data["methods"][m].values())
            n = min(len(r["probes"]) for r in runs)
            xs = [runs[0]["probes"][i][0] for i in range(n)]
            for row, (idx, name) in enumerate(((1, "proxy (reward model)"), (2, "gold score"),
                                               (3, "KL to SFT policy"))):
                vals = [[r["probes"][i][idx] for r in runs] for i in range(n)]
                ax = axes[row][col]
                line, = ax.plot(xs, [statistics.fmean(v) for v in vals], label=m)
                ax.fill_between(xs, [min(v) for v in vals], [max(v) for v in vals],
                                color=line.get_color(), alpha=0.15)
                ax.set_ylabel(name)
        axes[0][col].set_title(f"{family.upper()} family (mean, min-max over seeds)")
        axes[0][col].legend(fontsize=8)
        axes[2][col].set_xlabel("iteration (generation batch of 16)")
    fig.tight_layout()
    # beside overopt.md, not in figures/: that folder holds exactly what the suite report makes
    fig.savefig(results / f"{task}_proxy_gold.png", dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.rlhf_overopt", description=__doc__.splitlines()[0])
    p.add_argument("action", choices=("collect", "report"))
    p.add_argument("results", type=Path)
    a = p.parse_args(argv)
    if a.action == "collect":
        collect(a.results)
    print(report(a.results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
