"""What an adapter tells ``mask_dynamic`` about one model family: its attention sites and geometry.

An adapter never runs or copies a model's forward. It only *points*: which modules compute attention,
what role each plays, how their keys are laid out, how the mask reaches them (the module's own
mask keyword where it has one, else interception of SDPA / softmax while the module runs), the patch
size where the family fixes it, and the row order in which its patch embedding receives the frames.
The patch embedding itself is never named: the session observes which module consumes the images.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Callable

from torch import nn

from maskattn.errors import MaskAttnError
from maskattn.masking.layout import TokenLayout

ROLES = ("frame", "global", "cross", "encoder", "auto", "pass")
DOORS = ("intercept", "attn_mask", "key_padding_mask")


@dataclass
class Site:
    """One attention module to mask.

    ``role``: frame / global / cross / encoder, ``"auto"`` (decided per call from the shape), or ``"pass"``
    (attention over tokens that hold no image patch, e.g. VGGT's camera trunk: passed through, reported).
    ``door``: ``"intercept"`` (SDPA and softmax are intercepted while the module runs), ``"attn_mask"``
    (the module takes a mask keyword, ``mask_arg``, and gets an additive bias) or ``"key_padding_mask"``
    (``nn.MultiheadAttention``).
    ``layout``: the key layout, or None to establish it per call (``maskattn.masking.provenance``).

    Example::

        >>> from torch import nn
        >>> site = Site("blocks.0.attn", nn.MultiheadAttention(8, 2), "frame", door="key_padding_mask")
        >>> site.role, site.door, site.layout, site.found      # no layout: established per call
        ('frame', 'key_padding_mask', None, 'adapter')
        >>> Site("blocks.0.mixer", nn.Linear(8, 8), "auto").door   # SDPA and softmax intercepted while it runs
        'intercept'
        >>> Site("blocks.0.mixer", nn.Linear(8, 8), "cross_view")
        Traceback (most recent call last):
        ...
        maskattn.errors.MaskAttnError: a Site role in ('frame', 'global', 'cross', 'encoder', 'auto', 'pass'); got role='cross_view' for 'blocks.0.mixer'. Fix: pass one of frame, global, cross, encoder, auto, pass
    """

    name: str
    module: nn.Module
    role: str
    door: str = "intercept"
    layout: TokenLayout | None = None
    mask_arg: str = "attn_mask"  # the keyword of the "attn_mask" door (timm: attn_mask; Hugging Face: attention_mask)

    found: str = "adapter"  # adapter / code (its forward names SDPA) / name / type (nn.MultiheadAttention) / behaviour

    def __post_init__(self):
        from maskattn.errors import MaskAttnError

        for what, value, allowed in (("role", self.role, ROLES), ("door", self.door, DOORS)):
            if value not in allowed:
                raise MaskAttnError(f"a Site {what} in {allowed}", got=f"{what}={value!r} for {self.name!r}",
                                    fix=f"pass one of {', '.join(allowed)}")


@dataclass
class ModelPlan:
    """Everything an adapter found on one model.

    Example::

        >>> from maskattn.masking.adapters import plan_for
        >>> from maskattn.testing import TinyReconstructor
        >>> plan = plan_for(TinyReconstructor(seed=0))                 # what mask_dynamic asks first
        >>> plan.adapter, plan.patch_size, len(plan.sites), plan.image_order
        ('standin', 14, 5, 'bs')
        >>> from torch import nn
        >>> mine = ModelPlan("mine", [Site("", nn.Linear(4, 4), "auto")])   # what an adapter of your own returns
        >>> mine.patch_size, mine.image_order, mine.heads
        (None, 'bs', {})
    """

    adapter: str
    sites: list[Site]
    patch_size: int | None = None
    # Forward pre-hooks (module, fn(args, kwargs, session)) that check the inputs against the masks and may
    # set per-call layouts (UniCeption's extra tokens are known only from its inputs).
    input_hooks: list[tuple[nn.Module, Callable]] = field(default_factory=list)
    # Row order in which the patch embedding receives the frames: "bs" (b·S + s) or "sb" (s·B + b).
    image_order: str = "bs"
    # Further modules to hook (e.g. layers with a fused fast path, opened by the block's mode).
    entries: list[nn.Module] = field(default_factory=list)
    # The family's prediction heads {name: module}, for heads=True (their patch-token inputs are neutralised).
    heads: dict = field(default_factory=dict)
    # Context managers ``scope(session)`` held while the block is open (e.g. to follow a model's view reordering).
    scopes: list[Callable] = field(default_factory=list)


def accepts_keyword(module: nn.Module, name: str) -> bool:
    """Whether ``module.forward`` takes a parameter called ``name`` (a mask door)."""
    try:
        return name in inspect.signature(module.forward).parameters
    except (TypeError, ValueError):
        return False


def heads_named(model: nn.Module, names) -> dict:
    """{name: module} of the family's prediction heads among ``names`` that this model has."""
    return {n: getattr(model, n) for n in names if isinstance(getattr(model, n, None), nn.Module)}


def check_images_match_masks(args, kwargs, session) -> None:
    """An input hook for a model called as ``model(images)`` with images (B, S, 3, H, W): they must match the masks."""
    images = args[0] if args else kwargs.get("images")
    B, S, H, W = session.pixel_shape
    if images is None or images.ndim != 5:
        return  # the model's own check reports it
    if tuple(images.shape[:2]) != (B, S) or tuple(images.shape[-2:]) != (H, W):
        raise MaskAttnError(
            f"images of {S} frames at {H}×{W}, shape ({B}, {S}, 3, {H}, {W}), to match the masks",
            got=f"images of shape {tuple(images.shape)}",
            fix="pass one mask per frame, at the images' resolution",
        )


def dynamic_tokens(session, t, what: str):
    """Bool (…, P) over the tokens of ``t`` (…, P, C), placed by their origins: True where the token is a dynamic patch
    token; ``LayoutError`` naming ``what`` where they cannot be placed (for adapters that keep dynamic tokens out of a
    value taken outside attention: Spann3R's ``check_sim``, CUT3R's image-level mean)."""
    from maskattn.errors import LayoutError
    from maskattn.masking import origins

    ids, origin = origins.key_ids(t, -2, (t.ndim - 1,))
    if ids is None:
        raise LayoutError(f"the tokens of {what} placed (followed from the patch embedding)",
                          got=(origin.why if origin is not None else "no patch token in them")
                          or "an op maskattn does not follow", fix="report the model")
    ids = origins.expanded(ids, t.shape[:-1] + (1,))[..., 0]
    return session._dynamic_at(ids.contiguous())

