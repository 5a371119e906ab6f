"""Env-step and training throughput of the --vector-env backends, side by side.

    python -m benchmarks.vector_env_speed [--env ALE/Pong-v5] [--num-envs 8] [--seconds 20]
                                          [--repeats 3] [--no-train] [--out PATH]

Env stepping: random actions (drawn before the clock starts), ``--seconds`` of ``step`` after a
warm-up, in env steps per second summed over the envs. Training: ``ppobr train``'s trainer with
the env's preset (Atari: 8 envs x 128 steps, 4 epochs x 4 minibatches, one torch thread) for
two iterations, in env steps per second of wall time. Each measurement runs in its own process,
the backends interleaved, and the table shows the median of ``--repeats`` with the range.

Backends: sync (one process), async (subprocess workers: the default, one per core, and one per
env), envpool (its C++ thread pool; skipped when envpool is not installed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

from benchmarks.records import add_out_argument, make_record, write_record

BACKENDS = {
    "sync": ("sync", None),
    "async": ("async", None),  # one worker per core (at most one per env)
    "async, 1 worker/env": ("async", "per-env"),
    "envpool": ("envpool", None),
}


def _pool(label: str, env_id: str, num_envs: int, seed: int = 0):
    kind, workers = BACKENDS[label]
    if kind == "async":
        from ppobr.ppo.envs import env_factory
        from ppobr.ppo.vecenv_async import AsyncEnvPool

        return AsyncEnvPool(env_factory(env_id), num_envs, seed,
                            num_workers=num_envs if workers == "per-env" else None)
    from ppobr.ppo.vector import make_vector_env

    return make_vector_env(kind, env_id, num_envs, seed)


def measure_steps(label: str, env_id: str, num_envs: int, seconds: float) -> dict:
    import numpy as np

    pool = _pool(label, env_id, num_envs)
    try:
        pool.reset()
        space = pool.single_action_space
        rng = np.random.default_rng(0)
        actions = rng.integers(0, space.n, (4096, num_envs))
        for t in range(50):  # warm-up
            pool.step(actions[t])
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            pool.step(actions[n % len(actions)])
            n += 1
        dt = time.perf_counter() - t0
        workers = len(getattr(pool, "worker_pids", [])) or None
    finally:
        pool.close()
    return {"steps_per_s": n * num_envs / dt, "workers": workers}


def measure_train(label: str, env_id: str, num_envs: int) -> dict:
    from ppobr.ppo import PPOConfig, PPOTrainer

    kind, workers = BACKENDS[label]
    if workers is not None:
        return {"steps_per_s": None}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = PPOConfig(env=env_id, vector_env=kind, num_envs=num_envs, num_steps=128,
                        total_timesteps=2 * num_envs * 128, run_dir=f"{tmp}/run", seed=0,
                        progress=False, tensorboard=False)
        trainer = PPOTrainer(cfg)
        try:
            t0 = time.perf_counter()
            trainer.train()
            dt = time.perf_counter() - t0
        finally:
            trainer.close()
    return {"steps_per_s": 2 * num_envs * 128 / dt}


def _run_one(what: str, label: str, args: argparse.Namespace) -> dict | None:
    cmd = [sys.executable, "-m", "benchmarks.vector_env_speed", "--one", what, label,
           "--env", args.env, "--num-envs", str(args.num_envs), "--seconds", str(args.seconds)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        tail = out.stderr.strip().splitlines()[-1:] or ["?"]
        print(f"  {what} {label}: failed ({tail[0]})", file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def _cell(values: list[float]) -> str:
    if not values:
        return "n/a"
    med = statistics.median(values)
    return f"{med:,.0f} ({min(values):,.0f}-{max(values):,.0f})"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ALE/Pong-v5")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-train", action="store_true", help="env stepping only")
    add_out_argument(p)
    p.add_argument("--one", nargs=2, metavar=("WHAT", "BACKEND"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.one:
        what, label = args.one
        res = (measure_steps(label, args.env, args.num_envs, args.seconds) if what == "steps"
               else measure_train(label, args.env, args.num_envs))
        print(json.dumps(res))
        return

    labels = list(BACKENDS)
    try:
        import envpool  # noqa: F401
    except ImportError:
        labels.remove("envpool")
        print("envpool is not installed: its rows are skipped", file=sys.stderr)
    load_before = os.getloadavg()[0]
    steps: dict[str, list[float]] = {k: [] for k in labels}
    train: dict[str, list[float]] = {k: [] for k in labels}
    workers: dict[str, int | None] = {}
    for r in range(args.repeats):  # interleaved: a slow minute of the machine hits every backend
        for label in labels:
            res = _run_one("steps", label, args)
            if res is not None:
                steps[label].append(res["steps_per_s"])
                workers[label] = res["workers"]
            if not args.no_train:
                res = _run_one("train", label, args)
                if res is not None and res["steps_per_s"] is not None:
                    train[label].append(res["steps_per_s"])
            print(f"  repeat {r + 1}/{args.repeats} {label}: done", file=sys.stderr)

    base = statistics.median(steps["sync"]) if steps["sync"] else None
    lines = [
        f"{args.env}, {args.num_envs} envs; {os.cpu_count()} cores ({platform.processor() or platform.machine()}); "
        f"median of {args.repeats} (range); env steps per second summed over the envs; "
        f"{args.seconds:g} s a measurement; load average {load_before:.1f} before, "
        f"{os.getloadavg()[0]:.1f} after (other work shares the cores)",
        "",
        f"| backend | worker processes | env stepping | vs sync | training (2 iterations of {args.num_envs}x128) |",
        "|---|---|---|---|---|",
    ]
    for label in labels:
        ratio = (f"{statistics.median(steps[label]) / base:.2f}x" if base and steps[label] else "n/a")
        w = workers.get(label)
        lines.append(f"| {label} | {w if w else '-'} | {_cell(steps[label])} | {ratio} | "
                     f"{_cell(train[label]) if train[label] else '-'} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        rows = [{"backend": label, "what": what, "repeat": i, "steps_per_s": v, "workers": workers.get(label)}
                for label in labels for what, got in (("env stepping", steps), ("training", train))
                for i, v in enumerate(got[label])]
        record = make_record("vector_env_speed", rows, env=args.env, num_envs=args.num_envs, seconds=args.seconds,
                             load_before=load_before)
        for path in write_record(args.out, record, table):
            print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
