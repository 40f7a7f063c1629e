"""Where the patch embedding's output lands: follow the image tokens from the patch embedding to each attention call and head.

A model that puts special tokens beside its patches (cls, registers, camera, scale) does so with
ordinary tensor ops: ``flatten`` + ``transpose`` of the patch embedding's (rows, C, h, w) output,
``torch.cat`` with the special tokens, additions of position embeddings, norms, linear layers,
residual sums, a ``reshape`` from frame rows (B·S, N, C) to global rows (B, S·N, C) and back, slicing,
cutting the views apart (``chunk`` / ``split`` / ``unbind`` / ``x[:, v·N:(v+1)·N]``) and joining them
again (``torch.stack``, ``torch.cat``). While a block needs it, every op of the forward is shown to
``follow``, which carries a ``Span`` — "the h·w patch tokens of frame k sit at ``start + k·period … + h·w``
along ``dim``" — from inputs to outputs for the ops it understands. Every other axis of the tensor
carries a label (``axes``) saying which frames it enumerates: ``"bs"`` (b·S + s), ``"sb"`` (s·B + b),
``"b"``, ``"s"``, ``"1"`` (a single-element axis) or ``"c"`` (channels); a tensor that holds one view
(or, along ``dim``, consecutive views) says which in ``view``; rows cut from the frame axis (a
mini-batch) say where they start in ``row0``. A rule only fires when the shapes prove
it (``B`` and ``S`` come from the masks); any other op drops the span and marks its output *lost*
(computed from patch tokens in a way not followed — ``roll``, ``flip``, ``gather``, sorting, a
reduction over tokens, indexing with tensors, …), and so does every op whose token-carrying inputs are
all lost (one followed input is enough to place the output's tokens). A slice that keeps special
tokens only is neither. So a layout read from a span is established on the call in
front of it, never assumed; where the span is lost, the caller refuses.

Why one file: the rules are one table over one ``Span`` type — each op's rule reads and writes the same
fields (``dim``, ``start``, ``period``, ``axes``, ``view``, ``row0``), and splitting them by op family would
split that invariant across files; the dispatch that shows ops to ``follow`` sits beside them.

Example::

    >>> import torch
    >>> reset(); start(batch=1, frames=2)
    >>> grid = torch.zeros(2, 8, 3, 4)                    # a patch embedding's output: 2 frames of 3×4
    >>> seed(grid, 3, 4)
    >>> flat = grid.flatten(2); follow(torch.Tensor.flatten, (grid, 2), {}, flat)
    >>> tokens = flat.transpose(1, 2); follow(torch.Tensor.transpose, (flat, 1, 2), {}, tokens)   # (2, 12, 8)
    >>> cls = torch.zeros(2, 1, 8)
    >>> x = torch.cat([cls, tokens], dim=1); follow(torch.cat, ([cls, tokens], 1), {}, x)
    >>> span_of(x)                                        # the patches of each row start after the cls token
    Span(dim=1, start=1, period=0, count=1, h=3, w=4, order='current', axes=('s', 'c'), view=None, row0=None)
    >>> views = x.chunk(2, dim=0); follow(torch.Tensor.chunk, (x, 2, 0), {}, views)
    >>> span_of(views[1]).view                            # the second row is view 1
    1
    >>> reset()
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass, replace

import torch

_TLS = threading.local()  # .table: id(tensor) -> (weakref, Span | Grid | LOST); .on: bool; .frames: (B, S)

# Ops that may move tokens along an axis while keeping the shape: a span never survives them.
_REORDER = {"roll", "flip", "fliplr", "flipud", "rot90", "sort", "argsort", "gather", "index_select", "take",
            "take_along_dim", "scatter", "scatter_add", "scatter_reduce", "index_add", "index_copy", "index_put",
            "masked_scatter", "put", "index_fill", "masked_select", "nonzero", "unique", "topk", "msort",
            "repeat_interleave", "tensor_split", "narrow_copy", "diagonal", "tril", "triu", "pad", "unfold",
            "pixel_shuffle", "pixel_unshuffle", "interpolate", "grid_sample", "conv1d", "conv2d", "conv3d",
            "max_pool2d", "avg_pool2d", "adaptive_avg_pool2d", "adaptive_avg_pool1d", "cumsum", "cumprod"}
_CAT = {"cat", "concat", "concatenate"}
_VIEWS = {"reshape", "view", "view_as", "reshape_as", "flatten", "unflatten", "squeeze", "unsqueeze"}
_PIECES = {"split", "chunk", "unbind", "split_with_sizes"}
# Ops whose output values do not depend on their input's values: never lost.
_FRESH = {"zeros_like", "ones_like", "empty_like", "full_like", "rand_like", "randn_like", "randint_like",
          "new_zeros", "new_ones", "new_empty", "new_full", "new_tensor", "size", "dim", "numel", "get_device"}
ROWS = ("bs", "sb", "b", "s")  # axis labels that enumerate frames


class _Lost:
    def __repr__(self):
        return "LOST"


LOST = _Lost()  # computed from patch tokens by an op not followed: where its tokens sit is unknown
_CLEAN = object()  # a rule's answer for an output that holds no patch token (special tokens only)


@dataclass(frozen=True)
class Span:
    """Patch tokens of frame k at ``start + k·period + [0, h·w)`` along ``dim`` (``count`` frames per row).

    ``axes``: a label for every other axis, in order ("bs", "sb", "b", "s", "1", "c"); ``view``: where no
    axis enumerates views, the view of the (first) frame along ``dim``; ``row0``: where rows were cut from the
    one frame axis (a mini-batch), the index its first element has in the full axis."""

    dim: int
    start: int
    period: int
    count: int
    h: int
    w: int
    order: str = "current"  # "input": rows in the order the model was given its views, even while it runs them reordered
    axes: tuple = ()
    view: int | None = None
    row0: int | None = None


@dataclass(frozen=True)
class Grid:
    """A (…, h, w, …) grid of patch tokens at dims ``dim``, ``dim + 1``; ``axes`` / ``view`` / ``row0`` as for ``Span``."""

    dim: int
    h: int
    w: int
    order: str = "current"
    axes: tuple = ()
    view: int | None = None
    row0: int | None = None


def _k(span) -> int:
    return 2 if isinstance(span, Grid) else 1


def start(batch: int | None = None, frames: int | None = None) -> None:
    """Follow ops from now on, for masks of ``batch`` × ``frames`` views."""
    _TLS.on = True
    if batch is not None:
        _TLS.frames = (int(batch), int(frames))
        _TLS.canon = {}  # canonical spellings depend on the frames


def active() -> bool:
    return getattr(_TLS, "on", False)


class paused:
    """``with paused():`` ops run untracked (maskattn's own work between a model's ops, e.g. in a head's pre-hook)."""

    def __enter__(self):
        self.was = active()
        _TLS.on = False

    def __exit__(self, *exc):
        _TLS.on = self.was


def reset() -> None:
    _TLS.table = {}
    _TLS.on = False
    _TLS.frames = None
    _TLS.canon = {}
    _TLS.limit = 4096


def _frames():
    return getattr(_TLS, "frames", None) or (None, None)


def _table() -> dict:
    if not hasattr(_TLS, "table"):
        _TLS.table = {}
    return _TLS.table


def seed(t: torch.Tensor, h: int, w: int, order: str = "bs") -> None:
    """Mark a patch embedding's (rows, C, h, w) output whose rows are frames in batch ``order`` ("bs" or "sb")."""
    if isinstance(t, torch.Tensor) and t.ndim == 4 and tuple(t.shape[2:]) == (h, w):
        _put(t, Grid(2, h, w, axes=(order, "c")))


def _label(a: str, B, S) -> str:
    if a in ("bs", "sb"):
        return "1" if B == 1 and S == 1 else "s" if B == 1 else "b" if S == 1 else a
    return "1" if (a == "b" and B == 1) or (a == "s" and S == 1) else a


def _canon(span):
    """One spelling per meaning: single-element batch / view axes are "1", so equal spans compare equal.

    Remembered per span object until the frames change (most ops hand their input's span on unchanged)."""
    if span is LOST:
        return span
    memo = getattr(_TLS, "canon", None)
    if memo is None:
        memo = _TLS.canon = {}
    hit = memo.get(id(span))
    if hit is not None and hit[0] is span:
        return hit[1]
    out = _spell(span)
    if len(memo) > 8192:
        memo.clear()
    memo[id(span)] = (span, out)  # holds the span, so its id is not reused while remembered
    memo[id(out)] = (out, out)  # a canonical span is its own spelling
    return out


def _spell(span):
    B, S = _frames()
    if B is not None and (B == 1 or S == 1):
        axes = tuple(_label(a, B, S) for a in span.axes)
        if axes != span.axes:
            span = replace(span, axes=axes)
    if isinstance(span, Span) and span.count == 1 and span.period:
        span = replace(span, period=0)  # one frame per row: the period means nothing, and must not tell equal spans apart
    return span


def _put(t, span) -> None:
    span = _canon(span)
    table = _table()
    if len(table) > getattr(_TLS, "limit", 4096):  # drop the entries of tensors already freed
        for key in [k for k, (ref, _) in table.items() if ref() is None]:
            del table[key]
        _TLS.limit = max(4096, 2 * len(table))
    table[id(t)] = (weakref.ref(t), span)


def carry(t: torch.Tensor, span) -> None:
    """Give ``t`` a span known to hold for it (an adapter that knows an op kept the tokens in place)."""
    _put(t, span)


def _entry(t, table=None):
    hit = (table if table is not None else _table()).get(id(t)) if isinstance(t, torch.Tensor) else None
    if hit is None or hit[0]() is not t:
        return None
    return hit[1]


def span_of(t):
    """The ``Span`` / ``Grid`` of ``t``, or None (untracked, or lost)."""
    s = _entry(t)
    return None if s is LOST else s


def lost(t) -> bool:
    """Whether ``t`` was computed from patch tokens by an op maskattn does not follow."""
    return _entry(t) is LOST


def _name(func) -> str:
    return getattr(func, "__name__", "").strip("_").rstrip("_")


def follow(func, args, kwargs, out) -> None:
    """Carry the span of a tracked input of ``func(*args, **kwargs)`` to ``out`` where the op keeps token positions;
    mark ``out`` lost where it was computed from patch tokens otherwise."""
    hits = _hits(_table(), args, kwargs)
    if not hits:
        return
    name = _name(func)
    tracked = [(a, s) for a, s in hits if s is not LOST]
    outs = out if isinstance(out, (tuple, list)) else (out,)
    if name in _FRESH:
        return
    done = False
    if tracked and name not in _REORDER:
        if name in _CAT:
            done = _follow_cat(args, kwargs, out)
        elif name == "stack":
            done = _follow_stack(args, kwargs, out)
        elif name in _PIECES:
            done = bool(args) and args[0] is tracked[0][0] and _follow_pieces(name, args, kwargs, *tracked[0], outs)
        else:  # the tokens of the first tracked input that the op keeps in place (other inputs only add to them)
            for o in outs:
                if not isinstance(o, torch.Tensor):
                    continue
                for a, s in tracked:
                    new = _carry(name, args, kwargs, a, s, o)
                    if new is _CLEAN:
                        done = True
                        break
                    if new is not None:
                        _put(o, new)
                        done = True
                        break
    if not done:
        for o in outs:
            if isinstance(o, torch.Tensor):
                _put(o, LOST)


def _hits(table, args, kwargs) -> list:
    """[(tensor, its entry)] of the tracked tensors among ``args`` and ``kwargs`` (as ``_tensors`` walks them)."""
    hits = []
    if not table:
        return hits
    for group in (args, kwargs.values()):
        for a in group:
            if isinstance(a, torch.Tensor):
                hit = table.get(id(a))
                if hit is not None and hit[0]() is a:
                    hits.append((a, hit[1]))
            elif isinstance(a, (list, tuple)):
                for x in a:
                    if isinstance(x, torch.Tensor):
                        hit = table.get(id(x))
                        if hit is not None and hit[0]() is x:
                            hits.append((x, hit[1]))
    return hits


def _tensors(args, kwargs):
    for a in list(args) + list(kwargs.values()):
        if isinstance(a, torch.Tensor):
            yield a
        elif isinstance(a, (list, tuple)):
            yield from (x for x in a if isinstance(x, torch.Tensor))


def _arg(args, kwargs, i, key, default):
    return args[i] if len(args) > i else kwargs.get(key, default)


# ---- joining ---------------------------------------------------------------------------------
def _follow_cat(args, kwargs, out) -> bool:
    tensors = args[0] if args else kwargs.get("tensors")
    dim = _arg(args, kwargs, 1, "dim", 0)
    if not isinstance(out, torch.Tensor) or not isinstance(tensors, (list, tuple)) or not out.ndim:
        return False
    dim %= out.ndim
    entries = [_entry(t) for t in tensors]
    spans = [e for e in entries if e is not None and e is not LOST]
    if not spans:
        return False
    kinds = {type(s) for s in spans}
    if len(kinds) != 1:
        return False
    first = spans[0]
    axis = _axis_of(first, dim)
    if axis is not None and first.axes[axis] == "c" and len(set(spans)) == 1:
        _put(out, first)  # features joined along a channel axis: the tokens stay where they were
        return True
    if any(e is LOST for e in entries):
        return False  # rows or tokens joined with a piece whose tokens cannot be placed
    if axis is not None and len(spans) == len(tensors):
        return _cat_views(spans, axis, out)
    if isinstance(first, Span) and dim == first.dim:
        return _cat_tokens(tensors, entries, dim, out)
    return False


def _axis_of(span, dim):
    """The index in ``span.axes`` of tensor axis ``dim`` (None: a token axis)."""
    if dim < span.dim:
        return dim
    if dim >= span.dim + _k(span):
        return dim - _k(span)
    return None


def _cat_views(spans, axis, out) -> bool:
    """Per-view tensors joined along a batch axis into view-major rows (s·B + b), or single-view rows into views."""
    B, S = _frames()
    label = spans[0].axes[axis]
    rest = {replace(s, view=None) for s in spans}
    if S is None or spans[0].row0 is not None or len(rest) != 1 or len(spans) != S or [s.view for s in spans] != list(range(S)):
        return False
    if label not in ("b", "1"):
        return False
    new = "sb" if label == "b" else "s"
    axes = spans[0].axes[:axis] + (new,) + spans[0].axes[axis + 1:]
    _put(out, replace(spans[0], axes=axes, view=None))
    return True


def _cat_tokens(tensors, entries, dim, out) -> bool:
    """Pieces of token sequences joined along the token axis: one tracked piece, or consecutive views."""
    pieces, offset = [], 0
    for t, s in zip(tensors, entries):
        if s is not None:
            if not isinstance(s, Span) or s.dim != dim:
                return False
            pieces.append((offset + s.start, s))
        offset += t.shape[dim] if t.ndim else 0
    if len(pieces) == 1:
        _put(out, replace(pieces[0][1], start=pieces[0][0]))
        return True
    ref = replace(pieces[0][1], start=0, period=0, count=1, view=None)
    if any(replace(s, start=0, period=0, count=1, view=None) != ref or s.view is None for _, s in pieces):
        return False
    periods = {s.period for _, s in pieces if s.count > 1}
    P = periods.pop() if len(periods) == 1 else (pieces[1][0] - pieces[0][0] if not periods else None)
    hw = ref.h * ref.w
    if P is None or P < hw:
        return False
    pos0, first = pieces[0]
    total = 0
    for pos, s in pieces:
        if pos != pos0 + total * P or s.view != first.view + total:
            return False
        total += s.count
    _put(out, replace(first, start=pos0, period=P, count=total))
    return True


def _follow_stack(args, kwargs, out) -> bool:
    tensors = args[0] if args else kwargs.get("tensors")
    if not isinstance(out, torch.Tensor) or not isinstance(tensors, (list, tuple)):
        return False
    dim = _arg(args, kwargs, 1, "dim", 0) % out.ndim
    spans = [span_of(t) for t in tensors]
    if any(s is None for s in spans) or len({type(s) for s in spans}) != 1:
        return False
    s0 = spans[0]
    if (dim > s0.dim and dim < s0.dim + _k(s0)) or s0.row0 is not None:
        return False
    axis = dim if dim <= s0.dim else dim - _k(s0)
    shift = 1 if dim <= s0.dim else 0
    if len(set(spans)) == 1:
        label = "c"  # the same frames stacked (layers, copies): a channel-like axis
    else:
        B, S = _frames()
        if len({replace(s, view=None) for s in spans}) != 1 or S is None or len(spans) != S \
                or [s.view for s in spans] != list(range(S)) or any(a in ROWS and "s" in a for a in s0.axes):
            return False
        label = "s"
    axes = s0.axes[:axis] + (label,) + s0.axes[axis:]
    _put(out, replace(s0, dim=s0.dim + shift, axes=axes, view=None if label == "s" else s0.view))
    return True


# ---- cutting ---------------------------------------------------------------------------------
def _follow_pieces(name, args, kwargs, a, s, outs) -> bool:
    if not outs or not all(isinstance(o, torch.Tensor) for o in outs):
        return False
    ndim = a.ndim
    dim = (_arg(args, kwargs, 1, "dim", 0) if name == "unbind" else _arg(args, kwargs, 2, "dim", 0)) % ndim
    drop = name == "unbind"
    sizes = [1 if drop else o.shape[dim] for o in outs]
    if sum(sizes) != a.shape[dim]:
        return False
    axis = _axis_of(s, dim)
    new = []
    if s.row0 is not None and axis is not None and s.axes[axis] != "c":
        return False  # rows already cut: not cut again
    if axis is None:  # cut along the token axis: each piece is a slice
        if not isinstance(s, Span) or drop:
            return False
        off = 0
        for n in sizes:
            new.append(_token_range(s, off, off + n))
            off += n
    else:
        label = s.axes[axis]
        B, S = _frames()
        for i, n in enumerate(sizes):
            if label == "c":
                piece = s
            elif label == "sb" and S is not None and len(sizes) == S and n == B and s.view is None:
                piece = replace(s, axes=s.axes[:axis] + ("b",) + s.axes[axis + 1:], view=i)
            elif label == "s" and n == 1 and s.view is None and S is not None and len(sizes) == S:
                piece = replace(s, axes=s.axes[:axis] + ("1",) + s.axes[axis + 1:], view=i)
            else:
                return False
            if drop:
                piece = replace(piece, axes=piece.axes[:axis] + piece.axes[axis + 1:],
                                dim=piece.dim - (1 if dim < s.dim else 0))
            new.append(piece)
    for o, piece in zip(outs, new):
        if piece is None:
            _put(o, LOST)
        elif piece is not _CLEAN:
            _put(o, piece)
    return True


def _token_range(s: Span, a: int, b: int):
    """The span of tokens [a, b) of ``s``'s token axis: a Span, _CLEAN (no patch token) or None (patches cut)."""
    hw = s.h * s.w
    full = []
    for k in range(s.count):
        p = s.start + k * s.period
        if a <= p and p + hw <= b:
            full.append(k)
        elif p < b and a < p + hw:
            return None  # a frame's patches cut apart
    if not full:
        return _CLEAN
    k0, n = full[0], len(full)
    if n == s.count:
        return replace(s, start=s.start - a)
    if s.view is None:
        return None
    return replace(s, start=s.start + k0 * s.period - a, count=n, view=s.view + k0)


# ---- one op, one input -----------------------------------------------------------------------
def _carry(name, args, kwargs, a: torch.Tensor, s, o: torch.Tensor):
    ins, outs = tuple(a.shape), tuple(o.shape)
    if name == "getitem":
        return _getitem(args, s, ins, outs)
    if name in ("transpose", "swapaxes", "swapdims", "permute", "movedim", "t"):
        return _permute(name, args, kwargs, s, a.ndim, outs)
    if outs == ins:
        return s  # elementwise, norms, dropout, residual sums, attention outputs, dtype/device moves
    last = len(ins) - 1
    if len(outs) == len(ins) and outs[:-1] == ins[:-1] and s.dim + _k(s) - 1 < last and s.axes[-1] == "c":
        return s  # the channel axis changed (linear layers, heads split off the last axis)
    if name in _VIEWS or name in ("contiguous",):
        return _reshape(s, ins, outs)
    return None


def _getitem(args, s, ins, outs):
    idx = args[1] if len(args) > 1 else None
    idx = idx if isinstance(idx, tuple) else (idx,)
    if any(i is None for i in idx) or idx.count(Ellipsis) > 1:
        return None
    if idx.count(Ellipsis) == 1:  # x[..., a:b, :]: expand to one slice per axis
        i = idx.index(Ellipsis)
        idx = idx[:i] + (slice(None),) * (len(ins) - len(idx) + 1) + idx[i + 1:]
    idx = idx + (slice(None),) * (len(ins) - len(idx))
    if len(idx) != len(ins) or any(not isinstance(i, (slice, int)) or isinstance(i, bool) for i in idx):
        return None
    axes, dim, row0, k = [], s.dim, None, _k(s)  # row0: set where rows are cut from the one frame axis
    for d, i in enumerate(idx):
        if s.dim <= d < s.dim + k:
            continue
        label = s.axes[_axis_of(s, d)]
        if isinstance(i, int):
            if label not in ("c", "1"):
                return None  # one row picked: not followed
            if d < s.dim:
                dim -= 1
            continue
        a, b, step = i.indices(ins[d])
        if (a, b, step) != (0, ins[d], 1):
            if step != 1:
                return None  # nothing strided
            frame_axes = [x for x in s.axes if x not in ("c", "1")]
            if label in ROWS and frame_axes == [label] and s.row0 is None and row0 is None and b > a:
                row0 = a  # a mini-batch of rows: row r here is row a + r of the full frame axis
            elif label != "c":
                return None  # channel axes may be sliced (the tokens stay), rows only as one run of one frame axis
        axes.append(label)
    if k == 2:  # a grid: only whole grids are followed
        whole = all(isinstance(i, slice) and i.indices(ins[d]) == (0, ins[d], 1)
                    for d, i in zip(range(s.dim, s.dim + 2), idx[s.dim:s.dim + 2]))
        return replace(s, dim=dim, axes=tuple(axes), row0=s.row0 if row0 is None else row0) if whole else None
    i = idx[s.dim]
    if isinstance(i, int):
        i %= ins[s.dim]
        return _CLEAN if _token_range(s, i, i + 1) is _CLEAN else None
    a, b, step = i.indices(ins[s.dim])
    if step != 1:
        return None
    new = _token_range(s, a, b)
    if new is None or new is _CLEAN:
        return new
    return replace(new, dim=dim, axes=tuple(axes), row0=s.row0 if row0 is None else row0)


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
    k = _k(s)
    if s.dim not in order:
        return None
    new_dim = order.index(s.dim)
    if k == 2 and (new_dim + 1 >= ndim or order[new_dim + 1] != s.dim + 1):
        return None
    axes = tuple(s.axes[_axis_of(s, o)] for o in order if _axis_of(s, o) is not None)
    return replace(s, dim=new_dim, axes=axes)


# ---- reshapes --------------------------------------------------------------------------------
def _atoms(axes, shape):
    """The frame / channel factors of axes with these labels and sizes, size-1 factors dropped; None if inconsistent."""
    B, S = _frames()
    out = []
    for label, n in zip(axes, shape):
        if label == "c":
            if n != 1:
                out.append(("c", n))
            continue
        if label == "1":
            if n != 1:
                return None
            continue
        if B is None:
            return None
        parts = {"b": [("b", B)], "s": [("s", S)], "bs": [("b", B), ("s", S)], "sb": [("s", S), ("b", B)]}[label]
        if math.prod(p for _, p in parts) != n:
            return None
        out += [p for p in parts if p[1] != 1]
    return out


def _group(atoms, sizes):
    """Labels for axes of ``sizes`` made of consecutive ``atoms`` (channel factors may split), or None."""
    atoms, labels, i = list(atoms), [], 0
    for n in sizes:
        got, prod = [], 1
        while prod < n and i < len(atoms):
            kind, size = atoms[i]
            if prod * size > n:
                if kind != "c" or n % prod or size % (n // prod):
                    return None
                part = n // prod
                atoms[i] = ("c", size // part)
                got.append(("c", part))
                prod *= part
                break
            got.append(atoms[i])
            prod *= size
            i += 1
        if prod != n:
            return None
        kinds = "".join(k for k, _ in got)
        if not kinds:
            labels.append("1")
        elif set(kinds) == {"c"}:
            labels.append("c")
        elif kinds in ROWS:
            labels.append(kinds)
        else:
            return None  # frames mixed with channels, or one frame factor twice
    return tuple(labels) if i == len(atoms) else None


def _reshape(s, ins, outs):
    k, d, hw = _k(s), s.dim, s.h * s.w
    if s.row0 is not None:
        return None  # rows cut from the frame axis are not reshaped further
    before, after = _atoms(s.axes[:d], ins[:d]), _atoms(s.axes[d:], ins[d + k:])
    if before is None or after is None:
        return None
    n_in = math.prod(ins[d:d + k])
    rows_in, ch_in = math.prod(ins[:d]), math.prod(ins[d + k:])

    def labelled(d2, k2, lead_atoms):
        lead, trail = _group(lead_atoms, outs[:d2]), _group(after, outs[d2 + k2:])
        return None if lead is None or trail is None else lead + trail

    for d2 in range(len(outs)):
        for k2 in (1, 2):
            if d2 + k2 > len(outs) or math.prod(outs[d2 + k2:]) != ch_in:
                continue
            tok_out, rows_out = outs[d2:d2 + k2], math.prod(outs[:d2])
            if k2 == 2:  # a grid out
                ok = tuple(tok_out) == (s.h, s.w) and rows_out == rows_in and (k == 2 or (
                    s.count == 1 and s.start == 0 and ins[d] == hw))
                axes = labelled(d2, 2, before) if ok else None
                if axes is not None:
                    return Grid(d2, s.h, s.w, s.order, axes, s.view)
                continue
            n_out = tok_out[0]
            if k == 2:
                if n_out == hw and rows_out == rows_in and (axes := labelled(d2, 1, before)) is not None:
                    return Span(d2, 0, 0, 1, s.h, s.w, s.order, axes, s.view)
                continue
            if n_out == n_in and rows_out == rows_in:
                axes = labelled(d2, 1, before)
                if axes is not None:
                    return replace(s, dim=d2, axes=axes)  # rows split or merged among themselves, or channels reshaped
            B, S = _frames()
            if s.count == 1 and n_out > n_in and n_out == n_in * (S or 0) and rows_out * S == rows_in \
                    and before and before[-1] == ("s", S) and s.view is None:
                axes = labelled(d2, 1, before[:-1])  # consecutive frame rows joined into one sequence
                if axes is not None:
                    return replace(s, dim=d2, period=n_in, count=S, axes=axes, view=0)
            if s.count > 1 and s.count == S and s.view == 0 and n_in == s.count * s.period and n_out == s.period \
                    and rows_out == rows_in * s.count:
                axes = labelled(d2, 1, before + [("s", S)])  # a sequence of equal frames split back into frame rows
                if axes is not None:
                    return replace(s, dim=d2, count=1, axes=axes, view=None)
    return None
