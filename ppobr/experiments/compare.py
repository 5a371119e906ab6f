"""``ppobr compare``: does an adaptive clip help on *your* task?

    ppobr compare --env CartPole-v1 Acrobot-v1 --schedules ppo ppobr kl-target --seeds 10 \\
        --total-timesteps 200000 --out runs/compare [--jobs N | --backend ray --address ...] \\
        [any other ppobr train flag, passed to every run]

Every (env, schedule, seed) trains as an ordinary ``ppobr train`` run (``ppobr train-marl``
with ``--marl``), through the same fan-out as the benchmark suite
(:func:`ppobr.experiments.runner.run_specs`: populations of runs that share their shapes, on
every core, or on a Ray cluster). ``DIR/report.md`` then compares each schedule with the first
(:mod:`ppobr.experiments.compare_report`).

Seeds are 1 ... N (``--seeds N``), or N fresh ones from ``--seed-start S`` on (S ... S + N - 1),
for re-running tuned configs on seeds their trials never saw (``benchmarks/tuning.py``).

Run again, it resumes: finished runs are skipped, a checkpointed one continues. Run again with
more seeds, envs or schedules, it trains only what is new. The settings every run shares (the
trainer, the budget, the passed-through flags) are recorded in ``DIR/compare.json``, and a
directory that holds other settings is refused: its runs would not compare. Everything is
checked before anything starts (each schedule parses and builds, each env builds, the flags
are ones the trainer takes), and bad input is one ``error:`` line.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

__all__ = ["add_compare_parser", "compare_main", "run_compare", "CompareTask", "CompareMethod", "CompareRun"]

DEFAULT_SCHEDULES = ("ppo", "ppobr")
ALIASES = {"ppo": "constant"}
"""``ppo`` is PPO's constant clip (``constant``: eps0, 0.2 by default)."""
OWN_FLAGS = {"--schedule": "--schedules S [S ...]", "--seed": "--seeds N", "--seeds": "--seeds N",
             "--run-dir": "--out DIR", "--resume": "running the same command again",
             "--env-fn": "--env (an id, or module:EnvId)"}
"""Flags of ``ppobr train`` that compare sets per run: passing one through is refused, with the
compare flag that does its job."""
SETTINGS_FILE = "compare.json"


@dataclass(frozen=True)
class CompareTask:
    name: str
    """File-safe form of ``env`` (summaries and run directories are named by it)."""
    kind: str
    """gym (``ppobr train``) or marl (``ppobr train-marl``)."""
    env: str


@dataclass(frozen=True)
class CompareMethod:
    name: str
    """File-safe form of ``spec``."""
    spec: str
    """As the user wrote it (``ppo``, ``ppobr:lambda1=0.7``)."""

    @property
    def schedule(self) -> str:
        """What ``ppobr train --schedule`` gets."""
        return ALIASES.get(self.spec, self.spec)


@dataclass(frozen=True)
class CompareRun:
    """One (env, schedule, seed): what :func:`~ppobr.experiments.runner.run_specs` runs."""

    task: CompareTask
    method: CompareMethod
    seed: int
    total_timesteps: int | None
    passthrough: tuple[str, ...]
    tracking: tuple[str, ...] = ()
    """``--track`` and its W&B flags: passed to every run, but no setting (they change no result)."""
    suite: ClassVar[str] = "compare"
    scale: ClassVar[str] = "compare"

    @property
    def run_id(self) -> str:
        return f"{self.task.name}/{self.method.name}/seed{self.seed}"

    def command(self, run_dir: str) -> list[str]:
        trainer = "train" if self.task.kind == "gym" else "train-marl"
        budget = ["--total-timesteps", str(self.total_timesteps)] if self.total_timesteps else []
        return ["ppobr", trainer, "--env", self.task.env, "--schedule", self.method.schedule, *budget,
                "--seed", str(self.seed), "--run-dir", run_dir, "--no-progress", *self.passthrough,
                *self.tracking]

    def to_dict(self) -> dict[str, Any]:
        return {"suite": self.suite, "scale": self.scale, "task": self.task.name, "task_kind": self.task.kind,
                "env": self.task.env, "method": self.method.name, "schedule": self.method.spec,
                "seed": self.seed}


class _OneLineParser(argparse.ArgumentParser):
    """argparse's errors as a ValueError, which ``ppobr``'s entry point prints as one line."""

    def error(self, message: str):  # type: ignore[override]
        raise ValueError(f"ppobr compare: {message}")


def _fill_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--env", nargs="+", required=True, metavar="ENV",
                   help="Gymnasium ids or module:EnvId (with --marl: PettingZoo Parallel env paths)")
    p.add_argument("--schedules", nargs="+", default=list(DEFAULT_SCHEDULES), metavar="S",
                   help="what ppobr train --schedule takes (ppobr:lambda1=0.7, kl-target, 0.3, ...), plus ppo "
                        "(the constant 0.2); the first is the baseline (default: ppo ppobr)")
    p.add_argument("--seeds", type=int, default=5, help="seeds per (env, schedule): 1 ... N (default 5)")
    p.add_argument("--seed-start", type=int, default=1, metavar="S",
                   help="the first seed: --seeds N runs seeds S ... S + N - 1 (default 1); fresh seeds, e.g. for "
                        "re-running a tuned config on seeds its trials did not use")
    p.add_argument("--total-timesteps", type=int, default=None,
                   help="env steps per run (default: the env family's preset)")
    p.add_argument("--out", required=True, metavar="DIR", help="results directory: runs, summaries, report.md")
    p.add_argument("--jobs", type=int, default=None, help="processes at a time (default: every core)")
    p.add_argument("--population", type=int, default=10,
                   help="at most this many runs of one env per process, trained as a population (1: alone)")
    p.add_argument("--backend", default="local", choices=["local", "ray"])
    p.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per process before its runs count as crashed")
    p.add_argument("--retry-crashed", action="store_true", help="run crashed runs again")
    p.add_argument("--marl", action="store_true", help="multi-agent: every run is ppobr train-marl")
    p.add_argument("--track", action="store_true",
                   help="log every run to Weights & Biases (pip install 'ppobr[track]'; docs/tracking.md)")
    p.add_argument("--wandb-project", default=None, help="with --track: the W&B project (default: ppobr)")
    p.add_argument("--wandb-entity", default=None, help="with --track: the W&B entity (team or user)")
    p.add_argument("--run-name", default=None,
                   help="with --track: W&B names each run <run-name>__<env>__<schedule>__seed<N>")
    return p


def _tracking(args: argparse.Namespace) -> tuple[str, ...]:
    """The W&B flags every run gets (``--track`` first refuses a missing wandb, in one line)."""
    named = (("--wandb-project", args.wandb_project), ("--wandb-entity", args.wandb_entity),
             ("--run-name", args.run_name))
    if not args.track:
        return ()
    from ppobr.tracking import import_wandb

    import_wandb()
    return ("--track", *[a for flag, v in named if v is not None for a in (flag, v)])


def add_compare_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``compare`` to an argparse ``add_subparsers()`` object (its handler: :func:`run_compare`,
    with the unknown arguments of ``parse_known_args`` as the passed-through flags)."""
    p = _fill_parser(subparsers.add_parser("compare", help="compare clip schedules over seeds on your envs",
                                           allow_abbrev=False))
    p.set_defaults(handler=run_compare)
    return p


def compare_main(argv: Sequence[str]) -> int:
    """``ppobr compare ...``."""
    p = _fill_parser(_OneLineParser(prog="ppobr compare", allow_abbrev=False,
                                    description="Train each schedule on every env and seed, then test each "
                                                "against the first: DIR/report.md (docs/compare.md).",
                                    epilog="Any other ppobr train (or train-marl) flag passes to every run."))
    args, passthrough = p.parse_known_args(list(argv))
    return run_compare(args, passthrough)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "_"


def _named(values: Sequence[str], what: str, flag: str) -> list[tuple[str, str]]:
    """(file-safe name, value) of each, refusing repeats and two values with one name."""
    seen: dict[str, str] = {}
    for v in values:
        name = _slug(v)
        if name in seen:
            same = "is given twice" if seen[name] == v else f"and {seen[name]!r} share the file name {name!r}"
            raise ValueError(f"{flag}: {what} {v!r} {same}; give each once")
        seen[name] = v
    return list(seen.items())


def _check_numbers(args: argparse.Namespace) -> None:
    if args.seeds < 2:
        raise ValueError(f"--seeds {args.seeds}: a comparison needs at least 2 seeds per schedule (and 4 for a "
                         "Mann-Whitney test to reach p < 0.05 at all); use --seeds 5 or more")
    if getattr(args, "seed_start", 1) < 0:
        raise ValueError(f"--seed-start {args.seed_start} must be 0 or more")
    for flag, v in (("--jobs", args.jobs), ("--population", args.population), ("--total-timesteps",
                                                                               args.total_timesteps)):
        if v is not None and v < 1:
            raise ValueError(f"{flag} {v} must be 1 or more")
    if len(args.schedules) < 2:
        raise ValueError(f"--schedules {' '.join(args.schedules)}: name at least two schedules to compare "
                         "(the first is the baseline), e.g. --schedules ppo ppobr")
    if args.address and args.backend != "ray":
        raise ValueError("--address is a Ray cluster's; add --backend ray")


def _check_passthrough(passthrough: Sequence[str]) -> None:
    for a in passthrough:
        flag = a.split("=", 1)[0]
        if flag in OWN_FLAGS:
            raise ValueError(f"{flag} is set by ppobr compare for each run; use {OWN_FLAGS[flag]}")
        if a.startswith("-") and not a.startswith("--") and not _is_number(a):
            raise ValueError(f"unknown argument {a!r}: ppobr train takes long flags (--name value)")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_config(cls: type, argv: list[str], prog: str):
    """``cli_config``, with tyro's boxed usage error turned into one line."""
    from ppobr.config import cli_config

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return cli_config(cls, argv, prog=prog)
    except SystemExit:
        # tyro draws a box (Unicode or ASCII): its title line, then the message
        said = [s for ln in err.getvalue().splitlines() if (s := ln.strip(" │╭╮╰╯─-|+=_"))]
        head = said[1] if len(said) > 1 else (said[0] if said else "bad arguments")
        raise ValueError(f"{prog} does not take these flags: {head} (see {prog} --help)") from None


def _check_gym(env: str, schedules: list[CompareMethod], common: list[str]) -> None:
    from ppobr.ppo import PPOConfig
    from ppobr.ppo.trainer import resolve_config

    family = None
    for m in schedules:
        cfg = _parse_config(PPOConfig, ["--env", env, "--schedule", m.schedule, *common], "ppobr train")
        if family is None:  # builds the env once: its spaces choose the preset
            family = resolve_config(cfg).preset
        resolved = cfg.resolved(family)
        if not resolved.uses_kl_penalty:
            resolved.build_schedule()


def _check_marl(env: str, schedules: list[CompareMethod], common: list[str]) -> None:
    from ppobr.marl.config import MARLConfig
    from ppobr.marl.envs import load_env_factory, resolve_env_path

    built = False
    for m in schedules:
        cfg = _parse_config(MARLConfig, ["--env", env, "--schedule", m.schedule, *common], "ppobr train-marl")
        cfg = replace(cfg, env=resolve_env_path(cfg.env)).resolved()
        if not built:
            load_env_factory(cfg.env, cfg.env_kwargs_dict())().close()
            built = True
        if cfg.objective != "kl":
            cfg.build_schedule()


def check_inputs(tasks: list[CompareTask], methods: list[CompareMethod], total_timesteps: int | None,
                 passthrough: Sequence[str]) -> None:
    """Every (env, schedule) parses, validates and builds as a run would, before any run starts;
    the first failure is a ValueError that names the env and the schedule."""
    from ppobr.cli import user_errors

    common = (["--total-timesteps", str(total_timesteps)] if total_timesteps else []) + list(passthrough)
    for t in tasks:
        check = _check_gym if t.kind == "gym" else _check_marl
        try:
            check(t.env, methods, common)
        except ValueError as exc:
            if "does not take these flags" in str(exc):
                raise
            msg = _first_line(exc)
            raise ValueError(msg if t.env in msg else f"--env {t.env}: {msg}") from None
        except user_errors() as exc:
            raise ValueError(f"--env {t.env} does not build: {_first_line(exc)}") from None
        except Exception as exc:  # an env's own constructor can raise anything
            raise ValueError(f"--env {t.env} does not build: {type(exc).__name__}: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _settings(args: argparse.Namespace, passthrough: Sequence[str]) -> dict[str, Any]:
    return {"trainer": "train-marl" if args.marl else "train", "total_timesteps": args.total_timesteps,
            "passthrough": list(passthrough)}


def _check_settings(out: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """``out``'s recorded settings must be these (a new directory takes them)."""
    path = out / SETTINGS_FILE
    if not path.is_file():
        if (out / "suite.json").is_file():
            raise ValueError(f"{out} holds another experiment (a suite.json but no {SETTINGS_FILE}); "
                             "use another --out")
        return {**settings, "envs": [], "schedules": []}
    old = json.loads(path.read_text())
    for key, flag in (("trainer", "--marl"), ("total_timesteps", "--total-timesteps"),
                      ("passthrough", "the passed-through flags")):
        if old.get(key) != settings[key]:
            raise ValueError(f"{out} holds a comparison run with {key} {old.get(key)!r}, not {settings[key]!r} "
                             f"({flag}); its runs would not compare with these: use another --out or the same "
                             "settings")
    return old


def run_compare(args: argparse.Namespace, passthrough: Sequence[str]) -> int:
    """Check everything, run what is not finished, write the report. 0: every run finished."""
    from ppobr.experiments.compare_report import build_compare_report
    from ppobr.experiments.runner import run_specs

    passthrough = list(passthrough)
    _check_numbers(args)
    _check_passthrough(passthrough)
    tracking = _tracking(args)
    kind = "marl" if args.marl else "gym"
    tasks = [CompareTask(name, kind, env) for name, env in _named(args.env, "env", "--env")]
    methods = [CompareMethod(name, spec) for name, spec in _named(args.schedules, "schedule", "--schedules")]
    out = Path(args.out)
    settings = _check_settings(out, _settings(args, passthrough))
    check_inputs(tasks, methods, args.total_timesteps, passthrough)
    first = getattr(args, "seed_start", 1)  # a Namespace of an older parser has no --seed-start
    seeds = list(range(first, first + args.seeds))
    runs = [CompareRun(t, m, seed, args.total_timesteps, tuple(passthrough), tracking)
            for t in tasks for m in methods for seed in seeds]
    out.mkdir(parents=True, exist_ok=True)
    settings["envs"] = list(dict.fromkeys([*settings["envs"], *args.env]))
    settings["schedules"] = list(dict.fromkeys([*settings["schedules"], *args.schedules]))
    (out / SETTINGS_FILE).write_text(json.dumps(settings, indent=2) + "\n")
    try:
        summaries = run_specs(runs, out, jobs=args.jobs or os.cpu_count() or 1, backend=args.backend,
                              address=args.address, timeout=args.timeout, retry_crashed=args.retry_crashed,
                              population=args.population)
    except KeyboardInterrupt:
        print(f"interrupted; run the same command again to go on: finished runs are skipped, the others "
              f"continue from their last checkpoint ({out})", file=sys.stderr)
        return 130
    report = build_compare_report(out, [t.name for t in tasks], [(m.name, m.spec) for m in methods], seeds)
    wanted = {r.run_id for r in runs}
    crashed = [s for s in summaries if f"{s['task']}/{s['method']}/seed{s['seed']}" in wanted
               and s["status"] != "ok"]
    print(f"{len(runs) - len(crashed)} runs ok, {len(crashed)} crashed; report: {report}")
    return 1 if crashed else 0
