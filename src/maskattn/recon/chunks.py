"""Overlapping temporal chunks (K frames, O shared with the previous chunk, after a temporal stride).

Feed-forward reconstructors cannot take a whole long video at once, so it is cut into chunks of K
frames, each sharing O frames with the previous one (the overlap that stitching aligns on).
The defaults reproduce the paper's counts.

Example::

    >>> len(plan_chunks(3565, 180, 90)), len(plan_chunks(3565, 180, 90, stride=5))
    (40, 8)
    >>> [c.tolist() for c in plan_chunks(10, 6, 3)]
    [[0, 1, 2, 3, 4, 5], [3, 4, 5, 6, 7, 8], [6, 7, 8, 9], [9]]
"""

from __future__ import annotations

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["plan_chunks", "overlap_frames"]


def plan_chunks(num_frames: int, chunk: int, overlap: int, stride: int = 1, drop_contained: bool = False) -> list[np.ndarray]:
    """The chunks as arrays of original frame indices.

    Every ``stride``-th frame is kept first (30 Hz → 6 Hz with stride 5); chunk c then starts at kept
    frame c·(K − O). ``drop_contained`` drops trailing chunks that lie wholly inside the previous one
    (they add no frame, only another Sim(3) to estimate).
    """
    for name, value in (("num_frames", num_frames), ("chunk", chunk), ("stride", stride)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise MaskAttnError(f"{name} as a positive integer", got=repr(value))
    if not isinstance(overlap, (int, np.integer)) or overlap < 3:
        raise MaskAttnError("overlap >= 3 frames (a Sim(3) needs at least 3 shared camera centres)", got=repr(overlap))
    if chunk <= overlap:
        raise MaskAttnError("chunk > overlap, so that every chunk adds new frames", got=f"chunk={chunk}, overlap={overlap}")
    kept = np.arange(0, num_frames, stride)
    step = chunk - overlap
    chunks = [kept[s:s + chunk] for s in range(0, len(kept), step)]
    if drop_contained:
        while len(chunks) > 1 and chunks[-1][-1] <= chunks[-2][-1]:
            chunks.pop()
    return chunks


def overlap_frames(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Frame indices shared by two chunks, sorted."""
    return np.intersect1d(a, b)
