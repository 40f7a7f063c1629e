"""The fused-map evaluation does its work once (issue 27: the demo evaluates eight runs of one video): the static
surface is built once per ground-truth content, thinned with a packed-key sort that gives ``np.unique``'s rows, and
the ghost distances are the accuracy query's own. Each shortcut is checked against the long way, with its twin."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from maskattn.metrics import fused_map
from maskattn.testing import synthetic_sequence


@given(hnp.arrays(np.int64, st.tuples(st.integers(1, 300), st.just(3)), elements=st.integers(-40, 40)))
def test_first_per_voxel_is_uniques_first_index(cells):
    want = np.unique(cells, axis=0, return_index=True)[1]
    assert np.array_equal(np.sort(fused_map._first_per_voxel(cells)), np.sort(want))


def _thinned(cells):
    return np.sort(fused_map._first_per_voxel(cells))


@given(hnp.arrays(np.int64, st.tuples(st.integers(1, 300), st.just(3)), elements=st.integers(-6, 6)),
       st.lists(st.integers(0, 300), max_size=6))
def test_thinning_each_frame_first_keeps_the_same_points(cells, cuts):
    """``static_surface`` thins each frame's points, then all of them: the same points, in the same order, as
    thinning all at once (the first point of a voxel overall is the first one in the first frame that has it)."""
    bounds = [0, *sorted(min(c, len(cells)) for c in cuts), len(cells)]
    kept = [a + _thinned(cells[a:b]) for a, b in zip(bounds, bounds[1:]) if b > a]
    index = np.concatenate(kept)
    assert np.array_equal(index[_thinned(cells[index])], _thinned(cells))


def test_twin_keeping_the_last_point_per_frame_keeps_other_points():
    cells = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0]])
    last = np.array([1, 2])  # the last point of each voxel in the one frame, not the first
    assert not np.array_equal(last[_thinned(cells[last])], _thinned(cells))


def test_twin_a_packing_with_the_wrong_extents_would_merge_voxels():
    """The property above can fail: radices from the maxima alone (not max − min + 1) fold two voxels into one."""
    cells = np.array([[0, 0, 0], [0, 1, -1]])
    bad = (cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]) * (cells[:, 2].max() + 1) + cells[:, 2]
    assert len(np.unique(bad)) == 1 and len(fused_map._first_per_voxel(cells)) == 2


def test_the_surface_is_built_once_per_content_and_rebuilt_when_the_truth_changes(monkeypatch):
    seq = synthetic_sequence(6, (24, 32), motion="walk", seed=0)
    calls = []
    original = fused_map.static_surface
    monkeypatch.setattr(fused_map, "static_surface", lambda *a, **k: calls.append(1) or original(*a, **k))
    fused_map._SURFACES.clear()
    first, tree = fused_map._surface_of(seq, 0.0125, None)
    again, same_tree = fused_map._surface_of(seq, 0.0125, None)
    assert again is first and same_tree is tree and len(calls) == 1 and not first.flags.writeable
    assert np.array_equal(tree.data, first)  # the cached tree is the surface's own
    seq.depth[2] *= 1.5  # the same object, other content: never the old surface
    changed, _ = fused_map._surface_of(seq, 0.0125, None)
    assert len(calls) == 2 and not np.array_equal(changed, first)


def test_ghost_distances_are_the_accuracy_querys_own():
    seq = synthetic_sequence(6, (24, 32), motion="walk", seed=1)
    rng = np.random.default_rng(0)
    G = fused_map.static_surface(seq.depth, seq.intrinsics, seq.cam2world, seq.static, spacing=0.0125)
    points = G[rng.choice(len(G), 500)] + rng.normal(scale=0.05, size=(500, 3))
    scores, d = fused_map.evaluate_fused_map(points, np.arange(6), seq.cam2world, seq, return_distances=True)
    aligned = fused_map.apply_sim3(fused_map.align_to_gt(seq.cam2world, seq.cam2world), points)
    assert np.array_equal(d, fused_map.ghost_distances(aligned, G))
    assert scores == fused_map.evaluate_fused_map(points, np.arange(6), seq.cam2world, seq)
