"""Training throughput: ppobr vs Stable-Baselines3 PPO vs the env alone, side by side.

    python -m benchmarks.speed [--repeats 3] [--envs Hopper-v5 CartPole-v1]

Same hyperparameters for both trainers: Hopper-v5 with CleanRL's MuJoCo settings (1 env x 2048
steps, 10 epochs x 32 minibatches of 64, obs + reward normalisation), CartPole-v1 with the
classic settings (4 envs x 128 steps, 4 epochs x 4 minibatches). Each measurement runs in its
own process; measurements are interleaved and repeated, and the table shows medians. Also
prints PPO-BR's overhead against constant epsilon in the same trainer.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time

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


def run_ppobr(env_id: str, schedule: str) -> float:
    from ppobr.ppo import PPOConfig, PPOTrainer

    s = SETTINGS[env_id]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = PPOConfig(env=env_id, schedule=schedule, total_timesteps=_steps(env_id), seed=0,
                        num_envs=s["num_envs"], num_steps=s["num_steps"], update_epochs=s["update_epochs"],
                        num_minibatches=s["num_minibatches"], learning_rate=s["learning_rate"],
                        ent_coef=s["ent_coef"], normalize_obs=s["normalize"], normalize_reward=s["normalize"],
                        run_dir=f"{tmp}/run", progress=False, tensorboard=False,
                        checkpoint_every=10_000)
        trainer = PPOTrainer(cfg)
        t0 = time.perf_counter()
        trainer.train()
        dt = time.perf_counter() - t0
        trainer.close()
    return _steps(env_id) / dt


def run_sb3(env_id: str, threads: int | None) -> float:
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
    t0 = time.perf_counter()
    model.learn(total_timesteps=_steps(env_id))
    dt = time.perf_counter() - t0
    venv.close()
    return _steps(env_id) / dt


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
    raise ValueError(f"unknown measurement {kind!r}")


def measure(kind: str, env_id: str) -> float:
    out = subprocess.run([sys.executable, "-m", "benchmarks.speed", "--one", kind, env_id],
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


KINDS = ("env", "ppobr", "constant", "sb3", "sb3-1thread")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--envs", nargs="+", default=list(SETTINGS))
    p.add_argument("--one", nargs=2, metavar=("KIND", "ENV"), help=argparse.SUPPRESS)
    p.add_argument("--json", default=None, help="also write the raw measurements here")
    args = p.parse_args(argv)
    if args.one:
        print(_one(*args.one))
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
    print(f"{'env':<12} {'what':<34} {'median steps/s':>15} {'runs':>28}")
    for env_id, by_kind in raw.items():
        med = {k: statistics.median(v) for k, v in by_kind.items()}
        for k in KINDS:
            runs = " ".join(f"{x:.0f}" for x in by_kind[k])
            print(f"{env_id:<12} {k:<34} {med[k]:>15.0f} {runs:>28}")
        best_sb3 = max(med["sb3"], med["sb3-1thread"])
        print(f"{env_id:<12} {'ppobr (PPO-BR) / best SB3':<34} {med['ppobr'] / best_sb3:>15.2f}x")
        print(f"{env_id:<12} {'ppobr (PPO-BR) / env only':<34} {med['ppobr'] / med['env']:>15.0%}")
        ratios = [c / b for b, c in zip(by_kind["ppobr"], by_kind["constant"])]
        print(f"{env_id:<12} {'PPO-BR overhead vs constant':<34} "
              f"{(statistics.median(ratios) - 1) * 100:>14.2f}% (median of paired runs)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(raw, fh, indent=2)


if __name__ == "__main__":
    main()
