"""Experiment tracking with Weights & Biases: CleanRL's ``--track``, one hook for every trainer.

A run whose config has ``track`` on mirrors to W&B what its metrics file and TensorBoard get:
:class:`ppobr.runlog.MetricsLogger` hands every row to :meth:`Tracker.log`, under the names
TensorBoard shows (``charts/episode_return_mean``, ``train/epsilon``, ...) with ``global_step``
as the x axis, so ``ppobr train``, ``ppobr train-marl``, populations (``--seeds``) and
``ppobr compare`` all log through the same few lines. The run's config (``config.json``, as
resolved) is the W&B run's config. ``ppobr evaluate RUN --video DIR --track`` adds the
evaluation's returns and its videos to the same W&B run.

CleanRL's ``wandb.init`` arguments, with two differences, each for a reason:

* scalars are logged directly, not by ``sync_tensorboard=True``: TensorBoard is optional here
  (``--no-tensorboard``), and one writer that feeds both never logs a row twice;
* videos are logged as files by ``ppobr evaluate``, not by ``monitor_gym=True``: the
  multi-agent trainer's videos never pass through Gymnasium's ``RecordVideo``.

The W&B run id is kept in ``RUN_DIR/wandb.json``, so ``--resume`` continues the same W&B run
(W&B cannot drop what it was sent: iterations logged after the last checkpoint of an
interrupted run show twice). ``WANDB_MODE=offline`` logs without an account or a network;
``wandb sync`` uploads later. ``wandb`` is an extra: ``pip install 'ppobr[track]'``.
"""

from __future__ import annotations

import json
import os
import re
import secrets
from pathlib import Path
from typing import Any

__all__ = ["Tracker", "import_wandb", "log_evaluation", "WANDB_FILE", "INSTALL"]

WANDB_FILE = "wandb.json"
"""In a run directory: the W&B run's id, project and entity (what ``--resume`` continues)."""
INSTALL = "pip install 'ppobr[track]'"
STEP = "global_step"


def import_wandb() -> Any:
    """``wandb``, or one ImportError line naming the pip command."""
    try:
        import wandb
    except ImportError:
        raise ImportError(f"--track logs to Weights & Biases, which is not installed: {INSTALL}") from None
    return wandb


def run_name(run_dir: Path, config: dict[str, Any]) -> str:
    """``--run-name``, or the run directory's name (CleanRL's ``<env>__<schedule>__<seed>__<time>``
    when ppobr chose it). A run that is one of many adds where it stands: a population's member
    its ``<population>__seed-N``, a ``ppobr compare`` run its ``<env>__<schedule>__seedN``."""
    parts = [run_dir.name]
    if (run_dir.parent / "population.json").is_file():
        parts = [run_dir.parent.name, run_dir.name]
    elif re.fullmatch(r"seed\d+", run_dir.name) and len(run_dir.parents) > 2 and run_dir.parents[2].name == "runs":
        parts = [run_dir.parents[1].name, run_dir.parent.name, run_dir.name]  # RESULTS/runs/<env>/<schedule>/seedN
    if config.get("run_name"):
        return "__".join([str(config["run_name"]), *parts]) if len(parts) > 1 else str(config["run_name"])
    return "__".join(parts)


class Tracker:
    """One W&B run, fed by a run's :class:`~ppobr.runlog.MetricsLogger`."""

    def __init__(self, run: Any) -> None:
        self.run = run

    @classmethod
    def open(cls, run_dir: str | os.PathLike[str], config: dict[str, Any]) -> Tracker:
        """Start (or, when ``run_dir`` holds ``wandb.json``, continue) the run's W&B run."""
        wandb = import_wandb()
        run_dir = Path(run_dir)
        path = run_dir / WANDB_FILE
        saved = json.loads(path.read_text()) if path.is_file() else {}
        project = config.get("wandb_project") or saved.get("project") or "ppobr"
        entity = config.get("wandb_entity") or saved.get("entity")
        run_id = saved.get("id") if saved.get("project", project) == project else None
        run_id = run_id or secrets.token_hex(4)  # W&B's own ids are 8 characters too
        # the id is on disk before W&B starts, so a run killed at once still resumes the same one
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"id": run_id, "project": project, "entity": entity}, indent=2) + "\n")
        os.replace(tmp, path)
        run = wandb.init(project=project, entity=entity, name=run_name(run_dir, config), id=run_id,
                         resume="allow", config=config, save_code=True, reinit="create_new")
        run.define_metric(STEP)
        run.define_metric("*", step_metric=STEP)
        return cls(run)

    def log(self, scalars: dict[str, float], step: int) -> None:
        self.run.log({**scalars, STEP: step})

    def log_videos(self, directory: str | os.PathLike[str], step: int, key: str = "videos/evaluate") -> int:
        """Every ``.mp4`` under ``directory`` (in name order); returns how many."""
        wandb = import_wandb()
        files = sorted(Path(directory).rglob("*.mp4"))
        for k, f in enumerate(files):
            self.run.log({key if len(files) == 1 else f"{key}/{k}": wandb.Video(str(f), format="mp4"), STEP: step})
        return len(files)

    def finish(self) -> None:
        self.run.finish()


def log_evaluation(run_dir: str | os.PathLike[str], config: dict[str, Any], step: int, result: dict[str, Any],
                   video: str | None = None) -> Tracker:
    """``ppobr evaluate --track``: the evaluation's numbers (``eval/...``) and ``video``'s episodes,
    into the run's W&B run (continued from ``wandb.json``), at ``step`` (the run's last)."""
    tracker = Tracker.open(run_dir, config)
    try:
        scalars = {f"eval/{k}": float(v) for k, v in result.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)}
        tracker.log(scalars, step)
        if video is not None:
            tracker.log_videos(video, step)
    finally:
        tracker.finish()
    return tracker
