"""The downstream package's own test: its model, masked by maskattn's core, keeps static pixels exact."""

import torch

from maskattn import MaskAttnError, mask_dynamic, verify
from multiview_depth import MultiViewDepth, masked_depth


def _case():
    images = torch.rand(1, 3, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    moving = torch.zeros(1, 3, 32, 32, dtype=torch.bool)
    moving[:, :, 8:16, 8:24] = True
    return images, moving


def test_masked_keys_get_no_attention_and_static_depth_ignores_the_moving_pixels():
    model, (images, moving) = MultiViewDepth(), _case()
    with torch.no_grad(), mask_dynamic(model, moving) as session:
        model(images)
    session.assert_covered()  # both encoder layers' attention was masked (through key_padding_mask)
    assert all(r["calls"] and not r["passed"] for r in session.report())  # every call masked: none passed through
    assert "followed: every key's own origin" in session.summary()  # each call's key mask read from its keys
    report = verify(model, images, moving)  # maskattn's own check: static outputs bit-identical under noise
    assert report.exact and report.tokens_exact, str(report)
    noisy = torch.where(moving.unsqueeze(2), torch.rand_like(images) * 10 - 5, images)
    static = ~moving
    assert torch.equal(masked_depth(model, images, moving)[static], masked_depth(model, noisy, moving)[static])


def test_twin_without_the_mask_the_moving_pixels_reach_static_depth():
    model, (images, moving) = MultiViewDepth(), _case()
    noisy = torch.where(moving.unsqueeze(2), torch.rand_like(images) * 10 - 5, images)
    with torch.no_grad():
        assert not torch.equal(model(images)[~moving], model(noisy)[~moving])


def test_masks_of_the_wrong_size_are_refused_by_name():
    model, (images, _) = MultiViewDepth(), _case()
    try:
        masked_depth(model, images, torch.zeros(1, 3, 16, 16, dtype=torch.bool))
    except MaskAttnError as err:
        assert "16" in str(err)
    else:
        raise AssertionError("masks at another resolution were accepted")
