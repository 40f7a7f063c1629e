"""Adapter for timm Vision Transformers (``vit_small_patch14_dinov2``, ``…_reg4_dinov2``, any ``VisionTransformer``).

Frames are the batch: images (S, 3, H, W) with masks (S, H, W). Tokens per frame are
[prefix tokens (cls, registers), patches]; ``num_prefix_tokens`` says how many. timm's ``Attention``
takes an ``attn_mask`` keyword and passes it to SDPA (``fused_attn=True``) or adds it to the logits
(``fused_attn=False``), so that keyword is the door: an additive (rows, 1, 1, N) bias, −inf on
dynamic patch keys.
"""

from __future__ import annotations

from maskattn.masking.adapters.base import ModelPlan, Site, accepts_keyword
from maskattn.masking.adapters.generic import attention_modules
from maskattn.masking.layout import TokenLayout


def matches(model) -> bool:
    return type(model).__module__.startswith("timm.") and hasattr(model, "patch_embed") and hasattr(model, "blocks")


def plan(model) -> ModelPlan:
    layout = TokenLayout(prefix=int(getattr(model, "num_prefix_tokens", 1)))
    sites = [Site(name, module, "encoder", "attn_mask" if accepts_keyword(module, "attn_mask") else "intercept", layout)
             for name, module in attention_modules(model)]
    patch = model.patch_embed.patch_size
    patch = patch[0] if isinstance(patch, (tuple, list)) else patch
    return ModelPlan("timm", sites, int(patch))
