"""Cost of one schedule ``update()`` next to one PPO minibatch step.

    python -m benchmarks.schedule_overhead

Prints a table (median of several repetitions). Target: ``update()`` under 50 us.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from ppobr.losses import clipped_surrogate, value_loss
from ppobr.schedules import SCHEDULES, TrainingSignals, make_schedule


def time_schedule(name: str, n: int) -> float:
    sched = make_schedule(name)
    sigs = [TrainingSignals(i, i / n, 0.5 + 0.1 * math.sin(i), math.log(2),
                            episode_returns=(float(i % 50), float(i % 7))) for i in range(n)]
    t0 = time.perf_counter()
    for s in sigs:
        sched.update(s)
    return (time.perf_counter() - t0) / n


def time_minibatch(n: int, batch: int = 64, obs_dim: int = 11, act_dim: int = 3) -> float:
    """One PPO minibatch step of CleanRL's MuJoCo setup: 64-64 tanh actor and critic, Adam."""
    torch.manual_seed(0)

    def mlp(out):
        return torch.nn.Sequential(torch.nn.Linear(obs_dim, 64), torch.nn.Tanh(),
                                   torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, out))

    actor, critic = mlp(act_dim), mlp(1)
    logstd = torch.nn.Parameter(torch.zeros(act_dim))
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters(), logstd], lr=3e-4, eps=1e-5)
    obs, act = torch.randn(batch, obs_dim), torch.randn(batch, act_dim)
    old_lp, adv, ret = torch.randn(batch), torch.randn(batch), torch.randn(batch)
    t0 = time.perf_counter()
    for _ in range(n):
        dist = torch.distributions.Normal(actor(obs), logstd.exp())
        lp = dist.log_prob(act).sum(-1)
        loss = clipped_surrogate(lp, old_lp, adv, 0.2).loss + 0.5 * value_loss(critic(obs).squeeze(-1), ret)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(opt.param_groups[0]["params"], 0.5)
        opt.step()
    return (time.perf_counter() - t0) / n


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--minibatches", type=int, default=300)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    mb = statistics.median(time_minibatch(args.minibatches) for _ in range(args.repeats))
    print(f"{'what':<38} {'median us':>10} {'vs minibatch':>13}")
    print(f"{'PPO minibatch step (64-64 MLP, b=64)':<38} {mb * 1e6:>10.1f} {1.0:>13.4f}")
    for name in sorted(SCHEDULES):
        t = statistics.median(time_schedule(name, args.updates) for _ in range(args.repeats))
        print(f"{'schedule update(): ' + name:<38} {t * 1e6:>10.2f} {t / mb:>13.4f}")
    print("(one update() per PPO iteration; CleanRL's MuJoCo setup runs 320 minibatch steps per iteration)")


if __name__ == "__main__":
    main()
