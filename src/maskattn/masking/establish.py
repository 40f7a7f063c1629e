"""Where the patch tokens sit in a call to an attention module no adapter described: proven on the call, or refused.

The layout comes from the span ``provenance`` followed from the patch embedding to one of the module's
inputs; where no token sits beside the patches there is nothing to place; a call that holds no frame
of patch keys (while the patch embedding proved the grid) passes through; anything else raises
``LayoutError`` with the candidates and the ``layout=`` fix.
"""

from __future__ import annotations

from maskattn.errors import LayoutError
from maskattn.masking import provenance
from maskattn.masking.layout import SpanLayout, TokenLayout

MAX_SPECIAL_TOKENS = 64  # per frame; more "special tokens" than this means the call is not what it seems
PASS = "pass"  # a call with no patch keys: nothing to mask


def establish(session, site, rows: int, n_keys: int, record):
    """The layout of a call to an attention module no adapter described: proven on this call, or refused."""
    B, S, hw = session.tokens.shape
    frame, glob = rows == B * S, rows == B
    for t in (record.inputs if record else []):
        span = provenance.span_of(t)
        if not isinstance(span, provenance.Span) or (span.h * span.w) != hw:
            continue
        if span.dim == 1 and tuple(t.shape[:2]) == (rows, n_keys) or span.dim == 0 and tuple(t.shape[:2]) == (n_keys, rows):
            lay = _layout_from_span(span, rows, n_keys, B, S, hw)
            if lay is not None:
                return lay
    if frame and n_keys == hw or glob and n_keys == S * hw:
        return TokenLayout()  # no token beside the patches: nothing to place
    if (frame and n_keys < hw) or (glob and not frame and n_keys < S * hw) or not (frame or glob):
        if session._require_consumer:
            return PASS  # the grid is proven by the patch embedding: this call holds no frame of patches
    extra = n_keys - (hw if frame else S * hw)
    cands = [TokenLayout(prefix=extra), TokenLayout(suffix=extra)] if frame else \
            [TokenLayout(prefix=p, global_end=extra - S * p) for p in range(0, extra // S + 1)][:4]
    raise LayoutError(
        f"{site.name}: where the image-patch tokens sit among this call's keys, established by following them "
        "from the patch embedding",
        got=f"{rows} rows × {n_keys} keys = {'one frame' if frame else f'{S} frames'} of {hw} patches + {extra} other "
            f"tokens, and the patch tokens could not be followed to this call; candidates: " + ", ".join(map(str, cands)),
        fix="pass layout=TokenLayout(...) (or {module pattern: TokenLayout}) naming where the special tokens sit")


def _rows_label(span):
    """The label of the rows axis of a (rows, N, …) or (N, rows, …) span."""
    return span.axes[0] if span.axes else None


def _layout_from_span(span, rows, n_keys, B, S, hw):
    label = _rows_label(span)
    if span.count == 1 and rows == B * S:
        suffix = n_keys - span.start - hw
        if suffix < 0 or span.start + suffix > MAX_SPECIAL_TOKENS:
            return None
        if label not in ("bs", "sb", "s", "b", "1"):
            return None  # rows that are not the B·S frames (one view's rows, channels)
        return TokenLayout(prefix=span.start, suffix=suffix, batch_order="sb" if label == "sb" else "bs")
    if span.count == S and rows == B and span.view == 0 and label in ("b", "1"):
        if span.start + S * span.period > n_keys + (span.period - hw) or span.period - hw > MAX_SPECIAL_TOKENS:
            return None
        return SpanLayout(start=span.start, period=span.period)
    return None
