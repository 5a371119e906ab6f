"""simple_spread (the newest installed version; the committed run used v3; N=3, 25 steps):
ppobr's IPPO/MAPPO x {constant, shared PPO-BR, per-agent
PPO-BR} next to a random policy and Stable-Baselines3 PPO with parameter sharing via SuperSuit.

    python -m benchmarks.marl_spread grid  --steps 150000 --seeds 1 2 3   # learning runs (2 at once)
    python -m benchmarks.marl_spread speed --steps 20000 --reps 3         # env steps/s, side by side
    python -m benchmarks.marl_spread table                                 # results -> markdown

Every run trains on the same budget of env steps (parallel env transitions; one env step is
three agent steps) and is then evaluated with the same routine: 50 episodes of the *sampled*
policy on env seeds 100000.. (the same seeds for every run). The statistic is the mean
per-agent episode return. Per-run JSON summaries go to benchmarks/results/marl/per_run/.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "marl"
RUNS = RESULTS / "per_run"  # (results/*/runs/ is git-ignored: that name is for scratch runs)
ENV = "mpe2.simple_spread"  # the newest installed simple_spread_vN
EVAL_EPISODES = 50
EVAL_SEED = 100_000

# the shared hyper-parameters (SB3 gets the same ones where they exist)
COMMON = dict(num_envs=8, num_steps=128, learning_rate=7e-4, gamma=0.95, gae_lambda=0.95,
              ent_coef=0.01, update_epochs=4)
OURS = {
    "ippo-constant": dict(algo="ippo", schedule="constant", per_agent=False),
    "ippo-ppobr-shared": dict(algo="ippo", schedule="ppobr", per_agent=False),
    "ippo-ppobr-per-agent": dict(algo="ippo", schedule="ppobr", per_agent=True),
    "mappo-constant": dict(algo="mappo", schedule="constant", per_agent=False),
    "mappo-ppobr-shared": dict(algo="mappo", schedule="ppobr", per_agent=False),
    "mappo-ppobr-per-agent": dict(algo="mappo", schedule="ppobr", per_agent=True),
}
SB3 = {
    # same gamma as ours; and SB3's own default, gamma 0.99
    "sb3-supersuit": dict(gamma=0.95),
    "sb3-supersuit-g0.99": dict(gamma=0.99),
}


# ---------------------------------------------------------------------------- evaluation
def evaluate(act_fn, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED) -> dict[str, Any]:
    """Mean per-agent return of ``act_fn(obs_dict) -> action_dict`` on fixed env seeds."""
    import numpy as np

    from ppobr.marl.envs import load_env_factory

    env = load_env_factory(ENV)()
    team, per_agent = [], {a: [] for a in env.possible_agents}
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        ret = dict.fromkeys(env.agents, 0.0)
        while env.agents:
            obs, rew, _, _, _ = env.step(act_fn(obs))
            for a, r in rew.items():
                ret[a] += r
        team.append(float(np.mean(list(ret.values()))))
        for a, r in ret.items():
            per_agent[a].append(r)
    env.close()
    return {"eval_return": float(np.mean(team)), "eval_return_std": float(np.std(team)),
            **{f"eval_return/{a}": float(np.mean(v)) for a, v in per_agent.items()}}


# ---------------------------------------------------------------------------- one run
def run_ours(name: str, seed: int, steps: int, out_dir: Path | None = None) -> dict[str, Any]:
    import numpy as np

    from ppobr.marl import MARLConfig, MARLTrainer
    from ppobr.marl.evaluate import MARLPolicy

    cfg = MARLConfig(env=ENV, total_timesteps=steps, seed=seed, progress=False, tensorboard=False,
                     run_dir=None if out_dir is None else str(out_dir / f"{name}-s{seed}"),
                     **COMMON, **OURS[name])
    tr = MARLTrainer(cfg)
    t0, c0 = time.perf_counter(), time.process_time()
    rows = tr.train()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    tr.close()
    policy = MARLPolicy(tr.agent)
    torch_seed(seed + 7)
    ev = evaluate(lambda obs: policy.act(obs, deterministic=False))
    last = [r["episode_return_mean"] for r in rows[-10:] if r["episode_return_mean"] is not None]
    eps_final = {k: rows[-1][k] for k in rows[-1] if k.startswith("epsilon/")}
    return {"name": name, "seed": seed, "env_steps": tr.global_step, "wall_s": wall,
            "env_steps_per_s": tr.global_step / wall, "env_steps_per_cpu_s": tr.global_step / cpu,
            "train_return_last10": float(np.mean(last)),
            "epsilon_final": eps_final, **ev}


def run_sb3(name: str, seed: int, steps: int, threads: int | None = 1) -> dict[str, Any]:
    import numpy as np
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    from ppobr.marl.envs import load_env_factory

    if threads is not None:
        # the grid runs two processes on two cores: one torch thread each, as ours uses
        torch.set_num_threads(threads)
    set_random_seed(seed)  # SuperSuit's vector env has no seed(): seed the libraries by hand
    env = ss.pettingzoo_env_to_vec_env_v1(load_env_factory(ENV)())
    env = ss.concat_vec_envs_v1(env, COMMON["num_envs"], num_cpus=0, base_class="stable_baselines3")
    model = PPO("MlpPolicy", env, n_steps=COMMON["num_steps"], batch_size=256,
                n_epochs=COMMON["update_epochs"], learning_rate=COMMON["learning_rate"],
                ent_coef=COMMON["ent_coef"], gae_lambda=COMMON["gae_lambda"],
                gamma=SB3[name]["gamma"], verbose=0)
    # SB3 counts agent steps (one per agent per env step): 3 agents -> 3x the env steps
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps * 3)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    env_steps = model.num_timesteps // 3
    train_returns = [ep["r"] for ep in list(model.ep_info_buffer)[-40:]] if model.ep_info_buffer else []
    env.close()

    def act(obs):
        names = list(obs)
        acts, _ = model.predict(np.stack([obs[a] for a in names]), deterministic=False)
        return {a: int(x) for a, x in zip(names, acts)}

    torch_seed(seed + 7)
    ev = evaluate(act)
    return {"name": name, "seed": seed, "env_steps": env_steps, "wall_s": wall,
            "env_steps_per_s": env_steps / wall, "env_steps_per_cpu_s": env_steps / cpu,
            "train_return_last10": float(np.mean(train_returns)) if train_returns else None, **ev}


def run_random(seed: int) -> dict[str, Any]:
    import numpy as np

    from ppobr.marl.envs import load_env_factory

    env = load_env_factory(ENV)()
    rng = np.random.default_rng(seed)
    ev = evaluate(lambda obs: {a: int(rng.integers(env.action_space(a).n)) for a in obs})
    return {"name": "random", "seed": seed, "env_steps": 0, **ev}


def torch_seed(seed: int) -> None:
    import torch

    torch.manual_seed(seed)


def _one(job: tuple[str, int, int]) -> dict[str, Any]:
    name, seed, steps = job
    if name in OURS:
        res = run_ours(name, seed, steps)
    elif name in SB3:
        res = run_sb3(name, seed, steps)
    else:
        res = run_random(seed)
    RUNS.mkdir(parents=True, exist_ok=True)
    (RUNS / f"{name}-s{seed}.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"{name} seed {seed}: eval {res['eval_return']:.2f} "
          f"({res.get('env_steps_per_s', 0):.0f} env steps/s)", flush=True)
    return res


def grid(args: argparse.Namespace) -> None:
    names = args.only or ["random", *OURS, *SB3]
    jobs = [(n, s, args.steps) for n in names for s in args.seeds
            if args.force or not (RUNS / f"{n}-s{s}.json").exists()]
    # random first (instant), SB3 with our gamma next, ours, and SB3 at its default gamma last
    rank = {n: i for i, n in enumerate(["random", "sb3-supersuit", *OURS, "sb3-supersuit-g0.99"])}
    jobs.sort(key=lambda j: rank[j[0]])
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        list(pool.map(_one, jobs))


# ---------------------------------------------------------------------------- throughput
_SPEED_CHILD = """
import json, sys, time
sys.path.insert(0, {root!r})
from benchmarks.marl_spread import run_ours, run_sb3, OURS
name, steps = {name!r}, {steps}
if name in OURS:
    r = run_ours(name, 1, steps)
elif name == "sb3-supersuit":
    r = run_sb3(name, 1, steps, threads=1)
else:  # torch's default thread count, as SB3 runs out of the box
    r = run_sb3("sb3-supersuit", 1, steps, threads=None)
print(json.dumps({{"name": name, "env_steps_per_s": r["env_steps_per_s"],
                  "env_steps_per_cpu_s": r["env_steps_per_cpu_s"]}}))
"""


def speed(args: argparse.Namespace) -> None:
    """Training throughput, ours and SB3's, each in a fresh process, interleaved, one at a time.

    Wall-clock steps/s depends on what else the machine runs; steps per CPU-second of the
    process (all its threads) is the steadier figure on a shared machine. Both are reported.
    """
    root = str(Path(__file__).resolve().parent.parent)
    names = args.names
    got: dict[str, dict[str, list[float]]] = {n: {"wall": [], "cpu": []} for n in names}
    for rep in range(args.reps):
        for n in names:
            code = _SPEED_CHILD.format(root=root, name=n, steps=args.steps)
            out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True,
                                 text=True, check=True, env={**os.environ})
            res = json.loads(out.stdout.strip().splitlines()[-1])
            got[n]["wall"].append(res["env_steps_per_s"])
            got[n]["cpu"].append(res["env_steps_per_cpu_s"])
            print(f"rep {rep} {n}: {res['env_steps_per_s']:.0f} env steps/s wall, "
                  f"{res['env_steps_per_cpu_s']:.0f} per CPU-second", flush=True)
    summary: dict[str, Any] = {
        n: {"median_env_steps_per_s": statistics.median(v["wall"]), "runs": v["wall"],
            "median_env_steps_per_cpu_s": statistics.median(v["cpu"]), "runs_cpu": v["cpu"]}
        for n, v in got.items()}
    ref = summary.get("sb3-supersuit")
    for n in names:
        if ref:
            summary[n]["vs_sb3"] = summary[n]["median_env_steps_per_s"] / ref["median_env_steps_per_s"]
            summary[n]["vs_sb3_cpu"] = (summary[n]["median_env_steps_per_cpu_s"]
                                        / ref["median_env_steps_per_cpu_s"])
    summary["steps_per_run"] = args.steps
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / args.out).write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


# ---------------------------------------------------------------------------- table
def table(args: argparse.Namespace) -> None:
    import numpy as np

    from ppobr.marl.envs import resolve_env_path

    rows = [json.loads(p.read_text()) for p in sorted(RUNS.glob("*.json"))]
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(r["name"], []).append(r)
    order = ["random", *OURS, *SB3]
    lines = ["| method | seeds | eval return per agent (mean ± std over seeds) | per seed | "
             "agent_0 / agent_1 / agent_2 | train return (last 10 it.) | env steps/s (in grid) |",
             "|---|---|---|---|---|---|---|"]
    for name in order:
        rs = sorted(by.get(name, []), key=lambda r: r["seed"])
        if not rs:
            continue
        ev = np.array([r["eval_return"] for r in rs])
        per = " / ".join(f"{np.mean([r[f'eval_return/agent_{i}'] for r in rs]):.2f}" for i in range(3))
        tr = [r["train_return_last10"] for r in rs if r.get("train_return_last10") is not None]
        sps = [r["env_steps_per_s"] for r in rs if r.get("env_steps_per_s")]
        std = ev.std(ddof=1) if len(ev) > 1 else 0.0
        lines.append(f"| {name} | {len(rs)} | {ev.mean():.2f} ± {std:.2f} | "
                     f"{', '.join(f'{x:.2f}' for x in ev)} | {per} | "
                     f"{f'{np.mean(tr):.2f}' if tr else '–'} | "
                     f"{f'{np.median(sps):.0f}' if sps else '–'} |")
    steps = {r["env_steps"] for r in rows if r["name"] != "random"}
    text = [f"{resolve_env_path(ENV)} (N=3, 25 steps), budget {sorted(steps)} env steps per run, "
            f"eval: {EVAL_EPISODES} episodes of the sampled policy on env seeds {EVAL_SEED}+.", "",
            *lines]
    for speed_path in sorted(RESULTS.glob("speed*.json")):
        sp = json.loads(speed_path.read_text())
        entries = {n: v for n, v in sp.items() if isinstance(v, dict)}
        reps = len(next(iter(entries.values()))["runs"])
        text += ["", f"Throughput ({speed_path.name}): each run a fresh process, runs interleaved, one "
                     f"at a time, {sp['steps_per_run']} env steps each, median of {reps}:", "",
                 "| trainer | env steps/s, wall (median) | runs | per CPU-second (median) | runs | "
                 "vs SB3 (wall / CPU) |", "|---|---|---|---|---|---|"]
        for n, v in entries.items():
            cpu = v.get("runs_cpu")
            text.append(
                f"| {n} | {v['median_env_steps_per_s']:.0f} | {', '.join(f'{x:.0f}' for x in v['runs'])} | "
                f"{v['median_env_steps_per_cpu_s']:.0f} | {', '.join(f'{x:.0f}' for x in cpu)} | "
                if cpu else
                f"| {n} | {v['median_env_steps_per_s']:.0f} | {', '.join(f'{x:.0f}' for x in v['runs'])} | – | – | ")
            vs = [f"{v[k]:.2f}x" for k in ("vs_sb3", "vs_sb3_cpu") if k in v]
            text[-1] += (" / ".join(vs) or "–") + " |"
    (RESULTS / "spread.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.marl_spread")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("grid")
    g.add_argument("--steps", type=int, default=150_000)
    g.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--only", nargs="+", default=None)
    g.add_argument("--force", action="store_true", help="rerun runs whose JSON exists")
    s = sub.add_parser("speed")
    s.add_argument("--steps", type=int, default=20_000)
    s.add_argument("--reps", type=int, default=3)
    s.add_argument("--names", nargs="+", default=["ippo-ppobr-per-agent", "mappo-ppobr-per-agent",
                                                   "sb3-supersuit", "sb3-supersuit-default-threads"])
    s.add_argument("--out", default="speed.json")
    sub.add_parser("table")
    args = p.parse_args(argv)
    {"grid": grid, "speed": speed, "table": table}[args.cmd](args)


if __name__ == "__main__":
    main()


def env_only(steps: int = 20_000, lean: bool = False) -> dict[str, float]:
    """The ceiling: 8 copies of the env stepped with random actions, no learning at all;
    ``lean``: through ppobr's lean AEC step instead of the env's own ``step``.

    python -c "from benchmarks.marl_spread import env_only; print(env_only())"
    """
    import numpy as np

    from ppobr.marl.envs import load_env_factory
    from ppobr.marl.vecenv import lean_aec_step

    envs = [load_env_factory(ENV)() for _ in range(8)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    rng = np.random.default_rng(0)
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    while n < steps:
        for e in envs:
            acts = {a: int(rng.integers(5)) for a in e.agents}
            lean_aec_step(e, acts) if lean else e.step(acts)
            n += 1
            if not e.agents:
                e.reset()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"env_steps_per_s": n / wall, "env_steps_per_cpu_s": n / cpu}


def env_only_main() -> None:
    """Both ceilings, alternating, 3 times each -> results/marl/env_only.json."""
    runs: dict[str, list[dict[str, float]]] = {"parallel_env.step": [], "lean_aec_step": []}
    for _ in range(3):
        runs["parallel_env.step"].append(env_only(lean=False))
        runs["lean_aec_step"].append(env_only(lean=True))
    summary = {k: {"median_env_steps_per_s": statistics.median(r["env_steps_per_s"] for r in v),
                   "median_env_steps_per_cpu_s": statistics.median(r["env_steps_per_cpu_s"] for r in v),
                   "runs": v} for k, v in runs.items()}
    (RESULTS / "env_only.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
