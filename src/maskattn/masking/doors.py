"""Mask doors a module already has: a keyword that carries a mask into its attention.

- ``attn_mask`` (timm ``Attention``) and ``attention_mask`` (Hugging Face attention modules): an
  additive (rows, 1, 1, N) bias, −inf on dynamic patch keys, combined with any mask the caller passes
  (a manual path adds it to its logits); where the module passes it on to SDPA unchanged, SDPA gets
  its boolean twin instead (``backends.bool_twin``; the rule is in ``maskattn.masking.backends``).
- ``key_padding_mask`` (``nn.MultiheadAttention``, also inside ``nn.TransformerEncoderLayer``):
  (rows, N) bool, True = ignore, OR-ed with the caller's own; a row the combination would leave with
  no key keeps the caller's mask. While a block runs, PyTorch's fused fast paths of these modules are
  off (a torch-function mode is active), so the keyword is honoured by the reference path.
"""

from __future__ import annotations

import torch

from maskattn.errors import LayoutError
from maskattn.masking import backends

KWARG_DOORS = ("attn_mask", "key_padding_mask")


def _first_tensor(args, kwargs):
    return next((a for a in list(args) + list(kwargs.values()) if isinstance(a, torch.Tensor)), None)


def _logits_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the module's attention logits will have: the autocast dtype where autocast would cast the float32
    hidden state's projections (a float32 bias would promote every bf16 logit to float32), else the state's own."""
    kind = x.device.type
    if x.dtype == torch.float32 and torch.is_autocast_enabled(kind):
        return torch.get_autocast_dtype(kind)
    return x.dtype


def open_door(session, site, args, kwargs, record):
    """New (args, kwargs) carrying the key mask through ``site``'s own keyword, or None when nothing is masked."""
    if site.door == "key_padding_mask":
        return _key_padding(session, site, args, kwargs, record)
    x = _first_tensor(args, kwargs)
    if x is None or x.ndim != 3:
        raise LayoutError(f"{site.name}: hidden states (rows, tokens, channels) as its first input",
                          got="no such tensor" if x is None else f"shape {tuple(x.shape)}")
    entry = session.entry(site, x.shape[0], x.shape[1], x.device, record, keys=(x, 1, 0, (2,)))
    record.entry = entry
    if entry is None or entry.keymask is None:
        return None
    bias, twin = entry.view(4, "bias", _logits_dtype(x)), entry.view(4, "keep")
    given = kwargs.get(site.mask_arg)
    if given is not None:  # always additive here: timm's manual path adds the mask to its logits
        twin = backends.combine(twin, given, False, None, None) if given.dtype == torch.bool else None
        if not given.is_floating_point():
            given = torch.zeros_like(given, dtype=x.dtype).masked_fill(~given, float("-inf"))
        bias = backends.combine(entry.view(4, "keep"), given, False, None, None)
    record.sent = (bias, twin, given is not None)  # SDPA gets the boolean twin (backends.bool_twin)
    session.stats[site.name].backends.add(f"bias({site.mask_arg})")
    return args, {**kwargs, site.mask_arg: bias}


def _key_padding(session, site, args, kwargs, record):
    module = site.module
    key = args[1] if len(args) > 1 else kwargs.get("key")
    if not isinstance(key, torch.Tensor):
        return None
    if key.ndim == 2:
        rows, n, keys = 1, key.shape[0], (key.unsqueeze(1), 0, 1, (2,))
    elif getattr(module, "batch_first", False):
        rows, n, keys = key.shape[0], key.shape[1], (key, 1, 0, (2,))
    else:
        n, rows, keys = key.shape[0], key.shape[1], (key, 0, 1, (2,))
    entry = session.entry(site, rows, n, key.device, record, keys=keys)
    record.entry = entry
    if entry is None or entry.keymask is None:
        return None
    if session.backend == "flex":
        raise session._flex_refused(site, "nn.MultiheadAttention's key_padding_mask door (its attention is no "
                                          "SDPA call of ours to run as flex)")
    ours = entry.keymask if key.ndim == 3 else entry.keymask[0]
    positional = len(args) > 3
    given = args[3] if positional else kwargs.get("key_padding_mask")
    if given is None:
        merged = ours
    elif given.dtype == torch.bool:
        merged = given | ours
        merged = torch.where(merged.all(-1, keepdim=True), given, merged)
    else:
        merged = given.masked_fill(ours, float("-inf"))
        merged = torch.where(torch.isneginf(merged).all(-1, keepdim=True), given, merged)
    session.stats[site.name].backends.add("key_padding_mask")
    if positional:
        return args[:3] + (merged,) + args[4:], kwargs
    return args, {**kwargs, "key_padding_mask": merged}
