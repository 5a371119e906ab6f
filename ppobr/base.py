"""The base trainer: one run lifecycle, one iteration skeleton, one checkpoint schema.

Both trainers (``ppobr.ppo`` for Gymnasium, ``ppobr.marl`` for PettingZoo) own only their
rollout collection and batch layout. :class:`BaseTrainer` owns the rest, once:

* the run lifecycle: :meth:`~BaseTrainer.open_run` (before anything is built: refuse a
  directory that holds a run unless ``resume``; check that a resumption has a checkpoint;
  extend a finished run whose budget was raised) and :meth:`~BaseTrainer.start_run` (the last
  step of construction: restore the checkpoint, write ``config.json``). ``run_dir=None`` means a
  run without files, in both trainers;
* the iteration skeleton :meth:`~BaseTrainer.iteration_step`: ``prepare`` (collect, the
  signals -> threshold step, the batch) -> ``update`` (the epochs) -> ``finish`` (KL-PPO's
  step, the counters, the metrics row);
* the run loop with its checkpoint cadence, and the checkpoint schema with exact resume.
"""

from __future__ import annotations

import os
import time
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from ppobr.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    numpy_rng_from_json,
    numpy_rng_to_json,
    rng_state,
    save_checkpoint,
    set_rng_state,
    upgrade_checkpoint,
)
from ppobr.config import RESUME_EXTENDABLE, RESUME_IGNORED
from ppobr.errors import TrainingDivergedError
from ppobr.objectives import Objective, batch_kl
from ppobr.runlog import MetricsLogger, RunDir, RunExistsError
from ppobr.schedules import EpsilonSchedule, TrainingSignals, checked_update, schedule_diagnostics, schedule_from_state

__all__ = ["BaseTrainer", "extend_if_asked"]


class BaseTrainer:
    """The run loop, the threshold step, checkpoints and resume, shared by both trainers.

    A subclass, in ``__init__``: sets ``cfg`` and calls :meth:`open_run` before it builds
    anything; sets ``model``, ``optimizer``, ``objective``, ``schedules`` (one per threshold),
    ``np_rng`` (its numpy Generator) and calls :meth:`_init_counters`; ends with
    :meth:`start_run`. It implements :meth:`prepare`, :meth:`update` and :meth:`finish` (one
    iteration), :meth:`_extra_state` / :meth:`_load_extra_state` (what only it has: normalisers,
    env replay state) and :meth:`close`.
    """

    resume_ignored: ClassVar[tuple[str, ...]] = RESUME_IGNORED
    """Config fields that may differ between a run and its resumption."""

    kind: ClassVar[str] = ""
    cfg: Any
    run: RunDir | None
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    objective: Objective
    schedules: list[EpsilonSchedule]
    np_rng: np.random.Generator

    def _init_counters(self) -> None:
        self.iteration = 0
        self.global_step = 0
        self.total_episodes = 0
        self.elapsed = 0.0  # wall seconds of earlier sessions of this run (resume)
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.last_diag: dict[str, float | None] = {}

    # ---- the run lifecycle ----------------------------------------------------------
    def open_run(self) -> None:
        """Before anything is built or written: the run directory (None: a run without files),
        refused if it holds a run and ``resume`` is off (nothing is touched); with ``resume``, it
        must hold a checkpoint, and a raised budget extends the run (:func:`extend_if_asked`)."""
        cfg = self.cfg
        self.run = RunDir(cfg.run_dir) if cfg.run_dir else None
        if self.run is None:
            if cfg.resume:
                raise ValueError("--resume needs --run-dir (the run directory to continue)")
            return
        if cfg.resume:
            if not self.run.latest_checkpoint.is_file():
                raise CheckpointError(f"cannot resume: {self.run.latest_checkpoint} does not exist")
            self.cfg = extend_if_asked(self.run, cfg)
        elif self.run.holds_run():
            raise RunExistsError(
                f"{self.run.path} already holds a run; pass --resume to continue it, or a new "
                "--run-dir (or delete the directory) to start over")

    def start_run(self) -> None:
        """The last step of construction: on resume, check the config against the run's and
        restore its checkpoint; then write ``config.json``."""
        if self.run is None:
            return
        if self.cfg.resume:
            self.run.check_resume_config(self.config_record(), ignore=self.resume_ignored + RESUME_EXTENDABLE)
            self.load_for_resume(self.run.latest_checkpoint)
        self.run.write_config(self.config_record())

    # ---- one iteration: the skeleton, filled in by each trainer -----------------------
    def iteration_step(self) -> dict[str, Any]:
        """One PPO iteration: :meth:`prepare` (rollout, threshold step, batch), :meth:`update`
        (the epochs), :meth:`finish` (the KL-PPO step, counters, the metrics row)."""
        work = self.prepare()
        t = time.perf_counter()
        res = self.update(work)
        return self.finish(work, res, time.perf_counter() - t)

    def prepare(self) -> Any:
        raise NotImplementedError

    def update(self, work: Any) -> Any:
        raise NotImplementedError

    def finish(self, work: Any, res: Any, update_s: float) -> dict[str, Any]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    # ---- pieces every iteration uses ------------------------------------------------
    def anneal_learning_rate(self) -> None:
        """Linear decay to 0 over the budget (re-anchored to the new budget when a run is
        extended, as SB3's ``learn(..., reset_num_timesteps=False)``)."""
        if self.cfg.anneal_lr:
            lr = self.cfg.learning_rate * (1.0 - self.iteration / self.cfg.num_iterations)
            for g in self.optimizer.param_groups:
                g["lr"] = lr

    def step_schedules(self, signals: Sequence[TrainingSignals | None]) -> float:
        """Update each schedule from its signals (None: it keeps its threshold this iteration),
        each through :func:`checked_update`; return the seconds the rule took (timed inside the
        run, so its share of an iteration is immune to what else the machine is doing)."""
        t0 = time.perf_counter()
        if self.objective.uses_epsilon:
            for sched, sig in zip(self.schedules, signals, strict=True):
                if sig is not None:
                    checked_update(sched, sig)
        return time.perf_counter() - t0

    def schedule_metrics(self, names: Sequence[str] | None = None) -> dict[str, float]:
        """``epsilon_<key>`` (one schedule) or ``epsilon_<key>/<agent>`` of every schedule's
        diagnostics (PPO-BR: phi and rho), to see why a threshold moved."""
        if not self.objective.uses_epsilon:
            return {}
        row: dict[str, float] = {}
        for i, sched in enumerate(self.schedules):
            suffix = f"/{names[i]}" if names else ""
            for k, v in schedule_diagnostics(sched).items():
                row[f"epsilon_{k}{suffix}"] = float(v)
        return row

    @property
    def kl_penalty(self):
        """KL-PPO's adaptive penalty (None unless ``--objective kl``)."""
        return getattr(self.objective, "penalty", None)

    def kl_step(self, evaluate: Callable[[], torch.Tensor], old_logp: torch.Tensor,
                mask: torch.Tensor | None = None) -> tuple[dict[str, float], float]:
        """KL-PPO's step after the epochs: the batch KL of the new policy (``evaluate()``: the
        log-probs of the batch's actions) against the rollout's, handed to the objective.
        Returns its diagnostics and the seconds it took (a part of the method's own time)."""
        if not self.objective.needs_kl_after_update:
            return {}, 0.0
        t = time.perf_counter()
        with torch.no_grad():
            new_logp = evaluate()
        diag = self.objective.after_update(batch_kl(new_logp, old_logp, mask))
        return diag, time.perf_counter() - t

    def objective_metrics(self) -> dict[str, float]:
        """``kl_beta`` for KL-PPO."""
        return {} if self.kl_penalty is None else {"kl_beta": self.kl_penalty.beta}

    def diverged(self, what: str) -> TrainingDivergedError:
        """The error for a run that stopped being finite, saying what is kept."""
        ckpt = self.run.latest_checkpoint if self.run is not None else None
        if ckpt is not None and ckpt.is_file():
            kept = f"the last good checkpoint {ckpt} is kept"
        elif ckpt is not None:
            kept = (f"no checkpoint had been written yet (the first comes after iteration "
                    f"{self.cfg.checkpoint_every}), so there is nothing to resume from")
        else:
            kept = "this run writes no checkpoints (no run directory)"
        return TrainingDivergedError(f"{what} at iteration {self.iteration + 1}; training stopped, {kept}")

    def loss_diverged(self, loss: float, pg: float, v: float) -> TrainingDivergedError:
        return self.diverged(f"the loss became {loss} (policy {pg}, value {v})")

    # ---- the loop --------------------------------------------------------------------
    def train(self, until_step: int | None = None, max_iterations: int | None = None) -> list[dict[str, Any]]:
        """Train to ``total_timesteps``; or stop early, in whole iterations, once ``until_step``
        env steps are done or ``max_iterations`` more iterations have run. A checkpoint is
        written every ``checkpoint_every`` iterations and where training stops, so a later
        ``--resume`` continues exactly. Returns the metrics rows."""
        stop = self.stop_iteration(max_iterations)
        logger = self.open_logger()
        rows = []
        try:
            while not self.done(stop, until_step):
                row = self.iteration_step()
                rows.append(row)
                self.record(logger, row, stop, until_step)
        finally:
            if logger is not None:
                logger.close()
        return rows

    def stop_iteration(self, max_iterations: int | None = None) -> int:
        """The iteration this call of :meth:`train` stops at."""
        stop = self.cfg.num_iterations
        if max_iterations is not None:
            stop = min(stop, self.iteration + max_iterations)
        return stop

    def done(self, stop: int, until_step: int | None = None) -> bool:
        return self.iteration >= stop or (until_step is not None and self.global_step >= until_step)

    def open_logger(self) -> MetricsLogger | None:
        """The run's metrics.jsonl / TensorBoard writer (None for a run without a directory)."""
        cfg = self.cfg
        if self.run is None:
            return None
        return MetricsLogger(self.run, total_steps=cfg.num_iterations * cfg.batch_size,
                             resume_iteration=self.iteration if (cfg.resume or self.iteration) else None,
                             resume_step=self.global_step, tensorboard=cfg.tensorboard,
                             progress=cfg.progress)

    def record(self, logger: MetricsLogger | None, row: dict[str, Any], stop: int,
               until_step: int | None = None) -> None:
        """Log one iteration's row; checkpoint on the ``checkpoint_every`` cadence and where
        training stops."""
        if logger is None:
            return
        logger.log(row)
        early = until_step is not None and self.global_step >= until_step
        if (self.iteration % self.cfg.checkpoint_every == 0 or early or self.iteration == stop
                or self.iteration == self.cfg.num_iterations):
            logger.sync()
            self.save()

    # ---- checkpoints: one schema --------------------------------------------------------
    def config_record(self) -> dict[str, Any]:
        return self.cfg.to_dict()

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        pass

    def state_payload(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "format": CHECKPOINT_FORMAT,
            "config": self.config_record(),
            "counters": {"iteration": self.iteration, "global_step": self.global_step,
                         "episodes": self.total_episodes, "time_s": self.elapsed},
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedules": [s.state_dict() for s in self.schedules],
            "objective": self.objective.state_dict(),
            "recent_returns": list(self.recent_returns),
            "last_diag": dict(self.last_diag),
            "rng": rng_state(),
            "np_rng": numpy_rng_to_json(self.np_rng),
            "extra": self._extra_state(),
        }

    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        """Write a checkpoint (default ``RUN_DIR/checkpoints/latest.pt``), atomically."""
        if path is None:
            if self.run is None:
                raise ValueError("this run has no run directory: pass a path to save()")
            path = self.run.latest_checkpoint
        return save_checkpoint(path, self.state_payload())

    schedules_from_config = True
    """Whether :attr:`schedules` were built from the config's ``schedule`` (not handed in)."""

    def _keep_trained_schedule_params(self, states: list[dict[str, Any]], path: Any) -> None:
        """A run resumes with the schedule it was trained with. When a default of the schedule
        changed since the run was written (PPO-BR's tau went from 0.05 to 0.2) and ``--schedule``
        did not set that parameter, the checkpoint's parameters win, with one warning; a
        parameter the user set that differs stays an error (in ``load_state_dict``)."""
        if not self.schedules_from_config:
            return
        for i, (sched, state) in enumerate(zip(self.schedules, states)):
            changed = _differing_defaults(self.cfg, sched, state)
            if not changed:
                continue
            self.schedules[i] = schedule_from_state(state)
            if i == 0:
                warnings.warn(
                    f"{path} was trained with schedule parameters "
                    + ", ".join(f"{k}={state['params'][k]!r}" for k in changed)
                    + " (today's defaults: " + ", ".join(f"{k}={sched.params()[k]!r}" for k in changed)
                    + "); the run resumes with the parameters it was trained with",
                    RuntimeWarning, stacklevel=3)

    def load_for_resume(self, path: str | os.PathLike[str]) -> None:
        """Restore everything :meth:`state_payload` wrote, into the live objects (so a
        user's own schedule objects resume too)."""
        ck = upgrade_checkpoint(load_checkpoint(path))
        if ck.get("kind") != self.kind:
            raise CheckpointError(f"{path} is a {ck.get('kind')!r} checkpoint, not a {self.kind!r} one")
        if len(ck["schedules"]) != len(self.schedules):
            raise CheckpointError(f"{path} has {len(ck['schedules'])} schedule(s); this run has "
                                  f"{len(self.schedules)}")
        self._keep_trained_schedule_params(ck["schedules"], path)
        try:
            self.model.load_state_dict(ck["model"])
            self.optimizer.load_state_dict(ck["optimizer"])
            for sched, state in zip(self.schedules, ck["schedules"]):
                sched.load_state_dict(state)
            if self.objective.state_dict() is not None:
                self.objective.load_state_dict(ck["objective"])
            c = ck["counters"]
            self.iteration, self.global_step = int(c["iteration"]), int(c["global_step"])
            self.total_episodes, self.elapsed = int(c["episodes"]), float(c["time_s"])
            self.recent_returns = deque((float(x) for x in ck["recent_returns"]), maxlen=100)
            self.last_diag = dict(ck["last_diag"])
            self.np_rng = numpy_rng_from_json(ck["np_rng"])
            self._load_extra_state(ck["extra"])
            set_rng_state(ck["rng"])  # last: replaying the envs must not disturb it
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            if isinstance(exc, CheckpointError):
                raise
            raise CheckpointError(
                f"{path} does not match this run ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def _differing_defaults(cfg: Any, sched: Any, state: dict[str, Any]) -> list[str] | None:
    """The parameters in which a schedule built from ``cfg`` differs from the checkpoint's
    ``state`` only because a default changed (none of them set by ``--schedule``), or None when
    the difference is the user's (or the types differ): then the usual mismatch error stands."""
    params = getattr(sched, "params", None)
    if not callable(params) or not isinstance(state, dict) or state.get("type") != getattr(sched, "name", None):
        return None
    saved, now = state.get("params"), params()
    if not isinstance(saved, dict) or saved.keys() != now.keys() or saved == now:
        return None
    try:
        explicit = set(cfg.schedule_spec().params)
    except (AttributeError, ValueError):
        return None
    changed = [k for k in now if saved[k] != now[k]]
    return None if any(k in explicit for k in changed) else changed


def extend_if_asked(run: RunDir, cfg: Any) -> Any:
    """``--resume`` with a larger ``--total-timesteps``: the same run, extended.

    The learning-rate annealing is re-anchored to the new budget (lr = lr0 * (1 - iteration /
    new iterations), as SB3's ``learn(..., reset_num_timesteps=False)``), and so is the
    schedules' progress signal; ``config.json`` records each extension under ``extensions``.
    A smaller budget, or any other change, stays refused.
    """
    saved = run.read_config()
    old_total = saved.get("total_timesteps")
    if not isinstance(old_total, int) or cfg.total_timesteps == old_total:
        return replace(cfg, extensions=list(saved.get("extensions", [])))
    if cfg.total_timesteps < old_total:
        raise ValueError(f"cannot resume {run.path} with total_timesteps={cfg.total_timesteps}: "
                         f"the run's budget is {old_total}; a resumption may only raise it")
    return replace(cfg, extensions=[*saved.get("extensions", []),
                                    {"from_total_timesteps": old_total, "to_total_timesteps": cfg.total_timesteps}])


