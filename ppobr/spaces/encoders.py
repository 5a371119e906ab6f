"""Observation spaces -> encoders: the layout of an observation, and the module that maps a
batch of observations to flat features.

The space is read once, into an :class:`ObsLayout`: the list of its *leaves* (the tensors an
observation is made of, :mod:`ppobr.spaces.tree`), each with a kind that says how it is encoded:

============  ================================================  ===========================
kind          which spaces                                      encoded as
============  ================================================  ===========================
``box``       a Box that is not an image, any rank              flattened floats (the MLP's
                                                                input; *continuous*)
``image``     a Box that passes :func:`image_layout`            a CNN (:class:`ImageEncoder`)
``discrete``  Discrete                                          one-hot
``multi``     MultiDiscrete (any ``nvec`` shape)                one-hot per entry, concatenated
``binary``    MultiBinary                                       as is (0/1 floats)
============  ================================================  ===========================

Dict and Tuple spaces are one leaf per entry, encoded separately and concatenated in the space's
order (SB3's ``CombinedExtractor``). ``obs_keys`` picks top-level entries (or full leaf keys); a
Dict's ``"action_mask"`` entry is the action mask (:mod:`ppobr.spaces.masks`), never an input.
Any other space (Text, MiniGrid's ``MissionSpace``, Graph, Sequence) has no encoder: it is
refused in one line that names the key and ``--obs-keys``.

How an observation is stored (rollout buffers, vector envs, checkpoints): a space that is one
leaf, with no mask, is stored as the env gives it (float32 Box, uint8 image, int64 index). Any
other (a Dict or Tuple, or an observation with an action mask) is *packed* into one flat array
per env step (:meth:`ObsLayout.pack`): the leaves flattened in order, then the mask as 0/1. The
packed dtype is uint8 when every leaf fits in it exactly (images, bits, small indices: MiniGrid's
image and direction), else float32 (exact for indices below 2**24). One flat array is what the
vector envs' shared memory, their replay on resume and the checkpoints already handle; the
network unpacks it (:meth:`ObsLayout.unpack`) into ``{key: tensor}`` and the mask.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from ppobr.errors import UnsupportedSpaceError
from ppobr.spaces.tree import Path, get_path, is_composite, key_of, leaves

__all__ = ["ObsLeaf", "ObsLayout", "ObservationEncoder", "ImageEncoder", "observation_layout",
           "build_encoder", "image_layout", "parse_obs_keys", "TensorObs", "MASK_KEY"]

MASK_KEY = "action_mask"
TensorObs = dict[str, torch.Tensor]

_STORAGE = {"box": torch.float32, "image": torch.uint8, "discrete": torch.int64, "multi": torch.int64,
            "binary": torch.uint8}
_NP_STORAGE = {"box": np.float32, "image": np.uint8, "discrete": np.int64, "multi": np.int64, "binary": np.uint8}


def image_layout(space: spaces.Space) -> str | None:
    """``"hwc"``, ``"chw"`` or ``"hw"`` if ``space`` is an image, else None.

    The rule: a uint8 Box whose bounds are exactly 0 and 255, of rank 2 (one channel) or 3. The
    channel axis of a rank-3 image is the smallest one, the last on a tie (Gymnasium's HxWxC):
    MiniGrid's 7x7x3 and CarRacing's 96x96x3 are HxWxC, a 4x84x84 frame stack is CxHxW; a shape
    whose smallest axis is in the middle is not an image and is flattened. Unlike SB3's
    ``is_image_space`` the channel count is not limited to 1, 3 or 4 (frame stacks of colour
    images have 12), and a float Box is never an image: scaled pixels go to the MLP flattened.
    """
    if not isinstance(space, spaces.Box) or space.dtype != np.uint8:
        return None
    if not (np.all(space.low == 0) and np.all(space.high == 255)):
        return None
    shape = space.shape
    if len(shape) == 2:
        return "hw"
    if len(shape) != 3:
        return None
    if shape[2] <= shape[0] and shape[2] <= shape[1]:
        return "hwc"
    if shape[0] <= shape[1] and shape[0] <= shape[2]:
        return "chw"
    return None


def _kind(space: spaces.Space) -> str | None:
    if isinstance(space, spaces.Box):
        return "image" if image_layout(space) else "box"
    if isinstance(space, spaces.Discrete):
        return "discrete"
    if isinstance(space, spaces.MultiDiscrete):
        return "multi"
    if isinstance(space, spaces.MultiBinary):
        return "binary"
    return None


def _fits_uint8(space: spaces.Space, kind: str) -> bool:
    """Whether every value of a leaf is a uint8 as stored. A continuous (box) leaf never is, even
    a uint8 one: observation normalisation writes floats into its columns."""
    if kind in ("image", "binary"):
        return True
    if kind == "discrete":
        return 0 <= int(space.start) and int(space.start) + int(space.n) <= 256
    if kind == "multi":
        return bool(np.all(space.start >= 0) and np.all(space.start + space.nvec <= 256))
    return False


@dataclass(frozen=True)
class ObsLeaf:
    """One tensor of an observation: where it sits (``path`` into the raw observation), its
    space, and how it is encoded (``kind``, see the module docstring)."""

    key: str
    path: Path
    space: spaces.Space
    kind: str

    @property
    def continuous(self) -> bool:
        """Raw numbers fed to the network as they are: the leaves observation normalisation
        applies to. Images (scaled by 1/255), one-hots and bits are never normalised."""
        return self.kind == "box"

    @property
    def shape(self) -> tuple[int, ...]:
        """The shape of one observation of this leaf, as stored (no batch axis)."""
        if self.kind == "discrete":
            return ()
        if self.kind == "multi":
            return tuple(self.space.nvec.shape)
        return tuple(self.space.shape)

    @property
    def size(self) -> int:
        """How many numbers one observation of this leaf has (its width in a packed array)."""
        return math.prod(self.shape)

    @property
    def dtype(self) -> torch.dtype:
        """The storage dtype (rollout buffers): uint8 for images and bits, int64 for indices."""
        return _STORAGE[self.kind]

    @property
    def features(self) -> int | None:
        """The width of this leaf's encoding, or None for an image (the CNN decides)."""
        if self.kind == "discrete":
            return int(self.space.n)
        if self.kind == "multi":
            return int(self.space.nvec.sum())
        if self.kind == "image":
            return None
        return max(1, self.size)


def parse_obs_keys(text: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``"image,direction"`` (the ``--obs-keys`` option) -> ``("image", "direction")``."""
    if text is None:
        return None
    keys = [k.strip() for k in (text.split(",") if isinstance(text, str) else text)]
    if not keys or any(not k for k in keys):
        raise ValueError(f"obs_keys={text!r} is invalid: give comma-separated key names such as 'image,direction'")
    return tuple(keys)


@dataclass(frozen=True)
class ObsLayout:
    """What an observation space is made of and how it is stored; build it with
    :func:`observation_layout`."""

    space: spaces.Space
    leaves: tuple[ObsLeaf, ...]
    mask_from: str | None = None
    """Where the action mask comes from: ``"obs"`` (the ``action_mask`` entry), ``"env"`` (the
    env's ``action_masks()``), or None: no mask."""
    mask_width: int = 0
    """Booleans per mask (one per categorical logit of the action space)."""

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(leaf.key for leaf in self.leaves)

    @property
    def continuous_keys(self) -> tuple[str, ...]:
        """The leaves observation normalisation applies to (see :attr:`ObsLeaf.continuous`)."""
        return tuple(leaf.key for leaf in self.leaves if leaf.continuous)

    @property
    def has_image(self) -> bool:
        return any(leaf.kind == "image" for leaf in self.leaves)

    @property
    def packed(self) -> bool:
        """Whether an observation is stored packed into one flat array (the module docstring)."""
        return len(self.leaves) > 1 or bool(self.leaves[0].path) or self.mask_from is not None

    @property
    def is_flat(self) -> bool:
        """One rank-1 Box and nothing else: the observation the built-in MLP's fast path covers."""
        return not self.packed and self.leaves[0].kind == "box" and len(self.leaves[0].shape) == 1

    # ---- storage ----------------------------------------------------------------------
    @property
    def store_dtype(self) -> type[np.generic]:
        """The numpy dtype of a stored observation."""
        if not self.packed:
            return _NP_STORAGE[self.leaves[0].kind]
        return np.uint8 if all(_fits_uint8(leaf.space, leaf.kind) for leaf in self.leaves) else np.float32

    @property
    def store_shape(self) -> tuple[int, ...]:
        """The shape of one stored observation (no batch axis)."""
        if not self.packed:
            return self.leaves[0].shape
        return (sum(leaf.size for leaf in self.leaves) + self.mask_width,)

    def _offsets(self) -> list[int]:
        return list(np.cumsum([0] + [leaf.size for leaf in self.leaves]))

    @property
    def continuous_columns(self) -> np.ndarray:
        """The columns of a packed observation that observation normalisation applies to (the
        continuous leaves'); for an observation stored as is, every column if it is continuous."""
        if not self.packed:
            return np.arange(self.leaves[0].size if self.leaves[0].continuous else 0)
        off = self._offsets()
        cols = [np.arange(off[i], off[i + 1]) for i, leaf in enumerate(self.leaves) if leaf.continuous]
        return np.concatenate(cols) if cols else np.zeros(0, np.int64)

    def pack(self, obs: Any, mask: Any = None) -> np.ndarray:
        """One env's raw observation (and its mask, for ``mask_from="env"``) as one flat array of
        :attr:`store_dtype`. An observation stored as is is returned as is."""
        if not self.packed:
            return obs
        dtype = self.store_dtype
        parts = [np.asarray(get_path(obs, leaf.path)).astype(dtype, copy=False).reshape(-1) for leaf in self.leaves]
        if self.mask_from == "obs":
            mask = obs[MASK_KEY]
        if self.mask_from is not None:
            m = np.asarray(mask).reshape(-1)
            if m.size != self.mask_width:
                raise ValueError(f"the action mask has {m.size} entries; this action space needs {self.mask_width} "
                                 "(one per action of each Discrete, per value of each MultiDiscrete entry)")
            parts.append(m.astype(bool).astype(dtype))
        return np.concatenate(parts)

    def unpack(self, x: torch.Tensor) -> tuple[TensorObs, torch.Tensor | None]:
        """Stored observations ``[*batch, *store_shape]`` -> (``{key: [*batch, *leaf shape]}`` in
        each leaf's storage dtype, the boolean mask ``[*batch, mask_width]`` or None)."""
        if not self.packed:
            return {self.leaves[0].key: x}, None
        batch = x.shape[:-1]
        off = self._offsets()
        out = {leaf.key: x[..., off[i]:off[i + 1]].reshape(*batch, *leaf.shape).to(leaf.dtype)
               for i, leaf in enumerate(self.leaves)}
        mask = x[..., off[-1]:] > 0.5 if self.mask_from is not None else None
        return out, mask

    def masks(self, stored: np.ndarray) -> np.ndarray | None:
        """The boolean masks ``[*batch, mask_width]`` of stored observations (numpy), or None."""
        if self.mask_from is None:
            return None
        return stored[..., stored.shape[-1] - self.mask_width:] > 0.5

    def describe(self) -> list[str]:
        """One line per leaf, for ``ppobr check-env``."""
        lines = [f"{leaf.key}: {leaf.space} -> {_DESCRIPTION[leaf.kind]}" for leaf in self.leaves]
        if self.mask_from:
            where = f"obs[{MASK_KEY!r}]" if self.mask_from == "obs" else "env.action_masks()"
            lines.append(f"action mask from {where} (not an input)")
        return lines


_DESCRIPTION = {"box": "flattened (MLP input, normalised with --normalize-obs)", "image": "CNN",
                "discrete": "one-hot", "multi": "one-hot per entry", "binary": "as is"}


def observation_layout(space: spaces.Space, obs_keys: str | Sequence[str] | None = None, *,
                       mask_from: str | None = None, mask_width: int = 0) -> ObsLayout:
    """Read ``space`` into its leaves; raise :class:`~ppobr.errors.UnsupportedSpaceError` (one
    line) for a leaf with no encoder, or ``ValueError`` for an ``obs_keys`` entry that is not
    there. ``mask_from`` / ``mask_width``: the action mask (:func:`ppobr.spaces.masks.mask_source`)."""
    keys = parse_obs_keys(obs_keys)
    composite = is_composite(space)
    has_mask_key = isinstance(space, spaces.Dict) and MASK_KEY in space.spaces
    if keys is not None and not composite:
        raise ValueError(f"obs_keys={','.join(keys)!r} is invalid: --obs-keys picks entries of a Dict or Tuple "
                         f"observation, and this one is {space}")
    found = [(key_of(p, "obs"), p, s) for p, s in leaves(space, skip_top=(MASK_KEY,) if has_mask_key else ())]
    if keys is not None:
        if has_mask_key and MASK_KEY in keys:
            raise ValueError(f"--obs-keys: {MASK_KEY!r} is the action mask, never an input; leave it out")
        for k in keys:
            if not any(name == k or name.startswith(k + ".") for name, _, _ in found):
                raise ValueError(f"--obs-keys: no observation key {k!r}; the keys are "
                                 f"{', '.join(name for name, _, _ in found)}")
        found = [f for f in found if any(f[0] == k or f[0].startswith(k + ".") for k in keys)]
    usable = [name for name, _, s in found if _kind(s) is not None]
    out = []
    for name, path, sub in found:
        kind = _kind(sub)
        if kind is None:
            if not composite:
                raise UnsupportedSpaceError(f"observation space {type(sub).__name__} has no encoder; wrap the env "
                                            "to turn it into Box, Discrete, MultiDiscrete or MultiBinary")
            hint = f"--obs-keys {','.join(usable)}" if usable else "--obs-keys"
            raise UnsupportedSpaceError(f"observation key {name!r} is a {type(sub).__name__} space, which has no "
                                        f"encoder; leave it out with {hint}")
        out.append(ObsLeaf(name, path, sub, kind))
    if not out:
        raise UnsupportedSpaceError(f"observation space {space} has no entry to encode")
    if has_mask_key:
        mask_from = "obs"
    return ObsLayout(space, tuple(out), mask_from, mask_width if mask_from else 0)


# ---------------------------------------------------------------------------- the modules
def _init(layer: nn.Module, gain: float = math.sqrt(2)) -> nn.Module:
    nn.init.orthogonal_(layer.weight, gain)  # orthogonal, zero bias: the init of the PPO references
    nn.init.zeros_(layer.bias)
    return layer


class ImageEncoder(nn.Module):
    """A CNN sized to the image, on uint8 pixels scaled by 1/255, then a ReLU linear layer.

    * Both sides at least 36 pixels: the Nature DQN trunk (8x8 stride 4, 4x4 stride 2, 3x3
      stride 1; 32, 64, 64 channels), as the Atari network at 84x84, and at 96x96
      (CarRacing) the same layers with a larger flattened size; 512 features.
    * Smaller images (MiniGrid's 7x7, where the Nature CNN's 8x8 kernel does not fit): up to
      three 3x3 convolutions (32, 64, 64 channels; stride 2 while a side is 16 or more, else 1),
      as many as the image allows; 256 features. At 7x7 that is 5x5, 3x3, then 1x1x64.
    """

    def __init__(self, space: spaces.Box, features: int | None = None) -> None:
        super().__init__()
        layout = image_layout(space)
        if layout is None:
            raise ValueError(f"{space} is not an image (see ppobr.spaces.encoders.image_layout)")
        self.layout = layout
        s = space.shape
        c, h, w = (1, *s) if layout == "hw" else (s[2], s[0], s[1]) if layout == "hwc" else s
        if min(h, w) >= 36:
            spec, features = [(32, 8, 4), (64, 4, 2), (64, 3, 1)], features or 512
        else:
            spec, size = [], min(h, w)
            for out in (32, 64, 64):
                if size < 3:
                    break
                stride = 2 if size >= 16 else 1
                spec.append((out, 3, stride))
                size = (size - 3) // stride + 1
            features = features or 256
        convs: list[nn.Module] = []
        inp = c
        for out, k, stride in spec:
            convs += [_init(nn.Conv2d(inp, out, k, stride)), nn.ReLU()]
            inp = out
        self.convs = nn.Sequential(*convs, nn.Flatten())
        with torch.no_grad():
            n_flat = self.convs(torch.zeros(1, c, h, w)).shape[1]
        self.fc = nn.Sequential(_init(nn.Linear(n_flat, features)), nn.ReLU())
        self.out_dim = features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float() / 255.0
        if self.layout == "hw":
            x = x.unsqueeze(1)
        elif self.layout == "hwc":
            x = x.permute(0, 3, 1, 2)
        return self.fc(self.convs(x))


class _Flat(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], -1).float()


class _OneHot(nn.Module):
    """One-hot of each entry (``n`` values starting at ``start``), concatenated."""

    def __init__(self, nvec: np.ndarray, start: np.ndarray) -> None:
        super().__init__()
        nvec = np.asarray(nvec, dtype=np.int64).reshape(-1)
        offsets = np.concatenate([[0], np.cumsum(nvec)[:-1]]) - np.asarray(start, dtype=np.int64).reshape(-1)
        self.register_buffer("offsets", torch.as_tensor(offsets, dtype=torch.int64))
        self.total = int(nvec.sum())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idx = x.reshape(x.shape[0], -1).long() + self.offsets
        return torch.zeros(x.shape[0], self.total, device=x.device).scatter_(1, idx, 1.0)


def _leaf_module(leaf: ObsLeaf) -> nn.Module:
    if leaf.kind == "image":
        return ImageEncoder(leaf.space)
    if leaf.kind == "discrete":
        return _OneHot(np.array([leaf.space.n]), np.array([leaf.space.start]))
    if leaf.kind == "multi":
        return _OneHot(leaf.space.nvec, leaf.space.start)
    return _Flat()


class ObservationEncoder(nn.Module):
    """``{key: tensor [*batch, *leaf shape]}`` -> ``[*batch, out_dim]``: each leaf encoded by its
    own module, concatenated in the layout's order. Any number of leading batch axes."""

    def __init__(self, layout: ObsLayout) -> None:
        super().__init__()
        self.layout = layout
        self.encoders = nn.ModuleList(_leaf_module(leaf) for leaf in layout.leaves)
        self.out_dim = sum(leaf.features or enc.out_dim for leaf, enc in zip(layout.leaves, self.encoders))

    def forward(self, obs: TensorObs) -> torch.Tensor:
        outs, batch = [], ()
        for leaf, enc in zip(self.layout.leaves, self.encoders):
            x = obs[leaf.key]
            batch = x.shape[: x.ndim - len(leaf.shape)]
            outs.append(enc(x.reshape(-1, *leaf.shape)))
        y = outs[0] if len(outs) == 1 else torch.cat(outs, dim=-1)
        return y.reshape(*batch, y.shape[-1])


def build_encoder(space: spaces.Space | ObsLayout, obs_keys: str | Sequence[str] | None = None) -> ObservationEncoder:
    """The encoder of an observation space (or of a layout already read from one): what a
    user-written policy module can use for the inputs it does not want to encode itself."""
    layout = space if isinstance(space, ObsLayout) else observation_layout(space, obs_keys)
    return ObservationEncoder(layout)
