"""Adapter for π³ (github.com/yyfz/Pi3): the generic path, plus the names of its prediction heads.

Its attention (SDPA under an imported name) is found and its layouts — ``[reg×5, patches]`` per frame in
the decoder, ``[cls, reg×4, patches]`` in the encoder — are established on the call. ``heads=True``
neutralises the dynamic patch tokens before the point, confidence and camera decoders (the camera
head pools every patch token, so without it the poses see the dynamic features).
"""

from __future__ import annotations

from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, heads_named

HEADS = ("point_decoder", "conf_decoder", "camera_decoder")


def matches(model) -> bool:
    return type(model).__module__.startswith("pi3.") and hasattr(model, "decoder")


def plan(model) -> ModelPlan:
    return ModelPlan("pi3", generic.sites_of(model), None, heads=heads_named(model, HEADS))
