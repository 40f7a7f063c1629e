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
    """A streaming voxel accumulator: ``add`` points (N, 3) with colours (N, 3) uint8; read ``points()``, ``colors()``.

    Each ``add`` first sums runs of consecutive points that fall in the same voxel (points from a depth map
    arrive in pixel order, and neighbouring pixels share voxels: this shrinks the work without any sort),
    then sorts what is left, reduces it to one sum per voxel, and merges those into the sorted voxels kept so
    far: ``searchsorted`` finds the voxels already there (their sums grow in place) and the new ones are
    interleaved in one pass.
    """

    def __init__(self, voxel: float):
        if not voxel > 0:
            raise MaskAttnError("a positive voxel size", got=repr(voxel))
        self.voxel = float(voxel)
        self._keys = np.zeros(0, np.int64)
        self._data = np.zeros((7, 0))  # rows: sum x, y, z, sum r, g, b, count (one column per voxel)
        self.points_in = 0

    def __len__(self) -> int:
        return len(self._keys)

    def _encode(self, pts: np.ndarray) -> np.ndarray:
        q = pts * (1.0 / self.voxel)
        q += _OFFSET  # positive, so truncation is floor
        if q.size and (q.min() < 0 or q.max() >= (1 << _BITS)):
            raise MaskAttnError(f"points within ±{_OFFSET * self.voxel:.3g} of the origin at voxel {self.voxel}",
                                got="points outside that range", fix="use a larger voxel or drop far outliers")
        q = q.astype(np.int64)
        keys = q[:, 0] << (2 * _BITS)
        keys |= q[:, 1] << _BITS
        keys |= q[:, 2]
        return keys

    def add(self, pts: np.ndarray, colors: np.ndarray | None = None) -> None:
        pts = np.asarray(pts).reshape(-1, 3)
        n = len(pts)
        if n == 0:
            return
        if not np.isfinite(pts).all():
            raise MaskAttnError("finite points to fuse", got="NaN or inf coordinates")
        keys = self._encode(pts)
        # per-add partial sums in float32 (points are float32 model outputs; a voxel's partial sum stays
        # far inside float32 precision), accumulated across adds in float64
        data = np.empty((6, n), np.float32)
        data[:3] = pts.T
        data[3:6] = 0 if colors is None else np.asarray(colors).reshape(-1, 3).T
        count = None
        runs = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])  # consecutive points in one voxel
        if len(runs) < 0.9 * n:
            keys, data, count = keys[runs], np.add.reduceat(data, runs, axis=1), np.diff(np.r_[runs, n])
        order = np.argsort(keys)
        keys = keys[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        new = np.empty((7, len(starts)))
        new[:6] = np.add.reduceat(data[:, order], starts, axis=1)
        new[6] = np.diff(np.r_[starts, len(keys)]) if count is None else np.add.reduceat(count[order], starts)
        self._merge(keys[starts], new)
        self.points_in += n

    def _merge(self, new_keys: np.ndarray, new: np.ndarray) -> None:
        if not len(self._keys):
            self._keys, self._data = new_keys, new
            return
        pos = np.searchsorted(self._keys, new_keys)
        hit = pos < len(self._keys)
        hit[hit] = self._keys[pos[hit]] == new_keys[hit]
        self._data[:, pos[hit]] += new[:, hit]
        miss = np.flatnonzero(~hit)
        if miss.size:
            # both sides are sorted: the i-th new voxel lands at its searchsorted position + i
            total = len(self._keys) + miss.size
            is_new = np.zeros(total, bool)
            is_new[pos[miss] + np.arange(miss.size)] = True
            keys = np.empty(total, np.int64)
            keys[is_new], keys[~is_new] = new_keys[miss], self._keys
            data = np.empty((7, total))
            data[:, is_new], data[:, ~is_new] = new[:, miss], self._data
            self._keys, self._data = keys, data

    def points(self) -> np.ndarray:
        return (self._data[:3] / self._data[6]).T

    def colors(self) -> np.ndarray:
        return np.clip(np.round(self._data[3:6] / self._data[6]), 0, 255).astype(np.uint8).T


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
