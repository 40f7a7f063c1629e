"""Adapter for ``maskattn.models.LearnedReconstructor``: roles and layouts read from the model's own configuration.

The model is maskattn's own, so nothing about it needs to be found on the call: its frame blocks attend
over ``[camera, reg×n, patches]`` of one frame (B·S rows), its global blocks over the S frames of each
batch element laid end to end (B rows), ``patch_start = 1 + n_register`` tokens before the patches of
every frame. Declaring that here means no op of the forward is followed (``maskattn.masking.provenance``)
unless ``heads=True`` needs the spans of the heads' inputs; the test suite checks the declared layouts
against those established by following on the generic path (``tests/test_learned_model.py``).
``heads=True`` neutralises the dynamic patch tokens before ``camera_head`` (which pools them) and
``depth_head`` (whose convolutions mix neighbouring tokens). A model built with ``camera_head="compare"``
has one more attention call, ``camera_head.compare`` (every frame's patch tokens attending to frame 0's):
declared without a layout, since its keys are one frame's patches for queries of all frames — no
``TokenLayout`` describes that — so its key mask is read from the keys' own origins on every call
(and the forward's ops are followed for it). The model is recognised by the adapter name
its class declares (``LearnedReconstructor.maskattn_adapter``), never by importing it.
"""

from __future__ import annotations

from maskattn.masking.adapters.base import ModelPlan, Site, check_images_match_masks, heads_named
from maskattn.masking.layout import TokenLayout

HEADS = ("camera_head", "depth_head")


def matches(model) -> bool:
    return getattr(type(model), "maskattn_adapter", None) == "learned"


def plan(model) -> ModelPlan:
    layout = TokenLayout(prefix=model.patch_start)
    sites = [Site(f"frame_blocks.{i}.attn", b.attn, "frame", layout=layout) for i, b in enumerate(model.frame_blocks)]
    sites += [Site(f"global_blocks.{i}.attn", b.attn, "global", layout=layout) for i, b in enumerate(model.global_blocks)]
    compare = getattr(getattr(model, "camera_head", None), "compare", None)
    if compare is not None:  # keys: frame 0's patches only; no declared layout fits, so they are followed per call
        sites.append(Site("camera_head.compare", compare, "cross", layout=None))
    return ModelPlan("learned", sites, model.patch_size, [(model, check_images_match_masks)], heads=heads_named(model, HEADS))
