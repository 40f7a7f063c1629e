"""The fused static map: chunk points mapped by their Sim(3), filtered, voxel-subsampled while streaming.

Points are accumulated chunk by chunk into a voxel grid (one averaged point and colour per occupied
voxel), so memory is bounded by the occupied volume, not by the number of frames — the paper's 40
chunks × 180 frames at 518×392 (1.5 G points) fit easily.

Example::

    >>> import numpy as np
    >>> fused = VoxelFusion(voxel=1.0)
    >>> fused.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [5.0, 5.0, 5.0]]), np.zeros((3, 3), np.uint8))
    >>> len(fused), fused.points().round(2).tolist()
    (2, [[0.15, 0.15, 0.15], [5.0, 5.0, 5.0]])
"""

from __future__ import annotations

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.recon.sim3 import apply_sim3

__all__ = ["VoxelFusion", "fuse_chunks"]

_BITS = 21
_OFFSET = 1 << (_BITS - 1)


class VoxelFusion:
    """A streaming voxel accumulator: ``add`` points (N, 3) with colours (N, 3) uint8; read ``points()``, ``colors()``."""

    def __init__(self, voxel: float):
        if not voxel > 0:
            raise MaskAttnError("a positive voxel size", got=repr(voxel))
        self.voxel = float(voxel)
        self._keys = np.zeros(0, np.int64)
        self._sum = np.zeros((0, 3))
        self._col = np.zeros((0, 3))
        self._count = np.zeros(0, np.int64)
        self.points_in = 0

    def __len__(self) -> int:
        return len(self._keys)

    def _encode(self, pts: np.ndarray) -> np.ndarray:
        q = np.floor(pts / self.voxel).astype(np.int64) + _OFFSET
        if (q < 0).any() or (q >= (1 << _BITS)).any():
            raise MaskAttnError(f"points within ±{_OFFSET * self.voxel:.3g} of the origin at voxel {self.voxel}",
                                got="points outside that range", fix="use a larger voxel or drop far outliers")
        return (q[:, 0] << (2 * _BITS)) | (q[:, 1] << _BITS) | q[:, 2]

    def add(self, pts: np.ndarray, colors: np.ndarray | None = None) -> None:
        pts = np.asarray(pts, float).reshape(-1, 3)
        if len(pts) == 0:
            return
        cols = np.zeros_like(pts) if colors is None else np.asarray(colors, float).reshape(-1, 3)
        keys = self._encode(pts)
        keys = np.concatenate([self._keys, keys])
        uniq, inv = np.unique(keys, return_inverse=True)
        count = np.bincount(inv, weights=np.concatenate([self._count, np.ones(len(pts))]), minlength=len(uniq))
        summed = np.stack([np.bincount(inv, weights=np.concatenate([self._sum[:, k], pts[:, k]]), minlength=len(uniq))
                           for k in range(3)], 1)
        col = np.stack([np.bincount(inv, weights=np.concatenate([self._col[:, k], cols[:, k]]), minlength=len(uniq))
                        for k in range(3)], 1)
        self._keys, self._sum, self._col, self._count = uniq, summed, col, count.astype(np.int64)
        self.points_in += len(pts)

    def points(self) -> np.ndarray:
        return self._sum / self._count[:, None]

    def colors(self) -> np.ndarray:
        return np.clip(np.round(self._col / self._count[:, None]), 0, 255).astype(np.uint8)


def fuse_chunks(outputs, sims, *, voxel: float | None = None, conf_quantile: float = 0.1, dynamic=None,
                progress=None) -> VoxelFusion:
    """Fuse every chunk's confident points in the global frame.

    ``voxel``: voxel size in global units (default 1/200 of the first chunk's median depth);
    ``conf_quantile``: drop each chunk's least confident points below this quantile; ``dynamic``:
    an optional prior (N, H, W) — points on pixels it marks are dropped.
    """
    if len(outputs) != len(sims):
        raise MaskAttnError("one Sim(3) per chunk", got=f"{len(sims)} for {len(outputs)} chunks")
    if voxel is None:
        first = outputs[0]
        voxel = float(np.median(first.depth[first.valid()])) / 200.0
    fusion = VoxelFusion(voxel)
    items = list(zip(outputs, sims))
    for out, sim in (items if progress is None else progress(items)):
        keep = out.valid()
        if conf_quantile > 0:
            keep &= out.conf >= np.quantile(out.conf[keep], conf_quantile) if keep.any() else keep
        if dynamic is not None:
            keep &= ~np.asarray(dynamic)[out.frames]
        pts = apply_sim3(sim, out.points[keep].astype(float))
        fusion.add(pts, None if out.rgb is None else out.rgb[keep])
    return fusion
