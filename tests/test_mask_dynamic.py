"""The core guarantees of mask_dynamic on the stand-in, each with a twin that shows the check can fail.

(a) every masked key gets weight exactly 0.0 in every masked call — checked by an independent spy
    that sees the final SDPA / softmax calls and recomputes the weights;
(b) static patch tokens, special tokens, pose, latents and depth at static pixels are bit-identical when
    the masked pixels change — and the same change moves them without the mask;
(c) an all-False mask changes nothing; (d) bad input raises MaskAttnError;
(e) an exception inside the block leaves no hook or mode; (f) nesting and threads are isolated;
(g) the fully-masked-frame policy never yields NaN.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError, TokenLayout, mask_dynamic
from maskattn.errors import LayoutError, UnmaskableAttentionError
from maskattn.masking import state
from maskattn.testing import TinyReconstructor
from tests.conftest import (WeightSpy, as_test_layout, mode_stack_empty, no_hooks_left, oracle_key_mask, perturb, random_masks,
                            token_grid)

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

P = 8
configs = st.fixed_dictionaries({
    "special": st.sampled_from(["prefix", "suffix"]),
    "n_special": st.sampled_from([1, 5]),
    "global_tokens": st.integers(0, 2),
    "cross_attention": st.booleans(),
    "attention": st.sampled_from(["sdpa", "manual"]),
    "seed": st.integers(0, 3),
})
shapes = st.tuples(st.integers(1, 2), st.integers(1, 4), st.integers(1, 4), st.integers(1, 4))  # B, S, h, w


def build(cfg):
    return TinyReconstructor(patch_size=P, dim=32, heads=2, depth=2, **cfg)


def expected_key_mask(model, tok: torch.Tensor, rows: int, n_keys: int) -> torch.Tensor:
    """The oracle: which keys of a call are dynamic patches, from the stand-in's own configuration."""
    k, g = model.n_special, model.n_global_tokens
    side = {"prefix": k} if model.special == "prefix" else {"suffix": k}
    T = k + tok[0, 0].numel()
    B, S = tok.shape[:2]
    return oracle_key_mask(tok, rows, n_keys, global_end=g if n_keys == S * T + g and rows == B else 0, **side)


def Spy(model, tok):
    return WeightSpy(lambda rows, n: expected_key_mask(model, tok, rows, n))


def _case(cfg, shape, seed, density=0.3):
    B, S, h, w = shape
    rng = np.random.default_rng(seed)
    model = build(cfg)
    images = as_test_layout(torch.from_numpy(rng.random((B, S, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, B, S, h * P, w * P, density)
    return model, images, masks


# ---------------------------------------------------------------- (a) zero weight on masked keys
@given(configs, shapes, st.integers(0, 2**31 - 1))
def test_masked_keys_get_exactly_zero_weight(cfg, shape, seed):
    model, images, masks = _case(cfg, shape, seed)
    tok = token_grid(masks, P)
    with Spy(model, tok) as spy, mask_dynamic(model, masks, full_frame="unmask") as session:
        model(images)
    unmasked_rows = sum(r["unmasked_full_rows"] for r in session.report())
    assert spy.calls == len(session.sites)
    if unmasked_rows == 0:
        assert all(m == 0.0 for m in spy.max_on_dynamic)


def test_zero_weight_check_can_fail():
    model, images, masks = _case({"attention": "manual"}, (1, 3, 3, 3), seed=1, density=1.0)
    masks[:, :, :P, :P] = True
    with Spy(model, token_grid(masks, P)) as spy:
        model(images)  # no mask_dynamic: dynamic keys get real weight
    assert max(spy.max_on_dynamic) > 0.0


def test_audit_reports_zero_masked_weight():
    model, images, masks = _case({}, (1, 3, 3, 3), seed=2, density=1.0)
    masks[:, :, :P, :P] = True
    with mask_dynamic(model, masks, audit=True) as session:
        model(images)
    assert session.max_masked_weight() == 0.0


# ---------------------------------------------------------------- (b) static outputs bit-identical
def _static_outputs(out, tok, P):
    static_tok = ~tok  # (B, S, h, w)
    static_px = static_tok.repeat_interleave(P, 2).repeat_interleave(P, 3)
    parts = {"patch_tokens": out["patch_tokens"][static_tok], "special_tokens": out["special_tokens"],
             "pose": out["pose"], "depth": out["depth"][static_px]}
    if "latent_tokens" in out:
        parts["latent_tokens"] = out["latent_tokens"]
    return parts


@given(configs, shapes, st.integers(0, 2**31 - 1))
def test_static_outputs_bit_identical_when_masked_pixels_change(cfg, shape, seed):
    model, images, masks = _case(cfg, shape, seed)
    tok = token_grid(masks, P)
    other = perturb(images, masks, seed + 1)
    with mask_dynamic(model, masks) as session:
        a, b = model(images), model(other)
    if any(r["unmasked_full_rows"] for r in session.report()):
        return  # a fully dynamic frame is documented to be left unmasked in its frame layers
    for name, value in _static_outputs(a, tok, P).items():
        assert torch.equal(value, _static_outputs(b, tok, P)[name]), name


@pytest.mark.parametrize("cfg", [{}, {"special": "suffix", "global_tokens": 1, "attention": "manual"}])
def test_static_output_check_can_fail(cfg):
    model, images, masks = _case(cfg, (1, 3, 3, 3), seed=3)
    masks[:] = False
    masks[:, 1, :P, :P] = True  # one dynamic patch in frame 1
    tok = token_grid(masks, P)
    other = perturb(images, masks, 4)
    a, b = model(images), model(other)  # the same change, without the mask
    changed = [n for n, v in _static_outputs(a, tok, P).items() if not torch.equal(v, _static_outputs(b, tok, P)[n])]
    assert {"patch_tokens", "special_tokens", "pose"} <= set(changed)


# ---------------------------------------------------------------- (c) all-False mask is a no-op
@given(configs, shapes, st.integers(0, 2**31 - 1))
def test_all_false_mask_is_bit_identical_to_unmasked(cfg, shape, seed):
    model, images, _ = _case(cfg, shape, seed)
    B, S, _, H, W = images.shape
    ref = model(images)
    with mask_dynamic(model, torch.zeros(B, S, H, W, dtype=torch.bool)):
        out = model(images)
    assert all(torch.equal(ref[k], out[k]) for k in ref)


# ---------------------------------------------------------------- (d) bad input
@pytest.mark.parametrize("masks, match", [
    (torch.zeros(1, 3, 16, 16, dtype=torch.bool), "3 frames"),          # model gets 2 frames
    (torch.zeros(1, 2, 16, 24, dtype=torch.bool), "16, 24"),            # wrong W
    (torch.zeros(1, 2, 15, 16, dtype=torch.bool), "multiples"),         # H not a multiple of P
    (torch.full((1, 2, 16, 16), float("nan")), "NaN"),
    (torch.full((1, 2, 16, 16), 3), "0/1 or 0/255"),
    (torch.zeros(16, 16, dtype=torch.bool), r"\(S, H, W\) or \(B, S, H, W\)"),
    (torch.zeros(1, 1, 2, 16, 16, dtype=torch.bool), r"\(S, H, W\) or \(B, S, H, W\)"),
])
def test_bad_masks_raise(masks, match):
    model = build({})
    with pytest.raises(MaskAttnError, match=match):
        with mask_dynamic(model, masks):
            model(torch.rand(1, 2, 3, 16, 16))
    assert no_hooks_left(model) and mode_stack_empty()


def test_wrong_grid_is_caught_at_the_patch_embedding():
    model = PlainFrames(manual=False)
    with pytest.raises(LayoutError, match="patch embedding"):
        with mask_dynamic(model, torch.zeros(2, 16, 32, dtype=torch.bool)):
            model(torch.rand(2, 3, 32, 16))  # same token count, transposed grid
    assert no_hooks_left(model)


def test_bad_arguments_raise():
    model = build({})
    m = torch.zeros(1, 2, 16, 16, dtype=torch.bool)
    with pytest.raises(MaskAttnError, match="backend"):
        mask_dynamic(model, m, backend="fast")
    with pytest.raises(MaskAttnError, match="full_frame"):
        mask_dynamic(model, m, full_frame="maybe")
    with pytest.raises(MaskAttnError, match="nn.Module"):
        mask_dynamic(lambda x: x, m)
    with pytest.raises(MaskAttnError, match="patch_size"):
        mask_dynamic(torch.nn.Sequential(torch.nn.Linear(4, 4), LinearAttention()), m)
    with pytest.raises(MaskAttnError, match="attention modules"):
        mask_dynamic(torch.nn.Linear(4, 4), m)


# ---------------------------------------------------------------- (e) exceptions restore the model
def test_exception_in_block_restores_model():
    model, images, masks = _case({}, (1, 2, 2, 2), seed=5)
    ref = model(images)
    with pytest.raises(KeyError):
        with mask_dynamic(model, masks):
            model(images)
            raise KeyError("user code fails")
    assert no_hooks_left(model) and mode_stack_empty()
    assert all(torch.equal(ref[k], model(images)[k]) for k in ref)


def test_exception_inside_attention_forward_leaves_no_running_call():
    model, images, masks = _case({}, (1, 2, 2, 2), seed=6, density=1.0)
    masks[:, :, :P, :P] = True

    def boom(*_):
        raise RuntimeError("inside attention")

    handle = model.global_blocks[0].attn.proj.register_forward_pre_hook(boom)
    try:
        with mask_dynamic(model, masks):
            with pytest.raises(RuntimeError, match="inside attention"):
                model(images)
            assert not state.running()  # popped by the always-called post hook already
    finally:
        handle.remove()
    assert no_hooks_left(model) and mode_stack_empty()


# ---------------------------------------------------------------- (f) nesting and threads
def test_nested_blocks_use_the_innermost_masks_only():
    model, images, masks_a = _case({}, (1, 3, 3, 3), seed=7)
    masks_b = torch.zeros_like(masks_a)
    masks_b[:, :, :P] = True
    with mask_dynamic(model, masks_a):
        only_a = model(images)
    with mask_dynamic(model, masks_b):
        only_b = model(images)
    with mask_dynamic(model, masks_a):
        with mask_dynamic(model, masks_b):
            inner = model(images)
        outer_again = model(images)
    assert torch.equal(inner["pose"], only_b["pose"]) and torch.equal(outer_again["pose"], only_a["pose"])
    assert not torch.equal(only_a["pose"], only_b["pose"])
    assert no_hooks_left(model)


def test_threads_with_their_own_blocks_do_not_see_each_other():
    model, images, masks_a = _case({}, (1, 3, 3, 3), seed=8)
    masks_b = torch.zeros_like(masks_a)
    masks_b[:, :, P:] = True
    expected = {}
    for name, m in (("a", masks_a), ("b", masks_b), ("none", None)):
        if m is None:
            expected[name] = model(images)["pose"]
        else:
            with mask_dynamic(model, m):
                expected[name] = model(images)["pose"]
    barrier, results, errors = threading.Barrier(3), {}, []

    def work(name, m):
        try:
            barrier.wait()
            for _ in range(5):
                if m is None:
                    out = model(images)["pose"]
                else:
                    with mask_dynamic(model, m):
                        out = model(images)["pose"]
                assert torch.equal(out, expected[name]), name
            results[name] = True
        except BaseException as err:  # surfaced below
            errors.append(err)

    threads = [threading.Thread(target=work, args=a) for a in (("a", masks_a), ("b", masks_b), ("none", None))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == 3 and no_hooks_left(model)


# ---------------------------------------------------------------- (g) fully masked frames never NaN
class PlainFrames(torch.nn.Module):
    """A ViT with no special token at all: a fully dynamic frame would leave a row with no key."""

    def __init__(self, manual: bool):
        super().__init__()
        self.embed = torch.nn.Conv2d(3, 8, P, P)
        self.blocks = torch.nn.ModuleList([FrameAttention(manual) for _ in range(2)])

    def forward(self, x):
        t = self.embed(x).flatten(2).transpose(1, 2)
        for blk in self.blocks:
            t = t + blk(t)
        return t


class FrameAttention(torch.nn.Module):
    def __init__(self, manual):
        super().__init__()
        self.qkv, self.manual = torch.nn.Linear(8, 24), manual

    def forward(self, x):
        q, k, v = self.qkv(x).unsqueeze(1).chunk(3, dim=-1)
        if self.manual:
            return (((q @ k.transpose(-2, -1)) / math.sqrt(8)).softmax(-1) @ v).squeeze(1)
        return F.scaled_dot_product_attention(q, k, v).squeeze(1)


@pytest.mark.parametrize("manual", [True, False])
def test_fully_masked_frame_is_left_unmasked_with_a_warning(manual):
    model = PlainFrames(manual)
    x = torch.rand(2, 3, 16, 16)
    masks = torch.zeros(2, 16, 16, dtype=torch.bool)
    masks[0] = True  # every patch of frame 0 dynamic
    masks[1, :8, :8] = True
    with pytest.warns(UserWarning, match="every key masked"):
        with mask_dynamic(model, masks) as session:
            out = model(x)
    assert torch.isfinite(out).all()
    assert sum(r["unmasked_full_rows"] for r in session.report()) == 2
    with pytest.raises(MaskAttnError, match="at least one static key"):
        with mask_dynamic(model, masks, full_frame="raise"):
            model(x)


def test_fully_masked_row_check_can_fail():
    """The twin: masking every key of a row by hand does give NaN in a manual softmax."""
    logits = torch.rand(1, 1, 2, 4).masked_fill(torch.ones(4, dtype=torch.bool), float("-inf"))
    assert torch.isnan(logits.softmax(-1)).all()


# ---------------------------------------------------------------- model masks, layouts, refusals
class OwnMaskAttention(torch.nn.Module):
    def __init__(self, kind):
        super().__init__()
        self.kind = kind

    def forward(self, t):
        q = k = v = t.unsqueeze(1)
        N = t.shape[1]
        if self.kind == "causal":
            return F.scaled_dot_product_attention(q, k, v, is_causal=True)
        own = torch.ones(N, N, dtype=torch.bool).tril()
        if self.kind == "float":
            own = torch.zeros(N, N).masked_fill(~own, float("-inf"))
        return F.scaled_dot_product_attention(q, k, v, own)  # positional, like UniCeption


@pytest.mark.parametrize("kind", ["bool", "float", "causal"])
def test_model_own_mask_is_combined_not_replaced(kind):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 8, P, P), torch.nn.Flatten(2), Transpose(), OwnMaskAttention(kind))
    x = torch.rand(1, 3, 16, 16)
    masks = torch.zeros(1, 16, 16, dtype=torch.bool)
    masks[0, :8, 8:] = True  # token 1 (row 0, column 1) dynamic
    q = model[:3](x).unsqueeze(1)
    keep = torch.ones(4, 4, dtype=torch.bool).tril()  # the model's own (causal) mask ...
    keep[:, 1] = False  # ... and ours: key 1 masked for every query
    expected = F.scaled_dot_product_attention(q, q, q, keep)
    with mask_dynamic(model, masks):
        out = model(x)
    assert torch.allclose(out, expected, atol=1e-6)
    assert not torch.allclose(model(x), expected, atol=1e-6)  # twin: without the block it differs


class Transpose(torch.nn.Module):
    def forward(self, x):
        return x.transpose(1, 2)


def test_user_layout_overrides_inference():
    model = PlainFrames(manual=False)
    masks = torch.zeros(2, 16, 16, dtype=torch.bool)
    masks[:, :8, :8] = True
    with pytest.raises(LayoutError):
        with mask_dynamic(model, masks, layout=TokenLayout(prefix=1)):
            model(torch.rand(2, 3, 16, 16))
    with mask_dynamic(model, masks, layout=TokenLayout()) as session:
        model(torch.rand(2, 3, 16, 16))
    assert all(r["layouts"] == ["frame TokenLayout()"] for r in session.report())


class NoAttentionInside(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.embed = torch.nn.Conv2d(3, 8, P, P)
        self.attention = torch.nn.Linear(8, 8)  # named like attention, computes none

    def forward(self, x):
        return self.attention(self.embed(x).flatten(2).transpose(1, 2))


class LinearAttention(torch.nn.Module):
    def forward(self, x):
        return x


def test_attention_we_cannot_see_is_refused_not_skipped():
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 8, P, P), LinearAttention())
    with pytest.raises(UnmaskableAttentionError, match="LinearAttention"):
        with mask_dynamic(model, torch.ones(1, 16, 16, dtype=torch.bool)):
            model(torch.rand(1, 3, 16, 16))
    with mask_dynamic(model, torch.ones(1, 16, 16, dtype=torch.bool), skip=["1"]) as session:
        model(torch.rand(1, 3, 16, 16))
    assert session.report()[-1]["door"] == "skipped by user"


def test_coverage_check_names_modules_never_called():
    model, images, masks = _case({}, (1, 2, 2, 2), seed=9)
    with mask_dynamic(model, masks) as session:
        pass
    with pytest.raises(MaskAttnError, match="frame_blocks.0.attn"):
        session.assert_covered()
    with mask_dynamic(model, masks) as session:
        model(images)
    session.assert_covered()
    assert "frame_blocks.0.attn" in session.summary()


# ---------------------------------------------------------------- switching kernels, other callers, user patches
class SwitchableAttention(torch.nn.Module):
    """SDPA by attribute or a hand-written softmax, chosen per call by a flag (like timm / UniCeption ``fused_attn``)."""

    def __init__(self):
        super().__init__()
        self.qkv, self.fused = torch.nn.Linear(8, 24), True

    def forward(self, x):
        q, k, v = self.qkv(x).unsqueeze(1).chunk(3, dim=-1)
        if self.fused:
            return F.scaled_dot_product_attention(q, k, v)
        return ((q @ k.transpose(-2, -1)) / math.sqrt(8)).softmax(-1) @ v


class SwitchModel(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.embed = torch.nn.Conv2d(3, 8, P, P)
        self.attention = SwitchableAttention()

    def forward(self, x):
        return self.attention(self.embed(x).flatten(2).transpose(1, 2))


def test_a_switch_from_sdpa_to_manual_softmax_is_still_masked():
    torch.manual_seed(0)
    model = SwitchModel()
    x = torch.rand(2, 3, 16, 16)
    masks = torch.zeros(2, 16, 16, dtype=torch.bool)
    masks[:, :8, :8] = True
    with mask_dynamic(model, masks) as session:
        first = model(x)
        fast = model(x)
        model.attention.fused = False
        switched = model(x)       # now a hand-written softmax: still masked
        again = model(x)
    model.attention.fused = True
    assert no_hooks_left(model)
    assert torch.allclose(first, fast) and torch.allclose(switched, first, atol=1e-6) and torch.allclose(again, first, atol=1e-6)
    assert session.report()[0]["calls"] >= 4
    unmasked = model(x)
    assert not torch.allclose(unmasked, first, atol=1e-4)  # twin: the mask did something


def test_sdpa_outside_the_model_and_in_other_threads_passes_through():
    q = torch.randn(1, 1, 4, 8)
    model, images, masks = _case({}, (1, 2, 2, 2), seed=12)
    expected = F.scaled_dot_product_attention(q, q, q)
    with mask_dynamic(model, masks):
        model(images)
        assert F.scaled_dot_product_attention is torch._C._nn.scaled_dot_product_attention  # nothing patched
        out = {}
        t = threading.Thread(target=lambda: out.setdefault("r", F.scaled_dot_product_attention(q, q, q)))
        t.start()
        t.join()
        assert torch.equal(F.scaled_dot_product_attention(q, q, q), expected)  # outside any attention module
    assert torch.equal(out["r"], expected) and no_hooks_left(model)


from torch.nn.functional import scaled_dot_product_attention as imported_sdpa  # noqa: E402

_REFERENCES = {
    "F attribute": lambda q, k, v: F.scaled_dot_product_attention(q, k, v),
    "imported name": lambda q, k, v: imported_sdpa(q, k, v),
    "torch._C._nn": lambda q, k, v: torch._C._nn.scaled_dot_product_attention(q, k, v),
    "F.softmax by hand": lambda q, k, v: F.softmax(q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1]), dim=-1) @ v,
    "torch.softmax by hand": lambda q, k, v: torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1]), -1) @ v,
}


class ReferencedAttention(torch.nn.Module):
    def __init__(self, how):
        super().__init__()
        self.qkv, self.how = torch.nn.Linear(8, 24), how

    def forward(self, x):
        q, k, v = self.qkv(x).unsqueeze(1).chunk(3, dim=-1)
        return _REFERENCES[self.how](q, k, v)


@pytest.mark.parametrize("how", sorted(_REFERENCES))
def test_every_way_of_calling_attention_is_masked(how):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 8, P, P), torch.nn.Flatten(2), Transpose(), ReferencedAttention(how))
    x = torch.rand(2, 3, 16, 16)
    masks = torch.zeros(2, 16, 16, dtype=torch.bool)
    masks[:, 8:, :8] = True  # token 2 of each frame
    q, k, v = model[3].qkv(model[:3](x)).unsqueeze(1).chunk(3, dim=-1)
    keep = torch.ones(2, 1, 1, 4, dtype=torch.bool)
    keep[..., 2] = False
    expected = F.scaled_dot_product_attention(q, k, v, attn_mask=keep)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        outs = [model(x) for _ in range(3)]  # the first call may teach the fast door; all must be masked
    for out in outs:
        assert torch.allclose(out, expected, atol=1e-6)
    assert session.report()[0]["calls"] == 3 and no_hooks_left(model)
    assert not torch.allclose(model(x), expected, atol=1e-4)  # twin


def test_all_false_masks_on_multihead_attention_differ_only_by_its_fused_path():
    """Where an all-False block is not bit-identical to no block, as the README states: nn.MultiheadAttention (and
    the TransformerEncoderLayer around it) runs PyTorch's fused fast path only while no torch-function mode is
    active, so inside a block it takes the reference path — the same arithmetic to rounding, not to the bit."""
    torch.manual_seed(0)
    embed, mha = torch.nn.Conv2d(3, 16, P, P), torch.nn.MultiheadAttention(16, 2, batch_first=True).eval()

    class Model(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.embed, self.mha = embed, mha

        def forward(self, x):
            t = self.embed(x).flatten(2).transpose(1, 2)
            return self.mha(t, t, t, need_weights=False)[0]

    model, x = Model().eval(), torch.rand(2, 3, 4 * P, 4 * P)
    with torch.no_grad():
        plain = model(x)
        with mask_dynamic(model, torch.zeros(2, 4 * P, 4 * P, dtype=torch.bool)):
            blocked = model(x)
    assert torch.allclose(plain, blocked, atol=1e-5)
