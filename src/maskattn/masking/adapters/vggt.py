"""Adapter for VGGT (github.com/facebookresearch/vggt): the generic path, plus the names of its prediction heads.

Everything about its attention is established on the call: the patch size from its DINOv2 patch
embedding, ``[camera, reg×4, patches]`` per frame followed from that embedding through frame and
global blocks, the camera trunk (attention over the S camera tokens, no patch key) passed through,
the track head's ``nn.MultiheadAttention`` through its key-padding door. ``heads=True`` neutralises
the dynamic patch tokens before ``camera_head``, ``depth_head``, ``point_head`` and ``track_head``.
"""

from __future__ import annotations

from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, heads_named

HEADS = ("camera_head", "depth_head", "point_head", "track_head")


def matches(model) -> bool:
    return type(model).__module__.startswith("vggt.") and hasattr(model, "aggregator")


def plan(model) -> ModelPlan:
    return ModelPlan("vggt", generic.sites_of(model), None, entries=generic.fast_path_layers(model),
                     heads=heads_named(model, HEADS))
