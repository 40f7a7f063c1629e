"""Adapter for Depth Anything 3 (PyPI ``depth-anything-3``): its views are reordered inside the forward, and the masks follow.

With three or more views, DA3's DINOv2 backbone picks a reference view before its first global
block and moves it to the front (``reorder_by_reference`` in
``depth_anything_3.model.dinov2.vision_transformer``); every later block runs in that order and the
returned features are put back. Masks that stayed in the input order would land on the wrong views
there. While a DA3 block is open, that function (and ``restore_original_order``, whose outputs — the
features the heads read — are back in the input order) is wrapped: the wrapper runs the original, asks the original for the permutation too (by reordering a
tensor of view indices, so the rule is upstream's own), and tells the session, which masks every
later call in the new order until the next forward. Everything else is the generic path: attention
found by behaviour, layouts followed from the patch embedding (``provenance``).
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import replace

import torch

from maskattn.masking import provenance, state
from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, heads_named

_MODULE = "depth_anything_3.model.dinov2.vision_transformer"
_NAME, _RESTORE = "reorder_by_reference", "restore_original_order"
_LOCK = threading.Lock()
_USERS = 0
_ORIGINAL = _ORIGINAL_RESTORE = None


def matches(model) -> bool:
    return type(model).__module__.startswith("depth_anything_3.")


def _following(x, b_idx, *args, **kwargs):
    out = _ORIGINAL(x, b_idx, *args, **kwargs)
    session = next((s for s in reversed(state.sessions()) if s.plan.adapter == "da3"), None)
    if session is None or not isinstance(x, torch.Tensor) or x.ndim < 3 or tuple(x.shape[:2]) != (session.batch, session.frames):
        return out
    B, S = session.batch, session.frames
    views = torch.arange(S, device=x.device, dtype=torch.float32).view(1, S, 1).expand(B, S, 1).contiguous()
    order = _ORIGINAL(views, b_idx, *args, **kwargs)[..., 0].long().cpu()  # (B, S): input view at each position
    session.follow_view_order(order, where=f"{_MODULE.rsplit('.', 1)[-1]}.{_NAME}")
    span = provenance.span_of(x)
    if span is not None:
        provenance.carry(out, span)  # the views moved, the tokens inside each view did not
    return out


def _restoring(x, b_idx, *args, **kwargs):
    out = _ORIGINAL_RESTORE(x, b_idx, *args, **kwargs)
    span = provenance.span_of(x)
    if span is not None and isinstance(out, torch.Tensor):
        provenance.carry(out, replace(span, order="input"))  # these rows are back in the input's view order
    return out


class _Scope:
    """Installs the wrapper while any DA3 block is open (refcounted, process-wide, restored when the last closes)."""

    def __init__(self, session):
        self.session = session

    def __enter__(self):
        global _USERS, _ORIGINAL, _ORIGINAL_RESTORE
        with _LOCK:
            if _USERS == 0:
                module = importlib.import_module(_MODULE)
                _ORIGINAL, _ORIGINAL_RESTORE = getattr(module, _NAME), getattr(module, _RESTORE)
                setattr(module, _NAME, _following)
                setattr(module, _RESTORE, _restoring)
            _USERS += 1
        return self

    def __exit__(self, *exc):
        global _USERS, _ORIGINAL, _ORIGINAL_RESTORE
        with _LOCK:
            _USERS -= 1
            if _USERS == 0:
                module = importlib.import_module(_MODULE)
                setattr(module, _NAME, _ORIGINAL)
                setattr(module, _RESTORE, _ORIGINAL_RESTORE)
                _ORIGINAL = _ORIGINAL_RESTORE = None


def plan(model) -> ModelPlan:
    # heads: the DualDPT depth head (cam_dec reads the camera tokens only: nothing to neutralise)
    return ModelPlan("da3", generic.sites_of(model), None, scopes=[_Scope], heads=heads_named(model, ("head",)))


def da3_steps(size_hw, process_res: int = 504, patch: int = 14):
    """The mask steps that mirror DA3's ``InputProcessor`` with ``process_res_method="upper_bound_resize"``:
    the longest side to ``process_res`` (cubic up, area down), then each side to its nearest multiple of
    ``patch`` by a small resize (cubic if either side grows, else area) — replayed conservatively.

    Example::

        >>> [s.size for s in da3_steps((480, 640))]
        [(378, 504), (378, 504)]
    """
    from maskattn.tokens import Resize

    H, W = size_hw
    steps = []
    if max(H, W) != process_res:
        scale = process_res / float(max(H, W))
        h, w = max(1, int(round(H * scale))), max(1, int(round(W * scale)))
        steps.append(Resize((h, w), "bicubic" if scale > 1.0 else "area"))
        H, W = h, w

    def nearest(x):
        down = (x // patch) * patch
        return down + patch if abs(down + patch - x) <= abs(x - down) else down

    h, w = max(1, nearest(H)), max(1, nearest(W))
    steps.append(Resize((h, w), "bicubic" if (w > W or h > H) else "area"))
    return steps


def da3_masks(masks, process_res: int = 504):
    """Masks at the original frame resolution → at the resolution DA3's input processor gives its network (S, H', W').

    Example::

        >>> import numpy as np
        >>> da3_masks(np.zeros((2, 480, 640), bool)).shape
        (2, 378, 504)
    """
    import numpy as np

    from maskattn.tokens import as_bool_masks, replay

    frames = [as_bool_masks(m, name=f"mask {i}").numpy() for i, m in enumerate(masks)]
    return np.stack([replay(f, da3_steps(f.shape, process_res)) for f in frames])
