"""Adapter for MapAnything (``mapanything.models.MapAnything``): its UniCeption encoder and info-sharing transformer.

The encoder runs on ``torch.cat(views)``, so its rows are in batch order v·B + b ("sb"); the
info-sharing transformer gets the encoder's per-view cls *after* each view's patches and one scale
token at the end of global sequences (read from its input on each call). Masks must be at the
resolution MapAnything feeds the encoder: use ``maskattn.masking.mapanything_masks`` to replay
``load_images``' resize + centre crop on masks at the original resolution.

``heads=True`` rewrites the inputs of ``dpt_feature_head`` and ``pose_head``: per-view grids split from
the info-sharing sequence, re-joined view-major by ``torch.cat(views, dim=0)`` and handed over in
UniCeption's ``PredictionHeadLayeredInput`` / ``PredictionHeadInput`` (whole, or in ``infer``'s
mini-batches of rows); ``provenance`` proves which view and batch element each row holds.
"""

from __future__ import annotations

from maskattn.masking.adapters import uniception
from maskattn.masking.adapters.base import ModelPlan, Site, heads_named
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
                     [(model.info_sharing, uniception.info_sharing_input_hook(info_sites))], image_order="sb",
                     heads=heads_named(model, ("dpt_feature_head", "pose_head")))  # scale_head reads the scale token only


# MapAnything's fixed-mapping resolutions per resolution set, keyed by the aspect ratio (W/H) *as its own table
# writes it* (mapanything/utils/image.py RESOLUTION_MAPPINGS, commit f7ebafb): the keys are rounded by hand
# upstream (9:16 is 0.567, not round(294/518, 3) = 0.568), and the closest key decides, so they must be these.
RESOLUTIONS = {
    518: {1.000: (518, 518), 1.321: (518, 392), 1.542: (518, 336), 1.762: (518, 294), 2.056: (518, 252),
          3.083: (518, 168), 0.757: (392, 518), 0.649: (336, 518), 0.567: (294, 518), 0.486: (252, 518)},
    512: {1.000: (512, 512), 1.333: (512, 384), 1.524: (512, 336), 1.778: (512, 288), 2.000: (512, 256),
          3.200: (512, 160), 0.750: (384, 512), 0.656: (336, 512), 0.562: (288, 512), 0.500: (256, 512)},
    504: {1.000: (504, 504), 1.333: (504, 378), 1.565: (504, 322), 1.800: (504, 280), 2.118: (504, 238),
          3.273: (504, 154), 0.750: (378, 504), 0.639: (322, 504), 0.556: (280, 504), 0.472: (238, 504)},
}


def fixed_mapping_size(sizes_hw, resolution_set: int = 518) -> tuple[int, int]:
    """The (W, H) ``load_images(resize_mode="fixed_mapping")`` picks: the table key closest to the mean W/H of all frames.

    Example::

        >>> fixed_mapping_size([(1920, 1011)])     # portrait, W/H = 0.5266: upstream's 9:16 key 0.567 is closest
        (294, 518)
    """
    from maskattn.errors import MaskAttnError

    if resolution_set not in RESOLUTIONS:
        raise MaskAttnError(f"resolution_set in {sorted(RESOLUTIONS)}", got=repr(resolution_set))
    mean_aspect = sum(w / h for h, w in sizes_hw) / len(sizes_hw)
    table = RESOLUTIONS[resolution_set]
    return table[min(sorted(table), key=lambda key: abs(key - mean_aspect))]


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
