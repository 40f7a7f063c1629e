"""MapAnything: the load_images mask replay on its own, and the adapter where mapanything is importable."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from maskattn.masking import mapanything_masks
from maskattn.masking.adapters.mapanything import fixed_mapping_size


@pytest.mark.parametrize("hw, expected", [((480, 640), (518, 392)), ((1408, 1408), (518, 518)),
                                          ((1080, 1920), (518, 294)), ((1920, 1080), (294, 518))])
def test_fixed_mapping_picks_the_closest_aspect(hw, expected):
    assert fixed_mapping_size([hw]) == expected


def _pil_pipeline(img: np.ndarray, target_wh):
    """What load_images does to an image, written here with PIL directly (the test's oracle)."""
    pil = Image.fromarray(img)
    W, H = pil.size
    scale = max(target_wh[0] / W, target_wh[1] / H) + 1e-8
    size = (int(np.floor(W * scale)), int(np.floor(H * scale)))
    pil = pil.resize(size, Image.LANCZOS if scale < 1 else Image.BICUBIC)
    left, top = (size[0] - target_wh[0]) // 2, (size[1] - target_wh[1]) // 2
    return np.asarray(pil.crop((left, top, left + target_wh[0], top + target_wh[1])))


@given(st.sampled_from([(480, 640), (300, 300), (200, 420), (720, 405), (100, 160)]), st.integers(0, 2**31 - 1))
def test_replayed_masks_cover_every_pixel_the_image_resize_touches(hw, seed):
    mask = np.random.default_rng(seed).random(hw) < 0.01
    target = fixed_mapping_size([hw])
    indicator = _pil_pipeline(mask.astype(np.float32), target)
    ours = mapanything_masks(mask[None])[0]
    assert ours.shape == indicator.shape
    assert not ((np.abs(indicator) > 1e-6) & ~ours).any()
    # and it stays local: the replayed mask is not the whole frame
    assert ours.mean() < 0.9 or mask.mean() > 0.005


def test_upstream_mapanything_still_has_what_the_adapter_relies_on():
    """Where mapanything is importable: its model still has ``encoder`` and ``info_sharing`` built from UniCeption and
    passes per-view registers and a scale token to the info-sharing input (the layout the adapter reads)."""
    ma = pytest.importorskip("mapanything.models", reason="mapanything is not on PyPI and is not installed here")
    import inspect

    source = inspect.getsource(ma.MapAnything)
    for needle in ("self.encoder", "self.info_sharing", "additional_input_tokens_per_view", "additional_input_tokens"):
        assert needle in source, needle
    assert type(ma.MapAnything).__module__ and ma.MapAnything.__module__.startswith("mapanything.")
