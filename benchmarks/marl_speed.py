"""Multi-agent throughput on simple_spread: ppobr train-marl vs SB3 PPO + SuperSuit vs the env alone.

    python -m benchmarks.marl_speed [--repeats 3] [--iterations 20] [--kinds ...] [--out PATH]

Equal settings for both trainers (``benchmarks.marl_spread.COMMON``): 8 env copies x 128 steps,
4 epochs x 4 minibatches (ppobr: 256 env steps = 768 agent samples; SB3: batch 768 of its
24 = 8 x 3 agent rows), two hidden layers of 64 (tanh) for actor and critic, lr 7e-4, gamma
0.95, GAE lambda 0.95, entropy 0.01, one torch thread each. SB3 shares one policy over the
agents through SuperSuit (``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``), ppobr
through parameter sharing with a one-hot agent id (its defaults: IPPO, per-agent PPO-BR).

What is measured, each in its own process, interleaved (the order alternates per repeat),
median of repeats:

* ``env`` / ``env-async``: random actions through ppobr's own vectoriser (``--vector-env sync``
  or ``async``, the trainer's settings): the ceiling for any trainer using it;
* ``ppobr-ippo`` / ``ppobr-mappo`` (``--vector-env sync``) and ``ppobr-ippo-async`` /
  ``ppobr-mappo-async``: ``ppobr train-marl --env mpe2.simple_spread`` with the settings above
  (the config is parsed by the CLI's own parser);
* ``sb3``: SB3 PPO + SuperSuit.

Two spans: the training loop alone (the loop's own wall clock; its CPU time is that of the
process and, for async, of its worker processes, which are joined inside the span), and the
whole process (from starting the interpreter to its exit: imports, construction, the loop,
teardown; wall clock and the CPU time of the process tree). One env step is one parallel
transition of one copy (three agent steps). Wall-clock rates depend on what else the machine
runs (each row records the load average around its runs); async trades CPU time for wall
time, so it shows in the wall-clock columns only where a core is free.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.marl_spread import COMMON, ENV
from benchmarks.records import add_out_argument, make_record, read_record, write_record

ROOT = Path(__file__).resolve().parent.parent
NUM_MINIBATCHES = 4
HIDDEN = 64
KINDS = ("env", "env-async", "ppobr-ippo", "ppobr-ippo-async", "ppobr-mappo", "ppobr-mappo-async", "sb3")
LABELS = {"env": "env only (ppobr's vectoriser, sync, random actions)",
          "env-async": "env only (ppobr's vectoriser, async, random actions)",
          "ppobr-ippo": "ppobr train-marl, IPPO, per-agent PPO-BR, --vector-env sync",
          "ppobr-ippo-async": "ppobr train-marl, IPPO, per-agent PPO-BR, --vector-env async",
          "ppobr-mappo": "ppobr train-marl, MAPPO, per-agent PPO-BR, --vector-env sync",
          "ppobr-mappo-async": "ppobr train-marl, MAPPO, per-agent PPO-BR, --vector-env async",
          "sb3": "SB3 PPO + SuperSuit, shared policy"}

__all__ = ["rows", "markdown", "measure", "KINDS"]


def _steps(iterations: int) -> int:
    return COMMON["num_envs"] * COMMON["num_steps"] * iterations


def _cli_args(algo: str, steps: int, vector_env: str = "sync") -> list[str]:
    c = COMMON
    return ["--env", ENV, "--algo", algo, "--total-timesteps", str(steps), "--seed", "1",
            "--vector-env", vector_env,
            "--num-envs", str(c["num_envs"]), "--num-steps", str(c["num_steps"]),
            "--update-epochs", str(c["update_epochs"]), "--num-minibatches", str(NUM_MINIBATCHES),
            "--learning-rate", str(c["learning_rate"]), "--gamma", str(c["gamma"]),
            "--gae-lambda", str(c["gae_lambda"]), "--ent-coef", str(c["ent_coef"]),
            "--hidden-size", str(HIDDEN), "--torch-threads", "1",
            "--no-progress", "--no-tensorboard"]


def _cpu_s(who: int = resource.RUSAGE_SELF) -> float:
    use = resource.getrusage(who)
    return use.ru_utime + use.ru_stime


def _timed(fn) -> tuple[float, float]:
    """Wall and CPU seconds of ``fn``: this process's and its children's that ended inside it
    (the async workers: ``fn`` closes the vectoriser, which joins them)."""
    w0, c0 = time.perf_counter(), _cpu_s() + _cpu_s(resource.RUSAGE_CHILDREN)
    fn()
    return time.perf_counter() - w0, _cpu_s() + _cpu_s(resource.RUSAGE_CHILDREN) - c0


def run_env_only(steps: int, vector_env: str = "sync") -> dict[str, float]:
    import numpy as np

    from ppobr.marl.cli import parse_config
    from ppobr.marl.envs import describe_env, load_env_factory
    from ppobr.marl.vecenv_async import VECTORISERS

    cfg = parse_config(_cli_args("ippo", steps, vector_env)).resolved()
    make = load_env_factory(cfg.env, cfg.env_kwargs_dict())
    probe = make()
    spec = describe_env(probe)
    probe.close()
    vec = VECTORISERS[vector_env](make, cfg.num_envs, spec, seed=cfg.seed + 1,
                                  fresh_env_per_episode=cfg.fresh_env_per_episode,
                                  lean_aec_step=cfg.lean_aec_step)
    vec.reset()
    rng = np.random.default_rng(0)
    n_act = np.asarray(spec.action_dims)
    E, T = cfg.num_envs, steps // cfg.num_envs

    def loop() -> None:
        for _ in range(T):
            vec.step(rng.integers(0, n_act, size=(E, spec.num_agents)))
        vec.close()

    wall, cpu = _timed(loop)
    return {"env_steps": T * E, "wall_s": wall, "cpu_s": cpu}


def run_ppobr(algo: str, steps: int, vector_env: str = "sync") -> dict[str, float]:
    from ppobr.marl.cli import parse_config
    from ppobr.marl.trainer import MARLTrainer

    trainer = MARLTrainer(parse_config(_cli_args(algo, steps, vector_env)))
    assert trainer.vec.backend == vector_env

    def loop() -> None:
        trainer.train()
        trainer.close()

    wall, cpu = _timed(loop)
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
    backend = "async" if kind.endswith("-async") else "sync"
    if kind in ("env", "env-async"):
        return run_env_only(steps, backend)
    if kind.startswith("ppobr-"):
        return run_ppobr(kind.split("-")[1], steps, backend)
    if kind == "sb3":
        return run_sb3(steps)
    raise ValueError(f"unknown measurement {kind!r}; choose from {KINDS}")


def measure(kind: str, iterations: int = 20) -> dict[str, float]:
    """One measurement in a fresh process: env steps, wall and CPU seconds of the loop, and of
    the whole process (its tree's CPU time, from the rusage of the children this one reaped)."""
    load0, cpu0, t0 = os.getloadavg()[0], _cpu_s(resource.RUSAGE_CHILDREN), time.perf_counter()
    out = subprocess.run([sys.executable, "-W", "ignore", "-m", "benchmarks.marl_speed", "--one", kind,
                          "--iterations", str(iterations)], capture_output=True, text=True, check=True,
                         cwd=ROOT)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row.update(process_wall_s=time.perf_counter() - t0,
               process_cpu_s=_cpu_s(resource.RUSAGE_CHILDREN) - cpu0,
               load=(load0 + os.getloadavg()[0]) / 2)
    return row


def rows(repeats: int = 3, iterations: int = 20, kinds: tuple[str, ...] = KINDS) -> list[dict[str, Any]]:
    """One row per measured kind: medians over ``repeats`` interleaved runs of ``iterations``
    rollouts each, and the ppobr rows' ratios against SB3 and the env alone."""
    raw: dict[str, list[dict[str, float]]] = {k: [] for k in kinds}
    for rep in range(repeats):
        for kind in (kinds if rep % 2 == 0 else tuple(reversed(kinds))):
            raw[kind].append(measure(kind, iterations))
    return summarise(raw)


def summarise(raw: dict[str, list[dict[str, float]]]) -> list[dict[str, Any]]:
    """The rows of :func:`rows` from the measurements of each kind (``raw`` keeps them, so that
    batches of repeats run at different times merge: ``--merge``)."""
    out = []
    for kind, runs in raw.items():
        wall = [r["env_steps"] / r["wall_s"] for r in runs]
        cpu = [r["env_steps"] / r["cpu_s"] for r in runs]
        proc = [r["process_wall_s"] for r in runs]
        proc_cpu = [r["process_cpu_s"] for r in runs]
        out.append({"env": ENV, "what": kind, "label": LABELS[kind], "env_steps": runs[0]["env_steps"],
                    "env_steps_per_s": statistics.median(wall), "runs": wall,
                    "env_steps_per_cpu_s": statistics.median(cpu), "runs_cpu": cpu,
                    "process_wall_s": statistics.median(proc), "runs_process_wall_s": proc,
                    "process_cpu_s": statistics.median(proc_cpu), "runs_process_cpu_s": proc_cpu,
                    "load": [r["load"] for r in runs], "raw": runs})
    med = {r["what"]: r for r in out}
    for r in out:
        if not r["what"].startswith("ppobr"):
            continue
        if "sb3" in med:
            sb3 = med["sb3"]
            r["vs_sb3_wall"] = r["env_steps_per_s"] / sb3["env_steps_per_s"]
            r["vs_sb3_cpu"] = r["env_steps_per_cpu_s"] / sb3["env_steps_per_cpu_s"]
            r["vs_sb3_process_wall"] = sb3["process_wall_s"] / r["process_wall_s"]
        env = med.get("env-async" if r["what"].endswith("-async") else "env")
        if env is not None:
            r["vs_env_cpu"] = r["env_steps_per_cpu_s"] / env["env_steps_per_cpu_s"]
    return out


def merge(paths: list[str]) -> list[dict[str, Any]]:
    """The rows of several records of this script (``--out``; or the lists of rows its ``--json``
    wrote before the record format), their measurements pooled per kind."""
    raw: dict[str, list[dict[str, float]]] = {}
    for path in paths:
        with open(path) as fh:
            data = json.load(fh)
        for row in (read_record(path)["rows"] if isinstance(data, dict) else data):
            if "raw" not in row:
                raise ValueError(f"{path} has no raw measurements (written before --merge existed)")
            raw.setdefault(row["what"], []).extend(row["raw"])
    return summarise(raw)


def markdown(table_rows: list[dict[str, Any]]) -> str:
    lines = ["| what | loop: env steps/s, wall (median; runs) | loop: env steps per CPU-second (median; runs) | "
             "whole process: s, wall (median; runs) | whole process: CPU s (median) | ppobr / SB3: loop wall, "
             "loop CPU, whole-process wall | load average (runs) |", "|---|---|---|---|---|---|---|"]
    for r in table_rows:
        runs = ", ".join(f"{x:.0f}" for x in r["runs"])
        runs_cpu = ", ".join(f"{x:.0f}" for x in r["runs_cpu"])
        runs_proc = ", ".join(f"{x:.1f}" for x in r["runs_process_wall_s"])
        vs = (f"{r['vs_sb3_wall']:.2f}x, {r['vs_sb3_cpu']:.2f}x, {r['vs_sb3_process_wall']:.2f}x"
              if "vs_sb3_wall" in r else "–")
        load = ", ".join(f"{x:.1f}" for x in r["load"])
        lines.append(f"| {r['label']} | {r['env_steps_per_s']:.0f} ({runs}) | "
                     f"{r['env_steps_per_cpu_s']:.0f} ({runs_cpu}) | {r['process_wall_s']:.1f} ({runs_proc}) | "
                     f"{r['process_cpu_s']:.1f} | {vs} | {load} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.marl_speed", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iterations", type=int, default=20, help="rollouts per measurement (1024 env steps each)")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    p.add_argument("--one", choices=KINDS, help=argparse.SUPPRESS)
    add_out_argument(p)
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="measure nothing: pool the runs of these records (or older --json files) into one table")
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(_one(args.one, _steps(args.iterations))))
        return
    if args.merge:
        table_rows = merge(args.merge)
    else:
        table_rows = rows(args.repeats, args.iterations, tuple(args.kinds))
    n = len(table_rows[0]["runs"])
    text = (f"{ENV}: {table_rows[0]['env_steps']} env steps per run, median of {n} runs per row\n\n"
            + markdown(table_rows))
    print(text)
    if args.out:
        record = make_record("marl_speed", table_rows, merged=args.merge or [])
        for path in write_record(args.out, record, text):
            print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
