"""Generic fallback for an unknown ViT: attention modules found by name, layouts inferred from call shapes.

Any module whose class name contains "Attention" (and that holds no such module itself) is a site.
Its role and layout are decided per call: rows = B·S is frame attention, rows = B is global; the
number of special tokens per frame is whatever the key count leaves beside the patches, assumed to sit
*before* the patches (the timm / Hugging Face / DINOv2 / VGGT convention). An ambiguous global call
(extra tokens that could be per-frame or per-sequence) raises ``LayoutError`` with the candidates.
"""

from __future__ import annotations

from maskattn.masking.adapters.base import ModelPlan, Site, find_patch_embeds, patch_size_of


def attention_modules(model) -> list[tuple[str, object]]:
    """(name, module) of the innermost modules whose class name contains 'attention'."""
    found = [(n, m) for n, m in model.named_modules() if "attention" in type(m).__name__.lower() and n]
    names = [n for n, _ in found]
    return [(n, m) for n, m in found if not any(o.startswith(n + ".") for o in names)]


def matches(model) -> bool:
    return True


def plan(model) -> ModelPlan:
    sites = [Site(n, m, "auto") for n, m in attention_modules(model)]
    embeds = find_patch_embeds(model)
    sizes = {patch_size_of(m) for _, m in embeds}
    return ModelPlan("generic", sites, sizes.pop() if len(sizes) == 1 else None, embeds)
