"""Every chunk plan stitches, and is checked before any chunk runs (issue 13, row 3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.recon.chunks import check_plan, plan_chunks
from maskattn.recon.pipeline import run_pipeline


@given(n=st.integers(1, 400), chunk=st.integers(4, 200), overlap=st.integers(3, 199), stride=st.integers(1, 6))
def test_every_plan_stitches_and_covers_every_kept_frame(n, chunk, overlap, stride):
    if overlap >= chunk:
        with pytest.raises(MaskAttnError):
            plan_chunks(n, chunk, overlap, stride)
        return
    chunks = plan_chunks(n, chunk, overlap, stride)
    kept = np.arange(0, n, stride)
    assert np.array_equal(np.unique(np.concatenate(chunks)), kept)
    assert all(len(c) <= chunk for c in chunks)
    for a, b in zip(chunks, chunks[1:]):
        assert len(np.intersect1d(a, b)) >= 3


@pytest.mark.parametrize("n, chunk, overlap", [(182, 180, 90), (181, 180, 90), (271, 180, 90), (272, 180, 90),
                                                (50, 10, 9), (12, 6, 5)])
def test_the_reported_plans_now_stitch(n, chunk, overlap):
    chunks = plan_chunks(n, chunk, overlap)
    assert chunks[-1][-1] == n - 1
    assert min(len(np.intersect1d(a, b)) for a, b in zip(chunks, chunks[1:])) >= 3


def test_the_paper_counts_are_kept():
    assert len(plan_chunks(3565, 180, 90)) == 40 and len(plan_chunks(3565, 180, 90, stride=5)) == 8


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
