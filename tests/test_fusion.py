"""Voxel fusion equals a plain dict-of-voxels fuser bit for bit, however the points are split into adds.

The reference below shares only the definition of a point's quantized place (its coordinate in whole
units of 2**-32 voxel, the rounding that also picks its voxel); grouping, summing, ordering, filtering and
the merging of adds are written independently, in plain Python integers.
"""

from __future__ import annotations

import math
from collections import defaultdict
from contextlib import contextmanager
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.recon import ChunkOutput
from maskattn.recon.fusion import voxel as fusion_module
from maskattn.recon.fusion.voxel import VoxelFusion, fuse_chunks
from maskattn.recon.stitching.sim3 import apply_sim3, identity
from maskattn.testing import simulate_chunk_outputs, synthetic_sequence
from maskattn.testing.simulate import random_rotation

ONE = 2.0 ** 32


def reference(voxel, chunks, toward_zero=False):
    """chunks: [(points (N, 3), colours (N, 3) or None)] → (points, colours, counts) in (x, y, z) voxel order."""
    scale = (1.0 / voxel) * ONE
    acc = defaultdict(lambda: [0] * 7)
    for pts, cols in chunks:
        for i, p in enumerate(np.asarray(pts, float).tolist()):
            fixed = [int(c * scale + 2.0 ** 52) for c in p]  # float64 rounding to whole units, as documented
            if toward_zero:  # the twin's wrong fuser
                fixed = [int(c * scale) + 2 ** 52 for c in p]
            cell = acc[tuple(f >> 32 for f in fixed)]
            for a in range(3):
                cell[a] += fixed[a] & 0xFFFFFFFF
                cell[3 + a] += 0 if cols is None else int(cols[i][a])
            cell[6] += 1
    keys = sorted(acc)
    out_p = [[((k[a] - 2 ** 20) + float(acc[k][a]) / float(acc[k][6]) / ONE) * voxel for a in range(3)] for k in keys]
    out_c = [[min(max(round(float(acc[k][3 + a]) / float(acc[k][6])), 0), 255) for a in range(3)] for k in keys]
    return (np.array(out_p, float).reshape(-1, 3), np.array(out_c, np.uint8).reshape(-1, 3),
            np.array([acc[k][6] for k in keys], np.int64))


def same(cloud, ref) -> bool:
    pts, cols, counts = ref
    return (len(cloud) == len(counts) and np.array_equal(cloud.points(), pts) and np.array_equal(cloud.colors(), cols)
            and np.array_equal(cloud.counts, counts))


@contextmanager
def blocks(tiny: bool):
    """tiny: batches of 5 points, merges by slabs of 8 entries after 12 waiting or 4 blocks — every merge path."""
    if not tiny:
        yield
        return
    with mock.patch.multiple(fusion_module, _SUB=5, _SLAB=8, _BUDGET=12, _MAX_BLOCKS=4):
        yield


def clouds(draw_seed, n, spread):
    rng = np.random.default_rng(draw_seed)
    centres = rng.uniform(-spread, spread, size=(max(1, n // 20), 3))
    pts = centres[rng.integers(0, len(centres), n)] + rng.normal(scale=0.3, size=(n, 3))  # shared voxels
    cols = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    return pts, cols


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 300), st.sampled_from([1.0, 40.0, 9e5]),
       st.floats(0.05, 3.0), st.lists(st.integers(0, 300), max_size=6), st.booleans(), st.booleans(),
       st.booleans())
def test_streaming_fusion_equals_the_dict_reference_bit_for_bit(seed, n, spread, voxel, cuts, coloured, tiny, peek):
    pts, cols = clouds(seed, n, spread * voxel)  # spread 9e5 voxels: keys too wide for the packed sort
    if seed % 2:  # in voxel order, as a depth map's neighbouring pixels come: runs of points in one voxel
        pts, cols = pts[np.argsort(pts[:, 0])], cols[np.argsort(pts[:, 0])]
    cols = cols if coloured else None
    edges = sorted({0, n, *[c % (n + 1) for c in cuts]})
    parts = [(pts[a:b], None if cols is None else cols[a:b]) for a, b in zip(edges[:-1], edges[1:])]
    with blocks(tiny):
        fusion = VoxelFusion(voxel)
        for k, (p, c) in enumerate(parts):
            fusion.add(p, c)
            if peek and k == 0:
                fusion.result()  # reading midway changes nothing
        cloud = fusion.result()
    assert cloud.points_in == n
    assert same(cloud, reference(voxel, [(pts, cols)]))
    if coloured:
        assert same(cloud, reference(voxel, parts))


def test_the_comparison_fails_on_a_wrong_fuser():
    """Twin: a fuser that truncates toward zero (no bias: negative coordinates land one voxel off), or one
    coordinate one part in 10**12 off, is caught."""
    pts, cols = clouds(1, 200, 3.0)
    fusion = VoxelFusion(0.5)
    fusion.add(pts, cols)
    cloud = fusion.result()
    good = reference(0.5, [(pts, cols)])
    assert same(cloud, good)
    assert not same(cloud, reference(0.5, [(pts, cols)], toward_zero=True))
    nudged = good[0].copy()
    nudged[0, 0] += 1e-12
    assert not same(cloud, (nudged, good[1], good[2]))


def test_float32_partial_sums_would_depend_on_the_split():
    """Twin: the former per-add float32 sums give different bits for the same points split differently."""
    rng = np.random.default_rng(0)
    pts = 1000.0 + rng.uniform(0, 9.0, size=(4000, 3))  # one 10-unit voxel, large coordinates

    def float32_fuse(parts):
        total = np.zeros(3)
        for p in parts:
            total += p.astype(np.float32).sum(0, dtype=np.float32)
        return total / len(pts)

    assert not np.array_equal(float32_fuse([pts]), float32_fuse(np.array_split(pts, 7)))
    whole, split = VoxelFusion(10.0), VoxelFusion(10.0)
    whole.add(pts)
    for p in np.array_split(pts, 7):
        split.add(p)
    assert np.array_equal(whole.result().points(), split.result().points())


@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.floats(0.05, 2.0))
def test_each_voxel_holds_the_mean_of_its_points(seed, parts, voxel):
    """Independent of the quantization: every fused point is the float mean of the points in its voxel."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=2.0, size=(500, 3))
    cols = rng.integers(0, 256, size=(500, 3), dtype=np.uint8)
    fusion = VoxelFusion(voxel)
    for chunk_pts, chunk_cols in zip(np.array_split(pts, parts), np.array_split(cols, parts)):
        fusion.add(chunk_pts, chunk_cols)
    fused = fusion.result()
    groups = defaultdict(list)
    for i, p in enumerate(pts):
        groups[tuple(np.floor(p / voxel).astype(int))].append(i)
    assert len(fused) == len(groups) and fused.points_in == 500
    expect = {k: ([math.fsum(pts[v, a]) / len(v) for a in range(3)], cols[v].mean(0)) for k, v in groups.items()}
    for p, c in zip(fused.points(), fused.colors()):
        key = tuple(np.floor(p / voxel).astype(int))
        assert np.allclose(p, expect[key][0], rtol=0, atol=voxel * 2.0 ** -31 + 1e-12)
        assert np.abs(c.astype(float) - expect[key][1]).max() <= 0.5 + 1e-9


def random_chunks(seed, n_chunks, shape=(3, 4, 5)):
    rng = np.random.default_rng(seed)
    S, H, W = shape
    outs, sims, prior = [], [], rng.random((n_chunks * S, H, W)) < 0.3
    for c in range(n_chunks):
        depth = rng.uniform(0.5, 3.0, (S, H, W)).astype(np.float32)
        depth[rng.random((S, H, W)) < 0.2] = np.inf
        pts = rng.normal(scale=1.5, size=(S, H, W, 3)).astype(np.float32)
        conf = rng.choice([0.5, 1.0, 2.0, 3.0], size=(S, H, W)).astype(np.float32)  # ties at the quantile
        rgb = rng.integers(0, 256, size=(S, H, W, 3), dtype=np.uint8)
        outs.append(ChunkOutput(np.arange(c * S, (c + 1) * S), depth, np.repeat(np.eye(3)[None], S, 0),
                                np.repeat(np.eye(4)[None], S, 0), pts, conf, rgb))
        sims.append((float(rng.uniform(0.5, 2.0)), random_rotation(rng), rng.normal(size=3)))
    return outs, sims, prior


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4), st.sampled_from([0.0, 0.1, 0.5]), st.booleans(), st.booleans())
def test_adding_chunks_one_at_a_time_equals_fuse_chunks_and_the_reference(seed, n_chunks, q, with_prior, tiny):
    outs, sims, prior = random_chunks(seed, n_chunks)
    prior = prior if with_prior else None
    with blocks(tiny):
        batch = fuse_chunks(outs, sims, voxel=0.3, conf_quantile=q, dynamic=prior)
        fusion = VoxelFusion(0.3, conf_quantile=q)
        for out, sim in zip(outs, sims):
            fusion.add_chunk(out, sim, None if prior is None else prior[out.frames])
        streamed = fusion.result()
        # the bare add(): one chunk's valid points with their confidence, the prior as `drop`
        plain = VoxelFusion(0.3, conf_quantile=q)
        for out, sim in zip(outs, sims):
            v = out.valid()
            keep = np.ones(int(v.sum()), bool)
            if q > 0:
                keep = out.conf[v] >= np.quantile(out.conf[v], q)
            drop = None if prior is None else prior[out.frames][v]
            sel = keep if drop is None else keep & ~drop
            pts = np.zeros((int(v.sum()), 3))  # what add() drops may be anything
            pts[sel] = apply_sim3(sim, out.points[v][sel].astype(float))
            plain.add(pts, out.rgb[v], out.conf[v], drop=drop)
        added = plain.result()
    chunks = []  # the reference filters by hand: valid depth, each chunk's quantile over its valid points, prior
    for out, sim in zip(outs, sims):
        keep = np.isfinite(out.depth) & (out.depth > 0)
        if q > 0:
            keep &= out.conf >= np.quantile(out.conf[keep], q)
        if prior is not None:
            keep &= ~prior[out.frames]
        chunks.append((apply_sim3(sim, out.points[keep].astype(float)), out.rgb[keep]))
    ref = reference(0.3, chunks)
    assert same(batch, ref) and same(streamed, ref) and same(added, ref)
    assert batch.points_in == streamed.points_in == added.points_in == sum(len(p) for p, _ in chunks)


def test_fusion_rejects_bad_points():
    with pytest.raises(MaskAttnError, match="finite"):
        VoxelFusion(0.1).add(np.array([[np.nan, 0, 0]]))
    with pytest.raises(MaskAttnError, match="finite"):
        VoxelFusion(0.1).add(np.array([[0, np.inf, 0]]))
    with pytest.raises(MaskAttnError, match="within"):
        VoxelFusion(0.1).add(np.array([[0, 0, 2e5]]))  # 2e6 voxels from the origin
    with pytest.raises(MaskAttnError, match="positive voxel"):
        VoxelFusion(0.0)
    with pytest.raises(MaskAttnError, match="positive voxel"):
        VoxelFusion(float("nan"))
    with pytest.raises(MaskAttnError, match="conf_quantile"):
        VoxelFusion(0.1, conf_quantile=1.0)
    with pytest.raises(MaskAttnError, match=r"shape \(N, 3\)"):
        VoxelFusion(0.1).add(np.zeros((4, 2)))
    with pytest.raises(MaskAttnError, match="confidence"):
        VoxelFusion(0.1, conf_quantile=0.1).add(np.zeros((4, 3)))  # no silent "kept every point"
    with pytest.raises(MaskAttnError, match="drop"):
        VoxelFusion(0.1).add(np.zeros((4, 3)), drop=np.zeros(4, np.uint8))
    with pytest.raises(MaskAttnError, match="uint8"):
        VoxelFusion(0.1).add(np.zeros((2, 3)), np.full((2, 3), 300))


def test_colours_in_some_adds_only_are_refused():
    """Uncoloured points would otherwise average into coloured voxels as black."""
    fusion = VoxelFusion(0.1)
    fusion.add(np.zeros((2, 3)), np.full((2, 3), 200, np.uint8))
    with pytest.raises(MaskAttnError, match="colours in every add"):
        fusion.add(np.zeros((2, 3)))


def test_fusing_chunks_drops_points_under_the_prior():
    seq = synthetic_sequence(12, (24, 32), motion="walk")
    outs, _ = simulate_chunk_outputs(seq, [range(12)])
    full = fuse_chunks(outs, [identity()], conf_quantile=0)
    static = fuse_chunks(outs, [identity()], conf_quantile=0, dynamic=seq.dynamic())
    assert static.points_in == int(seq.static.sum()) and full.points_in == seq.static.size


def test_a_0_1_integer_prior_drops_the_same_points_as_a_bool_one():
    """Twin of a former bug: ``~`` of a uint8 prior is 254/255, which kept every dynamic point."""
    outs, sims, prior = random_chunks(3, 2)
    as_bool = fuse_chunks(outs, sims, voxel=0.3, dynamic=prior)
    as_int = fuse_chunks(outs, sims, voxel=0.3, dynamic=prior.astype(np.uint8))
    assert np.array_equal(as_bool.points(), as_int.points()) and as_bool.points_in == as_int.points_in
    assert (~prior.astype(np.uint8)).astype(bool).all()  # what the old `keep &= ~dynamic` saw: nothing dropped
    with pytest.raises(MaskAttnError, match="bool dynamic prior"):
        fuse_chunks(outs, sims, voxel=0.3, dynamic=prior.astype(np.uint8) * 255)


def test_a_refused_add_leaves_nothing_of_itself_behind():
    """The bad point sits in a later batch than the first (batches of 5): nothing before it is fused either."""
    rng = np.random.default_rng(0)
    good, bad = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    bad[12] = np.nan
    with blocks(True):
        fusion = VoxelFusion(0.5)
        fusion.add(good)
        with pytest.raises(MaskAttnError, match="finite"):
            fusion.add(bad)
        far = rng.normal(size=(20, 3))
        far[17, 1] = 1e6
        with pytest.raises(MaskAttnError, match="within"):
            fusion.add(far)
        cloud = fusion.result()
    assert cloud.points_in == 20 and same(cloud, reference(0.5, [(good, None)]))


def test_the_accumulator_reads_like_its_result():
    """``points()`` / ``colors()`` on the VoxelFusion itself (what callers of the former API read) are result()'s,
    and stay current after more points come."""
    pts, cols = clouds(5, 120, 4.0)
    fusion = VoxelFusion(0.7)
    fusion.add(pts[:60], cols[:60])
    assert same(fusion.result(), reference(0.7, [(pts[:60], cols[:60])]))
    fusion.add(pts[60:], cols[60:])
    ref = reference(0.7, [(pts, cols)])
    assert np.array_equal(fusion.points(), ref[0]) and np.array_equal(fusion.colors(), ref[1])
    assert len(fusion) == len(ref[2]) and fusion.points_in == 120
