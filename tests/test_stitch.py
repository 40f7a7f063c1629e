"""Chunks and Sim(3) stitching against the synthetic ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.metrics import ate
from maskattn.recon import ChunkOutput, plan_chunks, stitch, umeyama
from maskattn.recon.stitching.sim3 import compose, invert
from maskattn.recon.stitching.sequential import StitchWarning
from maskattn.testing import simulate_chunk_outputs, synthetic_sequence
from maskattn.testing.simulate import random_rotation


# ------------------------------------------------------------------ chunks
# a start every K - O until a chunk reaches the last kept frame: ceil((kept - K) / (K - O)) + 1 chunks
@pytest.mark.parametrize("n, k, o, stride, expected", [(3565, 180, 90, 1, 39), (3565, 180, 90, 5, 7),
                                                       (713, 180, 90, 1, 7), (3565, 192, 96, 1, 37)])
def test_plan_chunks_counts(n, k, o, stride, expected):
    chunks = plan_chunks(n, k, o, stride)
    assert len(chunks) == expected
    kept = np.arange(0, n, stride)
    assert np.array_equal(np.unique(np.concatenate(chunks)), kept)
    for a, b in zip(chunks, chunks[1:]):
        assert len(np.intersect1d(a, b)) == o


def test_plan_chunks_bad_arguments():
    for args, match in [((10, 3, 3), "chunk > overlap"), ((10, 5, 2), "overlap >= 3"), ((0, 5, 3), "num_frames"),
                        ((10, 5, 3, 0), "stride")]:
        with pytest.raises(MaskAttnError, match=match):
            plan_chunks(*args)


# ------------------------------------------------------------------ Umeyama
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 10))
def test_umeyama_recovers_a_random_sim3(seed, s):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(20, 3))
    R, t = random_rotation(rng), rng.normal(size=3)
    s2, R2, t2 = umeyama(X, s * X @ R.T + t)
    assert np.isclose(s2, s, rtol=1e-6) and np.allclose(R2, R, atol=1e-6) and np.allclose(t2, t, atol=1e-5)
    assert np.isclose(np.linalg.det(R2), 1.0)


def test_umeyama_never_returns_a_reflection():
    X = np.random.default_rng(0).normal(size=(10, 3))
    s, R, t = umeyama(X, X * np.array([1, 1, -1]))  # a mirror image
    assert np.linalg.det(R) > 0 and s > 0
    with pytest.raises(MaskAttnError, match="at least 3"):
        umeyama(X[:2], X[:2])


# ------------------------------------------------------------------ stitching against ground truth
@pytest.fixture(scope="module")
def walk():
    return synthetic_sequence(60, (32, 40), seed=1, motion="walk")


@pytest.fixture(scope="module")
def mixed():
    return synthetic_sequence(80, (32, 40), seed=2, motion="mixed")


def _gt(seq, res):
    return seq.cam2world[res.frames]


@pytest.mark.parametrize("method", ["centers", "dense", "graph"])
def test_noise_free_stitch_equals_ground_truth_up_to_one_sim3(walk, method):
    outs, _ = simulate_chunk_outputs(walk, plan_chunks(60, 20, 10), seed=3)
    res = stitch(outs, method=method)
    assert len(res.frames) == 60
    assert ate(res.cam2world, _gt(walk, res))["rmse"] < 1e-6
    assert all(t.rmse_after < 1e-6 < t.rmse_before for t in res.transitions)


@pytest.mark.parametrize("method", ["centers", "dense", "graph"])
def test_noisy_stitch_stays_near_the_noise_floor(walk, method):
    outs, _ = simulate_chunk_outputs(walk, plan_chunks(60, 20, 10), seed=4, noise=1.0)
    res = stitch(outs, method=method)
    err = ate(res.cam2world, _gt(walk, res))["rmse"]
    assert err < 0.05  # per-frame noise is 0.01 m (σ); chunk scales are random in [0.5, 2]
    assert all(t.rmse_after < 0.1 * t.rmse_before for t in res.transitions)


def test_pure_rotation_is_flagged_and_dense_still_recovers(mixed):
    a, b = mixed.segments["rotate"]
    frames = np.arange(a, b + 1)
    chunks = [frames[:14], frames[8:]]
    outs, _ = simulate_chunk_outputs(mixed, chunks, seed=5)
    with pytest.warns(StitchWarning, match="coincident"):
        centres = stitch(outs, method="centers")
    assert centres.transitions[0].centres_doubtful and "coincident" in centres.transitions[0].reason
    assert centres.transitions[0].status == "fallback"  # flagged, but the sound dense evidence gave the Sim(3)
    assert centres.transitions[0].used == "dense" and centres.summary()["flagged_transitions"] == [1]
    dense = stitch(outs, method="dense")
    # gauge-free check: relative rotations between a frame of chunk 0 only and every other frame
    assert _relative_rotation_error(dense, mixed) < 1e-6
    assert _relative_rotation_error(centres, mixed) < 1e-6  # the automatic fallback
    with pytest.warns(StitchWarning):
        raw = stitch(outs, method="centers", fallback=False)
    assert _relative_rotation_error(raw, mixed) > 1e-3  # the twin: centres alone get them wrong


def _relative_rotation_error(res, seq):
    est, gt = res.cam2world, seq.cam2world[res.frames]
    rel_est = np.einsum("ji,njk->nik", est[0, :3, :3], est[:, :3, :3])
    rel_gt = np.einsum("ji,njk->nik", gt[0, :3, :3], gt[:, :3, :3])
    return float(np.abs(rel_est - rel_gt).max())


def test_a_chunk_turned_180_degrees_and_scale_jumps(walk):
    outs, truth = simulate_chunk_outputs(walk, plan_chunks(60, 20, 10), seed=6, scale_range=(0.2, 5.0))
    # turn chunk 2 by 180° about its z axis on top of its random frame
    flip = np.diag([-1.0, -1.0, 1.0])
    o = outs[2]
    cam = o.cam2world.copy()
    cam[:, :3, :3] = flip @ cam[:, :3, :3]
    cam[:, :3, 3] = cam[:, :3, 3] @ flip.T
    outs[2] = ChunkOutput(o.frames, o.depth, o.intrinsics, cam, o.points @ flip.T, o.conf, o.rgb)
    for method in ("centers", "dense"):
        res = stitch(outs, method=method)
        assert ate(res.cam2world, _gt(walk, res))["rmse"] < 1e-6


def test_outlier_frames_hurt_centres_more_than_dense(walk):
    outs, _ = simulate_chunk_outputs(walk, plan_chunks(60, 20, 10), seed=7, noise=0.3, outlier_fraction=0.1)
    with pytest.warns(StitchWarning):  # the outliers inflate the centre residual: centres are doubtful, flagged
        errs = {m: ate(stitch(outs, method=m).cam2world, walk.cam2world)["rmse"] for m in ("centers", "dense")}
        raw = ate(stitch(outs, method="centers", fallback=False).cam2world, walk.cam2world)["rmse"]
    # the wild frames themselves stay wrong (≈0.4 m each) in every method; the centres that pass their test
    # may be marginally better or worse than dense there
    assert errs["dense"] <= 1.05 * errs["centers"] and errs["dense"] < raw


def test_dense_uses_static_pixels_only(walk):
    outs, _ = simulate_chunk_outputs(walk, plan_chunks(60, 20, 10), seed=8)
    dyn = walk.dynamic()
    res = stitch(outs, method="dense", dynamic=dyn)
    assert ate(res.cam2world, walk.cam2world)["rmse"] < 1e-6
    with pytest.raises(MaskAttnError, match="static correspondences"):
        stitch(outs, method="dense", dynamic=np.ones_like(dyn), fallback=False)
    with pytest.warns(StitchWarning, match="only 0 static correspondences"):  # no static pixel: sound centres, loudly
        res = stitch(outs, method="dense", dynamic=np.ones_like(dyn))
    assert [t.used for t in res.transitions] == ["centers"] * len(res.transitions)
    assert ate(res.cam2world, walk.cam2world)["rmse"] < 1e-6


def test_loop_constraints_enter_the_graph(walk):
    outs, truth = simulate_chunk_outputs(walk, plan_chunks(60, 20, 10), seed=9, noise=0.5)
    # a loop between chunk 0 and the last chunk from the true relative Sim(3)
    rel = compose(truth[0], invert(truth[-1]))  # chunk last → world → chunk 0
    res = stitch(outs, method="graph", loops=[(0, len(outs) - 1, rel)])
    assert res.graph["edges"] >= len(outs) and res.graph["residual_after"] <= res.graph["residual_before"]


def test_bad_stitch_input(walk):
    outs, _ = simulate_chunk_outputs(walk, [range(0, 20), range(18, 40)], seed=1)
    with pytest.raises(MaskAttnError, match="share at least 3 frames"):
        stitch(outs)
    good, _ = simulate_chunk_outputs(walk, [range(0, 20), range(10, 30)], seed=1)
    with pytest.raises(MaskAttnError, match="method"):
        stitch(good, method="icp")
    o = good[0]
    bad = o.cam2world.copy()
    bad[3, :3, :3] *= 2.0
    with pytest.raises(MaskAttnError, match="rigid"):
        ChunkOutput(o.frames, o.depth, o.intrinsics, bad, o.points, o.conf)
    with pytest.raises(MaskAttnError, match="depth of shape"):
        ChunkOutput(o.frames[:-1], o.depth, o.intrinsics[:-1], o.cam2world[:-1], o.points[:-1], o.conf[:-1])
