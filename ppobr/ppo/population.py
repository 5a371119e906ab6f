"""Many single-agent runs of one shape trained together in one process.

    pop = PPOPopulation([PPOConfig(env="Hopper-v5", seed=s, run_dir=f"runs/h/seed-{s}") for s in (1, 2, 3)])
    pop.train()

or ``ppobr train --env Hopper-v5 --seeds 1 2 3 --run-dir runs/h``. Each member is a full run of
its own (``RUN_DIR/seed-<N>/``: config.json, metrics.jsonl, TensorBoard, checkpoints) with its own
envs, RNG streams, normalisation statistics, schedule and counters; what the members share is
one stacked network and one batched Adam (:mod:`ppobr.learners`), so an update of K members
costs little more than an update of one. Members may differ in seed, schedule, learning rate
and budget; everything that sets a tensor shape or the update's settings is shared.

A member whose rollout or loss stops being finite stops with its last good checkpoint while
the others go on; :attr:`PPOPopulation.failed` says which and why.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppobr.config import auto_run_dir
from ppobr.devices import resolve_device
from ppobr.engine import update_members
from ppobr.errors import TrainingDivergedError
from ppobr.learners import StackedLearner
from ppobr.ppo.config import PPOConfig
from ppobr.ppo.networks import NumpyStackedPolicy, stackable
from ppobr.ppo.trainer import PPOTrainer
from ppobr.ppo.vecenv_async import default_context
from ppobr.schedules import EpsilonSchedule

__all__ = ["PPOPopulation", "ShardedPopulation", "member_configs", "population_processes", "train_population"]


# what members may differ in; everything else must be equal
MEMBER_FIELDS = ("seed", "seeds", "schedule", "run_dir", "learning_rate", "total_timesteps",
                 "resume", "progress", "tensorboard", "extensions", "checkpoint_every", "schedule_defaults")


def member_configs(cfg: PPOConfig) -> list[PPOConfig]:
    """``--seeds 1 2 3 --run-dir R``: one config per seed, each with run dir ``R/seed-<N>``."""
    if len(set(cfg.seeds)) != len(cfg.seeds):
        raise ValueError(f"--seeds {' '.join(map(str, cfg.seeds))} repeats a seed")
    root = cfg.run_dir
    if root is None:
        if cfg.resume:
            raise ValueError("--resume needs --run-dir (the population directory to continue)")
        root = auto_run_dir(cfg.env, cfg.schedule, cfg.objective, "seeds-" + "-".join(map(str, cfg.seeds)))
    return [replace(cfg, seed=s, seeds=(), run_dir=str(Path(root) / f"seed-{s}"), progress=False)
            for s in cfg.seeds]


class PPOPopulation:
    """K :class:`PPOTrainer` runs stepped in lockstep, their updates batched into one."""

    def __init__(self, configs: Sequence[PPOConfig],
                 schedules: Sequence[float | EpsilonSchedule | None] | None = None) -> None:
        if not configs:
            raise ValueError("a population needs at least one member config")
        schedules = list(schedules) if schedules is not None else [None] * len(configs)
        if len(schedules) != len(configs):
            raise ValueError(f"{len(schedules)} schedules for {len(configs)} members: give one per member")
        dirs = [c.run_dir for c in configs]
        if None in dirs or len(set(map(str, dirs))) != len(dirs):
            raise ValueError("every member needs its own run_dir")
        self.members: list[PPOTrainer] = []
        try:
            for cfg, sched in zip(configs, schedules):
                self.members.append(PPOTrainer(cfg, sched, _learner="deferred"))
            self._check_shared()
            first = self.members[0].cfg
            device = resolve_device(first.device, wants_accelerator=len(self.members) > 1)
            self.learner = StackedLearner([m.net for m in self.members], first.learning_rate, fast=first.fast_update,
                                          device=device, compile=first.compile)
            for k, m in enumerate(self.members):
                m.attach(self.learner, k)
            for m in self.members:
                m.start_run()
        except BaseException:
            self.close()
            raise
        self.failed: dict[int, str] = {}
        """Member index -> why it stopped early (its last good checkpoint is kept)."""

    def _check_shared(self) -> None:
        first = self.members[0]
        if not stackable(first.net):
            raise ValueError(f"{first.cfg.env}: populations need ppobr's tanh MLP on a flat Box observation "
                             f"(update_path fast or stacked); this network ({type(first.net).__name__}) trains one "
                             "run per process (drop --seeds, or run the seeds one after another)")
        base = {k: v for k, v in first.cfg.to_dict().items() if k not in MEMBER_FIELDS}
        for k, m in enumerate(self.members[1:], 1):
            other = {k2: v for k2, v in m.cfg.to_dict().items() if k2 not in MEMBER_FIELDS}
            diff = sorted(f for f in set(base) | set(other) if base.get(f) != other.get(f))
            if diff:
                raise ValueError(f"member {k} ({m.cfg.run_dir}) differs from member 0 in {', '.join(diff)}: "
                                 "the members of a population share every setting but the seed, the "
                                 "schedule, the learning rate and the budget")
            if type(m.objective) is not type(first.objective):
                raise ValueError("the members of a population share one objective")

    # ---- the loop ----------------------------------------------------------------------
    def step(self, stops: Sequence[int], until_step: int | None = None) -> list[dict[str, Any] | None]:
        """One iteration of every member still training: each collects its rollout and steps
        its schedule, then one batched update, then each logs. Returns each member's row."""
        ks = [k for k, m in enumerate(self.members) if k not in self.failed and not m.done(stops[k], until_step)]
        works: dict[int, Any] = {}
        if ks:
            rollouts, rollout_s = self._collect(ks)
            for k, rollout in rollouts.items():
                try:
                    works[k] = self.members[k].prepare(rollout, rollout_s)
                except TrainingDivergedError as exc:
                    self._fail(k, exc)
        rows: list[dict[str, Any] | None] = [None] * len(self.members)
        if not works:
            return rows
        first = next(iter(works.values())).batch
        # members not training this iteration get a stand-in batch and are masked out
        batch = {key: torch.stack([works[k].batch[key] if k in works else first[key]
                                   for k in range(len(self.members))]) for key in first}
        coef = torch.tensor([m.objective.coefficient(works[k].epsilon) if k in works else 0.0
                             for k, m in enumerate(self.members)])
        active = torch.tensor([k in works for k in range(len(self.members))])
        perms = [m.permutation if k in works else torch.arange for k, m in enumerate(self.members)]
        t = time.perf_counter()
        coef_high = self.members[0].coef_high([works.get(k) for k in range(len(self.members))])
        results = update_members(batch, self.learner, objective=self.members[0].objective, coef=coef,
                                 settings=self.members[0].loss_settings(), permutations=perms, active=active,
                                 coef_high=coef_high)
        share = (time.perf_counter() - t) / len(works)
        for k, work in works.items():
            try:
                rows[k] = self.members[k].finish(work, results[k], share)
            except TrainingDivergedError as exc:
                self._fail(k, exc)
        return rows

    def _collect(self, ks: list[int]):
        """Every member's rollout, stepped in lockstep: one policy call per env step for all."""
        members = [self.members[k] for k in ks]
        t0 = time.perf_counter()
        for m in members:
            m.anneal_learning_rate()
        policy = NumpyStackedPolicy([m.net for m in members])
        states = [m.rollout_begin() for m in members]
        ok = [True] * len(ks)
        # a diverging policy overflows numpy before its loss turns NaN: the trainer's checks
        # say so in one line (as a single run's collect does)
        with np.errstate(over="ignore", invalid="ignore"):
            for t in range(members[0].cfg.num_steps):
                outs = policy.step(np.stack([m.next_obs for m in members]), [m.rng for m in members])
                for j, m in enumerate(members):  # every member's envs start; async workers step at once
                    if ok[j]:
                        m.rollout_send(outs[j][0])
                for j, m in enumerate(members):
                    if not ok[j]:
                        continue
                    try:
                        m.rollout_step(states[j], t, *outs[j], sent=True)
                    except TrainingDivergedError as exc:
                        ok[j] = False
                        self._fail(ks[j], exc)
            last = policy.value(np.stack([m.next_obs for m in members]))
        rollouts = {k: m.rollout_end(states[j], last[j]) for j, (k, m) in enumerate(zip(ks, members)) if ok[j]}
        return rollouts, (time.perf_counter() - t0) / len(ks)

    def _fail(self, k: int, exc: TrainingDivergedError) -> None:
        self.failed[k] = str(exc)
        print(f"member {self.members[k].cfg.run_dir}: {exc}; the other members go on", flush=True)

    def train(self, until_step: int | None = None, max_iterations: int | None = None) -> list[list[dict[str, Any]]]:
        """Train every member to its budget (or ``until_step`` / ``max_iterations`` more
        iterations, as :meth:`PPOTrainer.train`); return each member's rows."""
        stops = [m.stop_iteration(max_iterations) for m in self.members]
        loggers = [m.open_logger() for m in self.members]
        rows: list[list[dict[str, Any]]] = [[] for _ in self.members]
        try:
            while True:
                got = self.step(stops, until_step)
                if all(r is None for r in got):
                    break
                for k, row in enumerate(got):
                    if row is not None:
                        rows[k].append(row)
                        self.members[k].record(loggers[k], row, stops[k], until_step)
        finally:
            for lg in loggers:
                if lg is not None:
                    lg.close()
        return rows

    def close(self) -> None:
        for m in self.members:
            m.close()


# ---------------------------------------------------------------------------- every core
def population_processes(configs: Sequence[PPOConfig]) -> int:
    """How many processes train these members: ``population_processes``, 0 meaning one per core
    (at most one per member)."""
    want = configs[0].population_processes
    return max(1, min(len(configs), want or (os.cpu_count() or 1)))


def _shard_main(configs: list[PPOConfig], conn: Any) -> None:
    """One shard's process: its members as one stacked population, to their budgets."""
    try:
        pop = PPOPopulation(configs)
        try:
            rows = pop.train()
        finally:
            pop.close()
        conn.send(("ok", rows, pop.failed))
    except BaseException as exc:  # the parent says which shard and why, in one line
        from ppobr.cli import user_errors

        conn.send(("user-error" if isinstance(exc, user_errors()) else "error", f"{type(exc).__name__}: {exc}", None))
    finally:
        conn.close()


class ShardedPopulation:
    """A population trained in several processes: member ``i`` goes to process ``i % P``, and
    each process trains its members as one :class:`PPOPopulation` with its envs stepped
    in-process (``vector_env`` auto resolves to sync). Members are independent runs, so a
    member's results do not depend on its shard (tested). On a machine with P cores this uses
    all of them, where one process steps its envs in workers only while it is not updating."""

    def __init__(self, configs: Sequence[PPOConfig], processes: int) -> None:
        if processes < 1:
            raise ValueError(f"processes={processes} must be >= 1")
        self.configs = [replace(c, vector_env="sync") if c.vector_env == "auto" else c for c in configs]
        self.processes = min(processes, len(self.configs))
        self.failed: dict[int, str] = {}

    def train(self) -> list[list[dict[str, Any]]]:
        # fork on Linux, as the async env workers: no re-import of the caller's script (spawn
        # would need an ``if __name__ == "__main__"`` guard in every script that trains)
        ctx = mp.get_context(default_context())
        shards = [list(range(i, len(self.configs), self.processes)) for i in range(self.processes)]
        procs, conns = [], []
        try:
            for idx in shards:
                parent, child = ctx.Pipe(duplex=False)
                p = ctx.Process(target=_shard_main, args=([self.configs[k] for k in idx], child), daemon=False)
                p.start()
                child.close()
                procs.append(p)
                conns.append(parent)
            rows: list[list[dict[str, Any]]] = [[] for _ in self.configs]
            errors, user = [], True
            for idx, conn, p in zip(shards, conns, procs):
                try:
                    status, got, failed = conn.recv()
                except EOFError:
                    p.join()
                    status, got, failed = "error", f"its process died (exit code {p.exitcode})", None
                if status != "ok":
                    errors.append(f"seeds {', '.join(str(self.configs[k].seed) for k in idx)}: {got}")
                    user = user and status == "user-error"
                    continue
                for j, k in enumerate(idx):
                    rows[k] = got[j]
                for j, why in failed.items():
                    self.failed[idx[j]] = why
            for p in procs:
                p.join()
        finally:
            for p in procs:
                if p.is_alive():
                    p.terminate()
        if errors:  # bad input (a directory that holds a run, a bad value) stays one clear line
            raise (ValueError if user else RuntimeError)("; ".join(errors))
        return rows


def train_population(configs: Sequence[PPOConfig]) -> tuple[list[list[dict[str, Any]]], dict[int, str]]:
    """Train the members to their budgets, in as many processes as :func:`population_processes`
    says; return each member's rows and the members that stopped early (index -> why)."""
    n = population_processes(configs)
    if n > 1:
        sharded = ShardedPopulation(configs, n)
        return sharded.train(), sharded.failed
    pop = PPOPopulation(configs)
    try:
        rows = pop.train()
    finally:
        pop.close()
    return rows, pop.failed
