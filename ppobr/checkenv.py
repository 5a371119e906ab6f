"""``ppobr check-env ENV``: what the trainer will build for an env, or what to change.

The check builds the trainer itself, with one env copy and no files (the same code path as
``ppobr train`` / ``ppobr train-marl``), so what it prints is what a run gets: where the env
comes from, the env family the trainer picks and its preset row (``ppobr.families`` for
single-agent envs, ``ppobr.marl.families`` for multi-agent ones), the encoder of each
observation entry, the action distribution, the mask, the network and the update path
(``--json`` gives the family as ``{"name", "preset"}`` too). Then it runs the API checker of the env's own library
(Gymnasium's ``check_env``, PettingZoo's ``parallel_api_test``) and lists what that says. A
space or key the trainer cannot take is the trainer's own one-line error, which names the fix.

Exit status: 0 when the trainer builds and the API check passes (warnings are listed), 1 when
the trainer builds but the API check fails, 2 when the trainer cannot be built.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import re
import warnings
from collections.abc import Sequence
from typing import Any

__all__ = ["check_env_main", "is_multi_agent"]


def is_multi_agent(env: str) -> bool:
    """A PettingZoo env rather than a Gymnasium one: a dotted module path (``mpe2.simple_spread``)
    or ``package:env`` (``mpe2:simple_spread``) that Gymnasium's registry does not hold (after
    importing the package, as ``gym.make`` would) and that names an importable module."""
    import gymnasium as gym

    module, sep, name = env.partition(":")
    if sep:
        try:
            importlib.import_module(module)
        except ImportError:
            return False  # the trainer's own error names the package to install
        if name in gym.registry:
            return False
        path = f"{module}.{name}"
    else:
        if "." not in env or env in gym.registry:
            return False
        path = env
    base = path.rsplit("_v", 1)[0] if "_v" in path.rsplit(".", 1)[-1] else path
    try:
        return any(importlib.util.find_spec(p) is not None for p in (path, base))
    except (ImportError, ValueError):
        return False


def _gym_lines(args: argparse.Namespace) -> tuple[list[str], Any, dict[str, str]]:
    from ppobr.ppo.config import PPOConfig
    from ppobr.ppo.trainer import PPOTrainer

    extra: dict[str, Any] = {}
    for name in ("obs_keys", "policy", "net_arch", "activation"):
        if getattr(args, name, None) is not None:
            extra[name] = getattr(args, name)
    cfg = PPOConfig(env=args.env, env_kwargs=args.env_kwargs, total_timesteps=64, num_envs=1, num_steps=32,
                    num_minibatches=1, progress=False, tensorboard=False, vector_env="sync", **extra)
    trainer = PPOTrainer(cfg)
    try:
        c = trainer.cfg
        lines = [f"env: {c.env}" + (f" (factory {c.env_fn})" if getattr(c, "env_fn", None) else "")
                 + " - config.json records it, so evaluate and --resume rebuild it",
                 f"family: {trainer.family.name}; preset: {c.preset}"]
        family = {"name": trainer.family.name, "preset": c.preset}
        lines += trainer.plan.describe()
        lines += [f"network: {type(trainer.net).__name__}; update path: {c.update_path}"]
    finally:
        trainer.close()
    return lines, cfg, family


def _gym_api(cfg: Any) -> list[str]:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from ppobr.ppo.envs import env_source

    _, env = env_source(cfg.env, None, cfg.env_kwargs_dict(), False)[:2]
    try:
        raw = env.unwrapped if isinstance(env, gym.Env) else env
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(raw, skip_render_check=True)
    finally:
        env.close()
    said = sorted({re.sub(r"\x1b\[[0-9;]*m", "", str(w.message)).splitlines()[0][:200] for w in caught})
    return [f"gymnasium check_env: passed{', with warnings:' if said else ''}"] + [f"  - {s}" for s in said[:6]]


def _marl_lines(args: argparse.Namespace) -> tuple[list[str], Any, dict[str, str]]:
    from ppobr.marl.config import MARLConfig
    from ppobr.marl.families import find_marl_family
    from ppobr.marl.trainer import MARLTrainer

    extra = {k: getattr(args, k) for k in ("obs_keys", "policy") if getattr(args, k, None) is not None}
    cfg = MARLConfig(env=args.env, env_kwargs=args.env_kwargs, total_timesteps=64, num_envs=1, num_steps=16,
                     num_minibatches=1, progress=False, tensorboard=False, **extra)
    trainer = MARLTrainer(cfg)
    try:
        spec, c = trainer.spec, trainer.cfg
        kind = "Discrete" if spec.discrete else "Box"
        family = {"name": find_marl_family(c.env).name, "preset": c.preset}  # what resolved() matched
        lines = [f"env: {c.env} (a PettingZoo Parallel env) - config.json records it",
                 f"family: {family['name']}; preset: {c.preset}; algo {c.algo}; "
                 f"{'one network shared by all agents' if c.share_parameters else 'one network per agent'}"
                 if trainer.groups is None else
                 f"family: {family['name']}; preset: {c.preset}; algo {c.algo}; policy {c.policy}"]
        if trainer.groups is None:
            lines.append(f"agents ({spec.num_agents}): " + ", ".join(
                f"{a} obs {d} / {kind}({n})" for a, d, n in zip(spec.agents, spec.obs_dims, spec.action_dims)))
        else:  # the space path: one network per group of agents whose spaces agree
            lines += [s for g in trainer.groups for s in g.describe()]
        lines += ["global state: " + (str(spec.state_dim) if spec.state_dim is not None
                                      else "none (MAPPO's critic sees all observations)" if trainer.groups is None
                                      else "none (--algo mappo needs one on these spaces)"),
                  f"network: {type(trainer.agent).__name__}; update path: " + (
                      "autograd, numpy rollout (the fast MLP)" if trainer.groups is None else
                      "autograd, torch rollout (space groups" + (", LSTM actor and critic" if trainer.recurrent
                                                                  else "") + ")")]
        make_env = trainer.raw_make_env if trainer.groups is not None else trainer.make_env
    finally:
        trainer.close()
    return lines, make_env, family


def check_env_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="ppobr check-env", description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="a Gymnasium id, module:EnvId, or a PettingZoo module path")
    p.add_argument("--env-kwargs", default="{}", help="JSON object of constructor keyword arguments")
    p.add_argument("--obs-keys", default=None, help="the Dict entries the policy sees (ppobr train --obs-keys)")
    p.add_argument("--policy", default=None, help="ppobr train --policy")
    p.add_argument("--net-arch", default=None, help="ppobr train --net-arch")
    p.add_argument("--marl", action=argparse.BooleanOptionalAction, default=None,
                   help="a PettingZoo env (default: detected from the name)")
    p.add_argument("--api-test", action=argparse.BooleanOptionalAction, default=True,
                   help="run the env library's own API checker after the build")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
    args = p.parse_args(list(argv))
    marl = is_multi_agent(args.env) if args.marl is None else args.marl
    lines, handle, family = _marl_lines(args) if marl else _gym_lines(args)
    rc = 0
    if args.api_test:
        try:
            if marl:
                from ppobr.marl.envs import check_parallel_api

                with contextlib.redirect_stdout(io.StringIO()):  # its own "Passed" line: ours says it
                    check_parallel_api(handle)
                lines.append("pettingzoo parallel_api_test: passed")
            else:
                lines += _gym_api(handle)
        except Exception as exc:  # noqa: BLE001 - the checker's verdict is the result, not a crash
            lines.append(f"API check FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            rc = 1
    lines.append("ok: the trainer builds this env" + ("" if rc == 0 else "; fix what the API check says"))
    if args.json:
        print(json.dumps({"env": args.env, "multi_agent": marl, "family": family, "lines": lines, "ok": rc == 0}))
    else:
        print("\n".join(lines))
    return rc
