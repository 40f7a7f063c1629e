"""Pixels → token grid: validate binary masks, replay a model's resize / crop / pad, max-pool to patches.

A reconstructor never sees the original frames: it sees them resized, cropped and padded to its
tokenizer resolution, then cut into P×P patches. A dynamic-pixel mask must travel the same road,
or it lands on the wrong tokens. This module replays that geometry on masks *conservatively*: a
resized pixel is dynamic if the image resize blends it from any dynamic source pixel, and a token is
dynamic if any pixel of its patch is (seed paper eq. 9). So a token called static carries no dynamic
signal at all.

Example::

    >>> import numpy as np
    >>> from maskattn.tokens import Resize, CenterCrop, replay, pixel_to_token
    >>> mask = np.zeros((480, 640), bool); mask[100:140, 200:260] = True
    >>> m = replay(mask, [Resize((392, 523), "lanczos"), CenterCrop((392, 518))])
    >>> pixel_to_token(m, 14).shape
    (28, 37)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from maskattn.errors import MaskAttnError

__all__ = [
    "as_bool_masks",
    "pixel_to_token",
    "Resize",
    "CenterCrop",
    "Pad",
    "replay",
    "blackout",
]

# Half-width of each interpolation kernel's support, in source pixels at scale 1.
_SUPPORT = {"nearest": 0.5, "area": 0.5, "bilinear": 1.0, "linear": 1.0, "bicubic": 2.0, "cubic": 2.0,
            "lanczos": 3.0, "lanczos4": 4.0}


def as_bool_masks(masks, *, name: str = "masks") -> torch.Tensor:
    """Return ``masks`` as a bool CPU tensor (True = dynamic), refusing anything that is not binary.

    Accepts bool, 0/1 or 0/255 integers and 0.0/1.0 floats, as a torch tensor or numpy array.
    NaN, other values, or empty inputs raise ``MaskAttnError``.

    Example::

        >>> as_bool_masks(np.array([[0, 255]], np.uint8)).tolist()
        [[False, True]]
    """
    if isinstance(masks, np.ndarray):
        if masks.dtype.kind not in "biuf":
            raise MaskAttnError(f"{name} as a bool or numeric array", got=f"dtype {masks.dtype}",
                                fix="convert them first, e.g. np.asarray(masks, dtype=bool)")
        t = torch.from_numpy(np.ascontiguousarray(masks))
    elif isinstance(masks, torch.Tensor):
        if masks.is_meta:
            raise MaskAttnError(f"{name} with data", got="a tensor on the meta device", fix="pass the real masks")
        t = masks.detach().cpu()
    else:
        raise MaskAttnError(f"{name} as a torch tensor or numpy array", got=type(masks).__name__,
                            fix="stack the per-frame masks with np.stack or torch.stack")
    if t.numel() == 0:
        raise MaskAttnError(f"non-empty {name}", got=f"shape {tuple(t.shape)}")
    if t.dtype == torch.bool:
        return t
    if t.is_floating_point():
        if torch.isnan(t).any():
            raise MaskAttnError(f"binary {name}", got="NaN values", fix="threshold your soft masks first, e.g. probs > 0.5")
        ok = (t == 0) | (t == 1)
        if not bool(ok.all()):
            bad = t[~ok][:3].tolist()
            raise MaskAttnError(f"binary {name} with values 0/1", got=f"values such as {bad}",
                                fix="threshold soft masks or logits first, e.g. logits > 0")
        return t.bool()
    if t.is_complex():
        raise MaskAttnError(f"binary {name}", got=f"dtype {t.dtype}")
    values = torch.unique(t)
    allowed = {0, 1} if values.max() <= 1 else {0, 255}
    extra = [v for v in values.tolist() if v not in allowed]
    if extra:
        raise MaskAttnError(f"binary {name} with values 0/1 or 0/255", got=f"values {extra[:5]}",
                            fix="for instance-id maps use maskattn.prior to build a binary D_t first")
    return t != 0


def pixel_to_token(masks, patch_size: int):
    """Max-pool binary pixel masks (..., H, W) to their patch grid (..., H/P, W/P).

    A token is dynamic if any pixel of its P×P patch is dynamic (seed eq. 9). Returns the same kind
    (numpy or torch, bool) as it was given. H or W not a multiple of P raises ``MaskAttnError``.

    Example::

        >>> m = np.zeros((28, 28), bool); m[13, 13] = True
        >>> pixel_to_token(m, 14).astype(int).tolist()
        [[1, 0], [0, 0]]
    """
    was_numpy = isinstance(masks, np.ndarray)
    t = as_bool_masks(masks)
    if t.ndim < 2:
        raise MaskAttnError("masks with at least 2 dims (..., H, W)", got=f"shape {tuple(t.shape)}")
    if not isinstance(patch_size, int) or patch_size < 1:
        raise MaskAttnError("a positive integer patch_size", got=repr(patch_size))
    H, W = t.shape[-2:]
    P = patch_size
    if H % P or W % P:
        raise MaskAttnError(
            f"mask height and width that are multiples of the patch size {P}", got=f"{H}×{W}",
            fix="pass masks at the model's input resolution (after its resize/crop/pad), "
                "e.g. with maskattn.tokens.replay",
        )
    lead = t.shape[:-2]  # (never empty: as_bool_masks refuses that)
    # the patch rows first, on the bytes (the max of 0/1 is any): 6× faster than two strided any()s
    u = t.view(torch.uint8).reshape(*lead, H // P, P, W).amax(dim=-2)
    grid = u.reshape(*lead, H // P, W // P, P).amax(dim=-1).bool()
    return grid.numpy() if was_numpy else grid


def _source_intervals(n_in: int, n_out: int, interpolation: str) -> tuple[np.ndarray, np.ndarray]:
    """For each output index, the inclusive range of source indices that can contribute to it."""
    scale = n_in / n_out
    i = np.arange(n_out)
    if interpolation in ("nearest", "area"):
        lo = np.floor(i * scale).astype(int)
        hi = np.ceil((i + 1) * scale).astype(int) - 1
    else:
        center = (i + 0.5) * scale - 0.5
        support = _SUPPORT[interpolation] * max(scale, 1.0)  # antialiased kernels widen when shrinking
        lo = np.floor(center - support).astype(int)
        hi = np.ceil(center + support).astype(int)
    lo = np.clip(lo, 0, n_in - 1)
    hi = np.clip(np.maximum(hi, lo), 0, n_in - 1)
    return lo, hi


def _any_in_intervals(mask: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int) -> np.ndarray:
    """out[..., k, ...] = any(mask[..., lo[k]:hi[k]+1, ...]) along ``axis``, by prefix sums."""
    m = np.moveaxis(mask, axis, -1).astype(np.int32)
    csum = np.concatenate([np.zeros(m.shape[:-1] + (1,), np.int32), np.cumsum(m, axis=-1)], axis=-1)
    out = (csum[..., hi + 1] - csum[..., lo]) > 0
    return np.moveaxis(out, -1, axis)


@dataclass(frozen=True)
class Resize:
    """Resize to ``size`` = (height, width) with the image's interpolation, conservatively for masks.

    >>> import numpy as np
    >>> from maskattn.tokens import Resize
    >>> mask = np.zeros((4, 4), bool); mask[0, 0] = True
    >>> Resize((2, 2), "area")(mask).astype(int).tolist()    # the output pixel whose area holds it is dynamic
    [[1, 0], [0, 0]]

    ``interpolation``: nearest, area, bilinear, bicubic, lanczos (PIL/OpenCV Lanczos-3) or lanczos4
    (OpenCV's 8-tap). The mask keeps every output pixel whose interpolation kernel touches a dynamic
    source pixel.
    """

    size: tuple[int, int]
    interpolation: str = "bilinear"

    def __post_init__(self):
        if self.interpolation not in _SUPPORT:
            raise MaskAttnError(f"interpolation in {sorted(_SUPPORT)}", got=repr(self.interpolation))
        if len(self.size) != 2 or min(self.size) < 1:
            raise MaskAttnError("size as (height, width) with positive values", got=repr(self.size))

    def __call__(self, mask: np.ndarray) -> np.ndarray:
        H, W = mask.shape[-2:]
        h, w = self.size
        lo, hi = _source_intervals(H, h, self.interpolation)
        rows = _any_in_intervals(mask, lo, hi, axis=mask.ndim - 2)
        lo, hi = _source_intervals(W, w, self.interpolation)
        return _any_in_intervals(rows, lo, hi, axis=mask.ndim - 1)


@dataclass(frozen=True)
class CenterCrop:
    """Crop the centre (height, width), with the same rounding as torchvision / PIL: top = (H - h) // 2.

    >>> import numpy as np
    >>> from maskattn.tokens import CenterCrop
    >>> mask = np.zeros((4, 6), bool); mask[1, 2] = True      # top = (4 - 2) // 2, left = (6 - 2) // 2
    >>> CenterCrop((2, 2))(mask).astype(int).tolist()
    [[1, 0], [0, 0]]
    """

    size: tuple[int, int]

    def __call__(self, mask: np.ndarray) -> np.ndarray:
        H, W = mask.shape[-2:]
        h, w = self.size
        if h > H or w > W:
            raise MaskAttnError(f"a crop no larger than the mask ({H}×{W})", got=f"{h}×{w}",
                                fix="resize first, or use Pad")
        top, left = (H - h) // 2, (W - w) // 2
        return mask[..., top:top + h, left:left + w]


@dataclass(frozen=True)
class Pad:
    """Pad with static (False) pixels: (top, bottom, left, right). Padding carries no scene content.

    >>> import numpy as np
    >>> from maskattn.tokens import Pad
    >>> Pad(top=1)(np.ones((1, 2), bool)).astype(int).tolist()
    [[0, 0], [1, 1]]
    """

    top: int = 0
    bottom: int = 0
    left: int = 0
    right: int = 0

    def __call__(self, mask: np.ndarray) -> np.ndarray:
        if min(self.top, self.bottom, self.left, self.right) < 0:
            raise MaskAttnError("non-negative padding", got=repr(self))
        width = [(0, 0)] * (mask.ndim - 2) + [(self.top, self.bottom), (self.left, self.right)]
        return np.pad(mask, width, constant_values=False)


def replay(masks, steps: Sequence) -> np.ndarray:
    """Apply the model's geometric preprocessing ``steps`` (Resize, CenterCrop, Pad, …) to masks (..., H, W).

    Example::

        >>> m = np.zeros((10, 10), bool); m[0, 0] = True
        >>> replay(m, [Resize((5, 5), "nearest"), Pad(left=1)]).shape
        (5, 6)
    """
    m = as_bool_masks(masks).numpy()
    for step in steps:
        m = step(m)
    return np.ascontiguousarray(m)


def blackout(images, masks, value: float = 0.0):
    """The paper's naive pixel-level baseline: set the masked pixels of ``images`` to ``value``.

    ``images`` (..., 3, H, W) torch or (..., H, W, 3) numpy; ``masks`` (..., H, W) binary. Returns a copy.

    Example::

        >>> img = torch.ones(1, 3, 2, 2); m = torch.tensor([[[True, False], [False, False]]])
        >>> blackout(img, m)[0, :, 0, 0].tolist()
        [0.0, 0.0, 0.0]
    """
    m = as_bool_masks(masks)
    if isinstance(images, np.ndarray):
        if images.shape[:-1] != tuple(m.shape):
            raise MaskAttnError("masks shaped like the images without the channel axis (..., H, W, C)",
                                got=f"images {images.shape}, masks {tuple(m.shape)}")
        out = images.copy()
        out[m.numpy()] = value
        return out
    if images.shape[:-3] + images.shape[-2:] != m.shape:
        raise MaskAttnError("masks shaped like the images without the channel axis (..., C, H, W)",
                            got=f"images {tuple(images.shape)}, masks {tuple(m.shape)}")
    return images.masked_fill(m.to(images.device).unsqueeze(-3), value)
