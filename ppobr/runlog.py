"""A run directory: ``config.json``, ``metrics.jsonl``, TensorBoard events, checkpoints.

Layout::

    RUN_DIR/
      config.json              the full config the run was started with
      metrics.jsonl            one JSON object per PPO iteration
      events.out.tfevents.*    TensorBoard scalars (same names, grouped train/ and charts/)
      checkpoints/latest.pt    the last checkpoint (atomic, weights_only loadable)

On resume, lines of ``metrics.jsonl`` written after the last checkpoint are dropped (they are
regenerated exactly by the resumed run) and TensorBoard purges events after that step.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from ppobr.objectives import ObjectiveSpec
from ppobr.schedules import KL_SHORTCUTS

__all__ = ["RunDir", "MetricsLogger", "read_metrics", "tensorboard_scalars", "ConfigMismatchError",
           "RunExistsError", "upgrade_config", "POPULATION_FILE", "population_members"]

CHART_KEYS = ("episode_return", "episode_length", "episodes", "steps_per_second", "global_step")


class ConfigMismatchError(ValueError):
    """``--resume`` was asked for a run started with another config."""


class RunExistsError(FileExistsError):
    """--run-dir already holds a run and --resume was not given."""


LEGACY_FIELDS = {"checkpoint_interval": "checkpoint_every"}
OBJECTIVE_FIELDS = {"kl_target": ("kl", "target"), "kl_beta": ("kl", "beta"), "dual_clip_c": ("dual-clip", "c")}
"""Config fields of one objective before ``--objective`` took parameters (``kl:target=0.02``):
field -> (objective, its spec parameter)."""
"""Config fields renamed since runs were written: a saved config's old name reads as the new one."""


def upgrade_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A saved ``config.json`` as today's fields read it: the one place old names live (renamed
    fields, the ``--schedule kl`` shortcut as a config stores it)."""
    out = dict(saved)
    for before, now in LEGACY_FIELDS.items():
        if before in out and now not in out:
            out[now] = out.pop(before)
    if str(out.get("schedule", "")).strip().lower() in KL_SHORTCUTS:
        out.update(schedule="constant", objective="kl")
    # the per-objective fields before --objective took a spec: they join the spec's parameters
    legacy = {k: out.pop(k) for k in [k for k in OBJECTIVE_FIELDS if k in out]}
    name = str(out.get("objective", "clip"))
    params = {key: legacy[field] for field, (objective, key) in OBJECTIVE_FIELDS.items()
              if field in legacy and objective == name and ":" not in name}
    if params:
        out["objective"] = ObjectiveSpec(name, params).canonical()
    return out


class RunDir:
    """Paths of one run, and its config file."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def latest_checkpoint(self) -> Path:
        return self.checkpoint_dir / "latest.pt"

    def holds_run(self) -> bool:
        """Whether a run was written here (its config, metrics or a checkpoint)."""
        return self.config_path.exists() or self.metrics_path.exists() or self.latest_checkpoint.exists()

    def write_config(self, config: dict[str, Any]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        tmp = self.config_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.config_path)

    def read_config(self) -> dict[str, Any]:
        if not self.config_path.is_file():
            raise FileNotFoundError(f"{self.path} is not a ppobr run directory (no config.json)")
        try:
            return json.loads(self.config_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.config_path} is not valid JSON ({exc})") from None

    def check_resume_config(self, config: dict[str, Any], ignore: tuple[str, ...] = ()) -> None:
        """Raise :class:`ConfigMismatchError` naming the fields that differ."""
        old = upgrade_config(self.read_config())
        # a field the saved config lacks was added to ppobr after the run started: the run used
        # what is now its default, so it is not a change
        keys = (set(old) & set(config)) | (set(old) - set(config))
        keys -= set(ignore)
        diff = sorted(k for k in keys if old.get(k) != config.get(k))
        if diff:
            parts = ", ".join(f"{k}: {old.get(k)!r} -> {config.get(k)!r}" for k in diff[:5])
            raise ConfigMismatchError(
                f"cannot resume {self.path}: it was started with another config ({parts}); "
                "resume with the same settings or use a new --run-dir"
            )


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no NaN; null says "not available"
    return v


def read_metrics(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read ``metrics.jsonl`` (a run directory or the file itself), skipping a torn last line."""
    p = Path(path)
    if p.is_dir():
        p = p / "metrics.jsonl"
    rows = []
    if not p.is_file():
        return rows
    with p.open() as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a crash mid-write: nothing after it is trusted
    return rows


def tensorboard_scalars(row: dict[str, Any]) -> dict[str, float]:
    """A metrics row's numbers under the names TensorBoard (and W&B) show them by: ``charts/``
    for the episode counters and the step, ``train/`` for the rest."""
    out: dict[str, float] = {}
    for key, val in row.items():
        if isinstance(val, (int, float)) and not isinstance(val, bool) and key != "iteration":
            group = "charts" if key.split("/")[0].startswith(CHART_KEYS) else "train"
            out[f"{group}/{key}"] = val
    return out


class MetricsLogger:
    """Appends one JSON line per iteration, mirrors scalars to TensorBoard and, when the run's
    config has ``track`` on, to Weights & Biases (:mod:`ppobr.tracking`); drives a progress bar."""

    def __init__(
        self,
        run_dir: RunDir,
        *,
        total_steps: int,
        resume_iteration: int | None = None,
        resume_step: int = 0,
        tensorboard: bool = True,
        progress: bool = True,
    ) -> None:
        self.run_dir = run_dir
        run_dir.path.mkdir(parents=True, exist_ok=True)
        self._track = None
        config = run_dir.read_config() if run_dir.config_path.is_file() else {}
        if config.get("track"):  # first: a missing wandb is refused before anything is written
            from ppobr.tracking import Tracker

            self._track = Tracker.open(run_dir.path, config)
        if resume_iteration is None:
            run_dir.metrics_path.write_text("")
        else:
            self._truncate_after(resume_iteration)
        self._fh = run_dir.metrics_path.open("a")
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            kwargs = {"purge_step": resume_step} if resume_iteration is not None else {}
            self._tb = SummaryWriter(str(run_dir.path), **kwargs)
        self._bar = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=total_steps, initial=resume_step, unit="step",
                             dynamic_ncols=True, file=sys.stderr, leave=True)
        self._last_step = resume_step

    def _truncate_after(self, iteration: int) -> None:
        rows = [r for r in read_metrics(self.run_dir.metrics_path) if r.get("iteration", -1) <= iteration]
        tmp = self.run_dir.metrics_path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
        os.replace(tmp, self.run_dir.metrics_path)

    def log(self, row: dict[str, Any]) -> None:
        row = {k: _clean(v) for k, v in row.items()}
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()
        step = int(row.get("global_step", 0))
        scalars = tensorboard_scalars(row)
        if self._tb is not None:
            for key, val in scalars.items():
                self._tb.add_scalar(key, val, step)
        if self._track is not None:
            self._track.log({**scalars, "iteration": row.get("iteration", 0)}, step)
        if self._bar is not None:
            self._bar.update(step - self._last_step)
            ret = row.get("episode_return_mean")
            self._bar.set_postfix(
                sps=f"{row.get('steps_per_second') or 0:.0f}",
                ret="-" if ret is None else f"{ret:.1f}",
                eps=f"{row.get('epsilon', float('nan')):.3f}" if row.get("epsilon") is not None else "-",
                refresh=False,
            )
        self._last_step = step

    def sync(self) -> None:
        """Flush everything to disk (called right before a checkpoint is written)."""
        self._fh.flush()
        os.fsync(self._fh.fileno())
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        self.sync()
        self._fh.close()
        if self._tb is not None:
            self._tb.close()
        if self._track is not None:
            self._track.finish()
        if self._bar is not None:
            self._bar.close()


POPULATION_FILE = "population.json"
"""Written in a population's root directory: which member directories it holds."""


def population_members(path: str | Path) -> list[Path] | None:
    """The member run directories of a population directory (None if ``path`` is not one)."""
    f = Path(path) / POPULATION_FILE
    if not f.is_file():
        return None
    try:
        names = json.loads(f.read_text())["members"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{f} is not a ppobr population file ({exc})") from None
    return [Path(path) / n for n in names]
