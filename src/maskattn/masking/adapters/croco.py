"""Adapter for the CroCo line (DUSt3R github.com/naver/dust3r, MASt3R naver/mast3r, MonST3R Junyi42/monst3r): the
generic path, plus the names of its prediction heads.

Every attention call is decided from its keys' own origins (``maskattn.masking.origins``): the siamese encoder's
``cat`` of both views, its ``chunk`` back into two tensors, each decoder block's self-attention within its view and
its cross-attention to the other view's tokens (keys from the other tensor: the other view's mask), any B, either
view order. ``heads=True`` neutralises the dynamic patch tokens of every input of ``downstream_head1`` and
``downstream_head2`` (DPT, DUSt3R's linear head, MASt3R's DPT + descriptor MLP), placed by the same origins.
"""

from __future__ import annotations

from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, heads_named

HEADS = ("downstream_head1", "downstream_head2")


def matches(model) -> bool:
    mod = type(model).__module__
    return (mod.startswith("dust3r.") or mod.startswith("mast3r.")) and hasattr(model, "dec_blocks2")


def plan(model) -> ModelPlan:
    return ModelPlan("croco", generic.sites_of(model), None, heads=heads_named(model, HEADS))
