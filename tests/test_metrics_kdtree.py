"""``nearest_tree`` (an unbalanced KD-tree, quicker to build) returns the default tree's distances bit for bit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial import cKDTree

from maskattn.metrics._common import nearest_tree

coords = st.floats(-100, 100, allow_nan=False, width=64)
clouds = hnp.arrays(np.float64, st.tuples(st.integers(1, 400), st.just(3)), elements=coords)


@settings(max_examples=60, deadline=None)
@given(clouds, clouds, st.booleans())
def test_distances_are_the_default_trees(P, Q, grid):
    if grid:  # many exact ties: points on an integer grid, queries on it too
        P, Q = np.round(P / 25) * 25, np.round(Q / 25) * 25
    assert np.array_equal(nearest_tree(P).query(Q)[0], cKDTree(P).query(Q)[0])


def test_twin_a_tree_over_other_points_gives_other_distances():
    rng = np.random.default_rng(0)
    P, Q = rng.normal(size=(300, 3)), rng.normal(size=(50, 3))
    assert not np.array_equal(nearest_tree(P + 1e-9).query(Q)[0], cKDTree(P).query(Q)[0])
