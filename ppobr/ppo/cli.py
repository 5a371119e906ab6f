"""``ppobr train``: the single-agent trainer's command line, generated from :class:`PPOConfig`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from ppobr.config import auto_run_dir, cli_config
from ppobr.ppo.config import PPOConfig
from ppobr.ppo.envs import split_env


def train_main(argv: Sequence[str]) -> int:
    config = cli_config(PPOConfig, argv, prog="ppobr train",
                        description="Train PPO / PPO-BR on a Gymnasium environment.")
    if config.seeds:
        return _train_population(config)
    if config.run_dir is None:
        # the directory is named by the env's id (no module: a colon is no file name on Windows)
        # or the factory's function name
        label = config.env_fn.rpartition(":")[2] if config.env_fn else split_env(config.env)[1]
        config = replace(config, run_dir=auto_run_dir(label, config.schedule, config.objective, str(config.seed)))
    from ppobr.ppo.trainer import PPOTrainer

    trainer = PPOTrainer(config)
    try:
        rows = trainer.train()
    finally:
        trainer.close()
    last = [r["episode_return_last100"] for r in rows if r.get("episode_return_last100") is not None]
    ret = f"{last[-1]:.1f}" if last else "n/a"
    print(f"done: {trainer.global_step} steps, mean return of the last 100 episodes {ret}; "
          f"run directory {trainer.run.path}")
    return 0


def _train_population(config: PPOConfig) -> int:
    import json
    from pathlib import Path

    from ppobr.ppo.population import member_configs, train_population
    from ppobr.runlog import POPULATION_FILE

    configs = member_configs(config)
    root = Path(configs[0].run_dir).parent
    record = {"kind": "ppo-population", "seeds": list(config.seeds),
              "members": [Path(c.run_dir).name for c in configs]}
    pop_file = root / POPULATION_FILE
    if config.resume:
        if not pop_file.is_file():
            raise FileNotFoundError(f"cannot resume: {root} is not a population directory (no {POPULATION_FILE})")
        old = json.loads(pop_file.read_text())
        if old.get("seeds") != list(config.seeds):
            raise ValueError(f"{root} holds seeds {old.get('seeds')}; resume it with --seeds "
                             f"{' '.join(map(str, old.get('seeds') or []))}")
    if not config.resume:
        root.mkdir(parents=True, exist_ok=True)
        pop_file.write_text(json.dumps(record, indent=2) + "\n")
    rows, failed = train_population(configs)
    for k, (c, r) in enumerate(zip(configs, rows)):
        last = [x["episode_return_last100"] for x in r if x.get("episode_return_last100") is not None]
        state = f"stopped: {failed[k]}" if k in failed else \
            f"mean return of the last 100 episodes {last[-1]:.1f}" if last else "no episode finished"
        steps = r[-1]["global_step"] if r else "no new"
        print(f"seed {c.seed}: {steps} steps, {state}")
    print(f"done: {len(configs)} runs in {root}")
    return 1 if failed else 0
