"""Where the patch embedding's output lands: follow the image tokens from the patch embedding to each attention call.

A model that puts special tokens beside its patches (cls, registers, camera, scale) does so with
ordinary tensor ops: ``flatten`` + ``transpose`` of the patch embedding's (rows, C, h, w) output,
``torch.cat`` with the special tokens, additions of position embeddings, norms, linear layers,
residual sums, a ``reshape`` from frame rows (B·S, N, C) to global rows (B, S·N, C) and back, slicing.
While a block needs it, every op of the forward is shown to ``follow``, which carries a ``Span`` —
"the h·w patch tokens of frame s sit at ``start + s·period … + h·w`` along ``dim``" — from inputs to
outputs for the ops it understands and drops it for every other op (anything that may reorder tokens:
``roll``, ``flip``, ``gather``, sorting, indexing with tensors, …). So a layout read from a span is
established on the call in front of it, never assumed; where the span is lost, the caller refuses.

Example::

    >>> import torch
    >>> reset(); start()
    >>> grid = torch.zeros(2, 8, 3, 4)                    # a patch embedding's output: 2 frames of 3×4
    >>> seed(grid, 3, 4)
    >>> flat = grid.flatten(2); follow(torch.Tensor.flatten, (grid, 2), {}, flat)
    >>> tokens = flat.transpose(1, 2); follow(torch.Tensor.transpose, (flat, 1, 2), {}, tokens)   # (2, 12, 8)
    >>> cls = torch.zeros(2, 1, 8)
    >>> x = torch.cat([cls, tokens], dim=1); follow(torch.cat, ([cls, tokens], 1), {}, x)
    >>> span_of(x)                                        # the patches of each row start after the cls token
    Span(dim=1, start=1, period=0, count=1, h=3, w=4, order='current')
    >>> reset()
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass, replace

import torch

_TLS = threading.local()  # .table: id(tensor) -> (weakref, Span | Grid); .on: bool

# Ops that may move tokens along an axis while keeping the shape: a span never survives them.
_REORDER = {"roll", "flip", "fliplr", "flipud", "rot90", "sort", "argsort", "gather", "index_select", "take",
            "take_along_dim", "scatter", "scatter_add", "scatter_reduce", "index_add", "index_copy", "index_put",
            "masked_scatter", "put", "index_fill", "masked_select", "nonzero", "unique", "topk", "msort",
            "repeat_interleave", "tensor_split", "narrow_copy", "diagonal", "tril", "triu", "pad", "unfold",
            "pixel_shuffle", "pixel_unshuffle", "interpolate", "grid_sample", "conv1d", "conv2d", "conv3d",
            "max_pool2d", "avg_pool2d", "adaptive_avg_pool2d", "adaptive_avg_pool1d", "cumsum", "cumprod"}
_CAT = {"cat", "concat", "concatenate"}
_VIEWS = {"reshape", "view", "view_as", "reshape_as", "flatten", "unflatten"}


@dataclass(frozen=True)
class Span:
    """Patch tokens of frame s at ``start + s·period + [0, h·w)`` along ``dim`` (``count`` frames per row)."""

    dim: int
    start: int
    period: int
    count: int
    h: int
    w: int
    order: str = "current"  # "input": rows in the order the model was given its views, even while it runs them reordered


@dataclass(frozen=True)
class Grid:
    """A (…, h, w, …) grid of patch tokens at dims ``dim``, ``dim + 1``."""

    dim: int
    h: int
    w: int
    order: str = "current"


def start() -> None:
    _TLS.on = True


def active() -> bool:
    return getattr(_TLS, "on", False)


def reset() -> None:
    _TLS.table = {}
    _TLS.on = False


def _table() -> dict:
    if not hasattr(_TLS, "table"):
        _TLS.table = {}
    return _TLS.table


def seed(t: torch.Tensor, h: int, w: int) -> None:
    """Mark a patch embedding's (rows, C, h, w) output."""
    if isinstance(t, torch.Tensor) and t.ndim == 4 and tuple(t.shape[2:]) == (h, w):
        _put(t, Grid(2, h, w))


def _put(t, span) -> None:
    if isinstance(span, Span) and span.count == 1 and span.period:
        span = replace(span, period=0)  # one frame per row: the period means nothing, and must not tell equal spans apart
    table = _table()
    if len(table) > 4096:  # drop the entries of tensors already freed
        for key in [k for k, (ref, _) in table.items() if ref() is None]:
            del table[key]
    table[id(t)] = (weakref.ref(t), span)


def carry(t: torch.Tensor, span) -> None:
    """Give ``t`` a span known to hold for it (an adapter that knows an op kept the tokens in place)."""
    _put(t, span)


def span_of(t):
    hit = _table().get(id(t)) if isinstance(t, torch.Tensor) else None
    if hit is None or hit[0]() is not t:
        return None
    return hit[1]


def _name(func) -> str:
    return getattr(func, "__name__", "").strip("_").rstrip("_")


def follow(func, args, kwargs, out) -> None:
    """Carry the span of a tracked input of ``func(*args, **kwargs)`` to ``out`` where the op keeps token positions."""
    tracked = [(a, span_of(a)) for a in _tensors(args, kwargs)]
    tracked = [(a, s) for a, s in tracked if s is not None]
    if not tracked:
        return
    name = _name(func)
    if name in _REORDER:
        return
    if name in _CAT:
        return _follow_cat(args, kwargs, out)
    outs = out if isinstance(out, (tuple, list)) else (out,)
    for o in outs:
        if not isinstance(o, torch.Tensor):
            continue
        for a, s in tracked:
            new = _carry(name, args, kwargs, a, s, o)
            if new is not None:
                _put(o, new)
                break


def _tensors(args, kwargs):
    for a in list(args) + list(kwargs.values()):
        if isinstance(a, torch.Tensor):
            yield a
        elif isinstance(a, (list, tuple)):
            yield from (x for x in a if isinstance(x, torch.Tensor))


def _follow_cat(args, kwargs, out):
    tensors = args[0] if args else kwargs.get("tensors")
    dim = args[1] if len(args) > 1 else kwargs.get("dim", 0)
    if not isinstance(out, torch.Tensor) or not isinstance(tensors, (list, tuple)):
        return
    dim %= out.ndim
    spans = [span_of(t) for t in tensors]
    tracked = [s for s in spans if s is not None]
    if any(not isinstance(s, Span) for s in tracked):
        return
    if all(s.dim < dim for s in tracked) and len(set(tracked)) == 1:
        _put(out, tracked[0])  # features joined along a channel axis: the tokens stay where they were
        return
    offset, hit = 0, None
    for t, s in zip(tensors, spans):
        if s is not None:
            if hit is not None or s.dim != dim:
                return  # two tracked pieces along the token axis, or rows joined: not followed
            hit = replace(s, start=s.start + offset)
        offset += t.shape[dim] if t.ndim else 0
    if hit is not None:
        _put(out, hit)


def _carry(name, args, kwargs, a: torch.Tensor, s, o: torch.Tensor):
    ins, outs = tuple(a.shape), tuple(o.shape)
    if name == "getitem":
        return _getitem(args, s, ins, outs)
    if name in ("transpose", "swapaxes", "swapdims", "permute", "movedim", "t"):
        return _permute(name, args, kwargs, s, a.ndim, outs)
    if outs == ins:
        return s  # elementwise, norms, dropout, residual sums, attention outputs, dtype/device moves
    if isinstance(s, Span) and len(outs) == len(ins) and outs[:-1] == ins[:-1] and s.dim < len(ins) - 1:
        return s  # the channel axis changed (linear layers, heads split off the last axis)
    if name in _VIEWS or name in ("contiguous",):
        return _reshape(s, ins, outs)
    return None


def _getitem(args, s, ins, outs):
    if not isinstance(s, Span) or len(outs) != len(ins):
        return None
    idx = args[1] if len(args) > 1 else None
    idx = idx if isinstance(idx, tuple) else (idx,)
    if idx.count(Ellipsis) == 1:  # x[..., a:b, :]: expand to one slice per axis
        i = idx.index(Ellipsis)
        idx = idx[:i] + (slice(None),) * (len(ins) - len(idx) + 1) + idx[i + 1:]
    idx = idx + (slice(None),) * (len(ins) - len(idx))
    if len(idx) != len(ins) or any(not isinstance(i, slice) for i in idx):
        return None
    if any(i != slice(None) for i in idx[:s.dim]):
        return None  # rows selected: not followed
    if any(i.step not in (None, 1) for i in idx[s.dim + 1:]):
        return None  # channel axes may be sliced (the tokens stay), but not strided
    a, b, step = idx[s.dim].indices(ins[s.dim])
    last = s.start + (s.count - 1) * s.period + s.h * s.w
    if step != 1 or s.start < a or last > b:
        return None
    return replace(s, start=s.start - a)


def _permute(name, args, kwargs, s, ndim, outs):
    if name in ("transpose", "swapaxes", "swapdims"):
        d0, d1 = (args[1], args[2]) if len(args) > 2 else (kwargs.get("dim0"), kwargs.get("dim1"))
        d0, d1 = d0 % ndim, d1 % ndim
        order = list(range(ndim))
        order[d0], order[d1] = order[d1], order[d0]
    elif name == "t":
        order = list(range(ndim))[::-1]
    elif name == "permute":
        order = list(args[1:]) if len(args) > 2 or not isinstance(args[1], (list, tuple)) else list(args[1])
        order = [d % ndim for d in order]
    else:
        return None
    if isinstance(s, Grid):
        if s.dim in order and s.dim + 1 in order and order.index(s.dim + 1) == order.index(s.dim) + 1:
            return replace(s, dim=order.index(s.dim))
        return None
    return replace(s, dim=order.index(s.dim))


def _reshape(s, ins, outs):
    if isinstance(s, Grid):
        d = s.dim
        if outs[:d] == ins[:d] and len(outs) > d and outs[d] == s.h * s.w and outs[d + 1:] == ins[d + 2:]:
            return Span(d, 0, 0, 1, s.h, s.w, s.order)
        return None
    d = s.dim
    if s.count == 1 and s.start == 0 and ins[d] == s.h * s.w and outs[:d] == ins[:d] and \
            tuple(outs[d:d + 2]) == (s.h, s.w) and outs[d + 2:] == ins[d + 1:]:
        return Grid(d, s.h, s.w, s.order)  # patch tokens laid back out as their h × w grid
    rows_in, n_in, ch_in = math.prod(ins[:d]), ins[d], math.prod(ins[d + 1:])
    for d2 in range(len(outs)):
        rows_out, n_out, ch_out = math.prod(outs[:d2]), outs[d2], math.prod(outs[d2 + 1:])
        if ch_out != ch_in:
            continue
        if n_out == n_in and rows_out == rows_in:
            return replace(s, dim=d2)  # rows split or merged among themselves, or channels reshaped
        if s.count == 1 and n_out % n_in == 0 and rows_out * (n_out // n_in) == rows_in:
            return replace(s, dim=d2, period=n_in, count=n_out // n_in)  # consecutive frame rows joined into one sequence
        if s.count > 1 and n_in == s.count * s.period and n_out == s.period and rows_out == rows_in * s.count:
            return replace(s, dim=d2, count=1)  # a sequence of equal frames split back into frame rows
    return None
