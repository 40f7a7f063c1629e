"""The view-order check at the cost of a checksum (issue 27): the proof that the patch embedding receives the
model's images in the masks' order stays, but costs an identity test or a strided fingerprint per frame; every
pixel is compared only where the fingerprints cannot decide (duplicate or blank frames) or to confirm a refusal.

Each path has its twin: a swap the fingerprints see is followed (each row masked with its own frame's mask); a
swap of two frames that differ only off the fingerprint grid is seen too, because such frames make the
fingerprints ambiguous and the full check runs; a frame the model altered is refused.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from maskattn import mask_dynamic
from maskattn.errors import LayoutError
from maskattn.masking import images as order
from maskattn.testing import TinyReconstructor

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

P = 4


class Permuting(nn.Module):
    """A patch embedding fed the views in ``perm`` order (None: as given), through a copy (a normalisation)."""

    def __init__(self, perm=None, copy=True):
        super().__init__()
        torch.manual_seed(0)
        self.embed = nn.Conv2d(3, 8, P, P)
        self.attn = nn.MultiheadAttention(8, 2, batch_first=True)
        self.perm, self.copy = perm, copy

    def forward(self, images):  # (1, S, 3, H, W)
        x = images[:, self.perm] if self.perm is not None else images
        x = x.flatten(0, 1)
        if self.copy:
            x = (x - 0.5) / 0.25  # a per-channel affine map: the order check must see through it
        t = self.embed(x).flatten(2).transpose(1, 2).reshape(1, -1, 8)
        return self.attn(t, t, t, need_weights=False)[0]


def _frames(S=4, H=8 * P, W=8 * P, seed=0):
    return torch.rand(1, S, 3, H, W, generator=torch.Generator().manual_seed(seed))


def _masks(S, H=8 * P, W=8 * P):
    m = torch.zeros(1, S, H, W, dtype=torch.bool)
    m[:, :, :P, :P] = True
    return m


@pytest.fixture
def full_checks(monkeypatch):
    """Counts the per-pixel comparisons the order check makes."""
    calls = []
    original = order.same_frame

    def counting(x, y, tol=1e-3):
        calls.append(1)
        return original(x, y, tol)

    monkeypatch.setattr(order, "same_frame", counting)
    return calls


def _run(model, images, masks):
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        model(images)
    return session


def test_distinct_frames_are_checked_by_fingerprint_only(full_checks):
    images = _frames()
    session = _run(Permuting(), images, _masks(4))
    assert session.view_order.startswith("checked") and full_checks == []


def test_the_input_tensor_itself_needs_no_pixel_comparison(full_checks):
    model = TinyReconstructor(patch_size=P, dim=16, heads=2)
    session = _run(model, _frames(S=3), _masks(3))
    assert session.view_order.startswith("checked") and full_checks == []


def _rows_seen(model, images, masks):
    """The (b, s) of each row the patch embedding received, as the block matched them on the pixels."""
    seen = []
    original = order.match_rows

    def spy(*args):
        seen.append(original(*args))
        return seen[-1]

    order.match_rows = spy
    try:
        _run(model, images, masks)
    finally:
        order.match_rows = original
    return [s for _, s in seen[0]]


def _distinct_masks(S, H=8 * P, W=8 * P):
    m = torch.zeros(1, S, H, W, dtype=torch.bool)
    for s in range(S):
        m[:, s, P * s:P * (s + 1), :P] = True  # a different dynamic patch in each frame
    return m


def test_a_swap_the_fingerprints_see_is_followed():
    images = _frames()
    assert _rows_seen(Permuting(perm=[0, 2, 1, 3]), images, _distinct_masks(4)) == [0, 2, 1, 3]
    assert _rows_seen(Permuting(perm=[0, 1, 2, 3]), images, _distinct_masks(4)) == [0, 1, 2, 3]  # twin: identity


def test_a_swapped_model_is_exact_and_the_plan_order_would_not_be(monkeypatch):
    images, masks = _frames(), _distinct_masks(4)
    other = torch.where(masks[:, :, None], torch.rand(images.shape, generator=torch.Generator().manual_seed(3)), images)
    model = Permuting(perm=[0, 2, 1, 3])
    static = ~masks[0, [0, 2, 1, 3], ::P, ::P].reshape(-1)  # the model's token order: its permuted frames

    def static_equal():
        with torch.no_grad(), mask_dynamic(model, masks, replay=False):
            return torch.equal(model(images)[0][static], model(other)[0][static])

    assert static_equal()
    monkeypatch.setattr(order, "match_rows", lambda x, frames, o, where, tokens: order._rows(frames.B, frames.S, o))
    assert not static_equal()  # twin: rows read in the plan's order mask the wrong frames


def test_duplicate_frames_take_the_exact_path(full_checks):
    images = _frames()
    images[:, 1] = images[:, 0]
    _run(Permuting(), images, _masks(4))
    assert len(full_checks) == 4  # every row compared in full: the fingerprints cannot tell frames 0 and 1 apart
    # and a swap of two distinct frames is still seen (the duplicates have the same masks: either is right)
    assert _rows_seen(Permuting(perm=[0, 1, 3, 2]), images, _masks(4))[2:] == [3, 2]


def test_frames_differing_off_the_fingerprint_grid_are_told_apart_in_full():
    """Frames 1 and 2 differ in one pixel that no fingerprint samples: the fingerprints call them ambiguous,
    so the swap is found by the full comparison (the twin: without the swap, the run passes)."""
    images = _frames(S=3, H=32 * P, W=32 * P)
    ys, xs = order._grid(*images.shape[-2:])
    assert (0 - ys.start) % ys.step != 0  # row 0 is off the grid
    images[:, 2] = images[:, 1]
    images[:, 2, :, 0, 0] += 0.5
    assert order._ambiguous(order._fingerprints(list(images[0]), ys, xs), order.TOL)
    assert _rows_seen(Permuting(perm=[0, 2, 1]), images, _masks(3, 32 * P, 32 * P)) == [0, 2, 1]
    assert _rows_seen(Permuting(), images, _masks(3, 32 * P, 32 * P)) == [0, 1, 2]


def test_an_altered_frame_is_refused():
    class Flipping(Permuting):
        def forward(self, images):
            return super().forward(images.flip(-1))

    with pytest.raises(LayoutError, match="no input frame"):
        _run(Flipping(), _frames(), _masks(4))


def test_a_channels_last_input_gets_the_same_verdicts():
    images = _frames()
    cl = images.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    assert not cl.is_contiguous()
    _run(Permuting(copy=False), cl, _masks(4))
    assert _rows_seen(Permuting(perm=[1, 0, 2, 3], copy=False), cl, _masks(4)) == [1, 0, 2, 3]


def test_per_view_inputs_are_not_stacked(full_checks):
    """A list of per-view tensors (MapAnything's views) is checked without stacking the frames."""
    class Views(Permuting):
        def forward(self, views):
            return super().forward(torch.stack(views, dim=1))

    images = _frames()
    views = [images[:, s] for s in range(4)]
    found = order.frames_of(order.find_images(views, *images.shape[-2:]), 1, 4)
    assert found.tensor is None and all(v.data_ptr() == w.data_ptr() for v, w in zip(found.views, views))
    with torch.no_grad(), mask_dynamic(model := Views(), _masks(4)) as session:
        model(views)
    assert session.view_order.startswith("checked") and full_checks == []


@pytest.mark.parametrize("B", [1, 2])
def test_view_major_rows_are_matched_to_their_frames(B):
    """Per-view tensors concatenated view-major (MapAnything's encoder: row s·B + b is view s of batch item b);
    the twin: the same rows read as frame rows are refused when B > 1."""
    images = _frames(S=3).expand(B, -1, -1, -1, -1).clone()
    images[1:] = images[1:].flip(-1) if B > 1 else images[1:]
    views = [images[:, s] for s in range(3)]
    frames = order.frames_of(order.find_images(views, *images.shape[-2:]), B, 3)
    order.check_order(torch.cat(views), frames, "sb", "encoder")
    if B > 1:
        with pytest.raises(LayoutError, match="reorders"):
            order.check_order(torch.cat(views), frames, "bs", "encoder")


def test_the_memory_shortcut_holds_only_for_the_frames_own_bytes(full_checks):
    """The identity proof compares addresses: the input's own rows pass with no pixel read; rows of the same
    storage one frame further on (same shape and strides, other bytes) are not taken for them — the pixel check
    runs and refuses the shift (the twin)."""
    base = _frames(S=5)
    frames = order.frames_of([base[:, :4]], 1, 4)
    order.check_order(base[:, :4].flatten(0, 1), frames, "bs", "embed")
    assert full_checks == [] and frames._views is None  # proven on the memory: no view of a frame was made
    shifted = base[:, 1:].flatten(0, 1)
    assert shifted.untyped_storage().data_ptr() == base.untyped_storage().data_ptr()
    assert not order._same_memory(shifted, frames, "bs")
    with pytest.raises(LayoutError, match="reorders"):
        order.check_order(shifted, frames, "bs", "embed")
    assert full_checks  # refused after the per-pixel confirmation


def test_the_memory_shortcut_is_off_after_an_in_place_write():
    """The input written in place after the frames were read (a model that shuffles its views in its own input
    tensor) has another version: its same memory proves nothing, the fingerprints decide (the twin: unwritten)."""
    images = _frames()
    frames = order.frames_of([images], 1, 4)
    assert order._same_memory(images.flatten(0, 1), frames, "bs")
    images.mul_(1.0)
    assert not order._same_memory(images.flatten(0, 1), frames, "bs")
