"""The fan-out: every (task, method, seed) of an experiment, run locally or on a Ray cluster,
many to a process where they can be, into a results directory (:mod:`ppobr.experiments.results`).

A run whose summary says ``ok`` is skipped, so an interrupted experiment resumes and a larger
one (more seeds, more methods) runs only what is new; a run directory with a checkpoint but no
summary is continued with ``--resume``. A run that fails is recorded with ``status: crashed``
and its error; it is never silently dropped.

Single-agent MLP runs of one task whose commands differ only in seed and schedule train as a
population (:class:`ppobr.ppo.PPOPopulation`: one process, stacked parameters, batched
updates), up to ``population`` members to a process; each member still has its own run
directory and summary, so the layout is the same as for separate runs. The summary's
``population`` says how many runs shared the process (and so its ``wall_s``).

``ppobr compare`` and the repository's benchmark suite (``python -m benchmarks run``) both run
through :func:`run_specs`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ppobr.experiments.parked import fetch_parked, parked_path, unpark
from ppobr.experiments.results import (
    RunLike,
    check_manifest,
    existing_manifest,
    git_commit,
    keep_config,
    run_dir_of,
    siblings,
    summarize_run,
    summary_path,
)

__all__ = ["run_specs", "group_specs", "population_key", "population_main", "execute_group"]


def _prepare(spec: RunLike, results: Path) -> tuple[list[str], list[str], Path]:
    """(the command as shown, the argv to execute, the run dir); resumes a checkpointed run."""
    run_dir = run_dir_of(results, spec)
    cmd = spec.command(str(run_dir))
    resume = (run_dir / "checkpoints" / "latest.pt").exists()
    if run_dir.exists() and not resume:
        shutil.rmtree(run_dir)  # started but never checkpointed: start over
    run_dir.mkdir(parents=True, exist_ok=True)
    return cmd, cmd + (["--resume"] if resume else []), run_dir


def _finish(spec: RunLike, cmd: list[str], run_dir: Path, rc: int | str, wall: float) -> dict[str, Any]:
    summary: dict[str, Any] = {**spec.to_dict(), "command": " ".join(cmd), "wall_s": wall}
    if rc == 0:
        try:
            summary.update(status="ok", **summarize_run(run_dir))
        except (ValueError, KeyError) as exc:
            summary.update(status="crashed", error=f"finished but unreadable metrics: {exc}")
    else:
        tail = (run_dir / "output.log").read_text(errors="replace").strip().splitlines()[-3:]
        summary.update(status="crashed", returncode=rc, error=" | ".join(tail))
    return summary


# ---------------------------------------------------------------------------- populations
_MEMBER_FLAGS = ("--seed", "--run-dir", "--schedule")


def population_key(spec: RunLike) -> tuple | None:
    """Runs with the same key can train in one population (None: this run trains alone)."""
    if spec.task.kind != "gym":
        return None
    from ppobr.families import find_family
    from ppobr.ppo.envs import env_family, split_env
    from ppobr.schedules import KL_SHORTCUTS

    try:
        family = env_family(spec.task.env)
    except (ValueError, ImportError):  # not resolvable here: the run's own process will say why
        family = find_family(split_env(spec.task.env)[1])
    if not family.populations:
        return None  # a family whose network trains eagerly (Atari's CNN): one run per process
    cmd = spec.command("RUN")
    if cmd[:2] != ["ppobr", "train"]:
        return None  # another library's run (benchmarks.peers): its own process
    shared, sched = [], None
    i = 0
    while i < len(cmd):
        if cmd[i] in _MEMBER_FLAGS:
            if cmd[i] == "--schedule":
                sched = cmd[i + 1]
            i += 2
            continue
        shared.append(cmd[i])
        i += 1
    objective = "kl" if sched in KL_SHORTCUTS else "clip"  # one objective per population
    return (spec.task.name, objective, tuple(shared))


def group_specs(todo: list[RunLike], population: int) -> list[list[RunLike]]:
    """Split the runs to do into processes: populations of at most ``population`` runs that
    share a :func:`population_key` (split evenly), the rest alone."""
    groups: dict[tuple, list[RunLike]] = {}
    out: list[list[RunLike]] = []
    for spec in todo:
        key = population_key(spec) if population > 1 else None
        if key is None:
            out.append([spec])
        else:
            groups.setdefault(key, []).append(spec)
    for specs in groups.values():
        chunks = -(-len(specs) // population)
        out.extend(specs[i::chunks] for i in range(chunks))
    return out


def population_main(members: list[tuple[list[str], str]]) -> int:
    """Train ``[(argv, run_dir), ...]`` (each argv a ``ppobr train ...`` command) as one
    population; write each member's ``status.json``. Returns 0 if every member finished."""
    from ppobr.config import cli_config
    from ppobr.ppo import PPOConfig, PPOPopulation

    configs = [cli_config(PPOConfig, argv[2:], prog="ppobr train") for argv, _ in members]
    pop = PPOPopulation(configs)
    try:
        pop.train()
    finally:
        pop.close()
    for k, (_, run_dir) in enumerate(members):
        status = {"status": "crashed", "error": pop.failed[k]} if k in pop.failed else {"status": "ok"}
        (Path(run_dir) / "status.json").write_text(json.dumps(status) + "\n")
    return 1 if pop.failed else 0


def _finish_member(spec: RunLike, cmd: list[str], run_dir: Path, rc: int | str, wall: float,
                   size: int, log: Path) -> dict[str, Any]:
    status_file = run_dir / "status.json"
    status = json.loads(status_file.read_text()) if status_file.is_file() else None
    if log != run_dir / "output.log" and log.is_file():
        shutil.copyfile(log, run_dir / "output.log")
    if status is not None:
        status_file.unlink()
        rc = 0 if status["status"] == "ok" else "diverged"
    out = _finish(spec, cmd, run_dir, rc, wall)
    if status is not None and status["status"] != "ok":
        out["error"] = status["error"]
    if size > 1:
        out["population"] = size
    return out


def _prepare_group(group: list[RunLike], results: Path):
    prepared = [_prepare(spec, results) for spec in group]
    log = prepared[0][2] / "output.log" if len(group) == 1 else \
        results / "logs" / f"{group[0].run_id.replace('/', '__')}+{len(group) - 1}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    return prepared, log


def execute_group(group: list[RunLike], results: Path, timeout: float | None,
                  cwd: str | None = None) -> list[dict[str, Any]]:
    """Run one spec, or a population, in a fresh interpreter (the Ray backend), from ``cwd``
    (None: this process's working directory)."""
    if len(group) == 1:
        return [_execute(group[0], results, timeout, cwd)]
    prepared, log = _prepare_group(group, results)
    members = results / "logs" / (log.stem + ".members.json")
    members.write_text(json.dumps([[argv, str(run_dir)] for _, argv, run_dir in prepared]))
    t0 = time.time()
    with open(log, "a") as out:
        try:
            rc: int | str = subprocess.run(
                [sys.executable, "-m", "ppobr.experiments.runner", "population", str(members)],
                stdout=out, stderr=subprocess.STDOUT, timeout=timeout, cwd=cwd).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    wall = time.time() - t0
    return [_finish_member(spec, cmd, run_dir, rc, wall, len(group), log)
            for spec, (cmd, _, run_dir) in zip(group, prepared)]


def _execute(spec: RunLike, results: Path, timeout: float | None, cwd: str | None) -> dict[str, Any]:
    """Run one spec in a fresh interpreter (used by the Ray backend)."""
    cmd, argv, run_dir = _prepare(spec, results)
    if argv[0] == "ppobr":
        argv = [sys.executable, "-m", "ppobr.cli", *argv[1:]]
    elif argv[0] == "python":
        argv = [sys.executable, *argv[1:]]
    t0 = time.time()
    with open(run_dir / "output.log", "a") as log:
        try:
            rc: int | str = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, timeout=timeout,
                                           cwd=cwd,
                                           env={**os.environ, "TRL_EXPERIMENTAL_SILENCE": "1"}).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    return _finish(spec, cmd, run_dir, rc, time.time() - t0)


def _child_main(argv: list, log_path: str) -> None:
    """Body of a forked worker: output to the run's log, then the command's own entry point
    (``argv`` a command), or a population (``argv`` a list of ``(command, run_dir)``)."""
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    # rebind the Python-level streams too (the parent's may be a capture object, not fd 1/2)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    os.environ["TRL_EXPERIMENTAL_SILENCE"] = "1"
    rc = 1
    try:
        if isinstance(argv[0], tuple):
            from ppobr.cli import user_errors

            try:
                rc = population_main(argv)
            except user_errors() as exc:
                print(f"error: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}")
                rc = 2
        elif argv[0] == "ppobr":
            from ppobr.cli import main as cli_main

            rc = cli_main(argv[1:])
        else:  # python -m MODULE ARGS
            import importlib

            rc = importlib.import_module(argv[2]).main(argv[3:]) or 0
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)


def _run_local(groups: list[list[RunLike]], results: Path, jobs: int, timeout: float | None, record) -> None:
    """Fork one worker per process-worth of runs (one run, or a population) from this
    (single-threaded) process, ``jobs`` at a time.

    The parent imports the trainers once, so a forked run starts in milliseconds instead of
    paying the torch / gymnasium import on every run.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    import ppobr.cli  # noqa: F401  (pre-import for the forked children)
    import ppobr.ppo.population  # noqa: F401
    import ppobr.ppo.trainer  # noqa: F401
    try:  # the multi-agent trainer too, so every run of a suite uses the code it started with
        import ppobr.marl.trainer  # noqa: F401
    except ImportError:
        pass

    ctx = mp.get_context("fork")
    queue = list(groups)
    running: dict[int, tuple[Any, list[RunLike], list, Path, float]] = {}
    while queue or running:
        while queue and len(running) < max(1, jobs):
            group = queue.pop(0)
            prepared, log = _prepare_group(group, results)
            if len(group) == 1:
                args = (prepared[0][1], str(log))
            else:
                args = ([(argv, str(run_dir)) for _, argv, run_dir in prepared], str(log))
            proc = ctx.Process(target=_child_main, args=args, daemon=False)
            proc.start()
            running[proc.sentinel] = (proc, group, prepared, log, time.time())
        ready = wait(list(running), timeout=1.0)
        now = time.time()
        for sentinel in list(running):
            proc, group, prepared, log, t0 = running[sentinel]
            timed_out = sentinel not in ready and timeout is not None and now - t0 > timeout
            if timed_out:
                proc.kill()
            if timed_out or sentinel in ready:
                proc.join()
                del running[sentinel]
                rc = "timeout" if timed_out else proc.exitcode
                for spec, (cmd, _, run_dir) in zip(group, prepared):
                    record(spec, _finish_member(spec, cmd, run_dir, rc, now - t0, len(group), log))



def run_specs(specs: list[RunLike], results: str | os.PathLike[str], *, jobs: int = 2,
              backend: str = "local", address: str | None = None, timeout: float | None = None,
              retry_crashed: bool = False, population: int = 10,
              read_with: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Run every spec not already finished; return all summaries (old and new). Runs that can
    share a process train as populations of at most ``population`` (1: every run alone);
    ``jobs`` processes run at a time, and ``timeout`` is per process. ``read_with`` names sibling
    results directories (of the same suite and scale) that this one's report reads as well: it
    is recorded in ``suite.json``, and a run finished there is not run again here."""
    results = Path(results)
    if not specs:
        raise ValueError("nothing to run: the selection of tasks and methods is empty")
    suite, scale = specs[0].suite, specs[0].scale
    old = existing_manifest(results, suite, scale)
    recorded = list(dict.fromkeys([*(old or {}).get("read_with", []), *read_with]))
    siblings_ = siblings(results, recorded, suite, scale)  # checked before anything is written
    todo, done = [], []
    for spec in specs:
        there = [summary_path(o, spec) for o in siblings_ if summary_path(o, spec).exists()]
        if there:  # finished in a directory read with this one: its run, not ours
            done.append(json.loads(there[0].read_text()))
            continue
        p = summary_path(results, spec)
        if p.exists():
            s = json.loads(p.read_text())
            if s.get("status") == "ok" or (s.get("status") == "crashed" and not retry_crashed):
                done.append(s)
                continue
        todo.append(spec)
    for spec in todo:  # parked elsewhere (and not started here): unpacked before anything starts
        run_dir = run_dir_of(results, spec)
        if not (run_dir / "checkpoints" / "latest.pt").exists() and (archive := fetch_parked(results, spec)):
            shutil.rmtree(run_dir, ignore_errors=True)
            unpark(archive, run_dir)
    # a resume that runs nothing and reads nothing new leaves suite.json as it was
    if old is None or todo or recorded != old.get("read_with", []):
        check_manifest(results, suite, scale, read_with)
    (results / "summaries").mkdir(parents=True, exist_ok=True)
    groups = group_specs(todo, population)
    commit = git_commit()  # the code every run launched from here trains with
    print(f"{len(done)} runs already finished, {len(todo)} to run in {len(groups)} processes "
          f"({backend}, {jobs} at a time)", flush=True)

    def record(spec: RunLike, summary: dict[str, Any]) -> None:
        summary.setdefault("commit", commit)
        tmp = summary_path(results, spec).with_suffix(".tmp")
        tmp.write_text(json.dumps(summary) + "\n")
        os.replace(tmp, summary_path(results, spec))
        keep_config(results, spec)
        if summary["status"] == "ok":  # finished: its parked copy is spent
            parked_path(results, spec).unlink(missing_ok=True)
        fr = summary.get("final_return")
        shown = f"final return {fr:.2f}" if isinstance(fr, (int, float)) else summary.get("error", "")[:120]
        print(f"[{summary['status']}] {spec.run_id}  {shown}  ({summary['wall_s']:.0f}s)", flush=True)
        done.append(summary)

    if backend == "ray":
        try:
            import ray
        except ImportError:
            raise ImportError("--backend ray needs ray: pip install 'ppobr[ray]'") from None
        # Ray workers do not share the driver's working directory: give them absolute paths
        # (on a multi-node cluster, RESULTS must be on a filesystem every node mounts)
        results = results.resolve()
        ray.init(address=address)
        remote = ray.remote(num_cpus=1)(execute_group)
        futures = {remote.remote(g, results, timeout, os.getcwd()): g for g in groups}
        pending = list(futures)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for spec, summary in zip(futures[ready[0]], ray.get(ready[0])):
                record(spec, summary)
    elif backend == "local":
        _run_local(groups, results, jobs, timeout, record)
    else:
        raise ValueError(f"unknown backend {backend!r}; choose local or ray")
    return done


if __name__ == "__main__":  # python -m ppobr.experiments.runner population MEMBERS.json (the Ray backend)
    if len(sys.argv) != 3 or sys.argv[1] != "population":
        sys.exit("usage: python -m ppobr.experiments.runner population MEMBERS.json")
    sys.exit(population_main([(a, d) for a, d in json.loads(Path(sys.argv[2]).read_text())]))
