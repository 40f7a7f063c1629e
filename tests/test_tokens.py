"""Pixels → tokens: max-pooling, conservative replay of resize / crop / pad, blackout, validation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from maskattn import MaskAttnError
from maskattn.tokens import CenterCrop, Pad, Resize, as_bool_masks, blackout, pixel_to_token, replay
from tests.conftest import token_grid

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs


@given(st.integers(1, 4), st.integers(1, 4), st.sampled_from([1, 2, 7, 14]), st.integers(0, 2**31 - 1))
def test_pixel_to_token_is_any_pixel_of_the_patch(h, w, P, seed):
    m = torch.from_numpy(np.random.default_rng(seed).random((1, 2, h * P, w * P)) < 0.02)
    assert torch.equal(pixel_to_token(m, P), token_grid(m, P))


@given(st.integers(1, 4), st.integers(1, 4), st.sampled_from([1, 2, 7, 14]), st.integers(0, 2**31 - 1))
def test_pixel_to_token_of_a_strided_view_is_any_pixel_of_the_patch(h, w, P, seed):
    """The grid is read from the mask's bytes through any strides (a transposed view, as a swapped-axes mask
    arrives), equal to the oracle's and to the grid of a contiguous copy."""
    m = torch.from_numpy(np.random.default_rng(seed).random((1, 2, w * P, h * P)) < 0.05).transpose(-1, -2)
    assert not m.is_contiguous() or min(h, w) * P == 1
    assert torch.equal(pixel_to_token(m, P), token_grid(m, P))
    assert torch.equal(pixel_to_token(m.contiguous(), P), pixel_to_token(m, P))


def test_pixel_to_token_single_pixel_marks_exactly_its_patch():
    m = np.zeros((28, 42), bool)
    m[20, 29] = True
    grid = pixel_to_token(m, 14)
    assert grid.sum() == 1 and grid[1, 2]


@pytest.mark.parametrize("shape", [(30, 28), (28, 29)])
def test_pixel_to_token_rejects_non_multiple(shape):
    with pytest.raises(MaskAttnError, match="multiples of the patch size"):
        pixel_to_token(np.zeros(shape, bool), 14)


@pytest.mark.parametrize("bad, match", [
    (np.array([[0, 2]]), "0/1 or 0/255"),
    (np.array([[0.0, np.nan]]), "NaN"),
    (np.array([[0.0, 0.5]]), "0/1"),
    ([[0, 1]], "numpy array"),
])
def test_as_bool_masks_rejects_non_binary(bad, match):
    with pytest.raises(MaskAttnError, match=match):
        as_bool_masks(bad)


def test_as_bool_masks_accepts_the_documented_encodings():
    for arr in (np.array([[0, 1]], np.uint8), np.array([[0, 255]], np.uint8), np.array([[0.0, 1.0]]),
                torch.tensor([[False, True]])):
        assert as_bool_masks(arr).tolist() == [[False, True]]


_CV2 = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR, "bicubic": cv2.INTER_CUBIC,
        "area": cv2.INTER_AREA, "lanczos4": cv2.INTER_LANCZOS4}
_PIL = {"nearest": Image.NEAREST, "bilinear": Image.BILINEAR, "bicubic": Image.BICUBIC, "lanczos": Image.LANCZOS}


def _leaks(src: np.ndarray, size, resized_indicator: np.ndarray, ours: np.ndarray) -> int:
    """Output pixels the image resize drew from a dynamic source pixel but we call static."""
    return int(((np.abs(resized_indicator) > 1e-6) & ~ours).sum())


@given(st.integers(8, 60), st.integers(8, 60), st.integers(4, 70), st.integers(4, 70),
       st.sampled_from(sorted(_PIL)), st.integers(0, 2**31 - 1))
def test_resize_is_conservative_against_pil(H, W, h, w, interp, seed):
    src = np.random.default_rng(seed).random((H, W)) < 0.05
    # Resize an indicator image of the dynamic pixels: any output touched by one is nonzero.
    indicator = np.asarray(Image.fromarray(src.astype(np.float32)).resize((w, h), _PIL[interp]))
    ours = Resize((h, w), interp)(src)
    assert _leaks(src, (h, w), indicator, ours) == 0


@given(st.integers(8, 60), st.integers(8, 60), st.integers(4, 70), st.integers(4, 70),
       st.sampled_from(sorted(_CV2)), st.integers(0, 2**31 - 1))
def test_resize_is_conservative_against_opencv(H, W, h, w, interp, seed):
    src = np.random.default_rng(seed).random((H, W)) < 0.05
    indicator = cv2.resize(src.astype(np.float32), (w, h), interpolation=_CV2[interp])
    ours = Resize((h, w), interp)(src)
    assert _leaks(src, (h, w), indicator, ours) == 0


def test_conservative_check_can_fail():
    """The twin: a plain nearest-neighbour resize of the mask does leak under bilinear image resizing."""
    src = np.zeros((40, 40), bool)
    src[::7, ::5] = True
    indicator = cv2.resize(src.astype(np.float32), (23, 17), interpolation=cv2.INTER_LINEAR)
    naive = cv2.resize(src.astype(np.uint8), (23, 17), interpolation=cv2.INTER_NEAREST).astype(bool)
    assert _leaks(src, (17, 23), indicator, naive) > 0


def test_resize_does_not_grow_without_need():
    src = np.zeros((56, 56), bool)
    src[14:28, 14:28] = True
    out = Resize((28, 28), "nearest")(src)
    assert out.sum() == 49 and out[7:14, 7:14].all()


def test_crop_and_pad_move_pixels_like_the_image():
    m = np.zeros((10, 12), bool)
    m[5, 6] = True
    cropped = CenterCrop((6, 6))(m)
    assert cropped.shape == (6, 6) and cropped[3, 3]
    padded = Pad(top=1, left=2)(cropped)
    assert padded.shape == (7, 8) and padded[4, 5] and padded.sum() == 1
    with pytest.raises(MaskAttnError, match="no larger"):
        CenterCrop((20, 20))(m)


def test_replay_composes_steps_and_validates_interpolation():
    m = np.zeros((480, 640), bool)
    m[100:140, 200:260] = True
    out = replay(m, [Resize((392, 523), "lanczos"), CenterCrop((392, 518))])
    assert out.shape == (392, 518) and out.any()
    with pytest.raises(MaskAttnError, match="interpolation"):
        Resize((4, 4), "magic")


def test_blackout_blanks_only_masked_pixels():
    img = torch.rand(1, 2, 3, 4, 4)
    m = torch.zeros(1, 2, 4, 4, dtype=torch.bool)
    m[0, 1, 2, 3] = True
    out = blackout(img, m)
    assert (out[0, 1, :, 2, 3] == 0).all()
    out[0, 1, :, 2, 3] = img[0, 1, :, 2, 3]
    assert torch.equal(out, img)
    np_img = np.ones((4, 4, 3))
    assert blackout(np_img, m[0, 1].numpy())[2, 3].tolist() == [0, 0, 0]
    with pytest.raises(MaskAttnError, match="shaped like the images"):
        blackout(img, m[0])
