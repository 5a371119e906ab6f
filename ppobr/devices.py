"""``--device``: where the networks, the rollout storage and the updates live.

Envs always step on the CPU; what a trainer moves is its networks, its batch and its update.
``auto`` picks an accelerator where it pays and the CPU where it does not:

* a CNN policy (Atari) or a population of two or more runs: CUDA if this torch build and machine
  have it, then Apple's MPS, else the CPU;
* a single small MLP run, and every multi-agent run: the CPU. Their minibatches are so small that
  a GPU's per-kernel launch cost outweighs its arithmetic (the reason SB3 warns against PPO with
  MLPs on a GPU), and the rollout's numpy policy needs the weights on the host anyway.

Asking for a device this torch build or machine lacks is refused in one line that names what
is available. Checkpoints always hold CPU tensors, so a run trained on one device evaluates
and resumes on another.
"""

from __future__ import annotations

import re

import torch

__all__ = ["available_devices", "resolve_device", "DEVICE_CHOICES"]

DEVICE_CHOICES = "auto, cpu, cuda, cuda:N or mps"


def available_devices() -> list[str]:
    """The devices this torch build and machine offer, CPU first."""
    out = ["cpu"]
    if torch.cuda.is_available():
        out += ["cuda"] + [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        out.append("mps")
    return out


def resolve_device(requested: str, *, wants_accelerator: bool) -> str:
    """The device a run uses: ``requested`` checked against this machine, or for ``auto`` the
    rule of the module docstring (``wants_accelerator``: a CNN policy or a population)."""
    name = str(requested).strip().lower()
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", name):
        raise ValueError(f"device={requested!r} is invalid: choose {DEVICE_CHOICES}")
    have = available_devices()
    if name == "auto":
        if wants_accelerator:
            for accel in ("cuda", "mps"):
                if accel in have:
                    return accel
        return "cpu"
    if name not in have:
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ValueError(f"device={requested!r} is not available here (torch {torch.__version__}, {build}); "
                         f"available: {', '.join(have)}")
    return name
