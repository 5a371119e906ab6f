"""Runs in flight, carried to another machine or a fresh clone without a checkpoint archive in
main's history: :func:`park` packs each checkpointed, unfinished run of a results directory
into ``RESULTS/parked/`` (ignored by git) and :func:`publish_parked` puts every archive on the
side branch ``parked`` as one parentless commit, replaced at each park; :func:`fetch_parked`
takes an archive back from that branch in a fresh clone, :func:`unpark` unpacks it to resume.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

from ppobr.experiments.results import RunLike, _spec_stem, _stem, _summary_file

__all__ = ["PARKED_BRANCH", "ParkedRunError", "park", "unpark", "parked_path", "publish_parked", "fetch_parked"]


class ParkedRunError(ValueError):
    """A parked run's archive cannot be unpacked into a run directory to resume."""


def _parked_file(results: Path, stem: str) -> Path:
    return results / "parked" / f"{stem}.tar.gz"


def parked_path(results: Path, spec: RunLike) -> Path:
    """Where :func:`park` puts the run's unfinished run directory (an archive git ignores)."""
    return _parked_file(results, _spec_stem(spec))


def park(results: str | os.PathLike[str]) -> list[Path]:
    """Pack every run of ``results`` that has a checkpoint but no finished summary into
    ``results/parked/`` (config, metrics, TensorBoard events, output log and the last
    checkpoint) and onto the side branch (:func:`publish_parked`), so that pushing that branch
    carries them to a fresh clone, where ``run`` resumes them; main is never asked to hold an
    archive. Archives of runs that have since finished are removed. Returns the archives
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
    publish_parked(results)
    return written


PARKED_BRANCH = "parked"
"""The side branch :func:`publish_parked` replaces with the archives of the runs in flight."""


def _git(args: list[str], cwd: Path, env: dict[str, str] | None = None, data: bytes | None = None) -> str:
    out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, input=data, check=True,
                         env=None if env is None else {**os.environ, **env})
    return out.stdout.decode().strip()


def _repo_root(path: Path) -> Path | None:
    try:
        return Path(_git(["rev-parse", "--show-toplevel"], path.resolve()))
    except (subprocess.CalledProcessError, FileNotFoundError, NotADirectoryError):
        return None


def publish_parked(results: Path, branch: str = PARKED_BRANCH) -> str | None:
    """Replace ``branch`` with one parentless commit holding every parked archive of the
    repository: those of ``results`` as they are on disk now (a finished run's archive is
    gone), those of other results directories as the branch held them. Returns the commit, or
    None outside a git checkout. Push it with ``git push --force origin parked``."""
    import tempfile

    root = _repo_root(results)
    if root is None:
        return None
    here = (results.resolve() / "parked").relative_to(root).as_posix()
    with tempfile.TemporaryDirectory() as tmp:
        env = {"GIT_INDEX_FILE": str(Path(tmp) / "index")}
        try:
            _git(["read-tree", f"refs/heads/{branch}^{{tree}}"], root, env)
        except subprocess.CalledProcessError:
            _git(["read-tree", "--empty"], root, env)
        old = [p for p in _git(["ls-files"], root, env).splitlines() if p.startswith(here + "/")]
        if old:
            _git(["update-index", "--force-remove", "--", *old], root, env)
        for f in sorted((results / "parked").glob("*.tar.gz")):
            blob = _git(["hash-object", "-w", str(f)], root)
            _git(["update-index", "--add", "--cacheinfo", f"100644,{blob},{here}/{f.name}"], root, env)
        tree = _git(["write-tree"], root, env)
        commit = _git(["commit-tree", tree, "-m", "runs in flight: parked archives (replaced at each park)"], root)
        _git(["update-ref", f"refs/heads/{branch}", commit], root)
    return commit


def fetch_parked(results: Path, spec: RunLike, branch: str = PARKED_BRANCH) -> Path | None:
    """The run's archive on disk, or copied there from ``branch`` (local, else ``origin/``) in
    a fresh clone; None if neither holds it."""
    target = parked_path(results, spec)
    if target.is_file():
        return target
    root = _repo_root(results) if results.exists() else None
    if root is None:
        return None
    rel = target.resolve().relative_to(root).as_posix() if target.parent.exists() else \
        (results.resolve() / "parked" / target.name).relative_to(root).as_posix()
    for ref in (branch, f"origin/{branch}"):
        try:
            data = subprocess.run(["git", "show", f"{ref}:{rel}"], cwd=root, capture_output=True, check=True).stdout
        except subprocess.CalledProcessError:
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        return target
    return None


def unpark(archive: Path, run_dir: Path) -> None:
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
