"""Training throughput: ppobr (one run, and populations) vs Stable-Baselines3 PPO vs the env alone.

    python -m benchmarks.speed [--repeats 3] [--envs Hopper-v5 CartPole-v1] [--marl] [--out PATH]

Same hyperparameters for both trainers: Hopper-v5 with CleanRL's MuJoCo settings (1 env x 2048
steps, 10 epochs x 32 minibatches of 64, obs + reward normalisation), CartPole-v1 with the
classic settings (4 envs x 128 steps, 4 epochs x 4 minibatches). Each measurement runs in its
own process; measurements are interleaved and repeated, and the table shows medians.

What is measured, per env:

* ``env``: the env alone (Gymnasium's sync vector env, random actions): the ceiling;
* ``ppobr`` / ``constant``: one run, PPO-BR / constant epsilon, training time after start-up
  (steady state); ``sb3`` / ``sb3-1thread``: SB3's ``learn`` at its default / one torch thread;
* ``ppobr-process`` / ``sb3-process``: the whole process at 32,768 steps, start-up (imports,
  env creation) included: ``ppobr train`` against a script that trains SB3;
* ``pop5``: a population of 5 seeds as ``ppobr train --seeds`` trains it (over one process per
  core, at most one per member), aggregate steps/s of the training,
  and ``pop5-process`` / ``seq5-process``: the population's whole process against five single
  processes one after another, 32,768 steps per run;
* ``mem10``: peak resident memory (MiB) of a population of 10 in one process.

``--marl`` adds simple_spread against SB3 + SuperSuit (``benchmarks.marl_speed``). ``--out PATH``
writes the record (``benchmarks.records``: one row per env, kind and repeat) and the table.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time

from benchmarks.records import add_out_argument, make_record, write_record

SETTINGS = {
    "Hopper-v5": dict(num_envs=1, num_steps=2048, update_epochs=10, num_minibatches=32,
                      learning_rate=3e-4, ent_coef=0.0, normalize=True, iterations=5),
    "CartPole-v1": dict(num_envs=4, num_steps=128, update_epochs=4, num_minibatches=4,
                        learning_rate=2.5e-4, ent_coef=0.01, normalize=False, iterations=40),
}


def _steps(env_id: str) -> int:
    s = SETTINGS[env_id]
    return s["num_envs"] * s["num_steps"] * s["iterations"]


def run_env_only(env_id: str) -> float:
    import gymnasium as gym

    s = SETTINGS[env_id]
    envs = gym.make_vec(env_id, num_envs=s["num_envs"], vectorization_mode="sync")
    envs.reset(seed=0)
    envs.action_space.seed(0)
    n = _steps(env_id) // s["num_envs"]
    t0 = time.perf_counter()
    for _ in range(n):
        envs.step(envs.action_space.sample())
    dt = time.perf_counter() - t0
    envs.close()
    return n * s["num_envs"] / dt


def _ppobr_config(env_id: str, tmp: str, schedule: str = "ppobr", **kw):
    from ppobr.ppo import PPOConfig

    s = SETTINGS[env_id]
    return PPOConfig(env=env_id, schedule=schedule, total_timesteps=_steps(env_id), seed=kw.pop("seed", 0),
                     num_envs=s["num_envs"], num_steps=s["num_steps"], update_epochs=s["update_epochs"],
                     num_minibatches=s["num_minibatches"], learning_rate=s["learning_rate"],
                     ent_coef=s["ent_coef"], normalize_obs=s["normalize"], normalize_reward=s["normalize"],
                     run_dir=kw.pop("run_dir", f"{tmp}/run"), progress=False, tensorboard=False,
                     checkpoint_every=10_000, **kw)


def run_ppobr(env_id: str, schedule: str) -> float:
    from ppobr.ppo import PPOTrainer

    with tempfile.TemporaryDirectory() as tmp:
        trainer = PPOTrainer(_ppobr_config(env_id, tmp, schedule))
        t0 = time.perf_counter()
        trainer.train()
        dt = time.perf_counter() - t0
        trainer.close()
    return _steps(env_id) / dt


def run_population(env_id: str, members: int, processes: int = 0) -> float:
    """Aggregate steps/s of a population trained as ``ppobr train --seeds`` trains it: over
    ``processes`` processes (0: one per core, at most one per member; 1: one process)."""
    from ppobr.ppo.population import train_population

    with tempfile.TemporaryDirectory() as tmp:
        configs = [_ppobr_config(env_id, tmp, seed=k, run_dir=f"{tmp}/seed-{k}", population_processes=processes)
                   for k in range(members)]
        t0 = time.perf_counter()
        train_population(configs)
        dt = time.perf_counter() - t0
    return members * _steps(env_id) / dt


def peak_memory_mib(env_id: str, members: int) -> float:
    """Peak resident memory of a population of ``members`` in one process (its env workers and
    any other processes not counted)."""
    import resource

    run_population(env_id, members, processes=1)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


PROCESS_STEPS = 32_768


def _train_args(env_id: str) -> list[str]:
    s = SETTINGS[env_id]
    return ["--env", env_id, "--total-timesteps", str(PROCESS_STEPS), "--num-envs", str(s["num_envs"]),
            "--num-steps", str(s["num_steps"]), "--update-epochs", str(s["update_epochs"]),
            "--num-minibatches", str(s["num_minibatches"]), "--learning-rate", str(s["learning_rate"]),
            "--ent-coef", str(s["ent_coef"]), "--normalize-obs", str(s["normalize"]),
            "--normalize-reward", str(s["normalize"]),
            "--no-progress", "--no-tensorboard", "--checkpoint-every", "10000"]


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return time.perf_counter() - t0


def process_time(kind: str, env_id: str) -> float:
    """Seconds of one whole process (or five, one after another), start-up included."""
    with tempfile.TemporaryDirectory() as tmp:
        ppobr = [sys.executable, "-m", "ppobr.cli", "train", *_train_args(env_id)]
        if kind == "ppobr-process":
            return _timed([*ppobr, "--seed", "0", "--run-dir", f"{tmp}/r"])
        if kind == "pop5-process":
            return _timed([*ppobr, "--seeds", "0", "1", "2", "3", "4", "--run-dir", f"{tmp}/p"])
        if kind == "seq5-process":
            return sum(_timed([*ppobr, "--seed", str(k), "--run-dir", f"{tmp}/s{k}"]) for k in range(5))
        if kind == "sb3-process":
            return _timed([sys.executable, "-m", "benchmarks.speed", "--sb3-process", env_id])
    raise ValueError(kind)


def run_sb3(env_id: str, threads: int | None, steps: int | None = None) -> float:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    if threads is not None:
        torch.set_num_threads(threads)
    s = SETTINGS[env_id]
    venv = make_vec_env(env_id, n_envs=s["num_envs"], seed=0)
    if s["normalize"]:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0)
    batch = s["num_envs"] * s["num_steps"] // s["num_minibatches"]
    model = PPO("MlpPolicy", venv, n_steps=s["num_steps"], batch_size=batch, n_epochs=s["update_epochs"],
                learning_rate=s["learning_rate"], ent_coef=s["ent_coef"], clip_range=0.2,
                gae_lambda=0.95, gamma=0.99, max_grad_norm=0.5, vf_coef=0.5, seed=0, device="cpu", verbose=0)
    steps = steps or _steps(env_id)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    dt = time.perf_counter() - t0
    venv.close()
    return steps / dt


def _one(kind: str, env_id: str) -> float:
    if kind == "env":
        return run_env_only(env_id)
    if kind == "ppobr":
        return run_ppobr(env_id, "ppobr")
    if kind == "constant":
        return run_ppobr(env_id, "constant")
    if kind == "sb3":
        return run_sb3(env_id, None)
    if kind == "sb3-1thread":
        return run_sb3(env_id, 1)
    if kind == "pop5":
        return run_population(env_id, 5)
    if kind == "mem10":
        return peak_memory_mib(env_id, 10)
    raise ValueError(f"unknown measurement {kind!r}")


def measure(kind: str, env_id: str) -> float:
    if kind.endswith("-process"):
        return process_time(kind, env_id)
    out = subprocess.run([sys.executable, "-m", "benchmarks.speed", "--one", kind, env_id],
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


UNITS = {"mem10": "MiB peak resident", "-process": "s wall, whole process"}
"""Each kind's unit in the record (every other kind: steps/s of training or stepping)."""
KINDS = ("env", "ppobr", "constant", "sb3", "sb3-1thread", "pop5", "ppobr-process", "sb3-process",
         "pop5-process", "seq5-process", "mem10")


def table(raw: dict[str, dict[str, list[float]]]) -> str:
    """The goals of the speed work, each a ratio of medians measured in this run."""
    lines = ["| env | figure | median | runs | goal |", "|---|---|---|---|---|"]
    for env_id, by_kind in raw.items():
        med = {k: statistics.median(v) for k, v in by_kind.items() if v}

        def row(what: str, value: str, runs: str = "", goal: str = "", env_id: str = env_id) -> None:
            lines.append(f"| {env_id} | {what} | {value} | {runs} | {goal} |")

        for k, unit in (("env", "steps/s"), ("ppobr", "steps/s"), ("constant", "steps/s"), ("sb3", "steps/s"),
                        ("sb3-1thread", "steps/s"), ("pop5", "steps/s (5 runs together)")):
            row(f"{k} ({unit})", f"{med[k]:.0f}", " ".join(f"{x:.0f}" for x in by_kind[k]))
        best_sb3 = max(med["sb3"], med["sb3-1thread"])
        hopper = env_id == "Hopper-v5"
        row("one run / best SB3, steady state", f"{med['ppobr'] / best_sb3:.2f}x", goal=">= 3x" if hopper else "")
        row("one run / env only", f"{med['ppobr'] / med['env']:.0%}", goal=">= 50%" if hopper else "")
        row(f"one run / SB3, whole process at {PROCESS_STEPS} steps",
            f"{med['sb3-process'] / med['ppobr-process']:.2f}x",
            f"{med['ppobr-process']:.1f} s vs {med['sb3-process']:.1f} s", ">= 2.5x" if hopper else "")
        row("population of 5 / env only", f"{med['pop5'] / med['env']:.0%}", goal="> 100%" if hopper else "")
        row("population of 5 / one run, steady state", f"{med['pop5'] / med['ppobr']:.2f}x")
        row(f"population of 5 / five processes one after another, {PROCESS_STEPS} steps each",
            f"{med['seq5-process'] / med['pop5-process']:.2f}x",
            f"{med['pop5-process']:.1f} s vs {med['seq5-process']:.1f} s", ">= 1.8x" if hopper else "")
        row("population of 10, peak resident memory", f"{med['mem10']:.0f} MiB",
            " ".join(f"{x:.0f}" for x in by_kind["mem10"]), "< 2048 MiB" if hopper else "")
        ratios = [c / b for b, c in zip(by_kind["ppobr"], by_kind["constant"])]
        row("PPO-BR's overhead vs constant epsilon (paired)", f"{(statistics.median(ratios) - 1) * 100:+.2f}%")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--envs", nargs="+", default=list(SETTINGS))
    p.add_argument("--marl", action="store_true", help="also simple_spread vs SB3 + SuperSuit")
    p.add_argument("--one", nargs=2, metavar=("KIND", "ENV"), help=argparse.SUPPRESS)
    p.add_argument("--sb3-process", metavar="ENV", help=argparse.SUPPRESS)
    add_out_argument(p)
    args = p.parse_args(argv)
    if args.one:
        print(_one(*args.one))
        return
    if args.sb3_process:
        run_sb3(args.sb3_process, None, steps=PROCESS_STEPS)
        return
    raw: dict[str, dict[str, list[float]]] = {}
    for env_id in args.envs:
        if env_id not in SETTINGS:
            raise SystemExit(f"error: no speed settings for {env_id!r}; choose from {list(SETTINGS)}")
        raw[env_id] = {k: [] for k in KINDS}
        for rep in range(args.repeats):
            order = KINDS if rep % 2 == 0 else tuple(reversed(KINDS))
            for kind in order:
                raw[env_id][kind].append(measure(kind, env_id))
                print(f"  {env_id} {kind}: {raw[env_id][kind][-1]:.1f}", file=sys.stderr, flush=True)
    out = table(raw)
    if args.marl:
        from benchmarks import marl_speed

        out += "\n" + marl_speed.markdown(marl_speed.rows(args.repeats))
    print(out, end="")
    if args.out:
        rows = [{"env": env_id, "kind": kind, "repeat": i, "value": v,
                 "unit": UNITS.get(kind[-8:] if kind.endswith("-process") else kind, "steps/s")}
                for env_id, kinds in raw.items() for kind, vs in kinds.items() for i, v in enumerate(vs)]
        for path in write_record(args.out, make_record("speed", rows), out):
            print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
