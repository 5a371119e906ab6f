"""The ``ppobr`` command.

    ppobr train        [--env CartPole-v1 --schedule ppobr ...]   single-agent PPO (Gymnasium)
    ppobr train-marl   --env mpe2.simple_spread ...            multi-agent PPO (PettingZoo)
    ppobr evaluate     RUN_DIR [--episodes 10] [--video DIR]      mean +- std return as JSON
    ppobr plot         RUN_DIR [RUN_DIR ...] -o out.png           return and epsilon vs steps
    ppobr bench        ...                                        the benchmark suite
    ppobr compare      --env E [E ...] --schedules ppo ppobr ...  schedules over seeds: report.md
    ppobr check-env    ENV [--obs-keys K,...]                     what the trainer builds, or what to change
    ppobr tune         --env E --schedule S --trials N --storage URL --out DIR   Optuna search: best.json
    ppobr export       RUN_DIR DIR                                a self-contained policy folder (safetensors)

Bad input (unknown env, bad config, corrupt checkpoint, ...) prints one ``error:`` line and
exits with status 2; ``PPOBR_DEBUG=1`` shows the traceback instead.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

USAGE = __doc__.split("\n\n")[1]

# subcommand -> "module:function"; each function takes argv (without the subcommand).
COMMANDS: dict[str, str] = {
    "train": "ppobr.ppo.cli:train_main",
    "train-marl": "ppobr.marl.cli:train_main",
    "evaluate": "ppobr.cli:evaluate_main",
    "plot": "ppobr.plot:main",
    "bench": "ppobr.cli:bench_main",
    "compare": "ppobr.experiments.compare:compare_main",
    "tune": "ppobr.experiments.tune:tune_main",
    "export": "ppobr.export:export_main",
    "check-env": "ppobr.checkenv:check_env_main",
}

# run kind (config.json "kind") -> "module:function(run_dir, episodes, video, seed) -> dict"
EVALUATORS: dict[str, str] = {
    "ppo": "ppobr.ppo.evaluate:evaluate_run",
    "marl": "ppobr.marl.evaluate:evaluate_run",
}


class UsageError(ValueError):
    """Bad command-line input."""


def bench_main(argv: Sequence[str]) -> int:
    """``ppobr bench ...``: ``python -m benchmarks ...`` in a ppobr checkout. The benchmark
    suite is a tool of the repository, not part of the installed package, so it runs as a
    separate process from the checkout's root (the library never imports it)."""
    import subprocess

    if not (Path.cwd() / "benchmarks" / "__main__.py").is_file():
        raise UsageError("ppobr bench runs the benchmark suite of a ppobr checkout, which the package "
                         "does not install: run it from the repository's root (or python -m benchmarks there)")
    return subprocess.call([sys.executable, "-m", "benchmarks", *argv])


def _resolve(target: str) -> Callable:
    mod, _, fn = target.partition(":")
    return getattr(importlib.import_module(mod), fn)


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad input, not a bug: shown as one line, exit 2."""
    from ppobr.checkpoint import CheckpointError
    from ppobr.errors import TrainingDivergedError

    errs: list[type[BaseException]] = [ValueError, FileNotFoundError, FileExistsError,
                                       CheckpointError, TrainingDivergedError, ImportError,
                                       NotADirectoryError]
    try:
        from gymnasium.error import Error as GymError

        errs.append(GymError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


def evaluate_main(argv: Sequence[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="ppobr evaluate", description="Evaluate a trained run.")
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--video", default=None, help="directory to write episode videos to")
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=True,
                   help="act with the distribution's mode (default) or sample")
    p.add_argument("--device", default="auto",
                   help="auto (the CPU: one step at a time), cpu, cuda, cuda:N or mps; any run loads on any device")
    p.add_argument("--track", action="store_true",
                   help="log the returns (and --video's episodes) to the run's W&B run (docs/tracking.md)")
    args = p.parse_args(list(argv))
    if args.episodes < 1:
        raise UsageError(f"--episodes={args.episodes} must be >= 1")
    from ppobr.runlog import RunDir

    if (Path(args.run_dir) / "population.json").is_file() and not (Path(args.run_dir) / "config.json").exists():
        members = sorted(p.name for p in Path(args.run_dir).glob("seed-*"))
        raise UsageError(f"{args.run_dir} is a population of {len(members)} runs; evaluate one member, "
                         f"e.g. ppobr evaluate {Path(args.run_dir) / (members[0] if members else 'seed-N')}")
    run = RunDir(args.run_dir)
    config = run.read_config()
    kind = config.get("kind", "ppo")
    if kind not in EVALUATORS:
        raise UsageError(f"{args.run_dir}: unknown run kind {kind!r}")
    if args.track:
        from ppobr.tracking import import_wandb

        import_wandb()  # before the episodes: a missing wandb is one line
    result = _resolve(EVALUATORS[kind])(args.run_dir, episodes=args.episodes, video=args.video,
                                        seed=args.seed, deterministic=args.deterministic, device=args.device)
    print(json.dumps(result))
    if args.track:
        from ppobr.runlog import read_metrics
        from ppobr.tracking import log_evaluation

        rows = read_metrics(run.metrics_path)
        log_evaluation(run.path, config, int(rows[-1].get("global_step", 0)) if rows else 0, result, args.video)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: ppobr COMMAND ...\n\n" + USAGE)
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd in ("--version", "version"):
        from ppobr import __version__

        print(__version__)
        return 0
    if cmd not in COMMANDS:
        import difflib

        close = difflib.get_close_matches(cmd, COMMANDS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        print(f"error: unknown command {cmd!r}{hint}; choose one of {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    try:
        rc = _resolve(COMMANDS[cmd])(rest)
    except KeyboardInterrupt:
        print("interrupted; the last checkpoint is kept (continue with --resume)", file=sys.stderr)
        return 130
    except user_errors() as exc:
        if os.environ.get("PPOBR_DEBUG"):
            raise
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
