"""`maskattn eval --synthetic` shows progress on its long parts, not only on the metric steps (issue 24 point 6:
"eval --synthetic is silent for minutes (its progress bar covers 70 s of 377 s)" — the fused map's truth
surface and distance queries and the picture ran without a bar)."""

from __future__ import annotations

import re

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from maskattn.cli.main import main
from maskattn.metrics.fused_map import _nearest

FUSED_LOOPS = ("truth surface", "fused points → truth", "truth → fused points")


def _run(tmp_path):
    s, r = tmp_path / "s", tmp_path / "r"
    assert main(["synth", "--out", str(s), "--num-frames", "12", "--size", "24", "32"]) == 0
    assert main(["reconstruct", "--frames", str(s / "frames"), "--model", "simulated", "--chunk", "8", "--overlap", "4",
                 "--variant", "none", "--out", str(r)]) == 0
    return s, r


def test_eval_synthetic_shows_a_bar_on_the_fused_map_and_the_picture(tmp_path, capsys):
    s, r = _run(tmp_path)
    capsys.readouterr()
    assert main(["eval", str(r), "--synthetic", str(s)]) == 0
    err = capsys.readouterr().err
    for label in ("metrics", *FUSED_LOOPS, "picture"):
        assert f"{label}:" in err, (label, err[-2000:])
    assert re.search(r"truth surface: +\d+%\|[^|]*\| \d+/12 ", err)  # a known total (one per frame): an ETA


def test_eval_without_synthetic_shows_no_fused_map_bar(tmp_path, capsys):
    """Twin: without ground truth no fused-map work runs, and no bar claims it."""
    _, r = _run(tmp_path)
    capsys.readouterr()
    assert main(["eval", str(r)]) == 0
    err = capsys.readouterr().err
    assert "picture:" in err and not any(f"{label}:" in err for label in FUSED_LOOPS)


@settings(max_examples=30, deadline=None)
@given(n_tree=st.integers(1, 300), n_query=st.integers(0, 400), blocks=st.integers(1, 50), seed=st.integers(0, 5))
def test_the_blocked_distance_query_gives_the_one_call_distances(n_tree, n_query, blocks, seed):
    """Counting the queries in blocks changes no distance (each point's query is independent)."""
    rng = np.random.default_rng(seed)
    tree = cKDTree(rng.normal(size=(n_tree, 3)))
    q = rng.normal(size=(n_query, 3))
    seen = []
    got = _nearest(tree, q, progress=lambda it: (seen.append(i) or i for i in it), blocks=blocks)
    assert np.array_equal(got, tree.query(q, workers=-1)[0] if n_query else np.zeros(0))
    assert len(seen) == (0 if n_query == 0 else -(-n_query // max(50_000, -(-n_query // blocks))))
