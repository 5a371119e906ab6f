"""Multi-agent throughput on simple_spread: ppobr train-marl vs SB3 PPO + SuperSuit vs the env alone.

    python -m benchmarks.marl_speed [--repeats 3] [--iterations 20] [--json FILE]

Equal settings for both trainers (``benchmarks.marl_spread.COMMON``): 8 env copies x 128 steps,
4 epochs x 4 minibatches (ppobr: 256 env steps = 768 agent samples; SB3: batch 768 of its
24 = 8 x 3 agent rows), two hidden layers of 64 (tanh) for actor and critic, lr 7e-4, gamma
0.95, GAE lambda 0.95, entropy 0.01, one torch thread each. SB3 shares one policy over the
agents through SuperSuit (``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``), ppobr
through parameter sharing with a one-hot agent id (its defaults: IPPO, per-agent PPO-BR).

What is measured, each in its own process, interleaved (the order alternates per repeat),
median of repeats; only the training loop is timed (imports and construction are not):

* ``env``: random actions through ppobr's own vectoriser (``MultiAgentVecEnv`` with the
  trainer's settings): the ceiling for any trainer using it;
* ``ppobr-ippo`` / ``ppobr-mappo``: ``ppobr train-marl --env mpe2.simple_spread`` with the
  settings above (the config is parsed by the CLI's own parser);
* ``sb3``: SB3 PPO + SuperSuit.

Wall-clock steps/s depends on what else the machine runs; env steps per CPU-second of the
process (``time.process_time``: all its threads) is the steadier figure on a shared machine
and fair between trainers that use threads differently. Both are reported; the ratios use
per-CPU-second. One env step is one parallel transition of one copy (three agent steps).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.marl_spread import COMMON, ENV

ROOT = Path(__file__).resolve().parent.parent
NUM_MINIBATCHES = 4
HIDDEN = 64
KINDS = ("env", "ppobr-ippo", "ppobr-mappo", "sb3")
LABELS = {"env": "env only (ppobr's vectoriser, random actions)",
          "ppobr-ippo": "ppobr train-marl, IPPO, per-agent PPO-BR",
          "ppobr-mappo": "ppobr train-marl, MAPPO, per-agent PPO-BR",
          "sb3": "SB3 PPO + SuperSuit, shared policy"}

__all__ = ["rows", "markdown", "measure", "KINDS"]


def _steps(iterations: int) -> int:
    return COMMON["num_envs"] * COMMON["num_steps"] * iterations


def _cli_args(algo: str, steps: int) -> list[str]:
    c = COMMON
    return ["--env", ENV, "--algo", algo, "--total-timesteps", str(steps), "--seed", "1",
            "--num-envs", str(c["num_envs"]), "--num-steps", str(c["num_steps"]),
            "--update-epochs", str(c["update_epochs"]), "--num-minibatches", str(NUM_MINIBATCHES),
            "--learning-rate", str(c["learning_rate"]), "--gamma", str(c["gamma"]),
            "--gae-lambda", str(c["gae_lambda"]), "--ent-coef", str(c["ent_coef"]),
            "--hidden-size", str(HIDDEN), "--torch-threads", "1",
            "--no-progress", "--no-tensorboard"]


def _timed(fn) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def run_env_only(steps: int) -> dict[str, float]:
    import numpy as np

    from ppobr.marl.cli import parse_config
    from ppobr.marl.envs import describe_env, load_env_factory
    from ppobr.marl.vecenv import MultiAgentVecEnv

    cfg = parse_config(_cli_args("ippo", steps)).resolved()
    make = load_env_factory(cfg.env, cfg.env_kwargs_dict())
    probe = make()
    spec = describe_env(probe)
    probe.close()
    vec = MultiAgentVecEnv(make, cfg.num_envs, spec, seed=cfg.seed + 1,
                           fresh_env_per_episode=cfg.fresh_env_per_episode, lean_aec_step=cfg.lean_aec_step)
    vec.reset()
    rng = np.random.default_rng(0)
    n_act = np.asarray(spec.action_dims)
    E, T = cfg.num_envs, steps // cfg.num_envs

    def loop() -> None:
        for _ in range(T):
            vec.step(rng.integers(0, n_act, size=(E, spec.num_agents)))

    wall, cpu = _timed(loop)
    vec.close()
    return {"env_steps": T * E, "wall_s": wall, "cpu_s": cpu}


def run_ppobr(algo: str, steps: int) -> dict[str, float]:
    from ppobr.marl.cli import parse_config
    from ppobr.marl.trainer import MARLTrainer

    trainer = MARLTrainer(parse_config(_cli_args(algo, steps)))
    wall, cpu = _timed(trainer.train)
    trainer.close()
    return {"env_steps": trainer.global_step, "wall_s": wall, "cpu_s": cpu}


def run_sb3(steps: int) -> dict[str, float]:
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    from ppobr.marl.envs import load_env_factory

    torch.set_num_threads(1)
    set_random_seed(1)  # SuperSuit's vector env has no seed(): seed the libraries by hand
    c = COMMON
    env = ss.pettingzoo_env_to_vec_env_v1(load_env_factory(ENV)())
    agents = env.num_envs  # SuperSuit's rows of one copy: its agents
    env = ss.concat_vec_envs_v1(env, c["num_envs"], num_cpus=0, base_class="stable_baselines3")
    rows_per_rollout = c["num_envs"] * agents * c["num_steps"]
    model = PPO("MlpPolicy", env, n_steps=c["num_steps"], batch_size=rows_per_rollout // NUM_MINIBATCHES,
                n_epochs=c["update_epochs"], learning_rate=c["learning_rate"], ent_coef=c["ent_coef"],
                gae_lambda=c["gae_lambda"], gamma=c["gamma"], clip_range=0.2, max_grad_norm=0.5,
                vf_coef=0.5, policy_kwargs=dict(net_arch=[HIDDEN, HIDDEN]), device="cpu",
                verbose=0)
    # SB3 counts agent steps (one per agent per env step)
    wall, cpu = _timed(lambda: model.learn(total_timesteps=steps * agents))
    env.close()
    return {"env_steps": model.num_timesteps // agents, "wall_s": wall, "cpu_s": cpu}


def _one(kind: str, steps: int) -> dict[str, float]:
    if kind == "env":
        return run_env_only(steps)
    if kind in ("ppobr-ippo", "ppobr-mappo"):
        return run_ppobr(kind.split("-")[1], steps)
    if kind == "sb3":
        return run_sb3(steps)
    raise ValueError(f"unknown measurement {kind!r}; choose from {KINDS}")


def measure(kind: str, iterations: int = 20) -> dict[str, float]:
    """One measurement in a fresh process: env steps, wall seconds and CPU seconds of the loop."""
    out = subprocess.run([sys.executable, "-W", "ignore", "-m", "benchmarks.marl_speed", "--one", kind,
                          "--iterations", str(iterations)], capture_output=True, text=True, check=True,
                         cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def rows(repeats: int = 3, iterations: int = 20, kinds: tuple[str, ...] = KINDS) -> list[dict[str, Any]]:
    """One row per measured kind: medians over ``repeats`` interleaved runs of ``iterations``
    rollouts each, and the ppobr rows' ratios against SB3 and the env alone (per CPU-second)."""
    raw: dict[str, list[dict[str, float]]] = {k: [] for k in kinds}
    for rep in range(repeats):
        for kind in (kinds if rep % 2 == 0 else tuple(reversed(kinds))):
            raw[kind].append(measure(kind, iterations))
    out = []
    for kind in kinds:
        wall = [r["env_steps"] / r["wall_s"] for r in raw[kind]]
        cpu = [r["env_steps"] / r["cpu_s"] for r in raw[kind]]
        out.append({"env": ENV, "what": kind, "label": LABELS[kind], "env_steps": raw[kind][0]["env_steps"],
                    "env_steps_per_s": statistics.median(wall), "runs": wall,
                    "env_steps_per_cpu_s": statistics.median(cpu), "runs_cpu": cpu})
    med = {r["what"]: r["env_steps_per_cpu_s"] for r in out}
    for r in out:
        if r["what"].startswith("ppobr"):
            if "sb3" in med:
                r["vs_sb3_cpu"] = r["env_steps_per_cpu_s"] / med["sb3"]
            if "env" in med:
                r["vs_env_cpu"] = r["env_steps_per_cpu_s"] / med["env"]
    return out


def markdown(table_rows: list[dict[str, Any]]) -> str:
    lines = ["| what | env steps/s, wall (median; runs) | env steps per CPU-second (median; runs) | "
             "ppobr / SB3 (CPU) | ppobr / env only (CPU) |", "|---|---|---|---|---|"]
    for r in table_rows:
        runs = ", ".join(f"{x:.0f}" for x in r["runs"])
        runs_cpu = ", ".join(f"{x:.0f}" for x in r["runs_cpu"])
        vs_sb3 = f"{r['vs_sb3_cpu']:.2f}x" if "vs_sb3_cpu" in r else "–"
        vs_env = f"{r['vs_env_cpu']:.0%}" if "vs_env_cpu" in r else "–"
        lines.append(f"| {r['label']} | {r['env_steps_per_s']:.0f} ({runs}) | "
                     f"{r['env_steps_per_cpu_s']:.0f} ({runs_cpu}) | {vs_sb3} | {vs_env} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.marl_speed", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iterations", type=int, default=20, help="rollouts per measurement (1024 env steps each)")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    p.add_argument("--one", choices=KINDS, help=argparse.SUPPRESS)
    p.add_argument("--json", default=None, help="also write the rows here")
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(_one(args.one, _steps(args.iterations))))
        return
    table_rows = rows(args.repeats, args.iterations, tuple(args.kinds))
    print(f"{ENV}: {_steps(args.iterations)} env steps per run, median of {args.repeats}\n")
    print(markdown(table_rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(table_rows, fh, indent=1)


if __name__ == "__main__":
    main()
