"""Exact or refused on the attention patterns research code is written in — no call passes on a guess.

Each pattern is a small model written the way such code is written (nobody here wrote it for maskattn):
heads folded into the batch, queries and keys from different tensors (views in separate tensors, every
frame to a reference frame), frames attended in chunks, tokens moved before attention, hand-written
softmax attention in a class of any name. Each is exact under ``mask_dynamic`` — the static tokens'
outputs are bit-identical when only dynamic pixels change — with its twin (the same run without the
block moves them). Keys that mix patch tokens outside attention, or come from an op maskattn does not
follow, are refused. A property test draws random compositions of these ops: "exact or refused", never
"ran and moved".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn

from maskattn import MaskAttnError, mask_dynamic
from maskattn.errors import LayoutError, UnmaskableAttentionError
from tests.conftest import as_test_layout, perturb, random_masks, token_grid

pytestmark = pytest.mark.exactness

P, C, HEADS = 4, 16, 2


def _case(B=1, S=3, h=3, w=3, seed=0):
    rng = np.random.default_rng(seed)
    images = as_test_layout(torch.from_numpy(rng.random((B, S, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, B, S, h * P, w * P, 0.35)
    masks[:, :, :P, :P] = True  # every frame: one dynamic patch …
    masks[:, :, -P:, -P:] = False  # … and one static one
    return images, masks


class Attention(nn.Module):
    """q from ``x``, k and v from ``ctx`` (self-attention when ``ctx`` is None); ``style`` picks how it is written."""

    def __init__(self, style="sdpa"):
        super().__init__()
        self.q, self.kv, self.proj, self.style = nn.Linear(C, C), nn.Linear(C, 2 * C), nn.Linear(C, C), style

    def forward(self, x, ctx=None):
        ctx = x if ctx is None else ctx
        R, N, _ = x.shape
        M = ctx.shape[1]
        q = self.q(x).reshape(R, N, HEADS, C // HEADS).permute(0, 2, 1, 3)
        k, v = self.kv(ctx).reshape(R, M, 2, HEADS, C // HEADS).permute(2, 0, 3, 1, 4)
        if self.style == "folded":  # the LDM / xformers style: heads folded into the batch, bmm + softmax
            q, k, v = (t.reshape(R * HEADS, -1, C // HEADS) for t in (q, k, v))
            w = torch.bmm(q, k.transpose(1, 2)) * (C // HEADS) ** -0.5
            o = torch.bmm(w.softmax(dim=-1), v).reshape(R, HEADS, N, C // HEADS)
        elif self.style == "folded_sdpa":
            q, k, v = (t.reshape(R * HEADS, -1, C // HEADS) for t in (q, k, v))
            o = F.scaled_dot_product_attention(q, k, v).reshape(R, HEADS, N, C // HEADS)
        elif self.style == "manual":
            o = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(C // HEADS), -1) @ v
        elif self.style.startswith("thresholded"):  # Spann3R's memory read: small weights zeroed, renormalised
            w = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(C // HEADS), -1)
            w[w < 0.1] = 0.5 if self.style == "thresholded, set to 0.5" else 0
            over = -2 if self.style == "thresholded, over queries" else -1
            o = (w / w.sum(dim=over, keepdim=True)) @ v
        else:
            o = F.scaled_dot_product_attention(q, k, v)
        return self.proj(o.transpose(1, 2).reshape(R, N, C))


class Attn(nn.Module):
    """Hand-written attention in a class whose name says nothing: found by what it computes."""

    def __init__(self):
        super().__init__()
        self.qkv = nn.Linear(C, 3 * C)

    def forward(self, x):
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        return torch.einsum("rnm,rmc->rnc", torch.einsum("rnc,rmc->rnm", q, k).mul(C ** -0.5).softmax(-1), v)


class EinsumAttention(Attention):
    """Cross-attention written with einsum and a softmax method, heads kept apart."""

    def forward(self, x, ctx=None):
        ctx = x if ctx is None else ctx
        R, N, _ = x.shape
        q = self.q(x).reshape(R, N, HEADS, C // HEADS)
        k, v = self.kv(ctx).reshape(R, ctx.shape[1], 2, HEADS, C // HEADS).unbind(2)
        w = torch.einsum("rnhc,rmhc->rhnm", q, k).mul((C // HEADS) ** -0.5).softmax(-1)
        return self.proj(torch.einsum("rhnm,rmhc->rnhc", w, v).reshape(R, N, C))


class Frames(nn.Module):
    """Patch embedding, then per-frame tokens (B·S, N, C) through ``body``; returns (B, S, N, C)."""

    def __init__(self, body):
        super().__init__()
        torch.manual_seed(0)
        self.embed, self.body = nn.Conv2d(3, C, P, P), body

    def forward(self, images):
        B, S = images.shape[:2]
        t = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        t = self.body(t, B, S)
        return t.reshape(B, S, -1, C)


class Body(nn.Module):
    def __init__(self, fn, *mods):
        super().__init__()
        self.fn, self.mods = fn, nn.ModuleList(mods)

    def forward(self, t, B, S):
        return self.fn(self.mods, t, B, S)


def _folded(mods, t, B, S):
    t = t + mods[0](t)
    g = t.reshape(B, -1, C)
    return (g + mods[1](g)).reshape(B * S, -1, C)


def _reference(mods, t, B, S):
    """Every frame cross-attends to frame 0 of its batch element (queries and keys from different tensors)."""
    x = t.reshape(B, S, -1, C)
    ref = x[:, 0]
    outs = [x[:, s] + mods[0](x[:, s], ref) for s in range(S)]
    return torch.stack(outs, 1).reshape(B * S, -1, C)


def _chunks(mods, t, B, S):
    """Frames attended two at a time (x.split(2)), no global attention."""
    pieces = []
    for piece in t.split(2):
        joint = piece.reshape(1, -1, C)
        pieces.append((joint + mods[0](joint)).reshape(piece.shape))
    return torch.cat(pieces)


def _hand_written(mods, t, B, S):
    return t + mods[0](t)


def _twice(mods, t, B, S):
    t = t + mods[0](t)
    return t + mods[1](t)


def _pooled(mods, t, B, S):
    """A mean over the patch tokens added to every token before attention (CUT3R's image-level feature)."""
    t = t + t.mean(1, keepdim=True)
    return t + mods[0](t)


PATTERNS = {
    "heads folded, bmm + softmax": lambda: Body(_folded, Attention("folded"), Attention("folded")),
    "heads folded, SDPA": lambda: Body(_folded, Attention("folded_sdpa"), Attention("folded_sdpa")),
    "cross-attention to frame 0": lambda: Body(_reference, Attention("sdpa")),
    "cross-attention to frame 0, manual": lambda: Body(_reference, Attention("manual")),
    "frames in chunks": lambda: Body(_chunks, Attention("sdpa")),
    "hand-written softmax in class Attn": lambda: Body(_hand_written, Attn()),
    "small weights zeroed and renormalised": lambda: Body(_twice, Attention("thresholded"), Attention("thresholded")),
}


def _static(masks):
    return ~token_grid(masks, P).flatten(2)  # (B, S, N)


def _run(model, images, masks, block=True):
    other = perturb(images, masks, 7)
    with torch.no_grad():
        if block:
            with mask_dynamic(model, masks, audit=True) as session:
                a, b = model(images), model(other)
        else:
            session, a, b = None, model(images), model(other)
    static = _static(masks)
    return session, torch.equal(a[static], b[static])


@pytest.mark.parametrize("name", list(PATTERNS))
@pytest.mark.parametrize("B", [1, 2])
def test_each_pattern_is_exact(name, B):
    images, masks = _case(B=B, S=4 if "chunks" in name else 3)
    model = Frames(PATTERNS[name]())
    session, equal = _run(model, images, masks)
    assert equal, session.summary()
    assert session.max_masked_weight() == 0.0
    assert all(r["calls"] > 0 and r["passed"] < r["calls"] for r in session.report())
    assert not _run(model, images, masks, block=False)[1]  # twin: without the block the static tokens move


def test_keys_that_mix_patch_tokens_are_refused_naming_the_op():
    images, masks = _case()
    model = Frames(Body(_pooled, Attention("sdpa")))
    with pytest.raises(LayoutError, match="mean") as caught:
        _run(model, images, masks)
    assert "mixes several patch tokens" in str(caught.value)
    assert "layout=" not in str(caught.value)  # no layout can place a key made of several tokens: none suggested
    assert not _run(model, images, masks, block=False)[1]  # twin: unmasked, the pooled keys carry the dynamic pixels


# ---------------------------------------------------------------- views in separate tensors (CroCo / DUSt3R)
class PairDecoder(nn.Module):
    """Two views encoded as one view-major batch (``torch.cat((img1, img2))``, as DUSt3R does), cut apart, then
    decoded apart: self-attention within a view, cross-attention to the other view."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.embed = nn.Conv2d(3, C, P, P)
        self.self1, self.cross1, self.self2, self.cross2 = (Attention("sdpa") for _ in range(4))

    def forward(self, img1, img2):
        f1, f2 = self.embed(torch.cat((img1, img2))).flatten(2).transpose(1, 2).chunk(2)
        f1, f2 = f1 + self.self1(f1), f2 + self.self2(f2)
        f1, f2 = f1 + self.cross1(f1, f2), f2 + self.cross2(f2, f1)
        return torch.stack((f1, f2), 1)  # (B, 2, N, C)


@pytest.mark.parametrize("style, why", [("thresholded, set to 0.5", "setitem"), ("thresholded, over queries", "div")])
def test_weights_given_a_constant_or_renormalised_over_queries_are_refused(style, why):
    """Twin of "small weights zeroed and renormalised": zeroing weights gives no key weight and a sum over the keys
    is the row's own, so both keep the rows and keys; a nonzero constant could give a masked key weight, and a sum
    over the queries holds the dynamic rows' weights — the next call's keys are refused naming the op."""
    images, masks = _case()
    model = Frames(Body(_twice, Attention(style), Attention(style)))
    with pytest.raises(LayoutError, match=why):
        _run(model, images, masks)


@pytest.mark.parametrize("B", [1, 2])
def test_pair_decoder_masks_each_cross_attention_with_the_other_views_keys(B):
    images, masks = _case(B=B, S=2)
    other = perturb(images, masks, 7)
    model = PairDecoder()
    static = _static(masks)
    with torch.no_grad():
        with mask_dynamic(model, masks, audit=True) as session:
            a = model(images[:, 0], images[:, 1])
            b = model(other[:, 0], other[:, 1])
        c = model(other[:, 0], other[:, 1])
    assert torch.equal(a[static], b[static]) and session.max_masked_weight() == 0.0
    assert not torch.equal(a[static], c[static])  # twin


def test_pair_decoder_with_one_views_mask_on_the_other_moves():
    """Twin of the rule: masking a cross-attention call with the query's view (the old guess) lets the other
    view's dynamic keys in — shown by swapping the two views' masks between the images and the block."""
    images, masks = _case(B=1, S=2)
    other = perturb(images, masks, 7)
    model = PairDecoder()
    static = _static(masks)
    with torch.no_grad(), mask_dynamic(model, masks.flip(1)):
        a = model(images[:, 0], images[:, 1])
        b = model(other[:, 0], other[:, 1])
    assert not torch.equal(a[static], b[static])


class PositionsCast(nn.Module):
    """A fixed positional table cast to the tokens' dtype and device with ``pe.to(x)`` (the tokens only a template)."""

    def __init__(self, N=9):
        super().__init__()
        torch.manual_seed(0)
        self.embed, self.attn = nn.Conv2d(3, C, P, P), Attention("sdpa")
        self.register_buffer("pe", torch.randn(N, C).double())

    def forward(self, images):
        t = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        t = t + self.pe.to(t)
        return (t + self.attn(t)).reshape(*images.shape[:2], *t.shape[1:])


def test_a_table_cast_like_the_tokens_holds_no_patch_token():
    """``pe.to(x)`` takes only x's dtype and device: the table holds no patch token (it was read as lost, and every
    attention after it refused); exact, with the twin."""
    images, masks = _case(B=1, S=2)
    session, same = _run(PositionsCast(), images, masks)
    assert same and session.max_masked_weight() == 0.0
    assert not _run(PositionsCast(), images, masks, block=False)[1]  # twin


class PairWithHeads(PairDecoder):
    """PairDecoder with a DPT-like head per view: a 3×3 convolution over that view's token grid (a head that mixes
    neighbouring tokens, dynamic ones into static ones, outside attention), as DUSt3R's heads read its decoders."""

    def __init__(self, h=3, w=3):
        super().__init__()
        self.h, self.w = h, w
        self.head1, self.head2 = (nn.Conv2d(C, 2, 3, padding=1) for _ in range(2))

    def forward(self, img1, img2):
        f = super().forward(img1, img2)
        B = f.shape[0]
        grid = lambda t: t.transpose(1, 2).reshape(B, C, self.h, self.w)  # noqa: E731
        return torch.stack((self.head1(grid(f[:, 0])), self.head2(grid(f[:, 1]))), 1)  # (B, 2, 2, h, w)


@pytest.mark.parametrize("B", [1, 2])
def test_heads_place_the_tokens_of_views_in_separate_tensors_by_their_origins(B):
    """heads=[...] on heads that read one view each from separate tensors (cut from a view-major batch): each
    dynamic token placed by its origin (view, batch row, patch) and replaced by its frame's static mean, so every
    output is bit-identical when only dynamic pixels change; the twin (heads=False) moves at static tokens."""
    images, masks = _case(B=B, S=2)
    other = perturb(images, masks, 7)
    model = PairWithHeads()
    static = _static(masks).reshape(B, 2, 1, 3, 3).expand(B, 2, 2, 3, 3)
    with torch.no_grad():
        with mask_dynamic(model, masks, heads=["head1", "head2"]) as session:
            a = model(images[:, 0], images[:, 1])
            b = model(other[:, 0], other[:, 1])
        with mask_dynamic(model, masks):
            c = model(images[:, 0], images[:, 1])
            d = model(other[:, 0], other[:, 1])
    assert torch.equal(a, b) and session.stats_heads == {"head1": 2, "head2": 2}
    assert not torch.equal(c[static], d[static])  # twin: the convolution carries dynamic tokens into static ones


def test_heads_accept_a_view_without_dynamic_pixels():
    """A head whose view has no dynamic pixel reads patch tokens that were placed, with nothing to replace: it runs
    (it was refused as 'no patch tokens followed'), exact, and its output equals the one without heads=True."""
    images, masks = _case(B=1, S=2)
    masks[:, 1] = False
    other = perturb(images, masks, 7)
    model = PairWithHeads()
    with torch.no_grad():
        with mask_dynamic(model, masks, heads=["head1", "head2"]) as session:
            a, b = model(images[:, 0], images[:, 1]), model(other[:, 0], other[:, 1])
        with mask_dynamic(model, masks):
            c = model(images[:, 0], images[:, 1])
    assert torch.equal(a, b) and session.stats_heads == {"head1": 2, "head2": 2}
    assert torch.equal(a[:, 1], c[:, 1]) and not torch.equal(a[:, 0], c[:, 0])  # twin: view 0's head input rewritten


def test_heads_that_are_also_given_the_images_run_as_before():
    """A head passed the input images beside the tokens (VGGT's DPT heads take them for their size): the images are
    left as they are (as before origins placed head inputs), the tokens placed and replaced; exact, with the twin."""

    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(C, 2, 3, padding=1)

        def forward(self, grid, images):
            return self.conv(grid)[..., : images.shape[-2] // P, : images.shape[-1] // P]

    class WithImages(PairDecoder):
        def __init__(self):
            super().__init__()
            self.head1 = Head()

        def forward(self, img1, img2):
            f = super().forward(img1, img2)[:, 0]
            return self.head1(f.transpose(1, 2).reshape(f.shape[0], C, 3, 3), img1)

    images, masks = _case(B=1, S=2)
    other = perturb(images, masks, 7)
    model = WithImages()
    with torch.no_grad():
        with mask_dynamic(model, masks, heads=["head1"]):
            a, b = model(images[:, 0], images[:, 1]), model(other[:, 0], other[:, 1])
        with mask_dynamic(model, masks):
            c, d = model(images[:, 0], images[:, 1]), model(other[:, 0], other[:, 1])
    assert torch.equal(a, b) and not torch.equal(c, d)


def test_heads_refuse_a_head_input_that_mixes_patch_tokens():
    class Mixed(PairWithHeads):
        def forward(self, img1, img2):
            f = PairDecoder.forward(self, img1, img2)
            f = f + f.mean(2, keepdim=True)  # every token mixed with all the others before the heads
            B = f.shape[0]
            grid = lambda t: t.transpose(1, 2).reshape(B, C, self.h, self.w)  # noqa: E731
            return torch.stack((self.head1(grid(f[:, 0])), self.head2(grid(f[:, 1]))), 1)

    images, masks = _case(B=1, S=2)
    model = Mixed()
    with torch.no_grad(), pytest.raises(MaskAttnError, match="head1.*mean"):
        with mask_dynamic(model, masks, heads=["head1", "head2"]):
            model(images[:, 0], images[:, 1])


def test_verify_reads_a_cross_attentions_static_rows_from_its_queries():
    """verify compares each attention output at its static query tokens: for a cross-attention those are the
    queries' view's, not its keys' (the other view's), so an exact pair decoder is not reported moved; twin: with
    one cross-attention skipped, verify names it."""
    from maskattn import verify

    images, masks = _case(B=1, S=2)
    masks[0, 1] = False
    masks[0, 1, -P:, :P] = True  # the two views' dynamic tokens differ
    model = PairDecoder()
    run = lambda m, x: m(x[:, 0], x[:, 1])  # noqa: E731
    report = verify(model, images, masks, call=run, seeds=1)
    assert report.attention_exact and report.tokens_exact, str(report)
    skipped = verify(model, images, masks, call=run, seeds=1, skip=["cross1"])
    assert not skipped.exact and not skipped.attention_exact and "cross1" in skipped.summary
    assert skipped.max_weight_on_changed_keys > 0.0  # the independent audit sees the unmasked keys


# ---------------------------------------------------------------- random compositions: exact or refused
OPS = ("frame", "folded", "global", "chunks", "reference", "perm", "mix", "fft", "channels_first")


class Composed(nn.Module):
    def __init__(self, ops, N):
        super().__init__()
        torch.manual_seed(1)
        self.embed, self.ops = nn.Conv2d(3, C, P, P), list(ops) + ["frame"]  # always ends on attention
        styles = {"folded": "folded"}
        self.attn = nn.ModuleList(Attention(styles.get(o, "manual" if i % 2 else "sdpa")) for i, o in enumerate(self.ops))
        self.perm = torch.randperm(N)

    def forward(self, images):
        B, S = images.shape[:2]
        t = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        for op, attn in zip(self.ops, self.attn):
            if op in ("frame", "folded"):
                t = t + attn(t)
            elif op == "global":
                g = t.reshape(B, -1, C)
                t = (g + attn(g)).reshape(t.shape)
            elif op == "chunks":
                t = _chunks([attn], t, B, S)
            elif op == "reference":
                t = _reference([attn], t, B, S)
            elif op == "perm":
                inv = torch.argsort(self.perm)
                t = t[:, self.perm]
                t = (t + attn(t))[:, inv]
            elif op == "mix":
                t = t + t.mean(1, keepdim=True)
            elif op == "fft":
                t = torch.fft.fft(t, dim=-1).real
            elif op == "channels_first":
                t = (t.transpose(1, 2) * 1.5).transpose(1, 2).contiguous()
        return t.reshape(B, S, -1, C)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(st.sampled_from(OPS), min_size=1, max_size=4), B=st.integers(1, 2), seed=st.integers(0, 2 ** 16))
def test_random_compositions_are_exact_or_refused(ops, B, seed):
    images, masks = _case(B=B, S=4, seed=seed)
    model = Composed(ops, N=9)
    try:
        session, equal = _run(model, images, masks)
    except (LayoutError, UnmaskableAttentionError) as refusal:
        assert "mix" in ops or "fft" in ops, (ops, refusal)
        return
    assert equal, (ops, session.summary())
    assert "mix" not in ops and "fft" not in ops  # these must never run: their keys carry dynamic pixels


# ---------------------------------------------------------------- replay: established once per input geometry
def test_a_later_forward_replays_the_established_key_ids_exactly():
    images, masks = _case(B=2)
    model = Frames(PATTERNS["heads folded, bmm + softmax"]())
    other = perturb(images, masks, 7)
    static = _static(masks)
    with torch.no_grad():
        with mask_dynamic(model, masks, replay=False) as followed:
            a = model(images)
        with mask_dynamic(model, masks) as first:
            model(images)  # establishes (or replays a recording an earlier test of this model left)
        with mask_dynamic(model, masks) as session:
            b, c = model(images), model(other)
    assert followed.replayed == 0 and session.replayed == 2
    assert torch.equal(a, b) and torch.equal(b[static], c[static])
    masks2 = masks.clone()
    masks2[:, :, -P:, :P] = True  # the same geometry, other masks: the recorded ids read the new masks
    with torch.no_grad(), mask_dynamic(model, masks2) as again:
        d, e = model(images), model(perturb(images, masks2, 8))
    assert again.replayed == 2 and torch.equal(d[_static(masks2)], e[_static(masks2)])


def test_replay_that_reads_a_wrong_recording_would_move_the_static_tokens():
    """Twin: the recorded ids are what decides a replayed call — shifted by one token, the static tokens move."""
    from maskattn.masking import session as sessions
    images, masks = _case(B=1)
    model = Frames(PATTERNS["frames in chunks"]())
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    for recording in sessions._RECORDINGS[model].values():
        recording.calls[:] = [(n, r, k, None if ids is None else torch.where(ids >= 0, (ids + 1) % ids.max().clamp_min(1), ids))
                              for n, r, k, ids in recording.calls]
    assert not _run(model, images, masks)[1]


class SortedTokens(nn.Module):
    """Tokens reordered by their own norm before attention (token merging, top-k selection): data-dependent."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.embed, self.attn = nn.Conv2d(3, C, P, P), Attention("sdpa")

    def forward(self, images):
        B, S = images.shape[:2]
        t = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        order = t.norm(dim=-1).argsort(dim=1)
        moved = torch.gather(t, 1, order[..., None].expand_as(t))
        inv = order.argsort(dim=1)
        back = torch.gather(moved + self.attn(moved), 1, inv[..., None].expand_as(t))
        return back.reshape(B, S, -1, C)


def test_a_data_dependent_arrangement_is_followed_every_forward_never_replayed():
    """The keys' order depends on their values, so sums run in another order when dynamic pixels change: the
    static outputs agree to rounding (not to the bit), and no masked key gets weight in any forward."""
    images, masks = _case(B=1)
    model, other, static = SortedTokens(), perturb(images, masks, 7), _static(masks)
    with torch.no_grad():
        with mask_dynamic(model, masks, audit=True) as session:
            a, b = model(images), model(other)
        c = model(other)
    assert session.replayed == 0 and session.max_masked_weight() == 0.0
    assert torch.allclose(a[static], b[static], atol=1e-5)
    assert not torch.allclose(a[static], c[static], atol=1e-5)  # twin: without the block they move


class Switch(nn.Module):
    """A Python flag changes which tokens attend: the same input geometry, another path."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.embed, self.attn, self.glob = nn.Conv2d(3, C, P, P), Attention("sdpa"), False

    def forward(self, images):
        B, S = images.shape[:2]
        t = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        if self.glob:
            t = t.reshape(B, -1, C)
        return (t + self.attn(t)).reshape(B, S, -1, C)


def test_a_forward_that_leaves_the_recorded_path_is_refused_with_the_fix():
    images, masks = _case(B=1)
    model = Switch()
    with torch.no_grad(), mask_dynamic(model, masks):
        model(images)
    model.glob = True
    with pytest.raises(LayoutError, match="replay=False"):
        with torch.no_grad(), mask_dynamic(model, masks):
            model(images)
    with torch.no_grad(), mask_dynamic(model, masks, replay=False) as session:
        a, b = model(images), model(perturb(images, masks, 7))
    assert session.replayed == 0 and torch.equal(a[_static(masks)], b[_static(masks)])


# ---------------------------------------------------------------- across forwards: a KV cache
class Streaming(nn.Module):
    """One frame per step; each step's queries attend to every earlier frame's keys, kept in a cache."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.embed, self.attn, self.cache = nn.Conv2d(3, C, P, P), Attention("sdpa"), None

    def step(self, img):
        t = self.embed(img).flatten(2).transpose(1, 2)
        ctx = t if self.cache is None else torch.cat([self.cache, t], 1)
        self.cache = ctx
        return t + self.attn(t, ctx)

    def inference(self, frames):
        self.cache = None
        return torch.stack([self.step(frames[:, s]) for s in range(frames.shape[1])], 1)


def test_one_block_over_a_stream_masks_the_cached_keys_with_their_own_frames():
    images, masks = _case(B=1, S=4)
    model, other, static = Streaming(), perturb(images, masks, 7), _static(masks)
    with torch.no_grad():
        with mask_dynamic(model, masks, images=images, audit=True) as session:
            a = model.inference(images)
        with mask_dynamic(model, masks, images=other):
            b = model.inference(other)
        c = model.inference(other)
    assert torch.equal(a[static], b[static]) and session.max_masked_weight() == 0.0
    assert not torch.equal(a[static], c[static])  # twin: unmasked, the cached dynamic keys reach later frames


def test_a_cache_carried_from_an_earlier_block_is_refused(monkeypatch):
    images, masks = _case(B=1, S=3)
    model = Streaming()

    def per_step_blocks(imgs):
        model.cache, outs = None, []
        for s in range(imgs.shape[1]):
            with torch.no_grad(), mask_dynamic(model, masks[:, s:s + 1], images=imgs[:, s:s + 1]):
                outs.append(model.step(imgs[:, s]))
        return torch.stack(outs, 1)

    with pytest.raises(LayoutError, match="earlier block"):
        per_step_blocks(images)
    from maskattn.masking import origins
    monkeypatch.setattr(origins, "retire", lambda: None)  # twin: forget what earlier blocks held: the cache passes as "none"
    static = _static(masks)
    a, b = per_step_blocks(images), per_step_blocks(perturb(images, masks, 7))
    assert not torch.equal(a[static], b[static])  # … silently wrong: the rule is what stops it


# ---------------------------------------------------------------- the declared path: attention= and register
class Mixer(nn.Module):
    """Attention in a module whose class name says nothing, computed through a helper function."""

    def __init__(self):
        super().__init__()
        self.qkv = nn.Linear(C, 3 * C)

    def forward(self, x):
        return _attend(*self.qkv(x).chunk(3, dim=-1))


def _attend(q, k, v):
    return F.scaled_dot_product_attention(q, k, v)


def test_attention_named_by_pattern_is_a_site_and_a_pattern_naming_nothing_is_refused():
    images, masks = _case(B=1)
    model = Frames(Body(_hand_written, Mixer()))
    with torch.no_grad(), mask_dynamic(model, masks, attention=["body.mods.0"]) as session:
        model(images)
    row = {r["name"]: r for r in session.report()}["body.mods.0"]
    assert row["found"] == "named" and row["calls"] == 1 and row["passed"] == 0
    assert _run(model, images, masks)[1]  # found by behaviour without the pattern: exact all the same
    with pytest.raises(MaskAttnError, match="attention="):
        mask_dynamic(model, masks, attention=["decoder.*"])


def test_a_registered_adapter_is_asked_before_the_built_in_ones():
    from maskattn.masking.adapters import ModelPlan, Site, register, unregister

    class Adapter:
        @staticmethod
        def matches(model):
            return isinstance(model, Frames)

        @staticmethod
        def plan(model):
            return ModelPlan("frames", [Site("body.mods.0", model.body.mods[0], "auto")])

    images, masks = _case(B=1)
    model = Frames(Body(_hand_written, Mixer()))
    register(Adapter)
    try:
        with torch.no_grad(), mask_dynamic(model, masks) as session:
            model(images)
    finally:
        unregister(Adapter)
    assert session.plan.adapter == "frames" and session.report()[0]["calls"] == 1
    with pytest.raises(MaskAttnError, match="matches"):
        register(object())


# ---------------------------------------------------------------- verify cannot vouch for a wrong mask
@pytest.mark.parametrize("style", ["sdpa", "manual", "folded", "einsum"])
def test_verify_audits_against_keys_found_from_the_pixels_not_the_sessions_mask(monkeypatch, style):
    """A session whose masks land on the wrong view (what the query's-view guess did) audits clean against its
    own masks; verify's independent audit — keys that change when only dynamic pixels change — catches it, for SDPA
    and for hand-written attention (``softmax(q @ kᵀ)``, ``bmm`` + softmax, ``einsum``), read at its softmax."""
    from maskattn import verify
    from maskattn.masking.session import MaskSession

    class Pair(nn.Module):
        def __init__(self):
            super().__init__()
            self.dec = PairDecoder()
            for name in ("self1", "cross1", "self2", "cross2"):
                setattr(self.dec, name, EinsumAttention() if style == "einsum" else Attention(style))

        def forward(self, images):
            return self.dec(images[:, 0], images[:, 1])

    images, masks = _case(B=1, S=2)
    model = Pair()
    report = verify(model, images, masks, seeds=1, replay=False)
    assert report.exact and report.max_weight_on_changed_keys == 0.0, str(report)
    true_tokens = MaskSession.tokens_in_input_order
    monkeypatch.setattr(MaskSession, "tokens_in_input_order", lambda self: true_tokens(self).flip(1))  # the wrong view
    wrong = verify(model, images, masks, seeds=1, replay=False)
    assert wrong.max_masked_weight == 0.0  # the session's own audit uses the same wrong masks: clean
    assert wrong.max_weight_on_changed_keys > 0.0 and not wrong.attention_exact and not wrong.exact


def test_one_block_over_several_streams_names_each_streams_frames():
    """``session.give_frames(frames)`` (what ``verify(..., images=)`` calls before each run of a loop): one block over
    two streams, each run's rows matched to its own frames — exact, with the twin: the second stream under the first
    stream's frames is refused (its rows hold no named frame), not masked on a guess."""
    images, masks = _case(B=1, S=4)
    model, other, static = Streaming(), perturb(images, masks, 7), _static(masks)
    with torch.no_grad():
        with mask_dynamic(model, masks, images=images, audit=True) as session:
            a = model.inference(images)
            session.give_frames(other)
            b = model.inference(other)
        with pytest.raises(LayoutError, match="holds no input frame"), mask_dynamic(model, masks, images=images):
            model.inference(images)
            model.inference(other)
    assert torch.equal(a[static], b[static]) and session.max_masked_weight() == 0.0
    with pytest.raises(MaskAttnError, match="images="), mask_dynamic(model, masks) as bad:
        bad.give_frames(images[:, :2])
