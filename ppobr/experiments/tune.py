"""``ppobr tune``: Optuna searches a schedule's parameters with PPO's hyperparameters.

    ppobr tune --env CartPole-v1 --schedule ppobr --trials 50 --storage sqlite:///tune.db \\
        --out runs/tune [--study-name X] [--jobs N] [--sampler tpe|random] [--pruner median|none] \\
        [any other ppobr train flag: it fixes that setting in every trial]

The search space is data, from two places:

* the schedule's own declared parameter ranges (:func:`ppobr.schedules.declared_ranges`: the
  ranges its validation checks, each with the window a tuner searches): PPO-BR's lambda1,
  lambda2 and tau (``temperature``), the constant clip's ``epsilon`` (``ppo`` is ``constant``);
* :data:`PPO_SPACE`, the PPO hyperparameters rl-baselines3-zoo tunes (``sample_ppo_params``):
  learning rate (log-uniform), rollout length, minibatches, epochs, gamma, GAE lambda and the
  entropy coefficient.

A setting the user fixes (``--gamma 0.99``, ``--schedule ppobr:lambda1=0.7``) leaves the search.

Each trial is a ``ppobr train`` command, parsed and trained in the worker without a run
directory; every iteration's mean return of the last 100 episodes is reported to the trial at
:data:`REPORT_POINTS` fixed fractions of the budget (the points the iteration crossed), so trials
with different rollout lengths are compared at the same steps, and the pruner stops the weak
ones. A trial's value is its final mean return of the last 100 episodes (``ppobr compare``'s
final return). A run that diverges counts as pruned.

Workers share the study through Optuna's storage (SQLite here, a PostgreSQL or MySQL URL on a
cluster): ``--jobs N`` starts N worker processes on one study, and the same command on another
machine with the same ``--storage`` and ``--study-name`` joins it. ``--trials N`` is the number of
finished (complete or pruned) trials the study should hold: a second run of the command resumes
the study and runs only what is missing, and a larger N adds trials. The best trial is printed
as the ``ppobr train`` command that reproduces it and written to ``DIR/best.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ppobr.experiments.compare import _is_number
from ppobr.schedules import ParamRange, ScheduleSpec, declared_ranges

__all__ = ["PPO_SPACE", "REPORT_POINTS", "SearchSpace", "tune_main", "run_worker", "make_pruner",
           "make_sampler", "open_study", "best_record"]

PPO_SPACE: dict[str, ParamRange | tuple[float, ...]] = {
    "learning_rate": ParamRange(0, low_open=True, search=(1e-5, 1e-2), log=True),
    "ent_coef": ParamRange(0, search=(1e-8, 0.1), log=True),
    "num_steps": (8, 16, 32, 64, 128, 256, 512, 1024, 2048),
    "num_minibatches": (1, 2, 4, 8, 16, 32),
    "update_epochs": (1, 5, 10, 20),
    "gamma": (0.9, 0.95, 0.98, 0.99, 0.995, 0.999, 0.9999),
    "gae_lambda": (0.8, 0.9, 0.92, 0.95, 0.98, 0.99, 1.0),
}
"""PPO's hyperparameters as rl-zoo3's ``sample_ppo_params`` tunes them (its batch size is our
minibatch count, its n_epochs our update_epochs): a range (continuous) or the choices."""

REPORT_POINTS = 20
"""Intermediate values per trial: the return at each 1/20 of the budget."""

OWN_FLAGS = {"--seeds": "one seed per trial (--seed)", "--run-dir": "--out DIR (trials keep no run directory; "
             "run the best trial's command with a --run-dir)", "--resume": "running the same command again",
             "--env-fn": "--env (an id, or module:EnvId)"}
SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "none")


def _optuna():
    try:
        import optuna
    except ImportError:
        raise ImportError("ppobr tune needs optuna: pip install 'ppobr[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # each trial's line is ours
    return optuna


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _fixed_fields(passthrough: Sequence[str]) -> set[str]:
    return {a.split("=", 1)[0][2:].replace("-", "_") for a in passthrough if a.startswith("--")}


@dataclass(frozen=True)
class SearchSpace:
    """What a study searches: the schedule's declared windows and PPO's, less what is fixed."""

    schedule: str
    """The registry name ``ppobr train --schedule`` gets (``ppo`` is ``constant``)."""
    schedule_params: dict[str, Any]
    """Parameters the user's spec fixes (``ppobr:lambda1=0.7``)."""
    schedule_space: dict[str, ParamRange]
    ppo_space: dict[str, ParamRange | tuple[float, ...]]
    num_envs: int
    total_timesteps: int
    num_steps: int
    """The rollout length of a study that does not search it."""

    @classmethod
    def build(cls, spec: str, passthrough: Sequence[str], num_envs: int, total_timesteps: int,
              num_steps: int) -> SearchSpace:
        parsed = ScheduleSpec.parse("constant" if spec == "ppo" else spec)
        if parsed.is_kl_shortcut:
            raise ValueError("--schedule kl is the KL-PPO objective, which declares no clip parameters; tune a "
                             "schedule (ppo, ppobr, ...) and pass --objective kl if you want its penalty")
        ranges = declared_ranges(parsed.name)
        sched = {k: r for k, r in ranges.items() if r.search is not None and k not in parsed.params}
        fixed = _fixed_fields(passthrough)
        ppo = {k: v for k, v in PPO_SPACE.items() if k not in fixed}
        if "num_steps" in ppo:
            steps = tuple(s for s in PPO_SPACE["num_steps"] if num_envs * s <= total_timesteps)
            if not steps:
                raise ValueError(f"--total-timesteps {total_timesteps} is smaller than the shortest rollout "
                                 f"({num_envs} envs x {PPO_SPACE['num_steps'][0]} steps); raise it")
            ppo["num_steps"] = steps
        return cls(parsed.name, dict(parsed.params), sched, ppo, num_envs, total_timesteps, num_steps)

    def names(self) -> list[str]:
        return [*self.schedule_space, *self.ppo_space]

    def sample(self, trial: Any) -> dict[str, Any]:
        """One point: Optuna's ``suggest_*`` for every dimension."""
        out: dict[str, Any] = {}
        for name, dim in [*self.schedule_space.items(), *self.ppo_space.items()]:
            if isinstance(dim, ParamRange):
                lo, hi = dim.search  # type: ignore[misc]
                out[name] = trial.suggest_int(name, int(lo), int(hi), log=dim.log) if dim.integer else \
                    trial.suggest_float(name, lo, hi, log=dim.log)
            else:
                out[name] = trial.suggest_categorical(name, list(dim))
        return out

    def argv(self, params: dict[str, Any], env: str, passthrough: Sequence[str]) -> list[str]:
        """The ``ppobr train`` arguments of one point (the minibatch count lowered to the largest
        divisor of the batch that leaves minibatches of 2 or more, as rl-zoo3 caps its batch size)."""
        sched = {**self.schedule_params, **{k: params[k] for k in self.schedule_space}}
        spec = self.schedule + (":" + ",".join(f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}"
                                               for k, v in sched.items()) if sched else "")
        ppo = {k: params[k] for k in self.ppo_space}
        if "num_minibatches" in ppo:
            batch = self.num_envs * ppo.get("num_steps", self.num_steps)
            ppo["num_minibatches"] = max(d for d in range(1, ppo["num_minibatches"] + 1)
                                         if batch % d == 0 and batch // d >= 2)
        out = ["--env", env, "--schedule", spec]
        for k, v in ppo.items():
            out += [_flag(k), repr(v) if isinstance(v, float) else str(v)]
        return out + list(passthrough)


def make_sampler(name: str, seed: int | None = None):
    optuna = _optuna()
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=5)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ValueError(f"--sampler {name}: choose one of {', '.join(SAMPLERS)}")


def make_pruner(name: str):
    """rl-zoo3's median pruner: 5 trials finish unpruned, and the first third of a trial's
    points are never pruned."""
    optuna = _optuna()
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=REPORT_POINTS // 3)
    if name == "none":
        return optuna.pruners.NopPruner()
    raise ValueError(f"--pruner {name}: choose one of {', '.join(PRUNERS)}")


def open_storage(url: str):
    """Optuna's RDB storage with heartbeats, so a trial whose worker was killed is marked failed
    (and run again) instead of counting as running for ever."""
    optuna = _optuna()
    if "://" not in url:
        raise ValueError(f"--storage {url!r} is not a database URL; give sqlite:///tune.db (or a "
                         "postgresql:// or mysql:// URL Optuna can open)")
    kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
    try:
        with warnings.catch_warnings():  # heartbeats are "experimental" in Optuna 4 and 5
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.storages.RDBStorage(url, engine_kwargs=kwargs, heartbeat_interval=30, grace_period=120)
    except Exception as exc:  # sqlalchemy's errors for an unknown dialect, a missing driver, no server
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"--storage {url!r} cannot be opened: {msg}") from None


def open_study(url: str, name: str, sampler: str = "tpe", pruner: str = "median",
               settings: dict[str, Any] | None = None):
    """Create or load the study; ``settings`` (what every trial shares) must match a loaded one's."""
    optuna = _optuna()
    study = optuna.create_study(storage=open_storage(url), study_name=name, direction="maximize",
                                load_if_exists=True, sampler=make_sampler(sampler), pruner=make_pruner(pruner))
    if settings is not None:
        old = study.user_attrs.get("settings")
        if old is None:
            study.set_user_attr("settings", settings)
        elif old != settings:
            diff = sorted(k for k in settings if old.get(k) != settings[k])
            raise ValueError(f"study {name!r} in {url} was tuned with other settings ({', '.join(diff)}: "
                             f"{old.get(diff[0])!r}, not {settings[diff[0]]!r}); its trials would not compare: "
                             "use another --study-name or the same settings")
    return study


class _Surplus(Exception):
    """Another worker took the last trial the study needs (this one is marked failed)."""


class IterationReporter:
    """Reports each iteration's return to the trial at the fixed points of the budget it
    crossed, and prunes where the pruner says so."""

    def __init__(self, trial: Any, total_timesteps: int) -> None:
        self.trial, self.total = trial, total_timesteps
        self.next_point = 1
        self.curve: list[tuple[int, float]] = []

    def __call__(self, global_step: int, value: float | None) -> None:
        if value is None:
            return
        self.curve.append((global_step, value))
        crossed = False
        while self.next_point <= REPORT_POINTS and global_step * REPORT_POINTS >= self.next_point * self.total:
            self.trial.report(value, self.next_point)
            self.next_point += 1
            crossed = True
        if crossed and self.trial.should_prune():
            raise _optuna().TrialPruned(f"pruned at {self.next_point - 1}/{REPORT_POINTS} of the budget")


TrainFn = Callable[[list[str], Callable[[int, float | None], None]], float]
"""(ppobr train argv, report(global_step, return)) -> the trial's value."""


def train_trial(argv: list[str], report: Callable[[int, float | None], None]) -> float:
    """Train one ``ppobr train`` command without a run directory, reporting every iteration."""
    from ppobr.config import cli_config
    from ppobr.errors import TrainingDivergedError
    from ppobr.ppo import PPOConfig
    from ppobr.ppo.trainer import PPOTrainer

    cfg = replace(cli_config(PPOConfig, argv, prog="ppobr train"), run_dir=None, progress=False)
    trainer = PPOTrainer(cfg)
    last = None
    try:
        stop = trainer.stop_iteration()
        while not trainer.done(stop):  # BaseTrainer.train's loop, without files
            row = trainer.iteration_step()
            last = row.get("episode_return_last100", last)
            report(row["global_step"], row.get("episode_return_last100"))
    except TrainingDivergedError as exc:
        raise _optuna().TrialPruned(f"diverged: {exc}") from None
    finally:
        trainer.close()
    if last is None:
        raise _optuna().TrialPruned("no episode ended within the budget")
    return float(last)


def _finished(study: Any) -> list[Any]:
    optuna = _optuna()
    return study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,
                                                    optuna.trial.TrialState.PRUNED))


def run_worker(study: Any, space: SearchSpace, env: str, passthrough: Sequence[str], n_trials: int,
               out: Path, train: TrainFn = train_trial, worker: str = "0") -> int:
    """Run trials until the study holds ``n_trials`` finished ones; returns how many this worker ran.

    Before a trial, and again once Optuna numbered it, the worker counts the trials ahead of it
    (finished or running): at ``n_trials`` it stops, so workers sharing a study together finish
    exactly ``n_trials`` (a trial numbered in the same instant as another worker's last one is
    marked failed, never run)."""
    optuna = _optuna()
    live = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED, optuna.trial.TrialState.RUNNING)
    (out / "trials").mkdir(parents=True, exist_ok=True)
    ran, surplus = 0, False

    def objective(trial: Any) -> float:
        nonlocal surplus
        ahead = [t for t in study.get_trials(deepcopy=False, states=live) if t.number < trial.number]
        if len(ahead) >= n_trials:
            trial.set_user_attr("surplus", True)
            surplus = True
            raise _Surplus()
        argv = space.argv(space.sample(trial), env, passthrough)
        trial.set_user_attr("argv", argv)
        trial.set_user_attr("worker", worker)
        reporter = IterationReporter(trial, space.total_timesteps)
        record = {"number": trial.number, "worker": worker, "pid": os.getpid(), "argv": argv}
        path = out / "trials" / f"trial-{trial.number:04d}.json"
        with open(path, "x") as fh:  # "x": a trial number run twice would fail here
            fh.write(json.dumps(record) + "\n")
        try:
            value = train(argv, reporter)
        except optuna.TrialPruned as exc:
            path.write_text(json.dumps({**record, "state": "pruned", "why": str(exc), "curve": reporter.curve}) + "\n")
            print(f"[{worker}] trial {trial.number}: {exc}", flush=True)
            raise
        path.write_text(json.dumps({**record, "state": "complete", "value": value, "curve": reporter.curve}) + "\n")
        print(f"[{worker}] trial {trial.number}: final return {value:.2f}", flush=True)
        return value

    while True:
        with warnings.catch_warnings():  # a killed worker's trial: failed, so it is run again
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)
        if len(study.get_trials(deepcopy=False, states=live)) >= n_trials:
            return ran
        study.optimize(objective, n_trials=1, catch=(_Surplus,))
        if surplus:
            return ran
        ran += 1


def best_record(study: Any, url: str) -> dict[str, Any]:
    done = [t for t in _finished(study) if t.value is not None]
    if not done:
        raise ValueError(f"study {study.study_name!r} has no completed trial (every one was pruned or failed)")
    best = max(done, key=lambda t: t.value)
    argv = best.user_attrs["argv"]
    states = [t.state.name.lower() for t in study.get_trials(deepcopy=False)]
    return {"study": study.study_name, "storage": url, "trial": best.number, "value": best.value,
            "params": best.params, "argv": ["ppobr", "train", *argv],
            "command": " ".join(_quote(a) for a in ["ppobr", "train", *argv]),
            "trials": {s: states.count(s) for s in sorted(set(states))}}


def _quote(arg: str) -> str:
    import shlex

    return shlex.quote(arg)


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        raise ValueError(f"ppobr tune: {message}")


def _parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="ppobr tune", allow_abbrev=False,
                       description="Tune a schedule's declared parameters with PPO's hyperparameters (Optuna); "
                                   "docs/tune.md.",
                       epilog="Any other ppobr train flag fixes that setting in every trial.")
    p.add_argument("--env", required=True, help="Gymnasium id or module:EnvId")
    p.add_argument("--schedule", required=True, help="what ppobr train --schedule takes, or ppo (the constant)")
    p.add_argument("--trials", type=int, required=True, help="finished trials the study should hold")
    p.add_argument("--storage", required=True, help="Optuna storage URL: sqlite:///tune.db, postgresql://...")
    p.add_argument("--out", required=True, metavar="DIR", help="best.json and one file per trial")
    p.add_argument("--study-name", default=None, help="default: <env>__<schedule>")
    p.add_argument("--jobs", type=int, default=1, help="worker processes on this machine (default 1)")
    p.add_argument("--sampler", default="tpe", choices=SAMPLERS)
    p.add_argument("--pruner", default="median", choices=PRUNERS)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # a --jobs child: run trials only
    return p


def _base_config(env: str, schedule: str, passthrough: list[str]):
    """The trials' shared config, resolved as ``ppobr train`` would (builds the env once)."""
    from ppobr.cli import user_errors
    from ppobr.experiments.compare import _parse_config
    from ppobr.ppo import PPOConfig
    from ppobr.ppo.trainer import resolve_config

    cfg = _parse_config(PPOConfig, ["--env", env, "--schedule", "constant" if schedule == "ppo" else schedule,
                                    *passthrough], "ppobr train")
    try:
        resolved = resolve_config(cfg)
    except user_errors() as exc:
        raise ValueError(f"--env {env} does not build: {str(exc).strip().splitlines()[0]}") from None
    if not resolved.uses_kl_penalty:
        resolved.build_schedule()
    return resolved


def tune_main(argv: Sequence[str]) -> int:
    """``ppobr tune ...``."""
    args, passthrough = _parser().parse_known_args(list(argv))
    passthrough = list(passthrough)
    if args.trials < 1:
        raise ValueError(f"--trials {args.trials} must be 1 or more")
    if args.jobs < 1:
        raise ValueError(f"--jobs {args.jobs} must be 1 or more")
    for a in passthrough:
        if a.split("=", 1)[0] in OWN_FLAGS:
            raise ValueError(f"{a.split('=', 1)[0]} is not a tune setting; use {OWN_FLAGS[a.split('=', 1)[0]]}")
        if a.startswith("-") and not a.startswith("--") and not _is_number(a):
            raise ValueError(f"unknown argument {a!r}: ppobr train takes long flags (--name value)")
    _optuna()
    try:
        spec_name = "constant" if args.schedule == "ppo" else ScheduleSpec.parse(args.schedule).name
        declared_ranges(spec_name)
    except ValueError as exc:
        raise ValueError(f"--schedule {args.schedule}: {exc}") from None
    open_storage(args.storage)  # a bad URL is one line before any env is built
    base = _base_config(args.env, args.schedule, passthrough)
    space = SearchSpace.build(args.schedule, passthrough, base.num_envs, base.total_timesteps, base.num_steps)
    name = args.study_name or f"{args.env.replace(':', '_')}__{args.schedule}"
    settings = {"env": args.env, "schedule": args.schedule, "passthrough": passthrough, "space": space.names()}
    study = open_study(args.storage, name, args.sampler, args.pruner, settings)
    out = Path(args.out)
    if args.worker is not None:
        run_worker(study, space, args.env, passthrough, args.trials, out, worker=args.worker)
        return 0
    before = len(_finished(study))
    print(f"study {name!r} ({args.storage}): {before} of {args.trials} trials finished; searching "
          f"{', '.join(space.names()) or 'nothing'} ({len(space.schedule_space)} of the schedule's)", flush=True)
    if not space.schedule_space:
        print(f"note: schedule {space.schedule!r} declares no tunable parameter range; only PPO's "
              "hyperparameters are searched", flush=True)
    try:
        if args.jobs == 1:
            run_worker(study, space, args.env, passthrough, args.trials, out)
        else:
            child = [sys.executable, "-m", "ppobr.cli", "tune", *argv]
            procs = [subprocess.Popen([*child, "--study-name", name, "--worker", str(k)]) for k in range(args.jobs)]
            codes = [p.wait() for p in procs]
            if any(codes):
                print(f"error: a tune worker exited with status {max(codes)} (its output is above); run the "
                      "command again to resume the study", file=sys.stderr)
                return 1
    except KeyboardInterrupt:
        print(f"interrupted; run the same command again to resume study {name!r}", file=sys.stderr)
        return 130
    record = best_record(study, args.storage)
    out.mkdir(parents=True, exist_ok=True)
    (out / "best.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"best trial {record['trial']}: final return {record['value']:.2f} ({record['trials']})\n"
          f"  {record['command']}\nwritten to {out / 'best.json'}")
    return 0
