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

__all__ = ["train_main", "parse_config"]


ALIASES = {"--checkpoint-interval": "--checkpoint-every"}
"""Old flag names that still work (the multi-agent CLI's names before both CLIs shared them)."""

SWITCHES = {"--fresh-env-per-episode": ["--fresh-env-per-episode", "True"],
            "--no-fresh-env-per-episode": ["--fresh-env-per-episode", "False"]}
"""On/off flags of fields a preset may also fill (``bool | None``, which tyro spells
``--flag {None,True,False}``): the ``--flag`` / ``--no-flag`` forms keep working."""


def parse_config(argv: Sequence[str]):
    from ppobr.config import cli_config
    from ppobr.marl.config import MARLConfig

    args: list[str] = []
    argv = list(argv)
    for k, a in enumerate(argv):
        given = k + 1 < len(argv) and argv[k + 1] in ("None", "True", "False")  # tyro's own form
        if a in SWITCHES and not given:
            args.extend(SWITCHES[a])
            continue
        flag, eq, val = a.partition("=")
        args.append(ALIASES.get(flag, flag) + eq + val)
    return cli_config(MARLConfig, args, prog="ppobr train-marl")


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
        "run_dir": cfg.run_dir,
    }
    print(json.dumps(summary), file=sys.stdout)
    return 0
