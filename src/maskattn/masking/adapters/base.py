"""What an adapter tells ``mask_dynamic`` about one model family: its attention sites and geometry.

An adapter never runs or copies a model's forward. It only *points*: which modules compute attention,
what role each plays, how their keys are laid out, how the mask reaches them (the module's own
``attn_mask`` keyword where it has one, else interception of SDPA / softmax for the duration of the
module's forward), the patch size, and the patch-embedding modules whose output grid must match the
masks.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Callable

from torch import nn

from maskattn.masking.layout import TokenLayout

ROLES = ("frame", "global", "cross", "encoder", "auto")
DOORS = ("intercept", "attn_mask")


@dataclass
class Site:
    """One attention module to mask.

    ``role``: frame / global / cross / encoder, or ``"auto"`` (decided per call from the shape).
    ``door``: ``"intercept"`` (SDPA and softmax are intercepted while the module runs) or
    ``"attn_mask"`` (the module takes an ``attn_mask`` keyword, timm style, and gets an additive bias).
    ``layout``: the key layout, or None to infer it from the call shapes (generic fallback).
    """

    name: str
    module: nn.Module
    role: str
    door: str = "intercept"
    layout: TokenLayout | None = None
    mask_arg: str = "attn_mask"  # the keyword of the "attn_mask" door (timm: attn_mask; Hugging Face: attention_mask)

    def __post_init__(self):
        assert self.role in ROLES and self.door in DOORS, (self.role, self.door)


@dataclass
class ModelPlan:
    """Everything an adapter found on one model."""

    adapter: str
    sites: list[Site]
    patch_size: int | None = None
    patch_embeds: list[tuple[str, nn.Module]] = field(default_factory=list)
    # Forward pre-hooks (module, fn(args, kwargs, session)) that check the inputs against the masks and may
    # set per-call layouts (UniCeption's extra tokens are known only from its inputs).
    input_hooks: list[tuple[nn.Module, Callable]] = field(default_factory=list)


def patch_size_of(conv: nn.Module) -> int | None:
    """P for a Conv2d with square kernel == stride (a patch embedding), else None."""
    if isinstance(conv, nn.Conv2d) and conv.kernel_size == conv.stride and conv.kernel_size[0] == conv.kernel_size[1]:
        return int(conv.kernel_size[0])
    return None


def find_patch_embeds(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """Every Conv2d of ``model`` whose kernel equals its stride (ViT patch embeddings)."""
    return [(n, m) for n, m in model.named_modules() if patch_size_of(m) is not None]


def accepts_keyword(module: nn.Module, name: str) -> bool:
    """Whether ``module.forward`` takes a parameter called ``name`` (a mask door)."""
    try:
        return name in inspect.signature(module.forward).parameters
    except (TypeError, ValueError):
        return False
