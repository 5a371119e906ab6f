"""Stable-Baselines3 PPO with a constant clip range vs the same PPO driven by PPO-BR.

    python -m benchmarks.sb3_compare --envs CartPole-v1:50000 Hopper-v5:100000 --seeds 0 1 2

Both arms are SB3 2.x ``PPO("MlpPolicy", env)`` with SB3's default hyperparameters (n_steps
2048, batch 64, 10 epochs, lr 3e-4, clip 0.2) and the same seed; the only difference is
``callback=PPOBRCallback(PPOBRSchedule())`` in the PPO-BR arm. Per run it reports the mean
return of the last 100 training episodes (SB3's ``rollout/ep_rew_mean``, the statistic
CleanRL reports), the mean return over *all* training episodes (an area-under-the-curve
proxy for speed of learning), wall time and the thresholds used. Per env and arm: mean and
std across seeds. It prints the table; ``--out PATH`` writes the record (``benchmarks.records``:
one row per run) and the page, and resumes from ``PATH.runs.jsonl`` (the committed comparison:
``--out benchmarks/results/integrations/sb3_compare``, written before the record format).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from benchmarks.records import add_out_argument, make_record, paths, write_record


def run_one(env_id: str, steps: int, seed: int, arm: str) -> dict[str, Any]:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from ppobr.schedules import PPOBRSchedule
    from ppobr_sb3 import PPOBRCallback

    torch.set_num_threads(1)

    class AllReturns(BaseCallback):
        """Keeps every finished episode's return (ep_info_buffer only holds the last 100)."""

        def __init__(self) -> None:
            super().__init__()
            self.returns: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                if "episode" in info:
                    self.returns.append(float(info["episode"]["r"]))
            return True

    env = gym.make(env_id)
    model = PPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    rec = AllReturns()
    callbacks: list[BaseCallback] = [rec]
    ppobr_cb = None
    if arm == "ppobr":
        ppobr_cb = PPOBRCallback(PPOBRSchedule())
        callbacks.append(ppobr_cb)
    t0 = time.perf_counter()
    model.learn(steps, callback=callbacks)
    wall = time.perf_counter() - t0
    last100 = [float(ep["r"]) for ep in model.ep_info_buffer]
    eps = ppobr_cb.history if ppobr_cb is not None else [0.2]
    return {
        "env": env_id, "steps": steps, "seed": seed, "arm": arm,
        "last100": statistics.fmean(last100) if last100 else float("nan"),
        "all_mean": statistics.fmean(rec.returns) if rec.returns else float("nan"),
        "episodes": len(rec.returns), "wall_s": wall,
        "eps_mean": statistics.fmean(eps), "eps_min": min(eps), "eps_max": max(eps),
    }


def _agg(xs: list[float]) -> str:
    if len(xs) == 1:
        return f"{xs[0]:.1f}"
    return f"{statistics.fmean(xs):.1f} ± {statistics.stdev(xs):.1f}"


def table(rows: list[dict[str, Any]]) -> str:
    out = ["| env | steps | arm | seeds | last-100 return | mean return, all episodes | "
           "epsilon mean [min, max] | wall s / run |",
           "|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["env"], r["steps"], r["arm"]) for r in rows}, key=lambda k: (k[0], k[2] != "ppo"))
    for env, steps, arm in keys:
        rs = [r for r in rows if (r["env"], r["steps"], r["arm"]) == (env, steps, arm)]
        name = "SB3 PPO (clip 0.2)" if arm == "ppo" else "SB3 PPO + PPO-BR callback"
        out.append(
            f"| {env} | {steps} | {name} | {len(rs)} | {_agg([r['last100'] for r in rs])} | "
            f"{_agg([r['all_mean'] for r in rs])} | "
            f"{statistics.fmean(r['eps_mean'] for r in rs):.3f} "
            f"[{min(r['eps_min'] for r in rs):.3f}, {max(r['eps_max'] for r in rs):.3f}] | "
            f"{statistics.fmean(r['wall_s'] for r in rs):.0f} |")
    out.append("")
    out.append("Per seed (last-100 return, PPO → PPO-BR):")
    out.append("")
    for env, steps in sorted({(r["env"], r["steps"]) for r in rows}):
        pairs = []
        for seed in sorted({r["seed"] for r in rows if r["env"] == env}):
            by = {r["arm"]: r["last100"] for r in rows if r["env"] == env and r["seed"] == seed}
            pairs.append(f"seed {seed}: {by.get('ppo', float('nan')):.1f} → {by.get('ppobr', float('nan')):.1f}")
        out.append(f"- {env} ({steps} steps): " + "; ".join(pairs))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["CartPole-v1:50000", "Hopper-v5:100000"],
                   help="ENV_ID:STEPS pairs")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--workers", type=int, default=1, help="parallel processes (the box has 2 cores)")
    add_out_argument(p)  # the committed comparison: benchmarks/results/integrations/sb3_compare
    args = p.parse_args(argv)
    jobs = []
    for spec in args.envs:
        env_id, _, steps = spec.partition(":")
        if not steps:
            raise ValueError(f"--envs entry {spec!r} must be ENV_ID:STEPS, e.g. CartPole-v1:50000")
        for seed in args.seeds:
            for arm in ("ppo", "ppobr"):
                jobs.append((env_id, int(steps), seed, arm))
    # With --out, each finished run is appended to PATH.runs.jsonl at once, so an interrupted
    # comparison resumes where it stopped instead of re-running finished seeds.
    stem = paths(args.out)[0].with_suffix("") if args.out else None
    log = stem.with_name(stem.name + ".runs.jsonl") if stem else Path(os.devnull)
    if stem:
        log.parent.mkdir(parents=True, exist_ok=True)
    done = [json.loads(line) for line in log.read_text().splitlines()] if stem and log.exists() else []
    key = lambda r: (r["env"], r["steps"], r["seed"], r["arm"])  # noqa: E731
    have = {key(r): r for r in done}
    rows: list[dict[str, Any]] = [have[j] for j in jobs if j in have]
    todo = [j for j in jobs if j not in have]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool, log.open("a") as f:
        for r in pool.map(run_one, *zip(*todo)) if todo else ():
            rows.append(r)
            f.write(json.dumps(r) + "\n")
            f.flush()
            print(f"{r['env']} seed {r['seed']} {r['arm']}: last100 {r['last100']:.1f} "
                  f"all {r['all_mean']:.1f} eps {r['eps_mean']:.3f} ({r['wall_s']:.0f}s)", flush=True)
    rows = [r for r in rows if key(r) in set(jobs)]
    text = table(rows)
    print(text)
    print(f"total wall: {time.perf_counter() - t0:.0f} s")
    if not args.out:
        return
    write_record(args.out, make_record("sb3_compare", rows),
        "# SB3 PPO vs SB3 PPO + PPO-BR callback\n\n"
        f"Command: `python -m benchmarks.sb3_compare --envs {' '.join(args.envs)} --seeds "
        f"{' '.join(map(str, args.seeds))} --workers {args.workers}`\n\n" + text + "\n")


if __name__ == "__main__":
    main()
