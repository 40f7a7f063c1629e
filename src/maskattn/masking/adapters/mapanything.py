"""Adapter for MapAnything (``mapanything.models.MapAnything``): its UniCeption encoder and info-sharing transformer.

The encoder runs on ``torch.cat(views)``, so its rows are in batch order v·B + b ("sb"); the
info-sharing transformer gets the encoder's per-view cls *after* each view's patches and one scale
token at the end of global sequences (read from its input on each call). Masks must be at the
resolution MapAnything feeds the encoder: use ``maskattn.masking.mapanything_masks`` to replay
``load_images``' resize + centre crop on masks at the original resolution.
"""

from __future__ import annotations

from maskattn.masking.adapters import uniception
from maskattn.masking.adapters.base import ModelPlan, Site
from maskattn.masking.adapters.generic import attention_modules


def matches(model) -> bool:
    return type(model).__module__.startswith("mapanything.") and hasattr(model, "encoder") and hasattr(model, "info_sharing")


def plan(model) -> ModelPlan:
    enc_sites, patch = uniception.encoder_sites(model.encoder, "encoder.", batch_order="sb")
    info_sites = uniception.info_sharing_sites(model.info_sharing, "info_sharing.")
    known = {id(s.module) for s in enc_sites + info_sites}
    # Any other attention module (e.g. in optional geometric-input encoders) is still masked or refused.
    others = [Site(n, m, "auto") for n, m in attention_modules(model) if id(m) not in known]
    return ModelPlan("mapanything", enc_sites + info_sites + others, patch,
                     [(model.info_sharing, uniception.info_sharing_input_hook(info_sites))], image_order="sb")


# MapAnything's fixed-mapping resolutions (W, H) per resolution set, as ``load_images`` uses them.
RESOLUTIONS = {
    518: [(518, 518), (518, 392), (518, 336), (518, 294), (518, 252), (518, 168),
          (392, 518), (336, 518), (294, 518), (252, 518)],
    512: [(512, 512), (512, 384), (512, 336), (512, 288), (512, 256), (512, 160),
          (384, 512), (336, 512), (288, 512), (256, 512)],
    504: [(504, 504), (504, 378), (504, 322), (504, 280), (504, 238), (504, 154),
          (378, 504), (322, 504), (280, 504), (238, 504)],
}


def fixed_mapping_size(sizes_hw, resolution_set: int = 518) -> tuple[int, int]:
    """The (W, H) ``load_images(resize_mode="fixed_mapping")`` picks: closest aspect to the mean W/H of all frames."""
    from maskattn.errors import MaskAttnError

    if resolution_set not in RESOLUTIONS:
        raise MaskAttnError(f"resolution_set in {sorted(RESOLUTIONS)}", got=repr(resolution_set))
    mean_aspect = sum(w / h for h, w in sizes_hw) / len(sizes_hw)
    return min(RESOLUTIONS[resolution_set], key=lambda wh: abs(round(wh[0] / wh[1], 3) - mean_aspect))


def load_images_steps(size_hw, target_wh):
    """The mask steps that mirror ``crop_resize_if_necessary``: resize to cover (Lanczos down, bicubic up), centre crop."""
    from maskattn.tokens import CenterCrop, Resize

    (H, W), (tw, th) = size_hw, target_wh
    scale = max(tw / W, th / H) + 1e-8
    new_w, new_h = int(W * scale), int(H * scale)
    return [Resize((new_h, new_w), "lanczos" if scale < 1 else "bicubic"), CenterCrop((th, tw))]


def mapanything_masks(masks, resolution_set: int = 518):
    """Masks at the original frame resolution → masks at the resolution MapAnything's encoder sees.

    Replays ``mapanything.utils.image.load_images(resize_mode="fixed_mapping")`` on each mask:
    the target size is chosen from the mean aspect ratio of all frames, each frame is resized to cover
    it and centre-cropped — conservatively, so every pixel the image resize blends from a dynamic
    pixel stays dynamic. ``masks``: a list of (H_i, W_i) arrays or an (S, H, W) array. Returns bool (S, H', W').

    Example::

        >>> import numpy as np
        >>> mapanything_masks(np.zeros((2, 480, 640), bool)).shape
        (2, 392, 518)
    """
    import numpy as np

    from maskattn.tokens import as_bool_masks, replay

    frames = [as_bool_masks(m, name=f"mask {i}").numpy() for i, m in enumerate(masks)]
    target = fixed_mapping_size([f.shape for f in frames], resolution_set)
    return np.stack([replay(f, load_images_steps(f.shape, target)) for f in frames])
