"""Runs (task x method x seed) locally or on a Ray cluster, many to a process where they can be.

Layout of a results directory::

    RESULTS/
      suite.json                     which suite and scale, commit, machine, package versions
      runs/<task>/<method>/seed<k>/  the ordinary ppobr run directory (+ output.log)
      summaries/<task>__<method>__seed<k>.json   what the report reads
      configs/<task>__<method>__seed<k>.json     the run's resolved config.json, kept with it

A run whose summary says ``ok`` is skipped, so an interrupted suite resumes; a run directory
with a checkpoint but no summary is continued with ``--resume``. A run that fails is recorded
with ``status: crashed`` and its error, and the report lists it; it is never silently dropped.

Run directories are not committed. To carry an unfinished run to another machine or a fresh
clone, :func:`park` packs each checkpointed run without a summary into
``RESULTS/parked/<task>__<method>__seed<k>.tar.gz`` (committed with the results); a later
``run`` in a checkout that has the archive but not the run directory unpacks it and resumes
from its checkpoint, and deletes the archive once the run has finished.

Single-agent MLP runs of one task whose commands differ only in seed and schedule train as a
population (:class:`ppobr.ppo.PPOPopulation`: one process, stacked parameters, batched
updates), up to ``population`` members to a process; each member still has its own run
directory and summary, so the layout is the same as for separate runs. The summary's
``population`` says how many runs shared the process (and so its ``wall_s``).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # Windows has no fcntl
    fcntl = None

from benchmarks.suites import RunSpec
from ppobr.experiments import stats
from ppobr.versions import package_versions

__all__ = ["run_specs", "summarize_run", "summary_path", "config_path", "keep_config", "machine_info",
           "park", "parked_path", "ResultsMismatchError", "ParkedRunError"]

CURVE_POINTS = 200


class ResultsMismatchError(ValueError):
    """The results directory belongs to another suite or scale."""


class ParkedRunError(ValueError):
    """A parked run's archive cannot be unpacked into a run directory to resume."""


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, check=True)
        # "+dirty": the code differs from the commit (results being written are not code)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top).",
                                ":(top,exclude)benchmarks/results"],
                               capture_output=True, text=True, cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_model() -> str:
    """The CPU's model name (Linux), or "unknown": float rounding can differ between models."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "unknown")
    except OSError:
        return "unknown"


def machine_info() -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {"platform": platform.platform(),
                            "processor": platform.processor() or platform.machine(),
                            "cpus": os.cpu_count(), "python": platform.python_version(),
                            "torch": torch.__version__}
    if (model := cpu_model()) != "unknown":  # so a reader can compare machines
        info["cpu_model"] = model
    try:  # Linux: the memory
        with open("/proc/meminfo") as fh:
            kib = next((int(ln.split()[1]) for ln in fh if ln.startswith("MemTotal:")), None)
        if kib:
            info["memory_gib"] = round(kib / 2**20, 1)
    except OSError:
        pass
    return info


def _stem(task: str, method: str, seed: int | str) -> str:
    """A run's file name in ``summaries/``, ``configs/`` and ``parked/`` (without the suffix)."""
    return f"{task}__{method}__seed{seed}"


def _spec_stem(spec: RunSpec) -> str:
    return _stem(spec.task.name, spec.method.name, spec.seed)


def _summary_file(results: Path, stem: str) -> Path:
    return results / "summaries" / f"{stem}.json"


def _parked_file(results: Path, stem: str) -> Path:
    return results / "parked" / f"{stem}.tar.gz"


def summary_path(results: Path, spec: RunSpec) -> Path:
    return _summary_file(results, _spec_stem(spec))


def run_dir_of(results: Path, spec: RunSpec) -> Path:
    return results / "runs" / spec.task.name / spec.method.name / f"seed{spec.seed}"


def parked_path(results: Path, spec: RunSpec) -> Path:
    """Where :func:`park` puts the run's unfinished run directory (an archive that is committed)."""
    return _parked_file(results, _spec_stem(spec))


def park(results: str | os.PathLike[str]) -> list[Path]:
    """Pack every run of ``results`` that has a checkpoint but no finished summary into
    ``results/parked/`` (config, metrics, TensorBoard events, output log and the last
    checkpoint), so that committing ``results`` carries it to a fresh clone, where ``run``
    resumes it. Archives of runs that have since finished are removed. Returns the archives
    written. Safe while the runs train: each archive holds a checkpoint and the metrics up
    to it or beyond (a resume drops the rows written after its checkpoint)."""
    import tarfile

    results = Path(results)
    if not (results / "suite.json").is_file():
        raise FileNotFoundError(f"{results} is not a results directory (no suite.json)")
    written = []
    for ckpt in sorted(results.glob("runs/*/*/seed*/checkpoints/latest.pt")):
        run_dir = ckpt.parent.parent
        name = _stem(run_dir.parent.parent.name, run_dir.parent.name, run_dir.name.removeprefix("seed"))
        summary = _summary_file(results, name)
        target = _parked_file(results, name)
        if summary.is_file() and json.loads(summary.read_text()).get("status") == "ok":
            target.unlink(missing_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_suffix(".tmp")
        # the checkpoint first, then the rest (so the metrics reach at least its iteration); of
        # checkpoints/ only the last (written atomically, so whole), no temporaries
        files = [ckpt] + [f for f in sorted(run_dir.rglob("*"))
                          if f.is_file() and f.relative_to(run_dir).parts[0] != "checkpoints"]
        with tarfile.open(tmp, "w:gz") as tar:
            for f in files:
                with open(f, "rb") as fh:  # the file as opened, even if the run replaces it meanwhile
                    tar.addfile(tar.gettarinfo(arcname=str(f.relative_to(run_dir)), fileobj=fh), fh)
        os.replace(tmp, target)
        written.append(target)
    return written


def _unpark(archive: Path, run_dir: Path) -> None:
    """Unpack a parked run into ``run_dir`` (which must not exist) to resume it."""
    import tarfile

    try:
        with tarfile.open(archive, "r:gz") as tar:
            tar.extractall(run_dir, filter="data")
    except (tarfile.TarError, OSError, EOFError) as exc:
        shutil.rmtree(run_dir, ignore_errors=True)
        raise ParkedRunError(f"cannot unpack the parked run {archive} ({exc}); delete it to start "
                             f"that run over") from None
    if not (run_dir / "checkpoints" / "latest.pt").is_file():
        shutil.rmtree(run_dir, ignore_errors=True)
        raise ParkedRunError(f"the parked run {archive} holds no checkpoints/latest.pt; delete it to "
                             f"start that run over")


def config_path(results: Path, spec: RunSpec) -> Path:
    """Where the run's resolved config is committed: ``configs/`` beside ``summaries/`` (run
    directories are not committed, so without this copy the config would go with them)."""
    return results / "configs" / f"{_spec_stem(spec)}.json"


def keep_config(results: Path, spec: RunSpec) -> Path | None:
    """Copy the run directory's ``config.json`` to :func:`config_path` (None: the run wrote none)."""
    src = run_dir_of(results, spec) / "config.json"
    if not src.is_file():
        return None
    dst = config_path(results, spec)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


def _downsample(points: list[list[float]], n: int = CURVE_POINTS) -> list[list[float]]:
    if len(points) <= n:
        return points
    step = (len(points) - 1) / (n - 1)
    return [points[round(i * step)] for i in range(n)]


def reward_term_stats(rho: list[float | None]) -> dict[str, float] | None:
    """How PPO-BR's reward term rho_t behaved once it switched on (its first non-zero value):
    the share of those iterations with rho strictly inside (0.05, 0.95) (``graded``: a gradual
    contraction; a bang-bang term sits at 0 or 1), the share of steps where it moved by more
    than 0.5 from one iteration to the next (``flip_rate``), and its mean. None for schedules
    without a reward term."""
    vals = [v for v in rho if v is not None]
    on = next((i for i, v in enumerate(vals) if v > 0), None)
    if on is None:
        return None
    act = vals[on:]
    flips = [abs(b - a) > 0.5 for a, b in zip(act, act[1:])]
    return {"active_share": len(act) / len(vals),
            "graded": statistics.fmean(0.05 < v < 0.95 for v in act),
            "flip_rate": statistics.fmean(flips) if flips else 0.0,
            "mean": statistics.fmean(act)}


def _binding_keys(rows: list[dict[str, Any]]) -> list[str]:
    """The metrics that say how often a bound binds: the clip fraction (per agent too, as
    ``clip_fraction/<agent>``) and dual-clip's floor (``dual_clip_fraction``)."""
    return sorted({k for r in rows for k in r
                   if k in ("clip_fraction", "dual_clip_fraction") or k.startswith("clip_fraction/")})


def summarize_run(run_dir: Path) -> dict[str, Any]:
    """The numbers the report needs, computed from metrics.jsonl (curves downsampled)."""
    from ppobr.runlog import read_metrics

    rows = read_metrics(run_dir)
    if not rows:
        raise ValueError(f"{run_dir} has no metrics")
    smooth_key = "episode_return_last100" if any(r.get("episode_return_last100") is not None for r in rows) \
        else "episode_return_mean"
    curve = [[r["global_step"], r[smooth_key]] for r in rows if r.get(smooth_key) is not None]
    raw_rows = [r for r in rows if r.get("episode_return_mean") is not None]
    raw = [r["episode_return_mean"] for r in raw_rows]
    if smooth_key == "episode_return_mean":
        # no last-100 window: smooth with a moving average over 10% of the iterations
        w = max(1, len(curve) // 10)
        vals = [c[1] for c in curve]
        curve = [[c[0], statistics.fmean(vals[max(0, i - w + 1): i + 1])] for i, c in enumerate(curve)]
    tail = raw[-max(1, len(raw) // 5):]
    tail_steps = [r["global_step"] for r in raw_rows[-len(tail):]]
    sched = [r["schedule_time_s"] for r in rows if r.get("schedule_time_s") is not None]
    total = rows[-1].get("time_s")
    eps_keys = sorted({k for r in rows for k in r if k == "epsilon" or k.startswith("epsilon/")})
    eps = [r["epsilon"] for r in rows if r.get("epsilon") is not None]
    span = max(eps) - min(eps) if eps else 0.0
    jumps = [abs(b - a) > 0.5 * span for a, b in zip(eps, eps[1:])] if span > 0 else []
    reward_term = reward_term_stats([r.get("epsilon_rho") for r in rows])
    env = None  # the env the run actually used (a multi-agent name resolves to its newest _vN)
    if (Path(run_dir) / "config.json").is_file():
        env = json.loads((Path(run_dir) / "config.json").read_text()).get("env")
    return {
        "env": env,
        "iterations": len(rows),
        "global_step": rows[-1]["global_step"],
        "time_s": total,
        "steps_per_second": statistics.median(r["steps_per_second"] for r in rows if r.get("steps_per_second")),
        # the clip-threshold rule's own time over the run's training time, both timed in the run
        "schedule_time_s": sum(sched) if sched else None,
        "schedule_share": sum(sched) / total if sched and total else None,
        "initial_return": curve[0][1] if curve else None,
        "final_return": curve[-1][1] if curve else None,
        "final_return_key": smooth_key,
        "final_phase_std": statistics.pstdev(tail) if len(tail) > 1 else 0.0,
        # the same iterations' fluctuation around their least-squares line in env steps: a run
        # still climbing in its last fifth is not counted as unstable (the paper's "variance")
        "final_phase_detrended_std": stats.detrended_std(tail_steps, tail) if len(tail) > 1 else 0.0,
        "final_phase_start": tail_steps[0] if tail_steps else None,
        "final_phase_points": len(tail),
        # how often the threshold moves by more than half the range it covers in the run, from
        # one iteration to the next (bang-bang switching scores high, a gradual trace near 0)
        "epsilon_range": [min(eps), max(eps)] if eps else None,
        "epsilon_jump_rate": statistics.fmean(jumps) if jumps else (0.0 if eps else None),
        "reward_term": reward_term,
        "curve": _downsample(curve),
        "epsilon": {k: _downsample([[r["global_step"], r[k]] for r in rows if r.get(k) is not None])
                    for k in eps_keys},
        # how often the clip binds: the mean over the run and over its last 20% (per agent too)
        "clip_fraction": {k: {"mean": statistics.fmean(v), "final": statistics.fmean(v[-max(1, len(v) // 5):])}
                          for k in _binding_keys(rows) if (v := [r[k] for r in rows if r.get(k) is not None])},
        "clip_fraction_curve": {k: _downsample([[r["global_step"], r[k]] for r in rows if r.get(k) is not None])
                                for k in _binding_keys(rows)},
        "approx_kl": _downsample([[r["global_step"], r["approx_kl"]] for r in rows if r.get("approx_kl") is not None]),
    }


def _prepare(spec: RunSpec, results: Path) -> tuple[list[str], list[str], Path]:
    """(the command as shown, the argv to execute, the run dir); resumes a checkpointed run."""
    run_dir = run_dir_of(results, spec)
    cmd = spec.command(str(run_dir))
    resume = (run_dir / "checkpoints" / "latest.pt").exists()
    if run_dir.exists() and not resume:
        shutil.rmtree(run_dir)  # started but never checkpointed: start over
    run_dir.mkdir(parents=True, exist_ok=True)
    return cmd, cmd + (["--resume"] if resume else []), run_dir


def _finish(spec: RunSpec, cmd: list[str], run_dir: Path, rc: int | str, wall: float) -> dict[str, Any]:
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


def population_key(spec: RunSpec) -> tuple | None:
    """Runs with the same key can train in one population (None: this run trains alone)."""
    if spec.task.kind != "gym":
        return None
    from ppobr.ppo.envs import is_atari
    from ppobr.schedules import KL_SHORTCUTS

    if is_atari(spec.task.env):
        return None  # the CNN trains eagerly, one run per process
    cmd = spec.command("RUN")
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


def group_specs(todo: list[RunSpec], population: int) -> list[list[RunSpec]]:
    """Split the runs to do into processes: populations of at most ``population`` runs that
    share a :func:`population_key` (split evenly), the rest alone."""
    groups: dict[tuple, list[RunSpec]] = {}
    out: list[list[RunSpec]] = []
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


def _finish_member(spec: RunSpec, cmd: list[str], run_dir: Path, rc: int | str, wall: float,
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


def _prepare_group(group: list[RunSpec], results: Path):
    prepared = [_prepare(spec, results) for spec in group]
    log = prepared[0][2] / "output.log" if len(group) == 1 else \
        results / "logs" / f"{group[0].run_id.replace('/', '__')}+{len(group) - 1}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    return prepared, log


def _execute_group(group: list[RunSpec], results: Path, timeout: float | None) -> list[dict[str, Any]]:
    """Run one spec, or a population, in a fresh interpreter (the Ray backend)."""
    if len(group) == 1:
        return [_execute(group[0], results, timeout)]
    prepared, log = _prepare_group(group, results)
    members = results / "logs" / (log.stem + ".members.json")
    members.write_text(json.dumps([[argv, str(run_dir)] for _, argv, run_dir in prepared]))
    t0 = time.time()
    with open(log, "a") as out:
        try:
            rc: int | str = subprocess.run(
                [sys.executable, "-m", "benchmarks.runner", "population", str(members)],
                stdout=out, stderr=subprocess.STDOUT, timeout=timeout,
                cwd=Path(__file__).resolve().parent.parent).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    wall = time.time() - t0
    return [_finish_member(spec, cmd, run_dir, rc, wall, len(group), log)
            for spec, (cmd, _, run_dir) in zip(group, prepared)]


def _execute(spec: RunSpec, results: Path, timeout: float | None) -> dict[str, Any]:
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
                                           cwd=Path(__file__).resolve().parent.parent,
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


def _run_local(groups: list[list[RunSpec]], results: Path, jobs: int, timeout: float | None, record) -> None:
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
    running: dict[int, tuple[Any, list[RunSpec], list, Path, float]] = {}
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


def siblings(results: str | os.PathLike[str], names: Sequence[str], suite: str, scale: str) -> list[Path]:
    """The results directories ``names`` (beside ``results``, as in ``suite.json``'s
    ``read_with``) that ``results`` is read together with; each must hold the same suite and scale."""
    results = Path(results)
    out = []
    for name in names:
        other = results.parent / name
        if other.resolve() == results.resolve():
            raise ValueError(f"{results} cannot be read with itself (read_with {name!r})")
        if not (other / "suite.json").is_file():
            raise FileNotFoundError(f"{results} reads {other} with its own runs (read_with {name!r}), and "
                                    f"{other} is not a results directory (no suite.json)")
        theirs = json.loads((other / "suite.json").read_text())
        if (theirs.get("suite"), theirs.get("scale")) != (suite, scale):
            raise ResultsMismatchError(f"{results} reads {other} (read_with {name!r}), which holds suite "
                                       f"{theirs.get('suite')!r} at scale {theirs.get('scale')!r}, not "
                                       f"{suite!r} at {scale!r}")
        out.append(other)
    return out


def _existing_manifest(results: Path, suite: str, scale: str) -> dict[str, Any] | None:
    """``results``' suite.json (None if there is none yet), checked to hold ``suite`` at ``scale``."""
    manifest = results / "suite.json"
    if not manifest.exists():
        return None
    old = json.loads(manifest.read_text())
    if (old.get("suite"), old.get("scale")) != (suite, scale):
        raise ResultsMismatchError(
            f"{results} holds results of suite {old.get('suite')!r} at scale {old.get('scale')!r}, "
            f"not {suite!r} at {scale!r}; use another --results directory"
        )
    return old


@contextlib.contextmanager
def _locked(directory: Path):
    """Hold an exclusive lock on ``directory`` (flock on the folder itself, so nothing is
    added to it): two runs that start on one results directory at once both record their
    invocation instead of one overwriting the other's."""
    directory.mkdir(parents=True, exist_ok=True)
    if fcntl is None:  # no flock on this platform: one run per results directory at a time
        yield
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def _write_manifest(manifest: Path, content: dict[str, Any]) -> None:
    tmp = manifest.with_suffix(".tmp")
    tmp.write_text(json.dumps(content, indent=2) + "\n")
    os.replace(tmp, manifest)  # a reader never sees half a suite.json


def _check_manifest(results: Path, suite: str, scale: str, read_with: Sequence[str] = ()) -> None:
    with _locked(results):
        _record_invocation(results, suite, scale, read_with)


def _record_invocation(results: Path, suite: str, scale: str, read_with: Sequence[str]) -> None:
    manifest = results / "suite.json"
    old = _existing_manifest(results, suite, scale)  # read under the lock: every entry so far
    if old is not None:
        if read_with:
            old["read_with"] = list(dict.fromkeys([*old.get("read_with", []), *read_with]))
        # a resumed suite may run on newer code: keep every (commit, time) it ran under
        entry = {"time": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": git_commit(),
                 "command": _command()}
        if package_versions() != old.get("packages"):
            entry["packages"] = package_versions()  # runs from here on used these
        machine = machine_info()
        if machine.get("cpu_model") != old.get("machine", {}).get("cpu_model"):
            entry["machine"] = machine  # another CPU: its float rounding differs
        old.setdefault("resumed", []).append(entry)
        _write_manifest(manifest, old)
    else:
        _write_manifest(manifest, {
            "suite": suite, "scale": scale, "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "commit": git_commit(), "machine": machine_info(),
            "packages": package_versions(), "command": _command(),
            **({"read_with": list(dict.fromkeys(read_with))} if read_with else {}),
        })


def _command() -> str:
    return " ".join(["python", "-m", "benchmarks", *sys.argv[1:]])


def run_specs(specs: list[RunSpec], results: str | os.PathLike[str], *, jobs: int = 2,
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
    old = _existing_manifest(results, suite, scale)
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
        if parked_path(results, spec).is_file() and not (run_dir / "checkpoints" / "latest.pt").exists():
            shutil.rmtree(run_dir, ignore_errors=True)
            _unpark(parked_path(results, spec), run_dir)
    # a resume that runs nothing and reads nothing new leaves suite.json as it was
    if old is None or todo or recorded != old.get("read_with", []):
        _check_manifest(results, suite, scale, read_with)
    (results / "summaries").mkdir(parents=True, exist_ok=True)
    groups = group_specs(todo, population)
    commit = git_commit()  # the code every run launched from here trains with
    print(f"{len(done)} runs already finished, {len(todo)} to run in {len(groups)} processes "
          f"({backend}, {jobs} at a time)", flush=True)

    def record(spec: RunSpec, summary: dict[str, Any]) -> None:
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
            raise ImportError("--backend ray needs ray: pip install -e '.[ray]'") from None
        # Ray workers do not share the driver's working directory: give them absolute paths
        # (on a multi-node cluster, RESULTS must be on a filesystem every node mounts)
        results = results.resolve()
        ray.init(address=address)
        remote = ray.remote(num_cpus=1)(_execute_group)
        futures = {remote.remote(g, results, timeout): g for g in groups}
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


if __name__ == "__main__":  # python -m benchmarks.runner population MEMBERS.json (the Ray backend)
    if len(sys.argv) != 3 or sys.argv[1] != "population":
        sys.exit("usage: python -m benchmarks.runner population MEMBERS.json")
    sys.exit(population_main([(a, d) for a, d in json.loads(Path(sys.argv[2]).read_text())]))
