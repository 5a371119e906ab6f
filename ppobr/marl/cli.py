"""``ppobr train-marl``: the multi-agent trainer's command line (tyro over :class:`MARLConfig`).

    ppobr train-marl --env mpe2.simple_spread --schedule ppobr --per-agent \
        --algo mappo --total-timesteps 200000 --run-dir runs/spread --checkpoint-every 10

Bad input raises ValueError / ImportError / CheckpointError, which ``ppobr.cli`` turns into one
``error:`` line and exit status 2.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import replace

__all__ = ["train_main", "parse_config"]


SWITCHES = {"--fresh-env-per-episode": ["--fresh-env-per-episode", "True"],
            "--no-fresh-env-per-episode": ["--fresh-env-per-episode", "False"]}
"""On/off flags of fields a preset may also fill (``bool | None``, which tyro spells
``--flag {None,True,False}``): the ``--flag`` / ``--no-flag`` forms keep working."""


def parse_config(argv: Sequence[str]):
    from ppobr.config import auto_run_dir, cli_config
    from ppobr.marl.config import MARLConfig

    args: list[str] = []
    argv = list(argv)
    for k, a in enumerate(argv):
        given = k + 1 < len(argv) and argv[k + 1] in ("None", "True", "False")  # tyro's own form
        if a in SWITCHES and not given:
            args.extend(SWITCHES[a])
            continue
        args.append(a)
    cfg = cli_config(MARLConfig, args, prog="ppobr train-marl")
    if cfg.run_dir is None:
        cfg = replace(cfg, run_dir=auto_run_dir(cfg.env, cfg.schedule, cfg.objective, str(cfg.seed)))
    return cfg


def train_main(argv: Sequence[str]) -> int:
    from ppobr.marl.trainer import MARLTrainer

    cfg = parse_config(argv)
    trainer = MARLTrainer(cfg)
    try:
        rows = trainer.train()
    finally:
        trainer.close()
    last = next((r for r in reversed(rows) if r.get("episode_return_mean") is not None), None)
    summary = {
        "iterations": trainer.iteration,
        "global_step": trainer.global_step,
        "episode_return_mean": None if last is None else last["episode_return_mean"],
        "epsilon": {a: float(e) for a, e in zip(trainer.spec.agents, trainer.epsilons())},
        "run_dir": str(trainer.run.path),
    }
    print(json.dumps(summary), file=sys.stdout)
    return 0
