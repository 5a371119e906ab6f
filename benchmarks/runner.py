"""Runs (task x method x seed) as independent processes, locally or on a Ray cluster.

Layout of a results directory::

    RESULTS/
      suite.json                     which suite and scale, commit, machine, package versions
      runs/<task>/<method>/seed<k>/  the ordinary ppobr run directory (+ output.log)
      summaries/<task>__<method>__seed<k>.json   what the report reads

A run whose summary says ``ok`` is skipped, so an interrupted suite resumes; a run directory
with a checkpoint but no summary is continued with ``--resume``. A run that fails is recorded
with ``status: crashed`` and its error, and the report lists it; it is never silently dropped.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.suites import RunSpec
from ppobr.versions import package_versions

__all__ = ["run_specs", "summarize_run", "summary_path", "machine_info", "ResultsMismatchError"]

CURVE_POINTS = 200


class ResultsMismatchError(ValueError):
    """The results directory belongs to another suite or scale."""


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


def machine_info() -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {"platform": platform.platform(),
                            "processor": platform.processor() or platform.machine(),
                            "cpus": os.cpu_count(), "python": platform.python_version(),
                            "torch": torch.__version__}
    try:  # Linux: the CPU model and the memory, so a reader can compare machines
        with open("/proc/cpuinfo") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), None)
        with open("/proc/meminfo") as fh:
            kib = next((int(ln.split()[1]) for ln in fh if ln.startswith("MemTotal:")), None)
        if model:
            info["cpu_model"] = model
        if kib:
            info["memory_gib"] = round(kib / 2**20, 1)
    except OSError:
        pass
    return info


def summary_path(results: Path, spec: RunSpec) -> Path:
    return results / "summaries" / f"{spec.task.name}__{spec.method.name}__seed{spec.seed}.json"


def run_dir_of(results: Path, spec: RunSpec) -> Path:
    return results / "runs" / spec.task.name / spec.method.name / f"seed{spec.seed}"


def _downsample(points: list[list[float]], n: int = CURVE_POINTS) -> list[list[float]]:
    if len(points) <= n:
        return points
    step = (len(points) - 1) / (n - 1)
    return [points[round(i * step)] for i in range(n)]


def summarize_run(run_dir: Path) -> dict[str, Any]:
    """The numbers the report needs, computed from metrics.jsonl (curves downsampled)."""
    from ppobr.runlog import read_metrics

    rows = read_metrics(run_dir)
    if not rows:
        raise ValueError(f"{run_dir} has no metrics")
    smooth_key = "episode_return_last100" if any(r.get("episode_return_last100") is not None for r in rows) \
        else "episode_return_mean"
    curve = [[r["global_step"], r[smooth_key]] for r in rows if r.get(smooth_key) is not None]
    raw = [r["episode_return_mean"] for r in rows if r.get("episode_return_mean") is not None]
    if smooth_key == "episode_return_mean":
        # no last-100 window: smooth with a moving average over 10% of the iterations
        w = max(1, len(curve) // 10)
        vals = [c[1] for c in curve]
        curve = [[c[0], statistics.fmean(vals[max(0, i - w + 1): i + 1])] for i, c in enumerate(curve)]
    tail = raw[-max(1, len(raw) // 5):]
    sched = [r["schedule_time_s"] for r in rows if r.get("schedule_time_s") is not None]
    total = rows[-1].get("time_s")
    eps_keys = sorted({k for r in rows for k in r if k == "epsilon" or k.startswith("epsilon/")})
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
        "curve": _downsample(curve),
        "epsilon": {k: _downsample([[r["global_step"], r[k]] for r in rows if r.get(k) is not None])
                    for k in eps_keys},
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


def _child_main(argv: list[str], log_path: str) -> None:
    """Body of a forked worker: output to the run's log, then the command's own entry point."""
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    # rebind the Python-level streams too (the parent's may be a capture object, not fd 1/2)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    os.environ["TRL_EXPERIMENTAL_SILENCE"] = "1"
    rc = 1
    try:
        if argv[0] == "ppobr":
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


def _run_local(todo: list[RunSpec], results: Path, jobs: int, timeout: float | None, record) -> None:
    """Fork one worker per run from this (single-threaded) process, ``jobs`` at a time.

    The parent imports the trainers once, so a forked run starts in milliseconds instead of
    paying the torch / gymnasium import on every run.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    import ppobr.cli  # noqa: F401  (pre-import for the forked children)
    import ppobr.ppo.trainer  # noqa: F401
    try:  # the multi-agent trainer too, so every run of a suite uses the code it started with
        import ppobr.marl.trainer  # noqa: F401
    except ImportError:
        pass

    ctx = mp.get_context("fork")
    queue = list(todo)
    running: dict[int, tuple[Any, RunSpec, list[str], Path, float]] = {}
    while queue or running:
        while queue and len(running) < max(1, jobs):
            spec = queue.pop(0)
            cmd, argv, run_dir = _prepare(spec, results)
            proc = ctx.Process(target=_child_main, args=(argv, str(run_dir / "output.log")), daemon=False)
            proc.start()
            running[proc.sentinel] = (proc, spec, cmd, run_dir, time.time())
        ready = wait(list(running), timeout=1.0)
        now = time.time()
        for sentinel in list(running):
            proc, spec, cmd, run_dir, t0 = running[sentinel]
            if sentinel not in ready and timeout is not None and now - t0 > timeout:
                proc.kill()
                proc.join()
                del running[sentinel]
                record(spec, _finish(spec, cmd, run_dir, "timeout", now - t0))
            elif sentinel in ready:
                proc.join()
                del running[sentinel]
                record(spec, _finish(spec, cmd, run_dir, proc.exitcode, now - t0))


def _check_manifest(results: Path, suite: str, scale: str) -> None:
    manifest = results / "suite.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if (old.get("suite"), old.get("scale")) != (suite, scale):
            raise ResultsMismatchError(
                f"{results} holds results of suite {old.get('suite')!r} at scale {old.get('scale')!r}, "
                f"not {suite!r} at {scale!r}; use another --results directory"
            )
        # a resumed suite may run on newer code: keep every (commit, time) it ran under
        entry = {"time": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": git_commit(),
                 "command": _command()}
        if package_versions() != old.get("packages"):
            entry["packages"] = package_versions()  # runs from here on used these
        old.setdefault("resumed", []).append(entry)
        manifest.write_text(json.dumps(old, indent=2) + "\n")
    else:
        results.mkdir(parents=True, exist_ok=True)
        manifest.write_text(json.dumps({
            "suite": suite, "scale": scale, "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "commit": git_commit(), "machine": machine_info(),
            "packages": package_versions(), "command": _command(),
        }, indent=2) + "\n")


def _command() -> str:
    return " ".join(["python", "-m", "benchmarks", *sys.argv[1:]])


def run_specs(specs: list[RunSpec], results: str | os.PathLike[str], *, jobs: int = 2,
              backend: str = "local", address: str | None = None, timeout: float | None = None,
              retry_crashed: bool = False) -> list[dict[str, Any]]:
    """Run every spec not already finished; return all summaries (old and new)."""
    results = Path(results)
    if not specs:
        raise ValueError("nothing to run: the selection of tasks and methods is empty")
    _check_manifest(results, specs[0].suite, specs[0].scale)
    (results / "summaries").mkdir(parents=True, exist_ok=True)
    todo, done = [], []
    for spec in specs:
        p = summary_path(results, spec)
        if p.exists():
            s = json.loads(p.read_text())
            if s.get("status") == "ok" or (s.get("status") == "crashed" and not retry_crashed):
                done.append(s)
                continue
        todo.append(spec)
    print(f"{len(done)} runs already finished, {len(todo)} to run ({backend}, {jobs} at a time)", flush=True)

    def record(spec: RunSpec, summary: dict[str, Any]) -> None:
        tmp = summary_path(results, spec).with_suffix(".tmp")
        tmp.write_text(json.dumps(summary) + "\n")
        os.replace(tmp, summary_path(results, spec))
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
        remote = ray.remote(num_cpus=1)(_execute)
        futures = {remote.remote(s, results, timeout): s for s in todo}
        pending = list(futures)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            record(futures[ready[0]], ray.get(ready[0]))
    elif backend == "local":
        _run_local(todo, results, jobs, timeout, record)
    else:
        raise ValueError(f"unknown backend {backend!r}; choose local or ray")
    return done
