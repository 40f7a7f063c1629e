"""The keyword door's additive bias in the dtype of the logits it is added to (issue 35, defect 7).

Under autocast a timm block's hidden state is float32 while its q·kᵀ logits are bf16: a float32 bias promoted
every logit (and the softmax input) to float32 — twice the memory of the score matrix on a GPU.
"""

from __future__ import annotations

import pytest
import torch

from maskattn import mask_dynamic
from maskattn.masking import doors

timm = pytest.importorskip("timm")


def _vit():
    from timm.models.vision_transformer import VisionTransformer

    torch.manual_seed(0)
    model = VisionTransformer(img_size=28, patch_size=14, embed_dim=16, depth=1, num_heads=2, num_classes=0).eval()
    for block in model.blocks:
        block.attn.fused_attn = False  # the manual path: logits + attn_mask
    return model


def _run(autocast, monkeypatch):
    sent = []
    real = doors.open_door

    def spy(*a, **k):
        out = real(*a, **k)
        if out is not None:
            sent.append(out[1]["attn_mask"].dtype)
        return out

    monkeypatch.setattr(doors, "open_door", spy)
    masks = torch.zeros(2, 28, 28, dtype=torch.bool)
    masks[:, :14, :14] = True
    model = _vit()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast), \
            mask_dynamic(model, masks, audit=True) as session:
        out = model(torch.rand(2, 3, 28, 28, generator=torch.Generator().manual_seed(0)))
    return sent, session, out


def test_under_autocast_the_bias_is_bf16_and_exact(monkeypatch):
    sent, session, out = _run(True, monkeypatch)
    assert sent and set(sent) == {torch.bfloat16}
    assert session.max_masked_weight() == 0.0 and torch.isfinite(out).all()


def test_twin_without_autocast_the_bias_is_float32(monkeypatch):
    sent, session, _ = _run(False, monkeypatch)
    assert sent and set(sent) == {torch.float32}
    assert session.max_masked_weight() == 0.0
