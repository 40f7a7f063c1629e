"""Stitching metrics from per-chunk raw outputs: (E) overlap camera-centre residual e_cen, scale stability s̄,
and (B) overlap geometry consistency B_all / B_static (seed paper Sec. 4.2, eqs. 15–16 and 19).

Both are evaluated in the global frame (chunk 0's units) after applying each chunk's Sim(3), so every
transition is measured on one scale.

Example::

    >>> from maskattn.testing import synthetic_sequence, simulate_chunk_outputs
    >>> from maskattn.recon import plan_chunks, stitch
    >>> seq = synthetic_sequence(24, (24, 32), motion="walk")
    >>> outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6))
    >>> res = stitch(outs, method="dense")
    >>> e = centre_residuals(outs, res.sims)
    >>> e["mean"] < 1e-6, round(geometry_consistency(outs, res.sims)["B_all"], 6)
    (True, 0.0)
"""

from __future__ import annotations

import numpy as np

from maskattn.metrics._common import check_masks, frame_mask, global_points, subsample
from maskattn.recon.sim3 import apply_sim3

__all__ = ["centre_residuals", "scale_stability", "geometry_consistency", "symmetric_nn_distance"]


def _pairs(outputs):
    for c in range(len(outputs) - 1):
        a, b = outputs[c], outputs[c + 1]
        frames = np.intersect1d(a.frames, b.frames)
        yield c, a, b, frames, np.searchsorted(a.frames, frames), np.searchsorted(b.frames, frames)


def centre_residuals(outputs, sims) -> dict:
    """(E) e_cen per transition c→c+1: RMS over overlap frames of ‖S_c(c_t^(c)) − S_{c+1}(c_t^(c+1))‖ (eq. 19)."""
    per = []
    for c, a, b, _, ia, ib in _pairs(outputs):
        ca = apply_sim3(sims[c], a.cam2world[ia, :3, 3])
        cb = apply_sim3(sims[c + 1], b.cam2world[ib, :3, 3])
        per.append(float(np.sqrt(np.mean(np.sum((ca - cb) ** 2, axis=1)))))
    arr = np.asarray(per) if per else np.zeros(1)
    return {"per_transition": per, "mean": float(arr.mean()), "median": float(np.median(arr))}


def scale_stability(sims) -> float:
    """s̄: the mean per-transition Umeyama scale s_c over chunks 2…C (near 1 = stable scale)."""
    return float(np.mean([s for s, _, _ in sims[1:]])) if len(sims) > 1 else 1.0


def symmetric_nn_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """½ (mean_p d(p, Q) + mean_q d(q, P)) with scipy's KD-tree (eq. 16)."""
    from scipy.spatial import cKDTree

    if len(P) == 0 or len(Q) == 0:
        return float("nan")
    return 0.5 * (float(cKDTree(Q).query(P)[0].mean()) + float(cKDTree(P).query(Q)[0].mean()))


def geometry_consistency(outputs, sims, static_masks=None, *, max_points: int = 2000) -> dict:
    """(B) B_all and B_static: the mean over overlap frames of the symmetric nearest-neighbour distance between
    both chunks' back-projected depth of that frame, in the global frame.

    ``static_masks`` (N, H, W), True = *not* static (an evaluation mask): B_static uses only pixels it calls static.
    Each point set is subsampled to ``max_points`` (deterministic) for speed.
    """
    static_masks = check_masks(static_masks, outputs, "evaluation masks")
    d_all, d_static = [], []
    for c, a, b, frames, ia, ib in _pairs(outputs):
        for k, (f, ka, kb) in enumerate(zip(frames, ia, ib)):
            seed = 1000 * c + k
            P = subsample(global_points(a, ka, sims[c]), max_points, seed)
            Q = subsample(global_points(b, kb, sims[c + 1]), max_points, seed + 1)
            d_all.append(symmetric_nn_distance(P, Q))
            if static_masks is not None:
                st = ~frame_mask(static_masks, int(f), a.size, "evaluation masks")
                P = subsample(global_points(a, ka, sims[c], st), max_points, seed)
                Q = subsample(global_points(b, kb, sims[c + 1], st), max_points, seed + 1)
                d_static.append(symmetric_nn_distance(P, Q))
    out = {"B_all": float(np.nanmean(d_all)) if d_all else float("nan"), "frames": len(d_all)}
    if static_masks is not None:
        out["B_static"] = float(np.nanmean(d_static)) if d_static else float("nan")
    return out
