"""``heads=True``: before a prediction head reads patch tokens, dynamic tokens are replaced by a value of static content only.

Attention masking keeps every static and special token free of dynamic content, but a head that
pools all patch tokens (π³'s and MapAnything's pose heads) or convolves across them (DPT heads) still
mixes the dynamic tokens' features into static outputs. With ``heads=True`` a forward pre-hook on each
head the adapter names (or each module matching ``heads=[pattern, …]``) rewrites every input in which
the patch tokens can be followed from the patch embedding (``provenance``): each dynamic patch token
becomes **the mean of the static patch tokens of the same frame in that tensor** (per channel; zero
where a frame has no static token). Why that value: it depends on static content only, it is the
value a plain average over the frame's tokens then returns (so a global average pool equals the
static-only average), and it is a feature the head has seen, unlike zeros. Every output of such a
head — poses, and per-pixel outputs everywhere — is then a function of static content only.

Inputs are walked through lists, tuples, dicts and dataclasses (UniCeption's ``PredictionHeadLayeredInput``
holding MapAnything's four view-major feature grids). Which frame each row of a tensor holds is read from
its span (``provenance``: the axis labels and view index proven along the way), never from its shape
or its position in a list. A head input computed from patch tokens in a way maskattn does not follow
(``provenance.lost``), or a head with no followed input at all, is refused (``MaskAttnError`` naming
the head and the input), never left as it was. ``heads=False`` (the default) is the paper's method.
"""

from __future__ import annotations

import dataclasses
import weakref

import torch

from maskattn.errors import MaskAttnError
from maskattn.masking import origins, provenance


def neutralise(session, name: str, args, kwargs):
    """(args, kwargs) with every followed patch-token tensor's dynamic tokens replaced; raises if one cannot be.

    Example::

        >>> import torch
        >>> from maskattn import mask_dynamic
        >>> from maskattn.testing import TinyReconstructor
        >>> model = TinyReconstructor(pose_head="pooled")
        >>> masks = torch.zeros(1, 2, 28, 28, dtype=torch.bool); masks[0, 0, :14] = True
        >>> with torch.no_grad(), mask_dynamic(model, masks, heads=True) as session:
        ...     _ = model(torch.rand(1, 2, 3, 28, 28))
        >>> sorted(session.stats_heads)                   # heads whose inputs were rewritten (tensors per forward)
        ['depth_head', 'pose_head']
    """
    count, lost = [0], []

    def walk(x, path, depth):
        if isinstance(x, torch.Tensor):
            span = provenance.span_of(x)
            if span is None:  # no span (or one lost on the way): the origin maps (``origins``) place the tokens
                out, placed = _by_origins(session, name, path, x, lost)
                if not placed and provenance.lost(x) and path not in lost:
                    lost.append(path)
                count[0] += placed
                return out
            out = _reused(session, x, span)
            if out is None:
                out = _replace(session, name, path, x, span)
                provenance.carry(out, span)
                _remember(session, x, span, out)
            count[0] += 1
            return out
        if depth > 8 and (isinstance(x, (list, tuple, dict)) or dataclasses.is_dataclass(x)):
            raise MaskAttnError(f"heads=True: the inputs of head {name} nested at most 8 containers deep",
                                got=f"{path} deeper", fix="leave heads=False for this model, or report it")
        if isinstance(x, (list, tuple)):
            items = [walk(y, f"{path}[{i}]", depth + 1) for i, y in enumerate(x)]
            if all(a is b for a, b in zip(items, x)):
                return x
            if isinstance(x, list):
                return items
            return type(x)(*items) if hasattr(x, "_fields") else type(x)(items)
        if isinstance(x, dict):
            items = {k: walk(v, f"{path}[{k!r}]", depth + 1) for k, v in x.items()}
            return x if all(items[k] is x[k] for k in x) else type(x)(items) if type(x) is not dict else items
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            changed = {}
            for f in dataclasses.fields(x):
                value = getattr(x, f.name, None)
                new = walk(value, f"{path}.{f.name}", depth + 1)
                if new is not value:
                    changed[f.name] = new
            if not changed:
                return x
            try:
                return dataclasses.replace(x, **changed)
            except (TypeError, ValueError) as err:
                raise MaskAttnError(f"heads=True: the input {path} of head {name} rebuilt with its patch tokens replaced",
                                    got=f"{type(x).__name__} refuses dataclasses.replace ({err})",
                                    fix="leave heads=False for this model, or report it") from None
        if hasattr(x, "__dict__") and not isinstance(x, (torch.nn.Module, type)) and not callable(x):
            for k, v in vars(x).items():
                if isinstance(v, torch.Tensor) and (provenance.span_of(v) is not None or provenance.lost(v)):
                    raise MaskAttnError(f"heads=True: patch tokens of head {name}'s inputs in lists, tuples, dicts or dataclasses",
                                        got=f"{path}.{k} inside a {type(x).__name__}, which maskattn cannot rebuild",
                                        fix="leave heads=False for this model, or report it")
        return x

    with provenance.paused():  # the replacement's own ops are not the model's: nothing to follow in them
        new_args = tuple(walk(a, f"input {i}", 0) for i, a in enumerate(args))
        new_kwargs = {k: walk(v, k, 0) for k, v in kwargs.items()}
    if lost:
        raise MaskAttnError(
            f"heads=True: every input of head {name} that was computed from patch tokens followed from the patch embedding",
            got=f"{', '.join(lost[:4])} computed from them by an op maskattn does not follow (where its dynamic tokens "
                "sit is unknown, so they would reach the head)",
            fix="leave heads=False for this model, or report the model (maskattn.masking.provenance needs a rule)")
    if count[0] == 0:
        raise MaskAttnError(
            f"heads=True: patch tokens that maskattn can follow from the patch embedding among the inputs of head {name}",
            got="none (its inputs were computed in a way maskattn does not follow, or it reads no patch token)",
            fix="leave heads=False for this model, or pass heads=[...] naming the modules that take the patch tokens")
    session.stats_heads[name] = session.stats_heads.get(name, 0) + count[0]
    return new_args, new_kwargs


def _reused(session, t: torch.Tensor, span):
    """The replacement already made of ``t`` in this forward (several heads read the same block outputs, as VGGT's
    depth, point and camera heads do), or None. Reused only while neither ``t`` nor the replacement has been
    written to since (same object, same version counter), so a head that edits its input in place gets a fresh one."""
    hit = getattr(session._tls, "replaced", {}).get(id(t))
    if hit is None:
        return None
    ref, version, same_span, out, out_version = hit
    if ref() is t and t._version == version and same_span == span and out._version == out_version:
        return out
    return None


def _remember(session, t: torch.Tensor, span, out: torch.Tensor) -> None:
    replaced = getattr(session._tls, "replaced", None)
    if replaced is not None:
        replaced[id(t)] = (weakref.ref(t), t._version, span, out, out._version)


def _replace(session, name, path, t: torch.Tensor, span) -> torch.Tensor:
    """``t`` with each dynamic patch token replaced by the mean of its frame's static patch tokens, per channel."""
    tokens = session.tokens_on(t.device, input_order=span.order == "input")
    B, S, hw = tokens.shape
    k = 2 if isinstance(span, provenance.Grid) else 1
    d = span.dim
    if k == 2:  # lay the grid out as one token axis
        flat = t.flatten(d, d + 1)
        sub = provenance.Span(d, 0, 0, 1, span.h, span.w, span.order, span.axes, span.view, span.row0)
        return _replace(session, name, path, flat, sub).reshape(t.shape)
    b_idx, s_idx = _frame_index(session, name, path, t, span, tokens.device)
    out = t.clone()
    for f in range(span.count):
        a = span.start + f * span.period
        frame = s_idx + f if s_idx is not None else None
        dyn = tokens[b_idx, frame if frame is not None else span.view + f]  # (rows…, hw) broadcast over t's other axes
        dyn = _place(dyn, t.ndim, d)
        _mean_fill(out.narrow(d, a, hw), dyn, d)  # ``out`` is a copy of ``t``: its dynamic tokens rewritten in place
    return out


def _frame_index(session, name, path, t, span, device=None):
    """Index tensors (b, s) on ``device`` (the token masks'), broadcastable over ``t``'s non-token axes, of the frame
    each row holds (s None: ``span.view``). Made where they index: host index tensors into a device mask are an
    upload per head input per forward."""
    B, S, hw = session.tokens.shape
    others = [i for i in range(t.ndim) if i != span.dim]
    shape = [t.shape[i] for i in others]
    b = s = None
    for j, (label, n) in enumerate(zip(span.axes, shape)):
        if label == "c":
            continue
        view = [1] * len(shape)
        view[j] = n
        r0 = span.row0 if label in provenance.ROWS and span.row0 is not None else 0  # rows cut from this axis
        r = torch.arange(n, device=device).view(view) + r0
        full = {"b": B, "s": S, "bs": B * S, "sb": B * S, "1": 1}.get(label)
        fits = n == full if span.row0 is None or label == "1" else 0 < n and r0 + n <= full
        if not fits or (label in ("b", "bs", "sb") and b is not None) or (label in ("s", "bs", "sb") and s is not None):
            raise _cannot(name, path, t, span)
        if label == "b":
            b = r
        elif label == "s":
            s = r
        elif label == "bs":
            b, s = r // S, r % S
        elif label == "sb":
            s, b = r // B, r % B
    if b is None:
        if B != 1:
            raise _cannot(name, path, t, span)
        b = torch.zeros([1] * len(shape), dtype=torch.long, device=device)
    if s is None:
        if span.view is None and S != 1:
            raise _cannot(name, path, t, span)
        if span.view is None:
            s = torch.zeros([1] * len(shape), dtype=torch.long, device=device)
    elif span.count != 1:
        raise _cannot(name, path, t, span)
    if s is None and span.view is not None and span.view + span.count > S:
        raise _cannot(name, path, t, span)
    return b, s


def _place(dyn, ndim, d):
    """(others…, hw) → the token axis moved to ``d`` among ``ndim`` axes."""
    return dyn.movedim(-1, d) if dyn.ndim == ndim else dyn


def _cannot(name, path, t, span):
    return MaskAttnError(f"heads=True: the patch tokens of head {name}'s input {path} placed on the masks' frames",
                         got=f"shape {tuple(t.shape)} with tokens {span}", fix="leave heads=False for this model, or report it")


def _mean_fill(x: torch.Tensor, dyn: torch.Tensor, d: int) -> torch.Tensor:
    """x with token axis ``d``; dyn bool broadcastable to x → x's dynamic tokens replaced, in place, by the mean of
    the static ones along ``d`` (0 where a frame has none); returns x. Dynamic values never enter the sum
    (``where``, not a product), so the mean is bit-identical whatever they are."""
    static = ~dyn
    n = static.sum(d, keepdim=True)
    total = torch.where(static, x.float(), torch.zeros((), dtype=torch.float32, device=x.device)).sum(d, keepdim=True)
    mean = torch.where(n > 0, total / n.clamp_min(1), torch.zeros((), dtype=torch.float32, device=x.device)).to(x.dtype)
    if torch.is_grad_enabled() and x.requires_grad:  # out= takes no gradient: the same values through a copy
        return x.copy_(torch.where(dyn, mean, x))
    return torch.where(dyn, mean, x, out=x)  # elementwise onto itself: no full-size temporary, no second copy


def _by_origins(session, name, path, t: torch.Tensor, lost: list) -> tuple[torch.Tensor, bool]:
    """(``t`` with each dynamic patch token replaced by the mean of the static patch tokens of its frame in ``t``
    (per channel), whether ``t`` holds patch tokens placed), the tokens placed by their origin maps
    (``maskattn.masking.origins``: the same maps that give every attention call its key mask); ``t`` itself when
    it holds no patch token, or no dynamic one (a view without dynamic pixels). An input whose tokens mix
    several patch tokens or were computed by an op not followed is added to ``lost`` (the head is refused).

    The token axes are those along which the origin map varies; every other axis is a channel. A token id is
    (b·S + s)·h·w + p of an input frame, so its frame is id // (h·w) and the mask ``tokens_in_input_order()``."""
    o = origins.of(t)
    if o is None:
        return t, False
    if o.lost and (o.why or "").startswith("the input images"):
        return t, False  # the images themselves (VGGT's DPT heads take them for their size): as without origins
    if o.lost:
        lost.append(f"{path} ({o.why or 'an op maskattn does not follow'})")
        return t, False
    if len(o.parts) != 1:
        lost.append(f"{path} (attention logits, not tokens)")
        return t, False
    ids = o.parts[0]
    if bool((ids == origins.MIXED).any()):
        lost.append(f"{path} ({o.why or 'an op maskattn does not follow'})")
        return t, False
    if bool((ids == origins.NONE).all()):
        return t, False
    ids = ids.view((1,) * (t.ndim - ids.ndim) + tuple(ids.shape)) if ids.ndim < t.ndim else ids
    token_axes = [d for d in range(t.ndim) if ids.shape[d] > 1]
    if any(ids.shape[d] not in (1, t.shape[d]) for d in range(t.ndim)):
        lost.append(f"{path} (an origin map of shape {tuple(ids.shape)} for a tensor {tuple(t.shape)})")
        return t, False
    channel_axes = [d for d in range(t.ndim) if d not in token_axes]
    order = token_axes + channel_axes
    x = t.permute(order)
    n_tok = 1
    for d in token_axes:
        n_tok *= t.shape[d]
    flat_ids = ids.permute(order).reshape(-1)[:n_tok] if not channel_axes else \
        ids.permute(order).reshape(n_tok, -1)[:, 0]
    dyn_all = session.tokens_in_input_order().reshape(-1).cpu()
    hw = session.tokens.shape[-1]
    if int(flat_ids.max()) >= dyn_all.numel():
        lost.append(f"{path} (a token id {int(flat_ids.max())} outside the block's {dyn_all.numel()} patch tokens)")
        return t, False
    patch = flat_ids >= 0
    dyn = torch.zeros(n_tok, dtype=torch.bool)
    dyn[patch] = dyn_all[flat_ids[patch].long()]
    if not bool(dyn.any()):
        return t, True  # placed: no dynamic token to replace
    frame = torch.where(patch, flat_ids // hw, torch.full_like(flat_ids, -1))
    rows = x.reshape(n_tok, -1).clone()  # (tokens, channels): a copy, its dynamic rows rewritten
    device = rows.device
    for f in torch.unique(frame[dyn]).tolist():
        static = ((frame == f) & ~dyn).to(device)
        here = ((frame == f) & dyn).to(device)
        n = int(static.sum())
        if n:  # the static tokens of frame f, gathered in their order: a sum of static content only
            mean = (rows[static].float().sum(0) / n).to(rows.dtype)
        else:
            mean = torch.zeros(rows.shape[1], dtype=rows.dtype, device=device)
        rows[here] = mean
    out = rows.reshape(x.shape).permute([order.index(d) for d in range(t.ndim)]).contiguous()
    origins.put(out, o)
    return out, True
