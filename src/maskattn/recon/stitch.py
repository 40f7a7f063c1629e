"""Stitching chunks into one global frame by Sim(3) on their overlaps (seed paper eqs. 12–15, and better).

- ``centers`` (the paper): Umeyama on the overlap camera centres of chunk c against the already
  stitched trajectory; S_1 = identity; T_t = S_c T̂_t with the scale on translations only; overlap
  frames keep the earlier chunk's pose.
- ``dense``: the same pixel of each overlap frame in both chunks' point maps is a correspondence
  (static pixels only, where a dynamic prior is given), confidence-weighted √(c₁c₂), refined by a robust
  IRLS (Huber or Cauchy) whose threshold is a fraction of the scene's viewing distance — never an
  absolute unit. It stays correct where the centres are degenerate (pure rotation, standstill).
- ``graph``: ``dense`` to start, then one Sim(3) per chunk refined jointly over every pair of chunks that
  share frames (plus user-given loop constraints) by Levenberg–Marquardt with a robust kernel.

Each transition reports its scale, the overlap-centre RMSE before and after alignment (eq. 19) and a
degeneracy flag from the singular values of the centred overlap centres.

Example::

    >>> from maskattn.testing import synthetic_sequence, simulate_chunk_outputs
    >>> from maskattn.recon.chunks import plan_chunks
    >>> seq = synthetic_sequence(24, (24, 32), motion="walk")
    >>> outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6))
    >>> res = stitch(outs, method="centers")
    >>> res.cam2world.shape, res.transitions[0].rmse_after < 1e-6
    ((24, 4, 4), True)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.recon.sim3 import apply_sim3, apply_to_poses, identity, singular_values, umeyama
from maskattn.recon.types import ChunkOutput

__all__ = ["stitch", "StitchResult", "Transition", "METHODS", "robust_weights"]

METHODS = ("centers", "dense", "graph")


@dataclass
class Transition:
    """Diagnostics of aligning chunk ``chunk`` onto the stitched trajectory."""

    chunk: int
    overlap: int
    scale: float
    rmse_before: float
    rmse_after: float
    degenerate: bool
    reason: str
    singular_values: list
    n_points: int = 0
    point_residual: float | None = None


@dataclass
class StitchResult:
    """Global poses of every frame, the chunk → global Sim(3)s, and per-transition diagnostics."""

    frames: np.ndarray
    cam2world: np.ndarray
    sims: list
    transitions: list
    method: str
    graph: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"method": self.method, "num_frames": int(len(self.frames)),
                "transitions": [asdict(t) for t in self.transitions],
                "sims": [{"s": float(s), "R": R.tolist(), "t": t.tolist()} for s, R, t in self.sims], **self.graph}


def robust_weights(r: np.ndarray, delta: float, kind: str) -> np.ndarray:
    """IRLS weights of residual norms ``r`` for a Huber or Cauchy kernel with threshold ``delta``."""
    if kind == "huber":
        return np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))
    if kind == "cauchy":
        return 1.0 / (1.0 + (r / delta) ** 2)
    raise MaskAttnError('robust kernel "huber" or "cauchy"', got=repr(kind))


def _index(out: ChunkOutput, frames: np.ndarray) -> np.ndarray:
    return np.searchsorted(out.frames, frames)


def _check(outputs):
    if not outputs:
        raise MaskAttnError("at least one chunk output", got="none")
    for c in range(1, len(outputs)):
        shared = np.intersect1d(outputs[c - 1].frames, outputs[c].frames)
        if len(shared) < 3:
            raise MaskAttnError(f"chunks {c - 1} and {c} to share at least 3 frames", got=f"{len(shared)} shared",
                                fix="plan chunks with overlap >= 3 (maskattn.recon.plan_chunks)")
        if outputs[c].size != outputs[0].size:
            raise MaskAttnError("every chunk at one resolution", got=f"{outputs[c].size} vs {outputs[0].size}")


def _degeneracy(centres: np.ndarray, scale: float):
    """Centres spread less than 1 % of the viewing distance (``scale``) → coincident; a second axis under 2 % of
    the first → collinear."""
    sv = singular_values(centres)
    if sv[0] < 1e-2 * scale:
        return True, "overlap camera centres (near-)coincide: standstill or pure rotation", sv
    if sv[1] < 0.02 * sv[0]:
        return True, "overlap camera centres are (near-)collinear: rotation about their line is unconstrained", sv
    return False, "", sv


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _static_mask(dynamic, frame: int, shape):
    if dynamic is None:
        return np.ones(shape, bool)
    m = dynamic[frame] if not callable(dynamic) else dynamic(frame)
    return ~np.asarray(m, bool)


def correspondences(a: ChunkOutput, b: ChunkOutput, frames, dynamic=None, max_points: int = 20000, seed: int = 0):
    """Same-pixel correspondences of overlap ``frames`` between chunks a and b: (Pa, Pb, weights, frame of each).

    Static pixels only (where ``dynamic`` (N, H, W) is given), valid depth in both, confidence above a tenth
    of the smaller median confidence, weights √(c_a c_b); at most ``max_points``, sampled deterministically.
    """
    ia, ib = _index(a, frames), _index(b, frames)
    keep = a.valid()[ia] & b.valid()[ib]
    keep &= np.stack([_static_mask(dynamic, f, a.size) for f in frames])
    ca, cb = a.conf[ia], b.conf[ib]
    floor = 0.1 * min(np.median(ca[keep]) if keep.any() else 0, np.median(cb[keep]) if keep.any() else 0)
    keep &= (ca > floor) & (cb > floor)
    f_idx, yy, xx = np.nonzero(keep)
    if len(f_idx) > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(len(f_idx), max_points, replace=False))
        f_idx, yy, xx = f_idx[pick], yy[pick], xx[pick]
    Pa = a.points[ia[f_idx], yy, xx].astype(float)
    Pb = b.points[ib[f_idx], yy, xx].astype(float)
    w = np.sqrt(ca[f_idx, yy, xx] * cb[f_idx, yy, xx]).astype(float)
    return Pa, Pb, w, np.asarray(frames)[f_idx]


def _dense_sim3(X, Y, w, centres_Y, frame_of, frames, robust, iters, delta):
    """Weighted Umeyama + robust IRLS; threshold = delta × median viewing distance of Y."""
    cam = dict(zip(frames, centres_Y))
    view = np.linalg.norm(Y - np.stack([cam[f] for f in frame_of]), axis=1)
    thresh = delta * float(np.median(view))
    sim = umeyama(X, Y, weights=w)
    for _ in range(iters):
        r = np.linalg.norm(Y - apply_sim3(sim, X), axis=1)
        sim = umeyama(X, Y, weights=w * robust_weights(r, thresh, robust))
    r = np.linalg.norm(Y - apply_sim3(sim, X), axis=1)
    return sim, float(np.median(r))


def stitch(outputs, method: str = "centers", *, dynamic=None, robust: str = "huber", iters: int = 5,
           delta: float = 0.05, max_points: int = 20000, loops=(), graph_iters: int = 20) -> StitchResult:
    """Align chunk outputs into one global frame (chunk 0 is the origin and the scale).

    ``dynamic``: optional prior (N, H, W) bool indexed by original frame (or a callable frame → mask);
    dense and graph use only pixels it calls static. ``loops``: extra constraints for ``graph`` as
    ``(i, j, (s, R, t))`` = the Sim(3) mapping chunk j's frame into chunk i's.
    """
    if method not in METHODS:
        raise MaskAttnError(f"method in {METHODS}", got=repr(method))
    _check(outputs)
    robust_weights(np.zeros(1), 1.0, robust)  # validate the kernel name early
    sims = [identity()]
    poses: dict[int, np.ndarray] = {int(f): p for f, p in zip(outputs[0].frames, outputs[0].cam2world)}
    transitions = []
    for c in range(1, len(outputs)):
        prev, cur = outputs[c - 1], outputs[c]
        frames = np.intersect1d(prev.frames, cur.frames)
        X = cur.cam2world[_index(cur, frames), :3, 3]
        Y = np.stack([poses[int(f)][:3, 3] for f in frames])
        valid = prev.valid()[_index(prev, frames)]
        scale = sims[c - 1][0] * float(np.median(prev.depth[_index(prev, frames)][valid])) if valid.any() else 1.0
        degenerate, reason, sv = _degeneracy(Y, scale)
        n_points, point_res = 0, None
        if method == "centers":
            sim = umeyama(X, Y)
        else:
            Pp, Pc, w, frame_of = correspondences(prev, cur, frames, dynamic, max_points, seed=c)
            if len(Pc) < 3:
                raise MaskAttnError(f"static correspondences between chunks {c - 1} and {c}", got=f"{len(Pc)}",
                                    fix="check depth validity and the dynamic prior on the overlap frames")
            sim, point_res = _dense_sim3(Pc, apply_sim3(sims[c - 1], Pp), w, Y, frame_of, frames, robust, iters, delta)
            n_points = len(Pc)
        sims.append(sim)
        transitions.append(Transition(c, len(frames), float(sim[0]), _rmse(X, Y), _rmse(apply_sim3(sim, X), Y),
                                      degenerate, reason, sv.tolist(), n_points, point_res))
        for f, p in zip(cur.frames, apply_to_poses(sim, cur.cam2world)):
            poses.setdefault(int(f), p)
    extra = {}
    if method == "graph":
        from maskattn.recon.graph import refine_pose_graph

        sims, extra = refine_pose_graph(outputs, sims, dynamic=dynamic, robust=robust, delta=delta,
                                        max_points=max_points // 4, loops=loops, iters=graph_iters)
        poses = {}
        for out, sim in zip(outputs, sims):
            for f, p in zip(out.frames, apply_to_poses(sim, out.cam2world)):
                poses.setdefault(int(f), p)
        for tr in transitions:
            cur, prev = outputs[tr.chunk], outputs[tr.chunk - 1]
            frames = np.intersect1d(prev.frames, cur.frames)
            a = apply_sim3(sims[tr.chunk - 1], prev.cam2world[_index(prev, frames), :3, 3])
            b = apply_sim3(sims[tr.chunk], cur.cam2world[_index(cur, frames), :3, 3])
            tr.rmse_after, tr.scale = _rmse(a, b), float(sims[tr.chunk][0])
    frames = np.array(sorted(poses))
    return StitchResult(frames, np.stack([poses[f] for f in frames]), sims, transitions, method, extra)
