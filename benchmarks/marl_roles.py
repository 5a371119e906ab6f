"""Do per-agent thresholds really diverge when agents are in different learning phases?

Two runs with one policy and one PPO-BR schedule per agent (``--no-share-parameters
--per-agent``), and a plot of every ``epsilon/<agent>`` and normalised ``entropy/<agent>``:

* ``knights_archers_zombies_v11``: archers (shoot from afar, 6 actions) and knights (melee);
  agents die mid-episode;
* ``ppobr.marl.toy`` with cues of 2, 6 and 16 classes: three agents whose tasks differ only in
  difficulty, so they become confident at different times.

    python -m benchmarks.marl_roles --kaz-steps 100000 --toy-steps 30000 [--out PATH]

It prints each env's summary; ``--out PATH`` writes the record (``benchmarks.records``: one row per
env) to PATH.json, a table to PATH.md and the figure to PATH.png. The committed
benchmarks/results/marl/per_agent_epsilon.{json,png} were written before the record format.
"""

from __future__ import annotations

import argparse
import json
import math

from benchmarks.records import add_out_argument, make_record, write_record


def run(env: str, env_kwargs: dict, steps: int, seed: int, **kw) -> tuple[list[dict], tuple[str, ...], list]:
    from ppobr.marl import MARLConfig, MARLTrainer

    cfg = MARLConfig(env=env, env_kwargs=json.dumps(env_kwargs), total_timesteps=steps, seed=seed,
                     share_parameters=False, per_agent=True, schedule="ppobr", progress=False,
                     tensorboard=False, **kw)
    tr = MARLTrainer(cfg)
    rows = tr.train()
    tr.close()
    max_ent = [tr.spec.max_entropy(i) for i in range(tr.spec.num_agents)]
    return rows, tr.spec.agents, max_ent


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.marl_roles")
    p.add_argument("--kaz-steps", type=int, default=100_000)
    p.add_argument("--toy-steps", type=int, default=30_000)
    p.add_argument("--seed", type=int, default=1)
    add_out_argument(p)
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    experiments = [
        ("knights_archers_zombies_v11 (IPPO, separate policies)",
         "pettingzoo.butterfly.knights_archers_zombies", {}, args.kaz_steps,
         dict(num_envs=8, num_steps=128, learning_rate=3e-4, gamma=0.99)),
        ("toy cue env, 2 / 6 / 16 classes (IPPO, separate policies)",
         "ppobr.marl.toy", {"n_actions": [2, 6, 16], "max_cycles": 25}, args.toy_steps,
         dict(num_envs=8, num_steps=64, learning_rate=1e-3, ent_coef=0.0)),
    ]
    fig, axes = plt.subplots(2, len(experiments), figsize=(6.5 * len(experiments), 7), sharex="col")
    summary = {}
    for col, (title, env, kwargs, steps, kw) in enumerate(experiments):
        rows, agents, max_ent = run(env, kwargs, steps, args.seed, **kw)
        x = [r["global_step"] for r in rows]
        for i, a in enumerate(agents):
            axes[0, col].plot(x, [r[f"epsilon/{a}"] for r in rows], label=a)
            ent = [r[f"entropy/{a}"] for r in rows]
            axes[1, col].plot(x, [math.nan if e is None else e / max_ent[i] for e in ent], label=a)
        axes[0, col].set_title(title, fontsize=10)
        axes[0, col].set_ylabel("epsilon (per-agent PPO-BR)")
        axes[1, col].set_ylabel("entropy / log(n actions)")
        axes[1, col].set_xlabel("env steps")
        axes[0, col].legend(fontsize=8)
        last = rows[-10:]
        summary[env] = {
            "env_kwargs": kwargs, "steps": steps, "seed": args.seed,
            "epsilon_last10_mean": {a: sum(r[f"epsilon/{a}"] for r in last) / len(last) for a in agents},
            "epsilon_range_over_agents_last10": max(
                max(r[f"epsilon/{a}"] for a in agents) - min(r[f"epsilon/{a}"] for a in agents) for r in last),
            "normalised_entropy_last": {a: (rows[-1][f"entropy/{a}"] or math.nan) / max_ent[i]
                                        for i, a in enumerate(agents)},
            "episode_return_last10": {a: _mean([r[f"episode_return_mean/{a}"] for r in last]) for a in agents},
        }
        print(env, json.dumps(summary[env], indent=1), flush=True)
    fig.tight_layout()
    if not args.out:
        return
    rows = [{"env": env, **values} for env, values in summary.items()]
    table = ["| env | steps | epsilon range over agents (last 10 iterations) |", "|---|---|---|"]
    table += [f"| {r['env']} | {r['steps']} | {r['epsilon_range_over_agents_last10']:.3f} |" for r in rows]
    js, _ = write_record(args.out, make_record("marl_roles", rows), "\n".join(table))
    fig.savefig(js.with_suffix(".png"), dpi=110)


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


if __name__ == "__main__":
    main()
