"""Adapter for UniCeption, the blocks MapAnything is made of: the DINOv2 encoder and the multi-view transformers.

- ``DINOv2Encoder``: each hub DINOv2 attention is wrapped in its own ``_AttentionWrapper`` class (a
  fresh class per block, so matched by name, never ``isinstance``) whose forward calls
  ``F.scaled_dot_product_attention(q, k, v, attn_bias)`` with the bias *positionally*; tokens are
  [cls, registers…, patches]; interception combines our mask with that bias.
- ``MultiViewAlternatingAttentionTransformer`` (+IFR) and ``MultiViewGlobalAttentionTransformer`` (+IFR):
  views' feature maps (B, C, h, w) are flattened to [view 0 patches, view 0 extra tokens, view 1 …]
  with the per-view extra tokens (MapAnything: the encoder's cls) *after* the patches and the global
  extra tokens (MapAnything: the scale token) once at the very end, in global layers only. Frame layers
  are (B·V, h·w + T, C) in batch order b·V + v. How many extra tokens there are is known only from the
  ``MultiViewTransformerInput``, so a pre-hook reads it on every call and sets the layout.

Masks for the transformers on their own are token grids: ``mask_dynamic(transformer, grids, patch_size=1)``.
"""

from __future__ import annotations

from maskattn.errors import MaskAttnError
from maskattn.masking.adapters.base import ModelPlan, Site
from maskattn.masking.adapters.generic import attention_modules
from maskattn.masking.layout import TokenLayout

_INFO_SHARING = "uniception.models.info_sharing"
_ENCODERS = "uniception.models.encoders"


def is_info_sharing(module) -> bool:
    return type(module).__module__.startswith(_INFO_SHARING) and hasattr(module, "self_attention_blocks")


def is_dinov2_encoder(module) -> bool:
    return type(module).__module__.startswith(_ENCODERS) and hasattr(module, "model") and hasattr(module, "with_registers")


def matches(model) -> bool:
    return is_info_sharing(model) or is_dinov2_encoder(model)


def encoder_sites(encoder, prefix: str = "", batch_order: str = "bs") -> tuple[list[Site], int]:
    """Sites of a UniCeption DINOv2 encoder: [cls, registers…, patches] per image."""
    n_reg = int(getattr(encoder.model, "num_register_tokens", 0) or 0)
    layout = TokenLayout(prefix=1 + n_reg, batch_order=batch_order)
    sites = [Site(prefix + name, module, "encoder", "intercept", layout) for name, module in attention_modules(encoder)]
    return sites, int(encoder.patch_size)


def info_sharing_sites(transformer, prefix: str = "") -> list[Site]:
    """Sites of a multi-view transformer; roles follow its depth index (alternating: even = global)."""
    alternating = "Alternating" in type(transformer).__name__
    sites = []
    for i, block in enumerate(transformer.self_attention_blocks):
        role = "global" if (not alternating or i % 2 == 0) else "frame"
        sites.append(Site(f"{prefix}self_attention_blocks.{i}.attn", block.attn, role, "intercept", TokenLayout()))
    return sites


def info_sharing_input_hook(sites: list[Site]):
    """A pre-hook that reads the extra-token counts of each call's MultiViewTransformerInput."""

    def hook(args, kwargs, session):
        model_input = args[0] if args else next(iter(kwargs.values()), None)
        features = getattr(model_input, "features", None)
        if features is None:
            return
        B, S = session.batch, session.frames
        if len(features) != S or any(tuple(f.shape[-2:]) != session.grid or f.shape[0] != B for f in features):
            shapes = [tuple(f.shape) for f in features]
            raise MaskAttnError(
                f"{S} views of (B={B}, C, {session.grid[0]}, {session.grid[1]}) features to match the masks",
                got=f"{len(features)} views of shapes {shapes[:4]}",
                fix="give one token-grid mask per view (patch_size=1 for the transformer on its own)")
        per_view = getattr(model_input, "additional_input_tokens_per_view", None)
        extra = getattr(model_input, "additional_input_tokens", None)
        layout = TokenLayout(suffix=int(per_view[0].shape[2]) if per_view is not None else 0,
                             global_end=int(extra.shape[2]) if extra is not None else 0)
        for site in sites:
            site.layout = layout

    return hook


def plan(model) -> ModelPlan:
    if is_info_sharing(model):
        sites = info_sharing_sites(model)
        return ModelPlan("uniception", sites, 1, [(model, info_sharing_input_hook(sites))])
    sites, patch = encoder_sites(model)
    return ModelPlan("uniception", sites, patch)
