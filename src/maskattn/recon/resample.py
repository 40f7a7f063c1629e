"""Network outputs back at the frames' resolution: each frame pixel takes the network pixel that holds its centre.

One rule for the four families (VGGT, π³, DA3, MapAnything): frame pixel i of n (centre i + 0.5) lies at
(i + 0.5)·m/n on an axis of m network pixels, so it takes network pixel ⌊(2i + 1)·m / 2n⌋, in integer
arithmetic (exact on every machine). It is not OpenCV's ``INTER_NEAREST``, which takes ⌊i·m/n⌋ — the pixel
holding the frame pixel's top-left corner, up to one network pixel off.

Example::

    >>> centre_pixels(6, 14).tolist()          # 6 frame columns over 14 network columns
    [1, 3, 5, 8, 10, 12]
    >>> centre_pixels(4, 2).tolist()           # upsampling: each network pixel twice
    [0, 0, 1, 1]
"""

from __future__ import annotations

import numpy as np

__all__ = ["centre_pixels", "at_frame_pixels"]


def centre_pixels(n: int, m: int) -> np.ndarray:
    """For each of ``n`` frame pixels on an axis, the index of the one of ``m`` network pixels holding its centre."""
    i = np.arange(int(n), dtype=np.int64)
    return np.minimum((2 * i + 1) * int(m) // (2 * int(n)), int(m) - 1)


def at_frame_pixels(a, size_hw) -> np.ndarray:
    """(S, h, w, …) maps covering the frames exactly → (S, H, W, …) with ``size_hw`` = (H, W), by ``centre_pixels``."""
    a = np.asarray(a)
    H, W = (int(v) for v in size_hw)
    rows, cols = centre_pixels(H, a.shape[1]), centre_pixels(W, a.shape[2])
    return np.ascontiguousarray(a[:, rows][:, :, cols])
