"""Every chunk plan stitches, and is checked before any chunk runs (issue 13, row 3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.recon.plan.chunks import check_plan, plan_chunks
from maskattn.recon.pipeline import run_pipeline


def _contained(inner, outer) -> bool:
    return bool(inner[0] >= outer[0] and inner[-1] <= outer[-1])


@given(n=st.integers(1, 400), chunk=st.integers(4, 200), overlap=st.integers(3, 199), stride=st.integers(1, 6))
def test_every_plan_stitches_covers_every_kept_frame_and_has_no_contained_chunk(n, chunk, overlap, stride):
    if overlap >= chunk:
        with pytest.raises(MaskAttnError):
            plan_chunks(n, chunk, overlap, stride)
        return
    chunks = plan_chunks(n, chunk, overlap, stride)
    kept = np.arange(0, n, stride)
    assert np.array_equal(np.unique(np.concatenate(chunks)), kept)
    assert all(len(c) == chunk for c in chunks[:-1]) and len(chunks[-1]) <= chunk
    assert chunks[-1][-1] == kept[-1]  # the last chunk ends at the last kept frame
    for a, b in zip(chunks, chunks[1:]):
        assert len(np.intersect1d(a, b)) >= overlap  # and starts where it shares at least O with its predecessor
    for i, a in enumerate(chunks):
        assert not any(_contained(a, b) for j, b in enumerate(chunks) if j != i), (i, a[[0, -1]].tolist())


# issue 24: 120 frames, K 40, O 20 planned 80-119 and then 100-119 (inside it); 96 frames with the
# reconstruct defaults (K 180, O 90) planned 0-95 and then 90-95.
@pytest.mark.parametrize("n, chunk, overlap, spans", [
    (120, 40, 20, [(0, 39), (20, 59), (40, 79), (60, 99), (80, 119)]),
    (96, 180, 90, [(0, 95)]),
    (182, 180, 90, [(0, 179), (90, 181)]),
    (16, 8, 4, [(0, 7), (4, 11), (8, 15)]),
])
def test_the_reported_contained_tails_are_gone(n, chunk, overlap, spans):
    assert [(int(c[0]), int(c[-1])) for c in plan_chunks(n, chunk, overlap)] == spans


def test_the_contained_check_can_fail():
    """Twin: the old plan for 120 frames (K 40, O 20) fails the containment assertion used above."""
    old = [np.arange(s, min(s + 40, 120)) for s in range(0, 120, 20)]
    assert _contained(old[-1], old[-2]) and (int(old[-1][0]), int(old[-1][-1])) == (100, 119)


@pytest.mark.parametrize("n, chunk, overlap", [(182, 180, 90), (181, 180, 90), (271, 180, 90), (272, 180, 90),
                                                (50, 10, 9), (12, 6, 5)])
def test_the_reported_plans_now_stitch(n, chunk, overlap):
    chunks = plan_chunks(n, chunk, overlap)
    assert chunks[-1][-1] == n - 1
    assert min(len(np.intersect1d(a, b)) for a, b in zip(chunks, chunks[1:])) >= 3


def test_the_paper_clip_is_covered_without_its_contained_tail():
    """The paper's 40 chunks (and 8 at 6 Hz) end with a chunk wholly inside the one before; the same frames
    need 39 (and 7)."""
    assert len(plan_chunks(3565, 180, 90)) == 39 and len(plan_chunks(3565, 180, 90, stride=5)) == 7
    assert len(range(0, 3565, 90)) == 40 and len(range(0, 713, 90)) == 8  # the paper's count: a start every K - O


def test_check_plan_refuses_a_plan_that_cannot_stitch():
    with pytest.raises(MaskAttnError, match="share at least 3"):
        check_plan([np.arange(0, 10), np.arange(8, 12)])


def test_the_pipeline_refuses_before_any_chunk_runs(tmp_path):
    calls = []

    def recon(frames, images, masks, suppression):  # pragma: no cover - must never run
        calls.append(frames)
        raise AssertionError("a chunk ran")

    masks = np.ones((20, 8, 8), bool)  # every overlap pixel dynamic: dense stitching cannot work
    with pytest.raises(MaskAttnError, match="static pixels in the overlap"):
        run_pipeline(recon, np.zeros((20, 8, 8, 3), np.uint8), chunk=10, overlap=5, variant="cumulative", masks=masks,
                     stitch_method="dense", out_dir=tmp_path / "r", progress=False)
    assert not calls and not (tmp_path / "r").exists()
