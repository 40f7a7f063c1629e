"""What mask each door hands the kernel: boolean wherever the model's own mask is absent or boolean
(the rule in ``maskattn.masking.backends``), so on CUDA a masked call keeps SDPA's memory-efficient kernel.

On the CPU a spy records the dtype of every SDPA ``attn_mask``; on CUDA the calls run with SDPA
restricted to the memory-efficient kernel (skipped without CUDA).
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from maskattn import mask_dynamic
from maskattn.masking import backends
from tests.test_real_models import FRAME_MODELS, _frames_case, frame_model

pytestmark = pytest.mark.exactness


class MaskDtypeSpy(torch.overrides.TorchFunctionMode):
    """The dtype of the ``attn_mask`` of every SDPA call (None: no mask); entered outside the block."""

    def __init__(self):
        super().__init__()
        self.dtypes = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in (F.scaled_dot_product_attention, torch._C._nn.scaled_dot_product_attention):
            mask = kwargs.get("attn_mask", args[3] if len(args) > 3 else None)
            self.dtypes.append(None if mask is None else mask.dtype)
        return func(*args, **kwargs)


SDPA_DOORS = ["timm vit_small_patch14_dinov2 fused", "hf Dinov2Model sdpa"]


def _run(name, **kw):
    model, _, run = frame_model(name)  # built once per name: the twin below runs the same weights
    images, masks = _frames_case(2, 3, 3, seed=0)
    with torch.no_grad(), MaskDtypeSpy() as spy, mask_dynamic(model, masks, audit=True, **kw) as session:
        out = run(images)
    return spy, session, out, (model, run, images, masks)


@pytest.mark.parametrize("name", SDPA_DOORS)
def test_keyword_doors_hand_sdpa_a_boolean_mask(name):
    spy, session, out, _ = _run(name, backend="bias")
    assert spy.dtypes and all(d == torch.bool for d in spy.dtypes)
    assert session.max_masked_weight() == 0.0


@pytest.mark.parametrize("name", SDPA_DOORS)
def test_without_the_twin_the_door_hands_sdpa_its_additive_mask(name, monkeypatch):
    """Twin: the same door with the swap disabled gives SDPA the float bias (and the same outputs)."""
    _, _, want, _ = _run(name, backend="bias")
    monkeypatch.setattr(backends, "bool_twin", lambda *a: None)
    spy, session, got, _ = _run(name, backend="bias")
    assert spy.dtypes and all(d is not None and d.is_floating_point for d in spy.dtypes)
    assert session.max_masked_weight() == 0.0
    assert torch.allclose(want, got, atol=1e-5)


def test_the_intercept_door_hands_sdpa_a_boolean_mask():
    from maskattn.testing import TinyReconstructor

    model = TinyReconstructor(patch_size=8, dim=32, heads=2, depth=1)
    masks = torch.zeros(1, 2, 16, 16, dtype=torch.bool)
    masks[:, :, :8] = True
    with torch.no_grad(), MaskDtypeSpy() as spy, mask_dynamic(model, masks, backend="bias"):
        model(torch.rand(1, 2, 3, 16, 16))
    assert spy.dtypes and all(d == torch.bool for d in spy.dtypes)


def test_bool_twin_follows_views_and_refuses_other_tensors():
    keep = torch.rand(3, 1, 1, 10) > 0.5
    sent = torch.zeros(keep.shape).masked_fill_(~keep, float("-inf"))
    view = sent[:, :, :, :7].expand(3, 2, 4, 7)
    twin = backends.bool_twin(sent, keep, view)
    assert twin.shape == view.shape and torch.equal(twin, ~torch.isneginf(view))
    assert backends.bool_twin(sent, keep, sent.clone()) is None  # another tensor: left as it is
    assert backends.bool_twin(sent, keep, sent.half()) is None  # converted by the model: left as it is
    assert backends.bool_twin(sent, None, sent) is None  # no boolean equivalent (a model's float mask)


def test_a_models_own_float_mask_stays_float():
    timm = pytest.importorskip("timm")
    attn = timm.layers.Attention(16, num_heads=2).eval()
    given = torch.zeros(2, 1, 1, 6)
    given[0, ..., 1] = -3.0  # a soft bias of the model's own
    masks = torch.zeros(1, 2, 6, 1, dtype=torch.bool)
    masks[0, :, 0] = True
    from maskattn import TokenLayout

    class Wrap(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.attn = attn

        def forward(self, x):
            return self.attn(x, attn_mask=given)

    wrap = Wrap()
    with torch.no_grad(), MaskDtypeSpy() as spy, mask_dynamic(wrap, masks, patch_size=1, layout=TokenLayout(),
                                                              audit=True) as session:
        wrap(torch.randn(2, 6, 16))
    assert session.max_masked_weight() == 0.0
    assert spy.dtypes and all(d is not None and d.is_floating_point for d in spy.dtypes)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("name", SDPA_DOORS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_on_cuda_a_masked_call_runs_on_the_memory_efficient_kernel(name, dtype):
    from torch.nn.attention import SDPBackend, sdpa_kernel

    model, _, run = FRAME_MODELS[name]()
    model = model.cuda()
    images, masks = _frames_case(2, 3, 3, seed=0)
    with torch.no_grad(), torch.autocast("cuda", dtype=dtype, enabled=dtype != torch.float32), \
            sdpa_kernel(SDPBackend.EFFICIENT_ATTENTION), mask_dynamic(model, masks, backend="bias", audit=True) as s:
        run(images.cuda())  # raises "No available kernel" if any masked call needed the math kernel
    assert s.max_masked_weight() == 0.0
