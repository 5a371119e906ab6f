"""Peer libraries on the generic-spaces suite, written as ppobr run directories.

    python -m benchmarks.peers --algo ppo --env minigrid:MiniGrid-DoorKey-5x5-v0 \\
        --obs-keys image,direction --total-timesteps 100000 --seed 1 --run-dir DIR

Each algorithm is what a Stable-Baselines3 user would reach for, at the library's defaults
(SB3 2.x: n_steps 2048, batch 64, 10 epochs, lr 3e-4, clip 0.2, one env), with the policy its
docs prescribe for the space:

* ``ppo``: ``stable_baselines3.PPO``, ``MultiInputPolicy`` for Dict observations, ``CnnPolicy``
  for images, ``MlpPolicy`` otherwise;
* ``recurrent-ppo``: ``sb3_contrib.RecurrentPPO`` with ``MlpLstmPolicy`` (or the Cnn / MultiInput
  variant);
* ``maskable-ppo``: ``sb3_contrib.MaskablePPO``, masks from the env's ``action_masks()``.

An image smaller than the Nature CNN's first kernel (MiniGrid's 7x7) makes SB3's image
extractors fail, so it is handed to SB3 as float32 (SB3 then flattens it into its MLP): the
change a user makes to get a run at all. ``--obs-keys`` keeps the named Dict entries, as
``ppobr train --obs-keys`` does (gymnasium's FilterObservation).

The run directory holds ``config.json`` (``kind: "sb3"``) and ``metrics.jsonl`` with ppobr's
row keys (``global_step``, ``episode_return_mean`` of the episodes that ended in the rollout,
``episode_return_last100``, ``time_s``, ``steps_per_second``), one row per rollout, so the
benchmark runner and report treat a peer run like any other.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ALGOS = ("ppo", "recurrent-ppo", "maskable-ppo")


def make_env(env_id: str, env_kwargs: dict[str, Any], obs_keys: list[str] | None):
    import gymnasium as gym
    from gymnasium import spaces

    module, sep, name = env_id.partition(":")
    if sep:
        importlib.import_module(module)
    else:
        name = env_id
    env = gym.make(name, **env_kwargs)
    if obs_keys:
        env = gym.wrappers.FilterObservation(env, obs_keys)
    space = env.observation_space
    small = {}
    leaves = space.spaces.items() if isinstance(space, spaces.Dict) else [(None, space)]
    for key, leaf in leaves:
        if isinstance(leaf, spaces.Box) and leaf.dtype == np.uint8 and len(leaf.shape) == 3 \
                and min(leaf.shape[:2]) < 36:  # below what the Nature CNN's kernels and strides take
            small[key] = leaf
    if small:
        def cast(obs):
            if isinstance(obs, dict):
                return {k: (v.astype(np.float32) if k in small else v) for k, v in obs.items()}
            return obs.astype(np.float32)

        def space_of(leaf):
            return spaces.Box(leaf.low.astype(np.float32), leaf.high.astype(np.float32), dtype=np.float32)

        new = spaces.Dict({k: (space_of(v) if k in small else v) for k, v in space.spaces.items()}) \
            if isinstance(space, spaces.Dict) else space_of(space)
        env = gym.wrappers.TransformObservation(env, cast, new)
    return env


def policy_for(space, algo: str) -> str:
    from gymnasium import spaces
    from stable_baselines3.common.preprocessing import is_image_space

    if isinstance(space, spaces.Dict):
        base = "MultiInputPolicy"
    elif is_image_space(space):
        base = "CnnPolicy"
    else:
        base = "MlpPolicy"
    if algo == "recurrent-ppo":
        return base.replace("Policy", "LstmPolicy")
    return base


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.peers", description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", choices=ALGOS, required=True)
    p.add_argument("--env", required=True)
    p.add_argument("--env-kwargs", default="{}")
    p.add_argument("--obs-keys", default=None)
    p.add_argument("--total-timesteps", type=int, required=True)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--run-dir", required=True)
    args, ignored = p.parse_known_args(argv)

    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from ppobr.versions import package_versions

    torch.set_num_threads(1)
    keys = args.obs_keys.split(",") if args.obs_keys else None
    kwargs = json.loads(args.env_kwargs)
    venv = DummyVecEnv([lambda: Monitor(make_env(args.env, kwargs, keys))])
    policy = policy_for(venv.observation_space, args.algo)
    if args.algo == "ppo":
        from stable_baselines3 import PPO as Algo
    elif args.algo == "recurrent-ppo":
        from sb3_contrib import RecurrentPPO as Algo
    else:
        from sb3_contrib import MaskablePPO as Algo
    model = Algo(policy, venv, seed=args.seed, verbose=0, device="cpu")
    run = Path(args.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({
        "kind": "sb3", "algo": args.algo, "policy": policy, "env": args.env, "env_kwargs": args.env_kwargs,
        "obs_keys": args.obs_keys, "total_timesteps": args.total_timesteps, "seed": args.seed,
        "ignored_flags": ignored, "versions": package_versions(["stable-baselines3", "sb3-contrib", "gymnasium"]),
    }, indent=1, sort_keys=True))

    class Rows(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.fresh: list[float] = []
            self.t0 = time.perf_counter()
            self.last: tuple[float, int] = (self.t0, 0)
            self.out = (run / "metrics.jsonl").open("w")
            self.iteration = 0

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                if "episode" in info:
                    self.fresh.append(float(info["episode"]["r"]))
            return True

        def _on_rollout_end(self) -> None:
            now, steps = time.perf_counter(), self.model.num_timesteps
            self.iteration += 1
            last100 = [float(e["r"]) for e in self.model.ep_info_buffer]
            row = {"iteration": self.iteration, "global_step": steps, "time_s": round(now - self.t0, 3),
                   "episode_return_mean": float(np.mean(self.fresh)) if self.fresh else None,
                   "episode_return_last100": float(np.mean(last100)) if last100 else None,
                   "episodes": len(self.fresh),
                   "steps_per_second": (steps - self.last[1]) / max(now - self.last[0], 1e-9)}
            self.out.write(json.dumps(row) + "\n")
            self.out.flush()
            self.fresh, self.last = [], (now, steps)

    rows = Rows()
    model.learn(args.total_timesteps, callback=rows)
    rows.out.close()
    print(f"done: {model.num_timesteps} steps ({args.algo}, {policy}); run directory {run}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
