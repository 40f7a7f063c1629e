"""Adapter for ``maskattn.models.LearnedReconstructor``: the generic path, plus the names of its prediction heads.

Its attention (SDPA in ``Attention.forward``) is found and its layout — ``[camera, reg×4, patches]`` per
frame — is established on the call, as for VGGT; the adapter recognises the model by its module and
class name, never by importing it. ``heads=True`` neutralises the dynamic patch tokens before
``camera_head`` (which pools them) and ``depth_head`` (whose convolutions mix neighbouring tokens).
"""

from __future__ import annotations

from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, heads_named

HEADS = ("camera_head", "depth_head")


def matches(model) -> bool:
    return type(model).__module__ == "maskattn.models.learned" and type(model).__name__ == "LearnedReconstructor"


def plan(model) -> ModelPlan:
    return ModelPlan("learned", generic.sites_of(model), None, heads=heads_named(model, HEADS))
