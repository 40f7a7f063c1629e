"""Adapter for Fast3R (github.com/facebookresearch/fast3r): the generic path, plus the names of its prediction heads.

Its encoder's view-major ``cat`` of all views (any B), the decoder's ``cat`` of every view's tokens along the token
axis (global attention) and the heads' view-major ``rearrange`` are followed by the keys' origins; nothing is
declared. ``heads=True`` neutralises the dynamic patch tokens of ``downstream_head`` and ``downstream_head_local``
(DPT: convolutions across tokens).
"""

from __future__ import annotations

from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, heads_named

HEADS = ("downstream_head", "downstream_head_local")


def matches(model) -> bool:
    return type(model).__module__.startswith("fast3r.") and hasattr(model, "decoder") and hasattr(model, "downstream_head")


def plan(model) -> ModelPlan:
    return ModelPlan("fast3r", generic.sites_of(model), None, heads=heads_named(model, HEADS))
