"""Issue 26 (item 4): the one rule that brings every family's network outputs back to the frames — the network
pixel holding each frame pixel's centre — checked in exact arithmetic; twin: OpenCV's INTER_NEAREST fails it."""

from __future__ import annotations

from fractions import Fraction

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn.recon.resample import centre_pixels


def _holds_centre(rows, n, m) -> bool:
    """Whether network pixel rows[i] (of m) contains the centre of frame pixel i (of n), in exact arithmetic."""
    return all(k <= Fraction(2 * i + 1, 2 * n) * m < k + 1 for i, k in enumerate(rows))


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 700), st.integers(1, 700))
def test_centre_pixels_hold_each_frame_pixels_centre(n, m):
    assert _holds_centre(centre_pixels(n, m).tolist(), n, m)


def test_inter_nearest_does_not_hold_the_centres():  # twin: OpenCV's rule fails the same check
    n, m = 6, 14
    floor_rule = cv2.resize(np.arange(m, dtype=np.float32)[None], (n, 1), interpolation=cv2.INTER_NEAREST)[0]
    assert not _holds_centre(floor_rule.astype(int).tolist(), n, m)
