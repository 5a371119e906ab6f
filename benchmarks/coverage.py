"""Registry coverage: for every env Gymnasium's registry holds after importing the third-party
packages we claim, can ppobr build a trainer for it, and can Stable-Baselines3?

    python -m benchmarks.coverage [--jobs 2] [--out benchmarks/results/generic]

The envs: Gymnasium's own plus minigrid, gymnasium_robotics, popgym and highway_env (the
``envs`` extra), the newest version of each env name, ALE aside (its 100-odd games share one
space layout, and the Atari family has its own tests). An env counts when ``gym.make`` builds it
here. Then, per env, each library gets one attempt at what its user would write:

* ppobr: ``PPOTrainer(PPOConfig(env=..., obs_keys=...))`` with a tiny budget (the trainer builds
  its envs, spaces, networks and update path), then ``close()``;
* SB3: ``PPO(policy, env)`` with the policy its docs prescribe (``MultiInputPolicy`` for Dict
  observations, ``CnnPolicy`` for images, ``MlpPolicy`` otherwise).

Dict entries that are not tensors (a Text space such as MiniGrid's ``mission``) are left out
for both (ppobr's ``--obs-keys``, gymnasium's ``FilterObservation`` for SB3). Each env is tried
in a worker process with a time limit, so that one env's crash or hang is that env's failure.
Writes ``coverage.json`` (every env, each library's outcome and error) and ``coverage.md``.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

PACKAGES = ("minigrid", "gymnasium_robotics", "popgym", "highway_env")
RESULTS = Path(__file__).resolve().parent / "results" / "generic"
LIMIT_S = 120


def _import_packages() -> dict[str, str]:
    import importlib

    out = {}
    for name in PACKAGES:
        try:
            importlib.import_module(name)
            out[name] = "ok"
        except Exception as exc:  # noqa: BLE001 - a package that fails to import is reported
            out[name] = f"{type(exc).__name__}: {exc}"
    return out


def env_ids() -> list[str]:
    """The newest version of every env name in the registry, ALE aside."""
    import gymnasium as gym

    newest: dict[tuple[str | None, str], tuple[int, str]] = {}
    for env_id, spec in gym.registry.items():
        if spec.namespace == "ALE" or env_id.startswith("ALE/"):
            continue
        key = (spec.namespace, spec.name)
        version = spec.version if spec.version is not None else -1
        if key not in newest or version > newest[key][0]:
            newest[key] = (version, env_id)
    return sorted(v[1] for v in newest.values())


def _tensor_keys(space) -> list[str] | None:
    """The Dict entries with tensor spaces (None: not a Dict, or nothing to leave out)."""
    from gymnasium import spaces

    if not isinstance(space, spaces.Dict):
        return None
    ok = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Dict, spaces.Tuple)
    keys = [k for k, s in space.spaces.items() if isinstance(s, ok)]
    return keys if len(keys) < len(space.spaces) else None


def _short(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".splitlines()[0]
    return re.sub(r"0x[0-9a-f]+", "0x..", text)[:240]


class _Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout(f"no result within {LIMIT_S} s")


def try_env(env_id: str) -> dict[str, Any]:
    """One env: does gym.make build it, and do ppobr's and SB3's trainers?"""
    import warnings

    import gymnasium as gym

    warnings.filterwarnings("ignore")
    out: dict[str, Any] = {"env": env_id}
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(LIMIT_S)
    try:
        env = gym.make(env_id)
        out["observation_space"] = str(env.observation_space)[:200]
        out["action_space"] = str(env.action_space)[:200]
        keys = _tensor_keys(env.observation_space)
        env.close()
    except BaseException as exc:  # noqa: BLE001
        signal.alarm(0)
        out["make"] = _short(exc)
        return out
    out["make"] = "ok"
    out["obs_keys"] = keys
    for name, attempt in (("ppobr", _ppobr), ("sb3", _sb3)):
        signal.alarm(LIMIT_S)
        try:
            out[name] = attempt(env_id, keys)
        except BaseException as exc:  # noqa: BLE001
            out[name] = _short(exc)
        finally:
            signal.alarm(0)
    return out


def _ppobr(env_id: str, keys: list[str] | None) -> str:
    from ppobr.ppo.config import PPOConfig
    from ppobr.ppo.trainer import PPOTrainer

    extra = {"obs_keys": ",".join(keys)} if keys else {}
    trainer = PPOTrainer(PPOConfig(env=env_id, total_timesteps=64, num_envs=1, num_steps=32, num_minibatches=1,
                                   progress=False, tensorboard=False, vector_env="sync", **extra))
    path = getattr(trainer.cfg, "update_path", None)
    trainer.close()
    return "ok" if path is None else f"ok ({path})"


def _sb3(env_id: str, keys: list[str] | None) -> str:
    import gymnasium as gym
    from gymnasium import spaces
    from stable_baselines3 import PPO
    from stable_baselines3.common.preprocessing import is_image_space

    env = gym.make(env_id)
    if keys:
        env = gym.wrappers.FilterObservation(env, keys)
    space = env.observation_space
    policy = "MultiInputPolicy" if isinstance(space, spaces.Dict) else \
        "CnnPolicy" if is_image_space(space) else "MlpPolicy"
    try:
        PPO(policy, env, n_steps=32, batch_size=32, device="cpu", verbose=0)
    finally:
        env.close()
    return f"ok ({policy})"


def _worker(ids: list[str]) -> list[dict[str, Any]]:
    import torch

    torch.set_num_threads(1)
    _import_packages()
    return [try_env(i) for i in ids]


def run(jobs: int) -> dict[str, Any]:
    imports = _import_packages()
    ids = env_ids()
    chunks = [ids[i::jobs] for i in range(jobs)]
    procs = [subprocess.Popen([sys.executable, "-m", "benchmarks.coverage", "--worker", json.dumps(c)],
                              stdout=subprocess.PIPE, text=True) for c in chunks]
    rows: list[dict[str, Any]] = []
    for p, chunk in zip(procs, chunks):
        stdout, _ = p.communicate()
        got = [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]
        done = {r["env"] for r in got}
        rows += got + [{"env": e, "make": "worker died before this env"} for e in chunk if e not in done]
    rows.sort(key=lambda r: r["env"])
    built = [r for r in rows if r.get("make") == "ok"]

    def ok(lib: str) -> int:
        return sum(str(r.get(lib, "")).startswith("ok") for r in built)

    from ppobr.versions import package_versions

    return {"packages": imports, "registered": len(ids), "built_by_gym_make": len(built),
            "ppobr": ok("ppobr"), "sb3": ok("sb3"),
            "versions": package_versions(("gymnasium", "minigrid", "gymnasium-robotics", "popgym", "highway-env",
                                          "stable-baselines3", "torch")),
            "envs": rows}


def _family(env_id: str) -> str:
    for prefix in ("MiniGrid", "BabyAI", "popgym", "PointMaze", "AntMaze", "Fetch", "HandManipulate", "HandReach",
                   "Adroit", "Franka", "Kitchen", "highway", "merge", "roundabout", "parking", "intersection",
                   "racetrack", "exit", "lane-keeping", "two-way", "u-turn"):
        if env_id.startswith(prefix):
            return prefix
    return "gymnasium" if "/" not in env_id else env_id.split("/")[0]


def markdown(res: dict[str, Any]) -> str:
    built = [r for r in res["envs"] if r.get("make") == "ok"]
    n = len(built)
    lines = ["# Registry coverage: which envs each library builds a trainer for", "",
             "Generated by `python -m benchmarks.coverage` (see its docstring for the rules).", "",
             f"- envs in the registry (newest version of each name, ALE aside): {res['registered']}",
             f"- of them built by `gym.make` here: **{n}**",
             f"- **ppobr builds {res['ppobr']} ({100 * res['ppobr'] / max(n, 1):.0f}%)**",
             f"- SB3 builds {res['sb3']} ({100 * res['sb3'] / max(n, 1):.0f}%)", "",
             "Versions: " + ", ".join(f"{k} {v}" for k, v in res["versions"].items()), "",
             "| family | envs | ppobr | SB3 |", "|---|---|---|---|"]
    fam = Counter(_family(r["env"]) for r in built)
    for f in sorted(fam):
        mine = [r for r in built if _family(r["env"]) == f]
        lines.append(f"| {f} | {len(mine)} | {sum(str(r.get('ppobr', '')).startswith('ok') for r in mine)} | "
                     f"{sum(str(r.get('sb3', '')).startswith('ok') for r in mine)} |")
    for lib in ("ppobr", "sb3"):
        errors = Counter(re.sub(r"'[^']*'", "'…'", str(r.get(lib)))[:120] for r in built
                         if not str(r.get(lib, "")).startswith("ok"))
        lines += ["", f"## Why {lib} fails (most common first)", ""]
        lines += [f"- {c} x `{e}`" for e, c in errors.most_common(12)] or ["- none"]
    not_built = Counter(str(r.get("make"))[:100] for r in res["envs"] if r.get("make") != "ok")
    lines += ["", "## Registered but not built by gym.make here", ""]
    lines += [f"- {c} x `{e}`" for e, c in not_built.most_common(10)] or ["- none"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.coverage", description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default=None, help="write coverage.json and coverage.md here (default: print only)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker is not None:
        for row in _worker(json.loads(args.worker)):
            print(json.dumps(row), flush=True)
        return 0
    res = run(max(1, args.jobs))
    md = markdown(res)
    print(md)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "coverage.json").write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")
        (out / "coverage.md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
