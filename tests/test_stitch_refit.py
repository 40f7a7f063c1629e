"""The dense stitch's IRLS refits are the plain weighted Umeyama loop, bit for bit (issue 27: a faster loop).

The loop now checks its points once, computes one residual per fit and runs the per-coordinate broadcasts and
sums column by column. The reference below is the loop as it was written before (public ``umeyama`` on every
refit, ``np.linalg.norm(Y - apply_sim3(sim, X), axis=1)`` recomputed before each fit): every figure must match
it exactly, on the same machine, same dtype, same thread count.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn.recon.stitching.correspond import robust_weights
from maskattn.recon.stitching.sim3 import _fit, _residual_norms, _row_sums, apply_sim3, umeyama
from maskattn.recon.stitching.sequential import _dense_sim3
from maskattn.testing.simulate import random_rotation


def _reference_umeyama(X, Y, w, with_scale=True):
    """Umeyama as ``sim3.umeyama`` computed it before the column-wise rewrite (numpy broadcasts, ``.sum(1)``)."""
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    U, D, Vt = np.linalg.svd((Yc * w[:, None]).T @ Xc)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    var_x = (w * (Xc ** 2).sum(1)).sum()
    s = float(np.trace(np.diag(D) @ S) / var_x) if (with_scale and var_x > 0) else 1.0
    s = 1.0 if s <= 0 else s
    R = U @ S @ Vt
    return s, R, my - s * R @ mx


def _reference_irls(X, Y, w, view, robust, iters, delta):
    """The IRLS of ``_dense_sim3`` as written before: public ``umeyama`` and a fresh residual before every refit."""
    thresh = delta * view
    sim = umeyama(X, Y, weights=w)
    inlier = np.ones(len(X), bool)
    for rnd in range(2):
        for _ in range(iters):
            r = np.linalg.norm(Y - apply_sim3(sim, X), axis=1)
            sim = umeyama(X, Y, weights=w * inlier * robust_weights(r, thresh, robust))
        if rnd == 0:
            r = np.linalg.norm(Y - apply_sim3(sim, X), axis=1)
            inlier = r <= 3.0 * float(np.median(r)) + 1e-12 * view
            if inlier.sum() < 3 or inlier.all():
                break
    r = np.linalg.norm(Y - apply_sim3(sim, X), axis=1)
    return sim, float(np.median(r))


def _overlap(seed, n, outliers):
    """Points X of a chunk, their images Y under a random Sim(3) with noise and a share of wild points."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3)) * rng.uniform(0.1, 3, 3) + rng.normal(size=3) * 5
    s, R, t = float(np.exp(rng.normal())), random_rotation(rng), rng.normal(size=3) * 3
    Y = s * X @ R.T + t + rng.normal(scale=0.01, size=X.shape)
    wild = rng.random(n) < outliers
    Y[wild] += rng.normal(scale=2.0, size=(int(wild.sum()), 3))
    return X, Y, rng.uniform(0.05, 1.0, n)


def _same(a, b):
    (s1, R1, t1), (s2, R2, t2) = a, b
    return s1 == s2 and np.array_equal(R1, R2) and np.array_equal(t1, t2)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 3000), st.booleans())
def test_fit_is_umeyama_bit_for_bit(seed, n, with_scale):
    X, Y, w = _overlap(seed, n, 0.1)
    assert _same(_fit(X, Y, w, with_scale), _reference_umeyama(X, Y, w, with_scale))
    assert _same(umeyama(X, Y, with_scale, w), _reference_umeyama(X, Y, w, with_scale))
    # non-contiguous points (camera centres sliced out of poses, as the centres stitch passes them)
    P = np.zeros((n, 4, 4))
    P[:, :3, 3] = X
    assert _same(umeyama(P[:, :3, 3], Y), _reference_umeyama(P[:, :3, 3], Y, np.ones(n)))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 5000))
def test_residual_norms_and_row_sums_bit_for_bit(seed, n):
    X, Y, _ = _overlap(seed, max(n, 3), 0.2)
    sim = umeyama(X, Y)
    buf = np.empty_like(X)
    assert np.array_equal(_residual_norms(sim, X, Y, buf), np.linalg.norm(Y - apply_sim3(sim, X), axis=1))
    A = np.random.default_rng(seed).normal(size=(n, 3)) * np.exp(np.random.default_rng(seed + 1).normal(size=(n, 3)) * 8)
    assert np.array_equal(_row_sums(A), A.sum(1))


def test_the_row_sum_order_matters():
    """Twin: the other association, a₀ + (a₁ + a₂), differs from numpy's row sum, so the equality above can fail."""
    A = np.random.default_rng(0).normal(size=(10000, 3)) * np.exp(np.random.default_rng(1).normal(size=(10000, 3)) * 8)
    assert not np.array_equal(A[:, 0] + (A[:, 1] + A[:, 2]), A.sum(1))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(20, 3000), st.sampled_from([0.0, 0.05, 0.3]),
       st.sampled_from(["huber", "cauchy"]), st.integers(0, 6))
def test_dense_irls_is_the_reference_loop_bit_for_bit(seed, n, outliers, robust, iters):
    X, Y, w = _overlap(seed, n, outliers)
    frames = np.arange(5)
    frame_of = np.random.default_rng(seed).integers(0, 5, n)
    centres = np.random.default_rng(seed + 2).normal(size=(5, 3)) * 4
    view = float(np.median(np.linalg.norm(Y - centres[frame_of], axis=1)))
    sim, med, got_view = _dense_sim3(X, Y, w, centres, frame_of, frames, robust, iters, 0.05)
    ref_sim, ref_med = _reference_irls(X, Y, w, view, robust, iters, 0.05)
    assert got_view == view and med == ref_med and _same(sim, ref_sim)


def test_the_reference_loop_tells_iterations_apart():
    """Twin: one IRLS iteration fewer changes the fit, so the bit-for-bit comparison above can fail (Cauchy: its
    weights never settle on a bit-exact fixed point, as Huber's do once every inlier is below the threshold)."""
    X, Y, w = _overlap(3, 2000, 0.3)
    frames, frame_of = np.arange(5), np.random.default_rng(3).integers(0, 5, 2000)
    centres = np.random.default_rng(5).normal(size=(5, 3)) * 4
    view = float(np.median(np.linalg.norm(Y - centres[frame_of], axis=1)))
    sim, _, _ = _dense_sim3(X, Y, w, centres, frame_of, frames, "cauchy", 3, 0.05)
    assert _same(sim, _reference_irls(X, Y, w, view, "cauchy", 3, 0.05)[0])
    assert not _same(sim, _reference_irls(X, Y, w, view, "cauchy", 2, 0.05)[0])
