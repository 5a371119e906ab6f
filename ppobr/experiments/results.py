"""A results directory: where each run of an experiment lives, what its summary holds, and the
manifest that says which code and machine produced it. :mod:`ppobr.experiments.runner` fills
it; ``ppobr compare`` and the repository's benchmark suite both read it.

Layout::

    RESULTS/
      suite.json                     which suite and scale, commit, machine, package versions
      runs/<task>/<method>/seed<k>/  the ordinary ppobr run directory (+ output.log)
      summaries/<task>__<method>__seed<k>.json   what a report reads
      configs/<task>__<method>__seed<k>.json     the run's resolved config.json, kept with it

Run directories are not meant to be committed, and neither are checkpoints: history would keep
every archive forever. To carry an unfinished run to another machine or a fresh clone,
:func:`ppobr.experiments.parked.park` packs each checkpointed run without a summary into
``RESULTS/parked/<task>__<method>__seed<k>.tar.gz`` (ignored by git) and, in a git checkout,
puts the archives of every results directory on the side branch ``parked``: one commit with no
parent, *replaced* at each park (:func:`publish_parked`), so main never holds an archive and the
branch holds only the runs in flight. The runner unpacks an archive from the directory or, in
a fresh clone, from that branch (``parked`` or ``origin/parked``), resumes from its checkpoint,
and drops the archive once the run has finished.

A run is anything shaped like :class:`RunLike` (the benchmark suite's ``RunSpec``, compare's
``CompareRun``): the runner reads only the attributes the protocol names.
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
from typing import Any, Protocol

try:
    import fcntl
except ImportError:  # Windows has no fcntl
    fcntl = None

from ppobr.experiments import stats
from ppobr.versions import package_versions

__all__ = ["RunLike", "summarize_run", "summary_path", "run_dir_of", "config_path", "keep_config",
           "machine_info", "cpu_model", "git_commit", "siblings",
           "existing_manifest", "check_manifest", "ResultsMismatchError"]


class TaskLike(Protocol):
    name: str
    kind: str
    """gym (``ppobr train``), marl (``ppobr train-marl``), or another kind (never a population)."""
    env: str


class MethodLike(Protocol):
    name: str


class RunLike(Protocol):
    """What the runner needs of one (task, method, seed)."""

    suite: str
    scale: str
    task: TaskLike
    method: MethodLike
    seed: int

    @property
    def run_id(self) -> str: ...

    def command(self, run_dir: str) -> list[str]:
        """The argv that trains it into ``run_dir`` (``ppobr ...`` or ``python -m MODULE ...``)."""
        ...

    def to_dict(self) -> dict[str, Any]:
        """What its summary records about it (task, task_kind, method, seed, ...)."""
        ...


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


def _spec_stem(spec: RunLike) -> str:
    return _stem(spec.task.name, spec.method.name, spec.seed)


def _summary_file(results: Path, stem: str) -> Path:
    return results / "summaries" / f"{stem}.json"


def summary_path(results: Path, spec: RunLike) -> Path:
    return _summary_file(results, _spec_stem(spec))


def run_dir_of(results: Path, spec: RunLike) -> Path:
    return results / "runs" / spec.task.name / spec.method.name / f"seed{spec.seed}"


def config_path(results: Path, spec: RunLike) -> Path:
    """Where the run's resolved config is committed: ``configs/`` beside ``summaries/`` (run
    directories are not committed, so without this copy the config would go with them)."""
    return results / "configs" / f"{_spec_stem(spec)}.json"


def keep_config(results: Path, spec: RunLike) -> Path | None:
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


def existing_manifest(results: Path, suite: str, scale: str) -> dict[str, Any] | None:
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


def check_manifest(results: Path, suite: str, scale: str, read_with: Sequence[str] = ()) -> None:
    with _locked(results):
        _record_invocation(results, suite, scale, read_with)


def _record_invocation(results: Path, suite: str, scale: str, read_with: Sequence[str]) -> None:
    manifest = results / "suite.json"
    old = existing_manifest(results, suite, scale)  # read under the lock: every entry so far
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
    """This process's command line as a user typed it: ``python -m PACKAGE ...`` when it runs a
    package's ``__main__`` (``python -m benchmarks run ...``), else the script's name (``ppobr
    compare ...``)."""
    script = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("python")
    head = ["python", "-m", script.parent.name] if script.name == "__main__.py" else [script.name]
    return " ".join([*head, *sys.argv[1:]])
