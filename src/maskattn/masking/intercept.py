"""Scoped interception of attention inside one module's forward: SDPA and hand-written softmax.

While a masked attention module runs, a ``TorchFunctionMode`` sees every
``scaled_dot_product_attention`` call however the model refers to it (``F.…``, a name imported from
``torch.nn.functional``, ``torch._C._nn.…``) and every softmax (``Tensor.softmax``, ``torch.softmax``,
``F.softmax``). SDPA calls get the key mask combined with any mask the model passes itself; softmax
calls over the key axis get −inf at masked keys before normalising. Nothing else is touched, and the
mode lives only for the duration of that module's forward.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

from maskattn.errors import UnmaskableAttentionError

SDPA_FUNCS = {F.scaled_dot_product_attention, torch._C._nn.scaled_dot_product_attention}
SOFTMAX_FUNCS = {torch.softmax, torch.Tensor.softmax, F.softmax, torch.special.softmax}
_SDPA_ARGS = ("query", "key", "value", "attn_mask", "dropout_p", "is_causal", "scale", "enable_gqa")


class AttentionInterceptor(TorchFunctionMode):
    """Routes the SDPA / softmax calls of one module to its session; counts what it masked."""

    def __init__(self, session, site):
        super().__init__()
        self.session, self.site, self.seen, self.seen_softmax = session, site, 0, 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in SDPA_FUNCS:
            self.seen += 1
            call = dict(zip(_SDPA_ARGS, args))
            call.update(kwargs)
            return self.session._sdpa(self.site, func, call)
        if func in SOFTMAX_FUNCS:
            self.seen += 1
            self.seen_softmax += 1
            return self._softmax(func, args, kwargs)
        return func(*args, **kwargs)

    def _softmax(self, func, args, kwargs):
        x = args[0] if args else kwargs["input"]
        dim = args[1] if len(args) > 1 else kwargs.get("dim")
        if not isinstance(x, torch.Tensor) or x.ndim < 3 or dim is None or dim % x.ndim != x.ndim - 1:
            raise UnmaskableAttentionError(
                f"{self.site.name}: a softmax over the last (key) axis of attention logits (rows, …, queries, keys)",
                got=f"softmax over dim={dim} of shape {tuple(getattr(x, 'shape', ()))}",
                fix=f"pass skip=['{self.site.name}'] if this module is not attention, or report the model",
            )
        entry = self.session._entry(self.site, x.shape[0], x.shape[-1], x.device)
        if entry.keymask is None:
            return func(*args, **kwargs)
        view = entry.view(x.ndim, "masked")
        rest = args[1:] if args else ()
        kwargs = {k: v for k, v in kwargs.items() if k != "input"}
        weights = func(x.masked_fill(view, float("-inf")), *rest, **kwargs)
        self.session._audit_weights(self.site, weights, view)
        return weights
