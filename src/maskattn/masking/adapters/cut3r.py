"""Adapter for CUT3R (github.com/CUT3R/CUT3R): the generic path, its prediction head, and the image-level mean that
feeds its local memory.

Every attention call — the CroCo encoder, the image decoder's self-attention over [pose token, patches] and its
cross-attention to the state, the state's blocks, the local memory's read and write blocks, the linear head's
``final_transform`` — is decided from its keys' own origins.

One value is taken from all of a frame's patch tokens outside attention: ``_get_img_level_feat``
(``torch.mean(feat, dim=1)``), the frame's image-level token, which queries the local memory for the frame's pose
token (``pose_retriever.inquire``) and is written into it with the decoded pose token (``update_mem``). Upstream's
mean carries a frame's dynamic pixels into every later frame's pose token, outside any attention mask. Under a block
the mean is taken over the frame's **static** patch tokens only (upstream's own expression where none is dynamic):
those tokens are exact under the block, so the image-level token, the memory and every pose token hold static
content, and it is passed on with no patch origin (nothing read from it needs a key mask). A frame whose every patch
is dynamic has no static mean: refused, naming the frame. ``heads=True`` names ``downstream_head``; its linear head
is per token and its attention is masked, so its outputs at static pixels are exact without it.

The mean is replaced on the model instance while the block is open (``model._get_img_level_feat``), put back on
exit; every other method is upstream's.

Example (the adapter a CUT3R model gets; the model needs its checkout, ``MASKATTN_CUT3R_PATH``)::

    >>> from maskattn.masking.adapters import cut3r
    >>> cut3r.HEADS
    ('downstream_head',)
"""

from __future__ import annotations

import contextlib

from maskattn.errors import MaskAttnError
from maskattn.masking import origins
from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, dynamic_tokens, heads_named

HEADS = ("downstream_head",)


def matches(model) -> bool:
    return (type(model).__module__.startswith("dust3r.") and hasattr(model, "pose_retriever")
            and hasattr(model, "dec_blocks_state") and callable(getattr(model, "_get_img_level_feat", None)))


def plan(model) -> ModelPlan:
    return ModelPlan("cut3r", generic.sites_of(model), None, heads=heads_named(model, HEADS), scopes=[_static_mean])


@contextlib.contextmanager
def _static_mean(session):
    model = session.model
    upstream = model._get_img_level_feat
    own = vars(model).get("_get_img_level_feat")

    def static_mean(feat):
        dynamic = dynamic_tokens(session, feat, "CUT3R's _get_img_level_feat (the frame's patch tokens)").to(feat.device)
        if not bool(dynamic.any()):
            out = upstream(feat)  # no dynamic token: upstream's own expression
        else:
            static = (~dynamic).to(feat.dtype)[..., None]
            n = static.sum(dim=1, keepdim=True)
            if bool((n == 0).any()):
                raise MaskAttnError(
                    "a CUT3R frame with at least one static patch: its image-level token (the mean of its patch "
                    "tokens, which queries and writes the local memory) is taken over the static ones under a block",
                    got=f"every patch dynamic in {_which(session, feat, int((n.flatten() == 0).nonzero()[0]))}",
                    fix="drop that frame, or mask fewer of its pixels (or pass a larger input size: more patches)")
            out = (feat * static).sum(dim=1, keepdim=True) / n
        origins.put(out, None)  # static content only: nothing read from it needs a key mask
        return out

    model._get_img_level_feat = static_mean
    try:
        yield
    finally:
        del model._get_img_level_feat
        if own is not None:
            model._get_img_level_feat = own


def _which(session, feat, row: int) -> str:
    """'frame s (batch row b)' of row ``row`` of ``feat`` (B, P, C), from its first token's id (input order B, S, h, w)."""
    from maskattn.masking import origins

    ids, _ = origins.key_ids(feat, -2, (feat.ndim - 1,))
    S, (h, w) = session.pixel_shape[1], session.grid
    token = int(origins.expanded(ids, feat.shape[:-1] + (1,))[row, 0, 0])
    return f"frame {token // (h * w) % S} (batch row {token // (S * h * w)})"

