"""Global refinement of one Sim(3) per chunk: a pose graph solved by Levenberg–Marquardt with a robust kernel.

Sequential stitching lets errors accumulate. Here every pair of chunks that shares frames contributes
its same-pixel point correspondences, and each user-given loop constraint (i, j, S_ij) contributes
virtual correspondences; all chunk Sim(3)s (chunk 0 fixed as the gauge) are refined together.

**Scale-consistent residuals.** A residual measured in global units, ‖S_i(p_i) − S_j(p_j)‖, shrinks when
the later chunks shrink, so minimising it drifts the scale down the chain (15 % over 20 noisy chunks).
Each edge's residual is therefore divided by its viewing distance in global units,
n_ij = √(s_i s_j D_i D_j) with D_i the median depth of chunk i in its own units:

    e = (S_i(p_i) − S_j(p_j)) / n_ij   (dimensionless: a fraction of the viewing distance),

which is invariant to any common scale of the chunks, so shrinking gains nothing. The robust kernel's
threshold is ``delta`` in the same units. The normal equations are accumulated edge by edge, so memory
grows with the number of chunks, not with the number of points.

**Never worse than its start.** The robust cost (with weights from the start) is evaluated before and
after; if the refinement did not lower it, the start is returned (``report["kept_start"]``). Edges whose
correspondences fail the conditioning test (``maskattn.recon.stitching.correspond``) are left out and listed
(``report["dropped_edges"]``), so a weak edge cannot pull the graph along its free directions; within an
edge, correspondences beyond 3 × the edge's median residual at the start (wild frames) are left out.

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
from maskattn.recon.stitching.correspond import MIN_POINTS, NOISE_FACTOR, conditioning, correspondences, robust_weights
from maskattn.recon.stitching.sim3 import apply_sim3

__all__ = ["refine_pose_graph", "graph_edges"]


def _skew(v):
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def _median_depth(out) -> float:
    depth = out.depth  # read once (a lazy chunk handle reads its file on each access)
    d = depth[np.isfinite(depth) & (depth > 0)]
    return float(np.median(d)) if d.size else 1.0


def graph_edges(outputs, dynamic=None, max_points: int = 5000, loops=()):
    """Edges (i, j, P_i, P_j, w): correspondences in chunk i's and chunk j's own frames."""
    edges = []
    for i in range(len(outputs)):
        for j in range(i + 1, len(outputs)):
            frames = np.intersect1d(outputs[i].frames, outputs[j].frames)
            if len(frames) >= 3:
                Pi, Pj, w, _ = correspondences(outputs[i].select(frames), outputs[j].select(frames), frames, dynamic,
                                               max_points, seed=7 * i + j)
                if len(Pi) >= 3:
                    edges.append((i, j, Pi, Pj, w))
    for i, j, sim_ij in loops:
        out = outputs[j].load()
        pts = out.points[out.valid()]
        pick = np.random.default_rng(i * 1000 + j).choice(len(pts), min(len(pts), max_points), replace=False)
        Pj = pts[pick].astype(float)
        edges.append((i, j, apply_sim3(sim_ij, Pj), Pj, np.ones(len(Pj))))
    return edges


def _perturb(sim, d):
    s, R, t = sim
    return s * np.exp(d[3]), rotation_about(d[:3], np.linalg.norm(d[:3])) @ R, t + d[4:]


def _rho(r, delta, kind):
    """The robust kernel's cost of residual norms ``r`` (Huber or Cauchy), matching ``robust_weights``."""
    if kind == "huber":
        return np.where(r <= delta, 0.5 * r ** 2, delta * (r - 0.5 * delta))
    return 0.5 * delta ** 2 * np.log1p((r / delta) ** 2)


def refine_pose_graph(outputs, sims, *, dynamic=None, robust="huber", delta=0.05, max_points=5000, loops=(),
                      iters: int = 20, min_points: int = MIN_POINTS, noise_factor: float = NOISE_FACTOR):
    """Refine ``sims`` (chunk → global) jointly; returns (sims, report).

    The report's residuals are RMS of the normalised residual e (fractions of the viewing distance)."""
    D = [_median_depth(o) for o in outputs]
    edges, dropped = [], []
    for e in graph_edges(outputs, dynamic, max_points, loops):
        i, j, Pi, Pj, w = e
        r = np.linalg.norm(apply_sim3(sims[i], Pi) - apply_sim3(sims[j], Pj), axis=1)
        view = sims[i][0] * D[i]
        cond = conditioning(apply_sim3(sims[i], Pi), float(np.median(r)), view, noise_factor=noise_factor,
                            min_points=min_points)
        if cond.doubtful:
            dropped.append({"edge": [int(i), int(j)], "reason": cond.reason})
        else:  # as in dense stitching: what lies beyond 3 x the median residual at the start is a wild frame
            keep = r <= 3.0 * float(np.median(r)) + 1e-12 * view
            edges.append((i, j, Pi[keep], Pj[keep], w[keep]))
    C = len(sims)
    start = list(sims)
    report = {"edges": len(edges), "dropped_edges": dropped, "residual_before": 0.0, "residual_after": 0.0,
              "kept_start": False, "residual_units": "fraction of the viewing distance"}
    if C < 2 or not edges:
        return start, report

    def residuals(current):
        out = []
        for i, j, Pi, Pj, _ in edges:
            n = np.sqrt(current[i][0] * current[j][0] * D[i] * D[j])
            out.append((apply_sim3(current[i], Pi) - apply_sim3(current[j], Pj)) / n)
        return out

    def weights_for(current):
        return [w * robust_weights(np.linalg.norm(r, axis=1), delta, robust)
                for r, (_, _, _, _, w) in zip(residuals(current), edges)]

    def cost(current, weights):
        return sum(float((w * (r ** 2).sum(1)).sum()) for r, w in zip(residuals(current), weights))

    def robust_cost(current):
        return sum(float((e[4] * _rho(np.linalg.norm(r, axis=1), delta, robust)).sum())
                   for r, e in zip(residuals(current), edges))

    def rms(current):
        r = np.concatenate(residuals(current))
        return float(np.sqrt(np.mean((r ** 2).sum(1))))

    report["residual_before"] = rms(start)
    lam = 1e-3
    P = 7 * (C - 1)
    for _ in range(iters):
        W = weights_for(sims)
        A, g = np.zeros((P, P)), np.zeros(P)
        for (i, j, Pi, Pj, _), w in zip(edges, W):
            n = np.sqrt(sims[i][0] * sims[j][0] * D[i] * D[j])
            a, b = sims[i][0] * Pi @ sims[i][1].T, sims[j][0] * Pj @ sims[j][1].T
            r = a + sims[i][2] - b - sims[j][2]
            eye = np.broadcast_to(np.eye(3), (len(a), 3, 3))
            blocks = {}
            if i > 0:
                blocks[i] = np.concatenate([-_skew(a), (a - r / 2)[:, :, None], eye], 2) / n
            if j > 0:
                blocks[j] = np.concatenate([_skew(b), (-b - r / 2)[:, :, None], -eye], 2) / n
            e = r / n
            for u, Ju in blocks.items():
                su = slice(7 * (u - 1), 7 * u)
                g[su] += np.einsum("n,nki,nk->i", w, Ju, e)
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
    if robust_cost(sims) > robust_cost(start):
        sims, report["kept_start"] = start, True
    report["residual_after"] = rms(sims)
    return sims, report
