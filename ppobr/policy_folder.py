"""The exported policy folder (``ppobr export``): its files, written and read, checked.

    DIR/model.safetensors        the network's weights (safetensors: data, never code)
    DIR/config.json              the run's config (what rebuilds the env and the network)
    DIR/obs_normalization.json   the observation normaliser's mean, var and count (null: none)
    DIR/ppobr_policy.json        format, version, and the sha256 of each of the three above

:func:`read_policy_folder` refuses a folder with a missing file, a file whose sha256 differs
from the manifest's, or an unknown format, with one line naming the file. The rest of the
folder (README.md, the learning curve, the replay video) is for people; nothing reads it back.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from ppobr.checkpoint import CheckpointError

__all__ = ["FORMAT", "MANIFEST", "WEIGHTS", "CONFIG", "OBS_NORM", "is_policy_folder", "write_policy_folder",
           "read_policy_folder"]

FORMAT, VERSION = "ppobr-policy", 1
MANIFEST = "ppobr_policy.json"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
OBS_NORM = "obs_normalization.json"
_CHECKED = (WEIGHTS, CONFIG, OBS_NORM)


def _safetensors():
    try:
        import safetensors.torch as st
    except ImportError:
        raise ImportError("an exported policy's weights are safetensors: pip install 'ppobr[export]'") from None
    return st


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_policy_folder(path: str | os.PathLike[str]) -> bool:
    """A folder ``ppobr export`` wrote (its manifest or its weights are there)."""
    p = Path(path)
    return p.is_dir() and ((p / MANIFEST).is_file() or (p / WEIGHTS).is_file())


def write_policy_folder(path: str | os.PathLike[str], config: dict[str, Any], model_state: dict[str, Any],
                        obs_norm: dict[str, Any] | None, kind: str = "ppo") -> list[Path]:
    """Write the weights, the config, the normaliser and the manifest; returns their paths."""
    st = _safetensors()
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    # own, contiguous storage per tensor: safetensors refuses shared or strided ones
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model_state.items()}
    st.save_file(tensors, str(out / WEIGHTS), metadata={"format": FORMAT, "version": str(VERSION), "kind": kind})
    (out / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    (out / OBS_NORM).write_text(json.dumps(obs_norm, indent=2) + "\n")
    manifest = {"format": FORMAT, "version": VERSION, "kind": kind,
                "files": {name: _sha256(out / name) for name in _CHECKED}}
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return [out / name for name in (*_CHECKED, MANIFEST)]


def read_policy_folder(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None]:
    """(config, model state dict, observation normaliser state or None), each file checked
    against the manifest first."""
    out = Path(path)
    how = "export the run again (ppobr export RUN_DIR DIR)"
    if not (out / MANIFEST).is_file():
        raise CheckpointError(f"{out} is not a complete exported policy: {MANIFEST} is missing; {how}")
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except json.JSONDecodeError:
        raise CheckpointError(f"{out / MANIFEST} is corrupted (not JSON); {how}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise CheckpointError(f"{out / MANIFEST} is not a {FORMAT} v{VERSION} manifest; {how}")
    for name in _CHECKED:
        if not (out / name).is_file():
            raise CheckpointError(f"{out} is not a complete exported policy: {name} is missing; {how}")
        if _sha256(out / name) != manifest.get("files", {}).get(name):
            raise CheckpointError(f"{out / name} is corrupted: its sha256 differs from {MANIFEST}'s; {how}")
    st = _safetensors()
    try:
        state = st.load_file(str(out / WEIGHTS))
    except Exception as exc:  # a file that matches its hash but is no safetensors file
        raise CheckpointError(f"{out / WEIGHTS} is not readable safetensors ({exc})") from None
    return json.loads((out / CONFIG).read_text()), state, json.loads((out / OBS_NORM).read_text())
