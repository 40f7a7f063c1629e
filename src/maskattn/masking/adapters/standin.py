"""Adapter for ``maskattn.testing.TinyReconstructor`` (``maskattn.models.standin``): exact roles and layouts from its
configuration. The model is recognised by the adapter name its class declares, never by importing it."""

from __future__ import annotations

from maskattn.masking.adapters.base import ModelPlan, Site, check_images_match_masks
from maskattn.masking.layout import TokenLayout


def matches(model) -> bool:
    # the model class declares its adapter (``TinyReconstructor.maskattn_adapter``; subclasses inherit it): the
    # masking core imports no model module
    return getattr(type(model), "maskattn_adapter", None) == "standin"


def plan(model) -> ModelPlan:
    k = model.n_special
    per_frame = TokenLayout(prefix=k) if model.special == "prefix" else TokenLayout(suffix=k)
    with_global = TokenLayout(prefix=per_frame.prefix, suffix=per_frame.suffix, global_end=model.n_global_tokens)
    sites = [Site(f"frame_blocks.{i}.attn", b.attn, "frame", layout=per_frame) for i, b in enumerate(model.frame_blocks)]
    sites += [Site(f"global_blocks.{i}.attn", b.attn, "global", layout=with_global) for i, b in enumerate(model.global_blocks)]
    if model.cross is not None:
        sites.append(Site("cross.attn", model.cross.attn, "cross", layout=per_frame))

    heads = {"depth_head": model.depth_head}  # the per-patch heads take the patch tokens
    if model.pooled_pose:
        heads["pose_head"] = model.pose_head
    return ModelPlan("standin", sites, model.patch_size, [(model, check_images_match_masks)], heads=heads)
