"""Fusion that spills its voxels to sorted runs on disk gives the in-memory bits, in bounded memory.

The reference is ``test_fusion.reference`` (a plain dict-of-voxels fuser in Python integers); tiny
budgets make every add spill and every read-out merge many runs over many slabs.
"""

from __future__ import annotations

import gc
from contextlib import contextmanager
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.io import ply
from maskattn.recon.fusion import voxel as fusion_module
from maskattn.recon.fusion import runs as voxelruns
from maskattn.recon.fusion.voxel import VoxelFusion, fuse_chunks
from maskattn.recon.pipeline import fuse_streaming
from tests.test_fusion import clouds, random_chunks, reference, same


@contextmanager
def tiny():
    """Batches of 5 points, at most 8 voxels in memory (so 8 per run), read-out slabs of 6, a sample of every
    2nd key: every spill and every slab path."""
    with mock.patch.multiple(fusion_module, _SUB=5, _SLAB=8, _BUDGET=12, _MAX_BLOCKS=4, _OUT_SLAB=6), \
            mock.patch.object(voxelruns, "_SAMPLE", 2):
        yield


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 300), st.sampled_from([1.0, 40.0, 9e5]), st.floats(0.05, 3.0),
       st.lists(st.integers(0, 300), max_size=6), st.booleans(), st.booleans())
def test_spilled_fusion_equals_the_reference_bit_for_bit(tmp_path_factory, seed, n, spread, voxel, cuts, coloured, peek):
    pts, cols = clouds(seed, n, spread * voxel)
    cols = cols if coloured else None
    edges = sorted({0, n, *[c % (n + 1) for c in cuts]})
    ref = reference(voxel, [(pts, cols)])
    with tiny():
        fusion = VoxelFusion(voxel, spill_dir=tmp_path_factory.mktemp("spill"), memory_voxels=8)
        for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            fusion.add(pts[a:b], None if cols is None else cols[a:b])
            if peek and k == 0:
                fusion.result()  # reading midway (which spills what is in memory) changes nothing
        if len(ref[2]) > 16:
            assert fusion.spilled >= 2  # the test really merged runs
        cloud = fusion.result()
        blocks = list(fusion.blocks())
        assert len(fusion) == len(ref[2])
    assert same(cloud, ref) and cloud.points_in == n
    assert np.array_equal(np.concatenate([b[0] for b in blocks]), ref[0])
    assert np.array_equal(np.concatenate([b[2] for b in blocks]), ref[2])
    fusion.close()


def test_merging_runs_without_adding_their_sums_is_caught():
    """Twin: a read-out that concatenates the runs' pieces instead of combining them (a voxel seen in two
    runs comes out twice) fails the comparison."""
    pts, cols = clouds(3, 300, 2.0)
    ref = reference(0.2, [(pts, cols)])

    def concat(parts, ws, keys_out, sums_out):
        keys = np.concatenate([k for k, _ in parts])
        order = np.argsort(keys, kind="stable")
        keys_out[:len(keys)] = keys[order]
        sums_out[:, :len(keys)] = np.concatenate([s for _, s in parts], axis=1)[:, order]
        return len(keys)

    with tiny():
        good = VoxelFusion(0.2, spill_dir=_fresh(), memory_voxels=8)
        good.add(pts, cols)
        assert same(good.result(), ref)
        bad = VoxelFusion(0.2, spill_dir=_fresh(), memory_voxels=8)
        bad.add(pts, cols)
        with mock.patch.object(fusion_module, "_combine", concat):
            assert not same(bad.result(), ref)


def _fresh():
    import tempfile

    return tempfile.mkdtemp()


def test_memory_stays_bounded_with_a_spill_folder_and_grows_without(tmp_path):
    """The held voxel tables stop growing at the budget when spilling; in memory they grow with the map."""
    rng = np.random.default_rng(0)
    spilled = VoxelFusion(0.05, spill_dir=tmp_path, memory_voxels=1 << 15)
    held = VoxelFusion(0.05)
    for _ in range(6):
        pts = rng.uniform(0, 10, size=(60_000, 3))  # nearly every point a new voxel
        spilled.add(pts)
        held.add(pts)
    sub = fusion_module._SUB
    # what the tables can hold is what they may have touched: fixed with a spill folder, the map without
    assert len(spilled._store.keys) <= 2 * ((1 << 15) + sub) and len(spilled._arena.keys) <= (1 << 15) + 2 * sub
    assert spilled.spilled >= 5
    assert len(held) > 300_000 and len(spilled) == len(held) and len(held._store.keys) >= len(held)
    assert np.array_equal(spilled.points(), held.points())


def test_adding_chunks_with_spills_equals_fuse_chunks(tmp_path):
    outs, sims, prior = random_chunks(11, 4)
    ref = fuse_chunks(outs, sims, voxel=0.3, conf_quantile=0.1, dynamic=prior)
    with tiny():
        fusion = fuse_streaming(outs, sims, voxel=0.3, conf_quantile=0.1, dynamic=prior, spill_dir=tmp_path,
                                memory_voxels=8)
        assert fusion.spilled > 1
        fused = tmp_path / "fused.ply"
        n = ply.write_ply_blocks(fused, ((p, c) for p, c, _ in fusion.blocks()))
    ply.write_ply(tmp_path / "ref.ply", ref.points(), ref.colors())
    assert n == len(ref) and fused.read_bytes() == (tmp_path / "ref.ply").read_bytes()
    assert np.array_equal(fusion.result().counts, ref.counts)


def test_the_runs_folder_goes_with_the_fusion(tmp_path):
    pts, _ = clouds(4, 200, 3.0)
    with tiny():
        fusion = VoxelFusion(0.1, spill_dir=tmp_path, memory_voxels=8)
        fusion.add(pts)
    (runs,) = list(tmp_path.iterdir())
    assert runs.name.startswith(".fusion-runs-") and any(runs.iterdir())
    fusion.close()
    assert not runs.exists()
    with tiny():
        fusion = VoxelFusion(0.1, spill_dir=tmp_path, memory_voxels=8)
        fusion.add(pts)
    assert len(list(tmp_path.iterdir())) == 1
    del fusion
    gc.collect()
    assert list(tmp_path.iterdir()) == []


def test_a_small_map_writes_no_runs(tmp_path):
    fusion = VoxelFusion(0.5, spill_dir=tmp_path)
    fusion.add(*clouds(2, 500, 3.0))
    assert fusion.spilled == 0 and len(fusion) > 0 and list(tmp_path.iterdir()) == []


def test_a_truncated_run_is_refused_not_read_short(tmp_path):
    pts, _ = clouds(5, 300, 3.0)
    with tiny():
        fusion = VoxelFusion(0.1, spill_dir=tmp_path, memory_voxels=8)
        fusion.add(pts)
        fusion._merge()
        fusion._spill()
        run = sorted(next(tmp_path.iterdir()).iterdir())[-1]
        run.write_bytes(run.read_bytes()[:-8])
        with pytest.raises(MaskAttnError, match="shorter than written"):
            fusion.result()


@pytest.mark.parametrize("bad", [0, 100, -1, 2.5, True, "1M"])
def test_bad_memory_budgets_are_refused(tmp_path, bad):
    with pytest.raises(MaskAttnError, match="memory_voxels"):
        VoxelFusion(0.1, spill_dir=tmp_path, memory_voxels=bad)


def test_an_unwritable_spill_folder_is_refused_before_any_point(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(MaskAttnError, match="writable folder"):
        VoxelFusion(0.05, spill_dir=blocker / "sub")


def test_only_runs_folders_whose_owner_is_gone_are_removed(tmp_path):
    """A killed run's folder (its process gone, or no owner recorded) is removed before a new fusion; a live
    fusion's — this process's — and another machine's stay. Twin: the live folder without its owner
    record would be taken for a killed run's and removed."""
    import socket
    import subprocess
    import sys

    live = voxelruns.VoxelRuns(tmp_path)
    live.write(np.array([1, 2]), np.ones((7, 2), np.int64))
    dead_pid = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout.strip()
    dead = tmp_path / ".fusion-runs-dead"
    dead.mkdir()
    (dead / "owner").write_text(f"{socket.gethostname()} {dead_pid}\n")
    unowned = tmp_path / ".fusion-runs-unowned"
    unowned.mkdir()
    elsewhere = tmp_path / ".fusion-runs-elsewhere"
    elsewhere.mkdir()
    (elsewhere / "owner").write_text(f"not-{socket.gethostname()} {dead_pid}\n")
    removed = voxelruns.VoxelRuns.remove_stale(tmp_path)
    assert sorted(p.name for p in removed) == [".fusion-runs-dead", ".fusion-runs-unowned"]
    assert live.dir.exists() and elsewhere.exists() and not dead.exists() and not unowned.exists()
    assert [len(k) for parts in live.slabs(1 << 16) for k, _ in parts] == [2]  # still readable
    (live.dir / "owner").unlink()  # the twin
    assert voxelruns.VoxelRuns.remove_stale(tmp_path) == [live.dir] and not live.dir.exists()


def test_a_block_without_colours_in_a_coloured_ply_is_refused_and_leaves_no_file(tmp_path):
    """Twin: the same blocks, all coloured, are written."""
    pts, cols = np.zeros((2, 3)), np.zeros((2, 3), np.uint8)
    with pytest.raises(MaskAttnError, match="colours in every block"):
        ply.write_ply_blocks(tmp_path / "c.ply", [(pts, cols), (pts, None)])
    assert list(tmp_path.iterdir()) == []
    assert ply.write_ply_blocks(tmp_path / "c.ply", [(pts, cols), (pts, cols)]) == 4
    assert [p.name for p in tmp_path.iterdir()] == ["c.ply"]
