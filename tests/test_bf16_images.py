"""A bf16 patch embedding (issue 35, defect 1): the view-order check reads bf16 rows and is still a check.

numpy has no bfloat16, so the fingerprints widen on the device before the host copy; the tolerance follows the
narrowest dtype, because a bf16 embedding receives the fp32 input rounded to 8 significant bits. Twins: the
same bf16 model that reorders its views is still refused, and the fp32 tolerance stays the fp32 one.
"""

from __future__ import annotations

import pytest
import torch

from maskattn import mask_dynamic
from maskattn.errors import LayoutError
from maskattn.masking import images as order
from maskattn.testing import TinyReconstructor


class CastingToWeights(TinyReconstructor):
    """Casts its fp32 images to the weights' dtype first, as HF Dinov2 does with bf16 weights."""

    def forward(self, images):
        return super().forward(images.to(self.patch_embed.weight.dtype))


class Reversing(TinyReconstructor):
    """Tokenizes its views in reverse order: the masks would land on the wrong frames."""

    def forward(self, images):
        return super().forward(images.flip(1))


def _case(dtype):
    images = torch.rand(1, 3, 3, 56, 56, generator=torch.Generator().manual_seed(0)).to(dtype)
    masks = torch.zeros(1, 3, 56, 56, dtype=torch.bool)
    masks[0, 0, :28, :28] = True
    return images, masks


@pytest.mark.parametrize("cls,image_dtype", [(TinyReconstructor, torch.bfloat16), (CastingToWeights, torch.float32)])
def test_bf16_model_runs_masked_with_exact_zero_weight(cls, image_dtype):
    model = cls().eval().to(torch.bfloat16)
    images, masks = _case(image_dtype)
    with torch.no_grad(), mask_dynamic(model, masks, audit=True) as session:
        out = model(images)
    assert out["depth"].dtype == torch.bfloat16 and torch.isfinite(out["depth"]).all()
    assert session.max_masked_weight() == 0.0


def test_twin_bf16_model_that_reorders_views_is_refused():
    model = Reversing().eval().to(torch.bfloat16)
    images, masks = _case(torch.bfloat16)
    with pytest.raises(LayoutError, match="row 0 holds input frame 2"):
        with torch.no_grad(), mask_dynamic(model, masks):
            model(images)


def test_tolerance_widens_only_for_narrow_dtypes():
    f32, bf16 = torch.zeros(1), torch.zeros(1, dtype=torch.bfloat16)
    assert order.tolerance(f32, f32) == order.TOL
    assert order.TOL < order.tolerance(bf16, f32) <= 4 * torch.finfo(torch.bfloat16).eps
    # still far below the residual of two distinct frames
    a, b = torch.rand(2, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    assert not order.same_frame(a.bfloat16(), b, order.tolerance(bf16))
    assert order.same_frame((a.bfloat16() * 2 - 1), a, order.tolerance(bf16))
