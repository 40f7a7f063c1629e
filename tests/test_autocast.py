"""``mask_dynamic`` under autocast and on CUDA (issue 23): exact zero weight, bit-identical static tokens, no NaN.

CPU autocast to bfloat16 stands in for the GPU's here; the CUDA tests at the end skip without a GPU.
"""

from __future__ import annotations

import contextlib

import pytest
import torch

from maskattn import mask_dynamic
from maskattn.testing import TinyReconstructor

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
P = 14


def _case(device="cpu"):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, 3, 3, 56, 56, generator=g)
    masks = torch.zeros(1, 3, 56, 56, dtype=torch.bool)
    masks[0, 0, :28, :28] = True  # 4 dynamic patches of frame 0
    masks[0, 2, 28:, 14:42] = True
    other = images.clone()
    other[..., :, :, :][masks.unsqueeze(2).expand_as(images)] = torch.rand(int(masks.sum()) * 3, generator=g)
    return images.to(device), other.to(device), masks


def _static_tokens(masks):
    """(S, h, w) True where a patch holds no dynamic pixel."""
    S, H, W = masks.shape[1:]
    return ~masks[0].reshape(S, H // P, P, W // P, P).any(4).any(2)


def _run(model, images, masks, backend, dtype, device, masked=True):
    ctx = torch.autocast(device, dtype=dtype) if dtype is not None else contextlib.nullcontext()
    with torch.no_grad(), ctx:
        if not masked:
            return model(images), None
        with mask_dynamic(model, masks, backend=backend, audit=True) as session:
            out = model(images)
    return out, session


@pytest.mark.parametrize("backend", ["bias", "compact"])
@pytest.mark.parametrize("dtype", [torch.bfloat16, None])
def test_static_tokens_are_bit_identical_under_autocast(backend, dtype):
    model = TinyReconstructor().eval()
    images, other, masks = _case()
    a, session = _run(model, images, masks, backend, dtype, "cpu")
    b, _ = _run(model, other, masks, backend, dtype, "cpu")
    static = _static_tokens(masks)
    assert session.max_masked_weight() == 0.0
    assert all(torch.isfinite(v).all() for v in a.values())
    assert torch.equal(a["patch_tokens"][0][static], b["patch_tokens"][0][static])
    assert torch.equal(a["special_tokens"], b["special_tokens"])


@pytest.mark.parametrize("dtype", [torch.bfloat16, None])
def test_twin_unmasked_static_tokens_do_change(dtype):
    """The same perturbation reaches static tokens without masking: the invariance above is the masking's."""
    model = TinyReconstructor().eval()
    images, other, masks = _case()
    a, _ = _run(model, images, masks, None, dtype, "cpu", masked=False)
    b, _ = _run(model, other, masks, None, dtype, "cpu", masked=False)
    assert not torch.equal(a["patch_tokens"][0][_static_tokens(masks)], b["patch_tokens"][0][_static_tokens(masks)])


def test_heads_under_autocast_keep_static_outputs():
    model = TinyReconstructor(pose_head="pooled").eval()
    images, other, masks = _case()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        with mask_dynamic(model, masks, heads=True):
            a = model(images)
        with mask_dynamic(model, masks, heads=True):
            b = model(other)
    assert torch.equal(a["pose"], b["pose"])


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_an_fp32_model_mask_under_a_low_precision_query_leaves_no_row_without_a_key(dtype):
    """A model's float mask (finfo(float32).min on masked keys) meets a bf16 / fp16 query: cast first, then combine,
    so a row our mask would empty keeps the model's mask and the call returns no NaN."""
    from maskattn.masking import backends

    q = torch.randn(1, 2, 3, 8).to(dtype)
    model = torch.zeros(1, 1, 1, 4)
    model[..., 1:] = torch.finfo(torch.float32).min  # the model keeps key 0 only
    keep = torch.tensor([False, True, True, True]).view(1, 1, 1, 4)  # we mask key 0
    mask = backends.combine(keep, model.to(dtype), False, q, q[..., :4, :])
    out = torch.nn.functional.scaled_dot_product_attention(q, torch.randn(1, 2, 4, 8).to(dtype),
                                                           torch.randn(1, 2, 4, 8).to(dtype), attn_mask=mask)
    assert torch.isfinite(out).all()
    late = backends.combine(keep, model, False, q, q[..., :4, :]).to(dtype)  # twin: combined in fp32, cast after
    assert torch.isneginf(late).all()  # every key -inf in the query's dtype: softmax would give NaN


# ------------------------------------------------------------------ on a GPU (exact, as on the CPU)
@cuda
@pytest.mark.parametrize("backend", ["bias", "compact"])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, None])
def test_cuda_static_tokens_are_bit_identical(backend, dtype):
    model = TinyReconstructor().eval().cuda()
    images, other, masks = _case("cuda")
    a, session = _run(model, images, masks, backend, dtype, "cuda")
    b, _ = _run(model, other, masks, backend, dtype, "cuda")
    static = _static_tokens(masks).cuda()
    assert session.max_masked_weight() == 0.0
    assert all(torch.isfinite(v).all() for v in a.values())
    assert torch.equal(a["patch_tokens"][0][static], b["patch_tokens"][0][static])


@cuda
def test_cuda_key_masks_are_copied_once_per_block():
    model = TinyReconstructor().eval().cuda()
    images, _, masks = _case("cuda")
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        model(images)
        first = {k: v.keymask for k, v in session._cache.items() if hasattr(v, "keymask") and v.keymask is not None}
        model(images)
        second = {k: v.keymask for k, v in session._cache.items() if hasattr(v, "keymask") and v.keymask is not None}
    assert first and all(v.device.type == "cuda" for v in first.values())
    assert all(second[k] is first[k] for k in first)
