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

A head input that holds patch tokens maskattn cannot place is refused (``MaskAttnError`` naming the
head), never left as it was. ``heads=False`` (the default) is the paper's method.
"""

from __future__ import annotations

import math

import torch

from maskattn.errors import MaskAttnError
from maskattn.masking import provenance


def neutralise(session, name: str, args, kwargs):
    """(args, kwargs) with every followed patch-token tensor's dynamic tokens replaced; raises if none was found."""
    count = [0]

    def walk(x, view=None, depth=0):
        if isinstance(x, torch.Tensor):
            span = provenance.span_of(x)
            if span is None:
                return x
            out = _replace(session, name, x, span, view)
            count[0] += 1
            provenance.carry(out, span)
            return out
        if depth < 3 and isinstance(x, (list, tuple)):
            per_view = len(x) == session.frames and session.frames > 1
            items = [walk(y, i if per_view else view, depth + 1) for i, y in enumerate(x)]
            return type(x)(items) if isinstance(x, tuple) else items
        if depth < 3 and isinstance(x, dict):
            return {k: walk(v, view, depth + 1) for k, v in x.items()}
        return x

    new_args = tuple(walk(a) for a in args)
    new_kwargs = {k: walk(v) for k, v in kwargs.items()}
    if count[0] == 0:
        raise MaskAttnError(
            f"heads=True: patch tokens that maskattn can follow from the patch embedding among the inputs of head {name}",
            got="none (its inputs were computed in a way maskattn does not follow, or it reads no patch token)",
            fix="leave heads=False for this model, or pass heads=[...] naming the modules that take the patch tokens")
    session.stats_heads[name] = session.stats_heads.get(name, 0) + count[0]
    return new_args, new_kwargs


def _replace(session, name, t: torch.Tensor, span, view) -> torch.Tensor:
    tokens = session.tokens_in_input_order() if span.order == "input" else session.tokens
    B, S, hw = tokens.shape
    if isinstance(span, provenance.Grid):
        d = span.dim
        lead, trail = t.shape[:d], t.shape[d + 2:]
        if trail:  # (rows…, h, w, C…): tokens first, channels after
            flat = t.flatten(d, d + 1)
            return _replace(session, name, flat, provenance.Span(d, 0, 0, 1, span.h, span.w, span.order), view).reshape(t.shape)
        # (rows, C…, h, w): channels before the grid
        rows = lead[0]
        x = t.reshape(rows, math.prod(lead[1:]), hw).transpose(1, 2)  # (rows, hw, C)
        y = _mean_fill(x, _dynamic(tokens, name, rows, view))
        return y.transpose(1, 2).reshape(t.shape)
    if span.count != 1:  # a global sequence (B, …, S frames …, C)
        rows = math.prod(t.shape[:span.dim])
        if rows != B or span.count != S:
            raise _cannot(name, t, span)
        out = t.reshape(rows, t.shape[span.dim], -1).clone()
        for s in range(S):
            a = span.start + s * span.period
            out[:, a:a + hw] = _mean_fill(out[:, a:a + hw], tokens[:, s])
        return out.reshape(t.shape)
    rows = math.prod(t.shape[:span.dim])
    x = t.reshape(rows, t.shape[span.dim], -1)
    out = x.clone()
    a = span.start
    out[:, a:a + hw] = _mean_fill(x[:, a:a + hw], _dynamic(tokens, name, rows, view))
    return out.reshape(t.shape)


def _dynamic(tokens, name, rows, view) -> torch.Tensor:
    B, S, hw = tokens.shape
    if rows == B * S:
        return tokens.reshape(B * S, hw)
    if view is not None and rows == B:
        return tokens[:, view]
    raise MaskAttnError(f"heads=True: the head {name}'s patch tokens in rows of B·S = {B * S} frames (or B = {B} per view)",
                        got=f"{rows} rows", fix="leave heads=False for this model, or report it")


def _cannot(name, t, span):
    return MaskAttnError(f"heads=True: the patch tokens of head {name}'s input placed on the masks",
                         got=f"shape {tuple(t.shape)} with tokens {span}", fix="leave heads=False for this model")


def _mean_fill(x: torch.Tensor, dyn: torch.Tensor) -> torch.Tensor:
    """x (rows, hw, C); dyn (rows, hw) bool → dynamic rows replaced by the mean of the static ones (0 if none)."""
    dyn = dyn.to(x.device)
    static = (~dyn).to(torch.float32).unsqueeze(-1)
    n = static.sum(1, keepdim=True)
    mean = (x.float() * static).sum(1, keepdim=True) / n.clamp_min(1)
    mean = torch.where(n > 0, mean, torch.zeros_like(mean)).to(x.dtype)
    return torch.where(dyn.unsqueeze(-1), mean.expand_as(x), x)
