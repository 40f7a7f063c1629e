"""The optional compiled fusion kernel (numba, ``pip install 'maskattn[fast]'``) gives the numpy path's bits.

Both compute the same integer sums per voxel (sums of integers do not depend on their order), so every
result — points, colours, counts, in memory and spilling — must be identical. tests/test_fusion.py and
tests/test_fusion_spill.py check whichever path is active against the dict reference; this file runs both
paths on the same inputs side by side. Skipped where numba is not installed.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.recon.fusion import voxel as fusion_module
from maskattn.recon.fusion import VoxelFusion

pytest.importorskip("numba")


_COMPILED = []


def _kernel():
    """The compiled kernel, built once for the whole file (each build is a fresh dispatcher that compiles anew)."""
    if not _COMPILED:
        fusion_module._KERNEL.pop("fn", None)
        _COMPILED.append(fusion_module._compiled_kernel())
        fusion_module._KERNEL.pop("fn", None)
    assert _COMPILED[0] is not None
    return _COMPILED[0]


def _fuse(kernel, parts, voxel, spill_dir=None, memory_voxels=1 << 20):
    fusion_module._KERNEL["fn"] = kernel
    try:
        f = VoxelFusion(voxel, spill_dir=spill_dir, memory_voxels=memory_voxels)
        for pts, cols in parts:
            f.add(pts, cols)
        res = f.result()
        f.close()
        return res
    finally:
        fusion_module._KERNEL.pop("fn", None)


def _same(a, b):
    return (np.array_equal(a.points(), b.points()) and np.array_equal(a.colors(), b.colors())
            and np.array_equal(a.counts, b.counts) and a.points_in == b.points_in)


def _points(seed, n, kind, dtype):
    rng = np.random.default_rng(seed)
    if kind == "depth":  # a depth map's pixels in order: long runs of neighbours in one voxel
        u, v = np.meshgrid(np.linspace(-1, 1, 97), np.linspace(-1, 1, max(n // 97, 1)))
        z = 2.0 + 0.3 * np.sin(3 * u) * np.cos(2 * v)
        pts = np.stack([u * z, v * z, z], -1).reshape(-1, 3)[:n]
    else:
        pts = rng.normal(size=(n, 3)) * rng.uniform(0.01, 5.0)
    pts = pts + rng.normal(size=3) * 10
    return pts.astype(dtype), rng.integers(0, 256, (len(pts), 3), dtype=np.uint8)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 80_000), st.sampled_from(["depth", "random"]),
       st.sampled_from([np.float64, np.float32]), st.booleans(), st.integers(1, 4), st.sampled_from([0.003, 0.02, 0.3]))
def test_the_kernel_gives_the_numpy_bits(seed, n, kind, dtype, coloured, splits, voxel):
    pts, cols = _points(seed, n, kind, dtype)
    cuts = np.linspace(0, len(pts), splits + 1).astype(int)
    parts = [(pts[a:b], cols[a:b] if coloured else None) for a, b in zip(cuts[:-1], cuts[1:])]
    assert _same(_fuse(_kernel(), parts, voxel), _fuse(None, parts, voxel))


def test_the_kernel_gives_the_numpy_bits_when_spilling(tmp_path):
    pts, cols = _points(1, 200_000, "random", np.float64)
    parts = [(pts[:120_000], cols[:120_000]), (pts[120_000:], cols[120_000:])]
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    spilled = _fuse(_kernel(), parts, 0.01, spill_dir=tmp_path / "a", memory_voxels=1 << 15)
    assert _same(spilled, _fuse(None, parts, 0.01, spill_dir=tmp_path / "b", memory_voxels=1 << 15))
    assert _same(spilled, _fuse(None, parts, 0.01))


def test_one_unit_moved_changes_the_result():
    """Twin: the comparison sees a single point moved by one 2**-32 voxel unit inside its voxel."""
    pts, cols = _points(2, 5000, "depth", np.float64)
    moved = pts.copy()
    moved[1234, 0] += 4 * 0.02 / 2.0 ** 32
    assert not _same(_fuse(_kernel(), [(moved, cols)], 0.02), _fuse(None, [(pts, cols)], 0.02))


def test_the_kernel_refuses_a_point_out_of_range_like_numpy():
    """The kernel's own range check (a safety net behind ``add``'s) refuses, not wraps a key around."""
    f = VoxelFusion(0.01)
    bad = np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [1e9, 0.0, 0.0]])
    for pts in (bad[:2], bad[[0, 2]]):
        with pytest.raises(MaskAttnError, match="finite points|points within"):
            f._reduce_compiled(_kernel(), pts, None)
    assert f._slots is not None and (f._slots == -1).all()  # the hash table is left clean for the next batch


def test_the_environment_can_turn_the_kernel_off(monkeypatch):
    monkeypatch.setenv("MASKATTN_FUSION_KERNEL", "numpy")
    fusion_module._KERNEL.pop("fn", None)
    try:
        assert fusion_module._compiled_kernel() is None
    finally:
        fusion_module._KERNEL.pop("fn", None)
