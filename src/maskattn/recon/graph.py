"""Global refinement of one Sim(3) per chunk: a pose graph solved by Levenberg–Marquardt with a robust kernel.

Sequential stitching lets errors accumulate. Here every pair of chunks that shares frames contributes
its same-pixel point correspondences, and each user-given loop constraint (i, j, S_ij) contributes
virtual correspondences; all chunk Sim(3)s (chunk 0 fixed as the gauge) are refined together by
minimising the robust (IRLS) sum of ‖S_i(p_i) − S_j(p_j)‖². The normal equations are accumulated edge
by edge, so memory grows with the number of chunks, not with the number of points.

Example::

    >>> from maskattn.testing import synthetic_sequence, simulate_chunk_outputs
    >>> from maskattn.recon import plan_chunks, stitch
    >>> seq = synthetic_sequence(24, (24, 32), motion="walk")
    >>> outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6), noise=0.5)
    >>> res = stitch(outs, method="graph")
    >>> res.graph["residual_after"] <= res.graph["residual_before"] + 1e-12
    True
"""

from __future__ import annotations

import numpy as np

from maskattn.geometry import rotation_about
from maskattn.recon.sim3 import apply_sim3

__all__ = ["refine_pose_graph", "graph_edges"]


def _skew(v):
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def graph_edges(outputs, dynamic=None, max_points: int = 5000, loops=()):
    """Edges (i, j, P_i, P_j, w): correspondences in chunk i's and chunk j's own frames."""
    from maskattn.recon.stitch import correspondences

    edges = []
    for i in range(len(outputs)):
        for j in range(i + 1, len(outputs)):
            frames = np.intersect1d(outputs[i].frames, outputs[j].frames)
            if len(frames) >= 3:
                Pi, Pj, w, _ = correspondences(outputs[i], outputs[j], frames, dynamic, max_points, seed=7 * i + j)
                if len(Pi) >= 3:
                    edges.append((i, j, Pi, Pj, w))
    for i, j, sim_ij in loops:
        out = outputs[j]
        pts = out.points[out.valid()]
        pick = np.random.default_rng(i * 1000 + j).choice(len(pts), min(len(pts), max_points), replace=False)
        Pj = pts[pick].astype(float)
        edges.append((i, j, apply_sim3(sim_ij, Pj), Pj, np.ones(len(Pj))))
    return edges


def _perturb(sim, d):
    s, R, t = sim
    return s * np.exp(d[3]), rotation_about(d[:3], np.linalg.norm(d[:3])) @ R, t + d[4:]


def _residuals(sims, edges):
    return [apply_sim3(sims[i], Pi) - apply_sim3(sims[j], Pj) for i, j, Pi, Pj, _ in edges]


def refine_pose_graph(outputs, sims, *, dynamic=None, robust="huber", delta=0.05, max_points=5000, loops=(),
                      iters: int = 20):
    """Refine ``sims`` (chunk → global) jointly; returns (sims, report with residuals before and after)."""
    from maskattn.recon.stitch import robust_weights

    edges = graph_edges(outputs, dynamic, max_points, loops)
    C = len(sims)
    sims = list(sims)
    if C < 2 or not edges:
        return sims, {"edges": len(edges), "residual_before": 0.0, "residual_after": 0.0}
    # robust threshold: a fraction of the typical viewing distance in the global frame
    view = []
    for out, sim in zip(outputs, sims):
        d = sim[0] * out.depth[out.valid()]
        view.append(np.median(d) if d.size else 1.0)
    thresh = delta * float(np.median(view))

    def cost(current, weights):
        return sum(float((w * (r ** 2).sum(1)).sum()) for r, w in zip(_residuals(current, edges), weights))

    def weights_for(current):
        return [w * robust_weights(np.linalg.norm(r, axis=1), thresh, robust)
                for r, (_, _, _, _, w) in zip(_residuals(current, edges), edges)]

    def rms(current):
        r = np.concatenate(_residuals(current, edges))
        return float(np.sqrt(np.mean((r ** 2).sum(1))))

    before = rms(sims)
    lam = 1e-3
    P = 7 * (C - 1)
    for _ in range(iters):
        W = weights_for(sims)
        A, g = np.zeros((P, P)), np.zeros(P)
        for (i, j, Pi, Pj, _), w in zip(edges, W):
            a, b = sims[i][0] * Pi @ sims[i][1].T, sims[j][0] * Pj @ sims[j][1].T
            r = a + sims[i][2] - b - sims[j][2]
            blocks = {}
            if i > 0:
                blocks[i] = np.concatenate([-_skew(a), a[:, :, None], np.broadcast_to(np.eye(3), (len(a), 3, 3))], 2)
            if j > 0:
                blocks[j] = np.concatenate([_skew(b), -b[:, :, None], -np.broadcast_to(np.eye(3), (len(b), 3, 3))], 2)
            for u, Ju in blocks.items():
                su = slice(7 * (u - 1), 7 * u)
                g[su] += np.einsum("n,nki,nk->i", w, Ju, r)
                for v, Jv in blocks.items():
                    sv = slice(7 * (v - 1), 7 * v)
                    A[su, sv] += np.einsum("n,nki,nkj->ij", w, Ju, Jv)
        current = cost(sims, W)
        for _ in range(10):
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            trial = [sims[0]] + [_perturb(sims[c], step[7 * (c - 1): 7 * c]) for c in range(1, C)]
            if cost(trial, W) < current:
                sims, lam = trial, max(lam / 3, 1e-9)
                break
            lam *= 4
        else:
            break
        if np.abs(step).max() < 1e-10:
            break
    return sims, {"edges": len(edges), "residual_before": before, "residual_after": rms(sims)}
