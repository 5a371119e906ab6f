"""Checkpoints: written atomically, read back with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts — data, never code. It is
first written to a temporary file in the same directory, flushed to disk, then moved over the
old one with ``os.replace`` (atomic on POSIX), so a crash mid-write leaves the previous
checkpoint intact.
"""

from __future__ import annotations

import json
import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "rng_state",
    "set_rng_state",
    "numpy_rng_to_json",
    "numpy_rng_from_json",
    "CHECKPOINT_FORMAT",
    "upgrade_checkpoint",
]

FORMAT_VERSION = 1
"""The file's envelope (``save_checkpoint``); the payload's schema is :data:`CHECKPOINT_FORMAT`."""

CHECKPOINT_FORMAT = 2
"""Version of the payload schema the trainers write (:meth:`ppobr.base.BaseTrainer.state_payload`);
:func:`upgrade_checkpoint` reads older ones."""


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable, corrupt or from an incompatible run."""


def _on_cpu(x: Any) -> Any:
    """Every tensor of a payload on the CPU, so a checkpoint loads on any device, and each in
    storage of its own: ``torch.save`` writes a view's whole storage, so a population member's
    weights (views of the population's stacked tensor) would otherwise carry every member's."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu() if x.device.type != "cpu" else x
        return x.clone() if x.untyped_storage().nbytes() > x.numel() * x.element_size() else x
    if isinstance(x, dict):
        return {k: _on_cpu(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_on_cpu(v) for v in x)
    return x


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> Path:
    """Atomically write ``payload`` (plus a format version) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format_version": FORMAT_VERSION, **_on_cpu(payload)}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a checkpoint as data only; raise :class:`CheckpointError` with the reason."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or foreign files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"checkpoint {path} is corrupt or not a ppobr checkpoint ({first})") from None
    if not isinstance(data, dict) or data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has an unknown format (expected format_version {FORMAT_VERSION})"
        )
    return data


def numpy_rng_to_json(gen: np.random.Generator) -> str:
    """A numpy Generator's state as a JSON string (its 128-bit ints survive weights_only)."""
    return json.dumps(gen.bit_generator.state)


def numpy_rng_from_json(text: str) -> np.random.Generator:
    state = json.loads(text)
    bitgen = getattr(np.random, state["bit_generator"])()
    bitgen.state = state
    return np.random.Generator(bitgen)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def rng_state() -> dict[str, Any]:
    """Global RNG states of torch (and of every CUDA device, where CUDA has been used: the
    CNN's rollout samples its actions there), numpy and Python's ``random``."""
    state = {
        "torch": torch.get_rng_state(),
        "numpy": json.dumps(_jsonable(np.random.get_state(legacy=False))),
        "python": json.dumps(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`. A checkpoint's CUDA states are restored where this machine
    has as many devices; elsewhere (a CUDA run resumed on a CPU) they have nothing to drive."""
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda and torch.cuda.is_available() and torch.cuda.device_count() == len(cuda):
        torch.cuda.set_rng_state_all(cuda)
    np_state = json.loads(state["numpy"])
    np_state["state"]["key"] = np.asarray(np_state["state"]["key"], dtype=np.uint32)
    np.random.set_state(np_state)
    py = json.loads(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))


def upgrade_checkpoint(ck: dict[str, Any]) -> dict[str, Any]:
    """Read a checkpoint written before the shared core (format 1) into today's schema."""
    if ck.get("format") == CHECKPOINT_FORMAT:
        return ck
    if ck.get("format") is not None:
        raise CheckpointError(f"checkpoint format {ck.get('format')} is newer than this ppobr "
                              f"({CHECKPOINT_FORMAT}); upgrade ppobr to load it")
    try:
        if ck.get("kind") == "ppo":
            def loads(x: Any) -> Any:
                return None if x is None else json.loads(x)

            envs = ck["envs"]
            return {
                "kind": "ppo", "format": CHECKPOINT_FORMAT, "config": json.loads(ck["config"]),
                "counters": dict(ck["counters"]), "model": ck["net"], "optimizer": ck["optimizer"],
                "schedules": [json.loads(ck["schedule"])], "objective": loads(ck.get("kl_penalty")),
                "recent_returns": ck["recent_returns"], "last_diag": json.loads(ck["last_diag"]),
                "rng": ck["rng"], "np_rng": ck["action_rng"],
                "extra": {"obs_norm": loads(ck.get("obs_norm")), "reward_scaler": loads(ck.get("reward_scaler")),
                          "envs": envs},
            }
        if ck.get("kind") == "marl":
            return {
                "kind": "marl", "format": CHECKPOINT_FORMAT, "config": ck["config"],
                "counters": {"iteration": ck["iteration"], "global_step": ck["global_step"],
                             "episodes": 0, "time_s": ck["elapsed"]},
                "model": ck["model"], "optimizer": ck["optimizer"], "schedules": ck["schedules"],
                "objective": None, "recent_returns": ck["recent_returns"], "last_diag": ck["last_diag"],
                "rng": ck["rng"], "np_rng": ck["np_rng"],
                "extra": {"value_norm": ck["value_norm"], "envs": ck["envs"]},
            }
    except KeyError as exc:
        raise CheckpointError(f"the checkpoint lacks {exc}; it is not a ppobr checkpoint") from None
    raise CheckpointError(f"unknown checkpoint kind {ck.get('kind')!r}")

