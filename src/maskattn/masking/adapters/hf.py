"""Adapter for Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` (and ViT-like HF vision models).

Frames are the batch (``pixel_values`` (S, 3, H, W)); tokens per frame are [cls, registers…, patches].
In transformers v5 each attention module takes ``attention_mask`` and hands it to the attention
interface (eager adds it to the logits, SDPA passes it on) — that keyword is the door. Older versions
whose attention takes no mask are intercepted instead (eager's softmax, or SDPA).
"""

from __future__ import annotations

from maskattn.masking.adapters.base import ModelPlan, Site, accepts_keyword
from maskattn.masking.adapters.generic import attention_modules
from maskattn.masking.layout import TokenLayout


def matches(model) -> bool:
    config = getattr(model, "config", None)
    return type(model).__module__.startswith("transformers.") and hasattr(config, "patch_size")


def plan(model) -> ModelPlan:
    config = model.config
    layout = TokenLayout(prefix=1 + int(getattr(config, "num_register_tokens", 0) or 0))
    sites = []
    for name, module in attention_modules(model):
        door = "attn_mask" if accepts_keyword(module, "attention_mask") else "intercept"
        sites.append(Site(name, module, "encoder", door, layout, mask_arg="attention_mask"))
    patch = config.patch_size
    return ModelPlan("hf", sites, int(patch[0] if isinstance(patch, (tuple, list)) else patch))
