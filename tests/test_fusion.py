"""Streaming voxel fusion equals a brute-force per-voxel mean, however the points are split into chunks."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.recon.fusion import VoxelFusion, fuse_chunks
from maskattn.recon.sim3 import identity
from maskattn.testing import simulate_chunk_outputs, synthetic_sequence


@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.floats(0.05, 2.0))
def test_voxel_fusion_matches_a_brute_force_mean(seed, parts, voxel):
    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=2.0, size=(500, 3))
    cols = rng.integers(0, 256, size=(500, 3), dtype=np.uint8)
    fused = VoxelFusion(voxel)
    for chunk_pts, chunk_cols in zip(np.array_split(pts, parts), np.array_split(cols, parts)):
        fused.add(chunk_pts, chunk_cols)
    groups = defaultdict(list)
    for i, p in enumerate(pts):
        groups[tuple(np.floor(p / voxel).astype(int))].append(i)
    assert len(fused) == len(groups) and fused.points_in == 500
    expect = {k: (pts[v].mean(0), cols[v].mean(0)) for k, v in groups.items()}
    for p, c in zip(fused.points(), fused.colors()):
        key = tuple(np.floor(p / voxel).astype(int))
        assert np.allclose(p, expect[key][0], atol=1e-9)
        assert np.abs(c.astype(float) - expect[key][1]).max() <= 0.5 + 1e-9


def test_fusion_rejects_bad_points():
    with pytest.raises(MaskAttnError, match="finite"):
        VoxelFusion(0.1).add(np.array([[np.nan, 0, 0]]))
    with pytest.raises(MaskAttnError, match="positive voxel"):
        VoxelFusion(0.0)


def test_fusing_chunks_drops_points_under_the_prior():
    seq = synthetic_sequence(12, (24, 32), motion="walk")
    outs, _ = simulate_chunk_outputs(seq, [range(12)])
    full = fuse_chunks(outs, [identity()], conf_quantile=0)
    static = fuse_chunks(outs, [identity()], conf_quantile=0, dynamic=seq.dynamic())
    assert static.points_in == int(seq.static.sum()) and full.points_in == seq.static.size
