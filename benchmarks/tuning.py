"""The tuning question of issue 51: is PPO-BR's adaptive clip worth the tuning a constant needs?

    python -m benchmarks.tuning run --env Hopper-v5 --total-timesteps 300000 --trials 30 --seeds 10 \\
        --out benchmarks/results/tuning/Hopper-v5 [--stage S [S ...]] [--jobs N] [any ppobr train flag]
    python -m benchmarks.tuning status DIR      # what is done and what is left
    python -m benchmarks.tuning report DIR      # DIR/report.md and report.json from DIR's files

Three arms on one env and one budget:

* ``ppo``: a ``ppobr tune --schedule ppo`` study of the constant clip's epsilon with the PPO
  hyperparameters (:data:`ppobr.experiments.tune.PPO_SPACE`);
* ``ppobr``: a ``ppobr tune --schedule ppobr`` study of PPO-BR's lambda1, lambda2 and tau
  (``temperature``) with the same PPO hyperparameters: the same trial budget (``--trials``
  finished trials, complete or pruned), sampler, pruner and trial seed (``--trial-seed``, every
  trial of both studies); neither sampler is seeded (``ppobr tune``'s default), so a resumed
  study does not draw its first points again;
* ``ppobr-default``: PPO-BR at its defaults (``--schedule ppobr``) with study ``ppo``'s best PPO
  hyperparameters; no study of its own.

Each arm's best config is then re-run on ``--seeds`` fresh seeds, ``--seed-start`` on (1001 by
default; the trials' seed may not be among them), through ``ppobr compare``'s runs and fan-out
(:class:`~ppobr.experiments.compare.CompareRun`, :func:`~ppobr.experiments.runner.run_specs`: a
population per process, finished runs skipped, a checkpointed one continued), into ``DIR/rerun``.
The report (:mod:`benchmarks.tuning_report`) tests ``ppobr-default`` and ``ppobr`` against ``ppo``.

Stages, in order: ``tune-ppo``, ``tune-ppobr``, ``rerun-ppo``, ``rerun-ppobr-default`` (both need
tune-ppo), ``rerun-ppobr`` (needs tune-ppobr). ``--stage`` runs some of them (a session's chunk);
without it, all. Every stage resumes: the studies live in ``DIR/tune-<study>/study.db`` (SQLite;
``ppobr tune`` runs only the trials missing), the re-runs skip what finished. Running the same
command again after a kill continues, and after the end does nothing. Stop a chunk with SIGINT
(``timeout -s INT 3h python -m benchmarks.tuning run ...``): the trial in flight is marked failed
and run again, the re-runs keep their checkpoints. A trial whose worker was killed outright counts
as running until Optuna's heartbeat grace (2 minutes) passes; ``status`` says so.

``DIR/tuning.json`` records the settings; a DIR with other settings is refused (``--trials`` and
``--seeds`` may grow), and so is a study whose best trial changed after its arms' re-runs began.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.tuning_report import ARMS, SETTINGS_FILE, STUDY_OF, build_tuning_report, read_best, read_state, seeds_of
from ppobr.experiments import tune
from ppobr.experiments.compare import OWN_FLAGS as COMPARE_FLAGS
from ppobr.experiments.compare import _is_number, _slug

STUDIES = ("ppo", "ppobr")
"""``ppobr tune --schedule`` of each study."""
STAGES = (*(f"tune-{s}" for s in STUDIES), *(f"rerun-{a}" for a in ARMS))
FIXED = ("env", "total_timesteps", "trial_seed", "seed_start", "sampler", "pruner", "extra")
"""Settings a DIR keeps for good (``trials`` and ``seeds`` may grow)."""
DRIVER_FLAGS = {"--schedule", "--seed", "--storage", "--study-name", "--trials", "--worker", *tune.OWN_FLAGS,
                *COMPARE_FLAGS}


# ------------------------------------------------------------------------------ settings
def _settings(args: argparse.Namespace, extra: list[str]) -> dict[str, Any]:
    for flag, v, least in (("--trials", args.trials, 1), ("--seeds", args.seeds, 2),
                           ("--total-timesteps", args.total_timesteps, 1), ("--seed-start", args.seed_start, 0),
                           ("--jobs", args.jobs or 1, 1)):
        if v < least:
            raise ValueError(f"{flag} {v} must be {least} or more")
    if args.seed_start <= args.trial_seed < args.seed_start + args.seeds:
        raise ValueError(f"--seed-start {args.seed_start} --seeds {args.seeds} re-runs seed {args.trial_seed}, the "
                         "trials' seed; the re-runs need fresh seeds (raise --seed-start)")
    for a in extra:
        if a.split("=", 1)[0] in DRIVER_FLAGS:
            raise ValueError(f"{a.split('=', 1)[0]} is set by benchmarks.tuning (see its --help)")
        if a.startswith("-") and not a.startswith("--") and not _is_number(a):
            raise ValueError(f"unknown argument {a!r}: ppobr train takes long flags (--name value)")
    return {"env": args.env, "total_timesteps": args.total_timesteps, "trials": args.trials, "seeds": args.seeds,
            "trial_seed": args.trial_seed, "seed_start": args.seed_start, "sampler": args.sampler,
            "pruner": args.pruner, "extra": extra}


def open_state(out: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """DIR's state with these settings (a new DIR takes them; another DIR's must match)."""
    if not (out / SETTINGS_FILE).is_file():
        if out.is_dir() and any(out.iterdir()):
            raise ValueError(f"{out} holds other files but no {SETTINGS_FILE}; use another --out")
        return {"settings": settings, "task": _slug(settings["env"]), "arms": {}}
    state = read_state(out)
    old = state["settings"]
    for k in FIXED:
        if old[k] != settings[k]:
            raise ValueError(f"{out} holds a tuning study with {k} {old[k]!r}, not {settings[k]!r}; its trials and "
                             "runs would not compare with these: use another --out or the same settings")
    state["settings"] = {**old, "trials": settings["trials"], "seeds": settings["seeds"]}
    return state


def _save(out: Path, state: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / SETTINGS_FILE).write_text(json.dumps(state, indent=2) + "\n")


def _tune_passthrough(s: dict[str, Any]) -> list[str]:
    """The ``ppobr train`` flags every trial of both studies gets (the tail of each trial's argv)."""
    return ["--total-timesteps", str(s["total_timesteps"]), "--seed", str(s["trial_seed"]), *s["extra"]]


def _study_dir(out: Path, study: str) -> Path:
    return out / f"tune-{study}"


# ------------------------------------------------------------------------------ progress
def study_counts(out: Path, state: dict[str, Any], study: str) -> Counter:
    """The study's trials by state (complete, pruned, running, fail), from its SQLite file."""
    db = _study_dir(out, study) / "study.db"
    if not db.is_file():
        return Counter()
    optuna = tune._optuna()
    try:
        loaded = optuna.load_study(study_name=f"{state['task']}__{study}", storage=f"sqlite:///{db}")
    except KeyError:
        return Counter()
    return Counter(t.state.name.lower() for t in loaded.get_trials(deepcopy=False))


def _finished(counts: Counter | dict) -> int:
    return counts.get("complete", 0) + counts.get("pruned", 0)


def study_done(out: Path, state: dict[str, Any], study: str) -> bool:
    """Enough finished trials, and best.json written from all of them."""
    best = read_best(out, study)
    n = _finished(study_counts(out, state, study))
    return best is not None and n >= state["settings"]["trials"] and _finished(best["trials"]) == n


def arm_config(out: Path, state: dict[str, Any], arm: str) -> dict[str, Any]:
    """What arm re-runs: its schedule and the ``ppobr compare`` passthrough (the best trial's PPO
    hyperparameters and the extra flags), from its study's best.json."""
    s, study = state["settings"], STUDY_OF[arm]
    best = read_best(out, study)
    if best is None:
        raise ValueError(f"rerun-{arm} needs tune-{study} finished first (no best.json yet)")
    argv, tail = best["argv"], _tune_passthrough(s)
    if argv[:5] != ["ppobr", "train", "--env", s["env"], "--schedule"] or argv[len(argv) - len(tail):] != tail:
        raise ValueError(f"{_study_dir(out, study) / 'best.json'} is not a trial of this study's settings")
    return {"schedule": "ppobr" if arm == "ppobr-default" else argv[5],
            "passthrough": [*argv[6:len(argv) - len(tail)], *s["extra"]], "study": study, "trial": best["trial"]}


def reruns_done(out: Path, state: dict[str, Any], arm: str, retry_crashed: bool = False) -> tuple[int, int]:
    """(finished, crashed) of the arm's seeds (a crashed run counts as finished unless retried)."""
    done = crashed = 0
    for seed in seeds_of(state["settings"]):
        path = out / "rerun" / "summaries" / f"{state['task']}__{arm}__seed{seed}.json"
        if path.is_file():
            ok = json.loads(path.read_text()).get("status") == "ok"
            crashed += not ok
            done += ok or not retry_crashed
    return done, crashed


def status_lines(out: Path, state: dict[str, Any], retry_crashed: bool = False) -> tuple[list[str], bool]:
    """One line per stage, a line of what is left; and whether everything is done."""
    s = state["settings"]
    steps_left, lines, all_done = 0, [f"{s['env']} at {s['total_timesteps']:,} steps ({out}):"], True
    studies = {st: study_done(out, state, st) for st in STUDIES}
    for st in STUDIES:
        c = study_counts(out, state, st)
        n = _finished(c)
        extra = ", ".join(f"{c[k]} {k}" for k in ("complete", "pruned", "running", "fail") if c.get(k))
        best = read_best(out, st)
        said = f"{n} of {s['trials']} trials finished" + (f" ({extra})" if extra else "")
        if studies[st]:
            said += f"; best trial {best['trial']}, final return {best['value']:,.1f}"
        elif c.get("running"):
            said += ("; a running trial that no worker runs is marked failed 2 minutes after its last "
                     "heartbeat, then run again")
        steps_left += max(0, s["trials"] - n) * s["total_timesteps"]
        all_done &= studies[st]
        lines.append(f"  {'tune-' + st:<20} {'done' if studies[st] else 'to do':<6} {said}")
    for arm in ARMS:
        done, crashed = reruns_done(out, state, arm, retry_crashed)
        n = s["seeds"]
        ready = studies[STUDY_OF[arm]]
        word = "done" if done >= n else ("to do" if ready else "waits")
        said = f"{done} of {n} seeds" + (f" ({crashed} crashed)" if crashed else "")
        said += "" if ready or done >= n else f", after tune-{STUDY_OF[arm]}"
        steps_left += (n - done) * s["total_timesteps"]
        all_done &= done >= n
        lines.append(f"  {'rerun-' + arm:<20} {word:<6} {said}")
    lines.append("  report" + " " * 15 + ("written" if (out / "report.md").is_file() else "not yet") +
                 f" (report.md); left: at most {steps_left:,} env steps (pruned trials stop early)")
    return lines, all_done


# ------------------------------------------------------------------------------ stages
def run_study(out: Path, state: dict[str, Any], study: str, jobs: int | None) -> int:
    """``ppobr tune`` on the study's SQLite file: runs only the trials it is missing."""
    s, d = state["settings"], _study_dir(out, study)
    d.mkdir(parents=True, exist_ok=True)
    return tune.tune_main(["--env", s["env"], "--schedule", study, "--trials", str(s["trials"]),
                           "--storage", f"sqlite:///{d / 'study.db'}", "--out", str(d),
                           "--study-name", f"{state['task']}__{study}", "--sampler", s["sampler"],
                           "--pruner", s["pruner"], "--jobs", str(jobs or 1), *_tune_passthrough(s)])


def run_reruns(out: Path, state: dict[str, Any], arms: list[str], jobs: int | None, retry_crashed: bool) -> int:
    """The arms' fresh seeds as ``ppobr compare`` runs them, in one fan-out (the arms that share
    their hyperparameters share populations). 0: every run finished."""
    from ppobr.experiments.compare import CompareMethod, CompareRun, CompareTask, check_inputs
    from ppobr.experiments.runner import run_specs

    s = state["settings"]
    task = CompareTask(state["task"], "gym", s["env"])
    runs = []
    for arm in arms:
        cfg = arm_config(out, state, arm)
        if state["arms"].get(arm, cfg) != cfg:
            old = state["arms"][arm]
            raise ValueError(f"arm {arm} was re-run with tune-{old['study']}'s trial {old['trial']}, and that "
                             f"study's best is now trial {cfg['trial']}; re-run into another --out")
        method = CompareMethod(arm, cfg["schedule"])
        check_inputs([task], [method], s["total_timesteps"], cfg["passthrough"])
        state["arms"][arm] = cfg
        runs += [CompareRun(task, method, seed, s["total_timesteps"], tuple(cfg["passthrough"]))
                 for seed in seeds_of(s)]
    _save(out, state)
    summaries = run_specs(runs, out / "rerun", jobs=jobs or os.cpu_count() or 1, retry_crashed=retry_crashed)
    wanted = {r.run_id for r in runs}
    return int(any(f"{x['task']}/{x['method']}/seed{x['seed']}" in wanted and x["status"] != "ok"
                   for x in summaries))


def run_main(args: argparse.Namespace, extra: list[str]) -> int:
    out = Path(args.out)
    state = open_state(out, _settings(args, extra))
    _save(out, state)
    stages = [st for st in STAGES if st in (args.stage or STAGES)]
    lines, _ = status_lines(out, state, args.retry_crashed)
    print("\n".join(["before:", *lines]), flush=True)
    rc = 0
    try:
        for study in (st for st in STUDIES if f"tune-{st}" in stages):
            if study_done(out, state, study):
                print(f"tune-{study}: done, nothing to run", flush=True)
                continue
            if (rc := run_study(out, state, study, args.jobs)) != 0:
                break
            if not study_done(out, state, study):
                print(f"tune-{study}: not finished (see status); run the same command again", flush=True)
                rc = 1
        arms = [a for a in ARMS if f"rerun-{a}" in stages]
        waiting = [a for a in arms if not study_done(out, state, STUDY_OF[a])]
        todo = [a for a in arms if a not in waiting
                and reruns_done(out, state, a, args.retry_crashed)[0] < state["settings"]["seeds"]]
        if rc == 0 and waiting:
            print(f"{', '.join('rerun-' + a for a in waiting)}: cannot start before "
                  f"{', '.join(sorted({'tune-' + STUDY_OF[a] for a in waiting}))} has finished", flush=True)
            rc = 1
        if rc == 0 and todo:
            rc = max(rc, run_reruns(out, state, todo, args.jobs, args.retry_crashed))
        elif rc == 0 and arms:
            print(f"{', '.join('rerun-' + a for a in arms)}: done, nothing to run", flush=True)
    except KeyboardInterrupt:
        print("interrupted; run the same command again to go on", file=sys.stderr)
        rc = 130
    build_tuning_report(out)
    lines, _ = status_lines(out, state, args.retry_crashed)
    print("\n".join(["now:", *lines]), flush=True)
    return rc


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.tuning", description=__doc__.splitlines()[0],
                                allow_abbrev=False)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", allow_abbrev=False, help="run the stages (or those --stage names); resumes",
                       epilog="Any other ppobr train flag passes to every trial and every re-run.")
    r.add_argument("--env", required=True, help="Gymnasium id or module:EnvId")
    r.add_argument("--total-timesteps", type=int, required=True, help="env steps per trial and per re-run")
    r.add_argument("--trials", type=int, default=30, help="finished trials per study (default 30)")
    r.add_argument("--seeds", type=int, default=10, help="fresh seeds per arm's re-run (default 10)")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--stage", nargs="+", choices=STAGES, default=None, metavar="STAGE",
                   help=f"run only these, of {', '.join(STAGES)} (default: all, in that order)")
    r.add_argument("--jobs", type=int, default=None,
                   help="tune workers per study (default 1); re-run processes at a time (default: every core)")
    r.add_argument("--trial-seed", type=int, default=1, help="the seed of every trial (default 1)")
    r.add_argument("--seed-start", type=int, default=1001, help="the re-runs' first seed (default 1001)")
    r.add_argument("--sampler", default="tpe", choices=tune.SAMPLERS)
    r.add_argument("--pruner", default="median", choices=tune.PRUNERS)
    r.add_argument("--retry-crashed", action="store_true", help="re-run crashed re-runs")
    for name, what in (("status", "what is done and what is left (exit 0: everything is done, 1: not yet)"),
                       ("report", "write DIR/report.md and report.json again, from DIR's files")):
        sub.add_parser(name, help=what).add_argument("dir", metavar="DIR")
    return p


def stoppable_by_sigint() -> None:
    """Make SIGINT stop a chunk (KeyboardInterrupt: the trial in flight is left to resume) even
    where the launcher ignored it: a shell starts a background job (``cmd &``, ``nohup``) with
    SIGINT ignored, and Python then never installs its handler, so ``kill -INT`` did nothing."""
    import signal

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: Sequence[str] | None = None) -> int:
    from ppobr.cli import user_errors

    args, extra = _parser().parse_known_args(list(sys.argv[1:] if argv is None else argv))
    try:
        if args.cmd == "run":
            stoppable_by_sigint()
            return run_main(args, list(extra))
        if extra:
            raise ValueError(f"unknown arguments: {' '.join(extra)}")
        out = Path(args.dir)
        state = read_state(out)
        if args.cmd == "report":
            print(build_tuning_report(out))
            return 0
        lines, done = status_lines(out, state)
        print("\n".join(lines))
        return 0 if done else 1
    except user_errors() as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
