"""One file per model family; ``plan_for(model)`` picks the first adapter that recognises the model."""

from __future__ import annotations

from maskattn.masking.adapters import croco, da3, fast3r, generic, hf, learned, mapanything, pi3, standin, timm, uniception, vggt
from maskattn.masking.adapters.base import ModelPlan, Site

# Most specific first; generic last.
ADAPTERS = [standin, learned, mapanything, da3, vggt, pi3, croco, fast3r, uniception, timm, hf, generic]


def plan_for(model) -> ModelPlan:
    for adapter in ADAPTERS:
        if adapter.matches(model):
            return adapter.plan(model)
    raise AssertionError("generic adapter matches everything")


__all__ = ["plan_for", "ModelPlan", "Site", "ADAPTERS"]
