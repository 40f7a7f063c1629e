"""Shared pieces of the metrics: per-chunk back-projection into the global frame, mask lookup, subsampling."""

from __future__ import annotations

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.geometry import backproject
from maskattn.recon.stitching.sim3 import apply_sim3


def frame_mask(masks, frame: int, shape, name: str) -> np.ndarray:
    """The evaluation mask (True = dynamic / not static) of one original frame, checked against ``shape``."""
    m = np.asarray(masks[frame], bool)
    if m.shape != tuple(shape):
        raise MaskAttnError(f"{name} at the chunk outputs' resolution {shape}", got=f"{m.shape} at frame {frame}",
                            fix="replay the masks to the model's resolution (maskattn.tokens.replay / mapanything_masks)")
    return m


def check_masks(masks, outputs, name: str):
    if masks is None:
        return None
    last = max(int(o.frames.max()) for o in outputs)
    if len(masks) <= last:
        raise MaskAttnError(f"{name} for every frame up to {last}", got=f"{len(masks)} masks")
    return masks


def global_points(out, k: int, sim, pixel_mask: np.ndarray | None = None) -> np.ndarray:
    """Back-projected valid depth of chunk frame ``k`` (chunk pose and intrinsics), mapped by ``sim``."""
    d = out.depth[k]
    ok = np.isfinite(d) & (d > 0)  # ``out.valid()[k]``, for this frame only
    valid = ok if pixel_mask is None else ok & pixel_mask
    depth = np.where(ok, d, 0.0).astype(float)
    pts = backproject(depth, out.intrinsics[k], out.cam2world[k])[valid]
    return apply_sim3(sim, pts)


def nearest_tree(points):
    """A KD-tree over ``points`` (N, 3) for exact nearest-neighbour distances, built without balancing.

    ``scipy``'s default tree balances every split at the median and shrinks its nodes to their points' box,
    which builds it about twice as slowly; neither changes what a query returns — the distance to the
    nearest point, computed from the same two points — so the distances are bit-identical to the default
    tree's (``tests/test_metrics_kdtree.py``, with its twin).

        >>> import numpy as np
        >>> from scipy.spatial import cKDTree
        >>> P = np.random.default_rng(0).normal(size=(500, 3)); Q = P[:50] + 0.01
        >>> bool((nearest_tree(P).query(Q)[0] == cKDTree(P).query(Q)[0]).all())
        True
    """
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def subsample(pts: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(pts) <= n:
        return pts
    return pts[np.random.default_rng(seed).choice(len(pts), n, replace=False)]
