"""backend="flex": flex_attention with a block mask built once per layout — the guarantees of the other
backends (zero weight on masked keys, bit-identical static outputs), close to ``bias``, loud refusals.

On the CPU flex_attention runs torch's unfused eager implementation (exact, slow), so these tests keep
the stand-in small; the compiled CUDA path is checked by the GPU test at the end (skipped without CUDA).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn import MaskAttnError, TokenLayout, mask_dynamic
from maskattn.masking import backends
from maskattn.testing import TinyReconstructor
from tests.conftest import WeightSpy, as_test_layout, oracle_key_mask, perturb, random_masks, token_grid

fa = pytest.importorskip("torch.nn.attention.flex_attention")
pytestmark = [pytest.mark.exactness,
              pytest.mark.filterwarnings("ignore:flex_attention called without torch.compile")]

P = 8


def _model(seed=0, **kw):
    return TinyReconstructor(patch_size=P, dim=32, heads=2, depth=1, global_tokens=1, seed=seed, **kw)


def _case(rng, B, S, h, w, density=0.4):
    images = as_test_layout(torch.from_numpy(rng.random((B, S, 3, h * P, w * P), dtype=np.float32)))
    return images, random_masks(rng, B, S, h * P, w * P, density)


# ---------------------------------------------------------------- the block mask itself
@settings(max_examples=25, deadline=None)
@given(st.integers(1, 3), st.integers(1, 300), st.integers(1, 300), st.floats(0, 1), st.integers(0, 2**31 - 1))
def test_block_mask_equals_torchs_create_block_mask(rows, n, q_len, density, seed):
    g = torch.Generator().manual_seed(seed)
    keep = torch.rand(rows, n, generator=g) >= density
    ours = backends.flex_block_mask(keep, q_len)
    ref = fa.create_block_mask(lambda b, h, q, kv: keep[b, kv], rows, None, q_len, n, device="cpu")
    for name in ("kv_num_blocks", "kv_indices", "full_kv_num_blocks", "full_kv_indices", "q_num_blocks", "q_indices"):
        assert torch.equal(getattr(ours, name), getattr(ref, name)), name
    assert ours.seq_lengths == ref.seq_lengths


def test_block_mask_comparison_can_fail():
    keep = torch.ones(1, 256, dtype=torch.bool)
    keep[0, :128] = False  # block 0 empty, block 1 full
    other = keep.clone()
    other[0, 0] = True  # block 0 now partial
    a, b = backends.flex_block_mask(keep, 256), backends.flex_block_mask(other, 256)
    assert not torch.equal(a.kv_num_blocks, b.kv_num_blocks)


# ---------------------------------------------------------------- the kernel gives masked keys zero weight
def _weights(q, k, block_mask):
    """flex's own weights: with v the identity, each output row is that query's weight over the keys."""
    n = k.shape[-2]
    v = torch.eye(n).expand(*k.shape[:-2], n, n).contiguous()
    return backends.flex_sdpa(q, k, v, block_mask)


def test_flex_gives_masked_keys_exactly_zero_weight_and_matches_sdpa():
    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(3, 2, 150, 16, generator=g), torch.randn(3, 2, 300, 16, generator=g)
    keep = torch.rand(3, 300, generator=g) > 0.4
    keep[0, :128] = False  # an empty block, skipped
    keep[1] = True  # full blocks
    w = _weights(q, k, backends.flex_block_mask(keep, 150))
    assert w.masked_select(~keep[:, None, None, :].expand_as(w)).abs().max() == 0.0
    ref = F.scaled_dot_product_attention(q, k, torch.eye(300).expand(3, 2, 300, 300), attn_mask=keep[:, None, None, :])
    assert torch.allclose(w, ref, atol=1e-6)
    plain = _weights(q, k, backends.flex_block_mask(torch.ones_like(keep), 150))  # twin: nothing masked
    assert plain.masked_select(~keep[:, None, None, :].expand_as(plain)).min() > 0.0


# ---------------------------------------------------------------- on a model: the guarantees
@settings(max_examples=8, deadline=None)
@given(st.integers(1, 2), st.integers(1, 3), st.integers(1, 3), st.integers(1, 3), st.booleans(), st.booleans(),
       st.integers(0, 2**31 - 1))
def test_flex_equals_bias_and_masked_keys_get_zero_weight(B, S, h, w, suffix, cross, seed):
    rng = np.random.default_rng(seed)
    model = _model(seed % 5, special="suffix" if suffix else "prefix", cross_attention=cross)
    images, masks = _case(rng, B, S, h, w)
    tok = token_grid(masks, P)
    k, g = model.n_special, model.n_global_tokens
    side = {"prefix": k} if model.special == "prefix" else {"suffix": k}

    def oracle(rows, n):
        return oracle_key_mask(tok, rows, n, global_end=g if n == S * (k + h * w) + g and rows == B else 0, **side)

    with torch.no_grad():
        with mask_dynamic(model, masks, backend="bias") as sb:
            a = model(images)
        with WeightSpy(oracle) as spy, mask_dynamic(model, masks, backend="flex") as sf:
            b = model(images)
    for key in a:
        assert torch.allclose(a[key], b[key], rtol=1e-5, atol=1e-5), key
    if masks.any() and not any(r["unmasked_full_rows"] for r in sb.report()):
        assert all(r["backends"] == ["flex"] for r in sf.report())
        assert spy.calls == len(sf.sites) and all(m == 0.0 for m in spy.max_on_dynamic)


def test_zero_weight_spy_sees_flex_and_can_fail():
    q, k = torch.randn(1, 2, 4, 8), torch.randn(1, 2, 4, 8)
    dynamic = torch.tensor([[True, False, False, False]])
    with WeightSpy(lambda rows, n: dynamic) as spy:
        fa.flex_attention(q, k, k)  # no block mask: the dynamic key gets weight
        backends.flex_sdpa(q, k, k, backends.flex_block_mask(~dynamic, 4))
    assert spy.calls == 2 and spy.max_on_dynamic[0] > 0.0 and spy.max_on_dynamic[1] == 0.0


def test_flex_keeps_static_outputs_bit_identical_and_builds_each_block_mask_once(monkeypatch):
    rng = np.random.default_rng(3)
    model = _model()
    images, masks = _case(rng, 2, 3, 3, 3, density=0.5)
    masks[:, :, :P, :P] = True
    tok = token_grid(masks, P)
    other = perturb(images, masks, 4)
    built = []
    real = backends.flex_block_mask
    monkeypatch.setattr(backends, "flex_block_mask", lambda keep, q_len: built.append(q_len) or real(keep, q_len))
    with torch.no_grad(), mask_dynamic(model, masks, backend="flex") as session:
        a, b = model(images), model(other)
    assert all(r["backends"] == ["flex"] for r in session.report())
    assert len(built) == len({r["layouts"][0] for r in session.report()})  # one per layout ...
    assert sum(r["calls"] for r in session.report()) > len(built)  # ... reused by every call of it
    assert torch.equal(a["pose"], b["pose"]) and torch.equal(a["patch_tokens"][~tok], b["patch_tokens"][~tok])
    with torch.no_grad():
        plain_a, plain_b = model(images), model(other)  # twin: the same change without the mask moves them
    assert not torch.equal(plain_a["patch_tokens"][~tok], plain_b["patch_tokens"][~tok])


# ---------------------------------------------------------------- refusals, never a silent other path
class _One(torch.nn.Module):
    """One attention over 1 row of N keys; ``how`` picks what the call carries."""

    def __init__(self, how):
        super().__init__()
        self.attention = _Call(how)

    def forward(self, x):
        return self.attention(x)


class _Call(torch.nn.Module):
    def __init__(self, how):
        super().__init__()
        self.how = how

    def forward(self, x):
        q = x.unsqueeze(1)
        if self.how == "plain":
            return F.scaled_dot_product_attention(q, q, q)
        if self.how == "causal":
            return F.scaled_dot_product_attention(q, q, q, is_causal=True)
        if self.how == "dropout":
            return F.scaled_dot_product_attention(q, q, q, dropout_p=0.5)
        if self.how == "5d":
            return F.scaled_dot_product_attention(q.unsqueeze(1), q.unsqueeze(1), q.unsqueeze(1)).squeeze(1)
        return (q @ q.transpose(-2, -1) / math.sqrt(q.shape[-1])).softmax(-1) @ q  # "softmax"


@pytest.mark.parametrize("how", ["causal", "dropout", "5d", "softmax"])
def test_calls_flex_cannot_take_are_refused_naming_auto(how):
    masks = torch.zeros(1, 1, 6, 6, dtype=torch.bool)
    masks[..., -2:, :] = True  # the last keys: every causal row keeps a static key
    x = torch.randn(1, 36, 8)
    model = _One(how)
    with pytest.raises(MaskAttnError, match='backend="auto"'):
        with torch.no_grad(), mask_dynamic(model, masks, patch_size=1, layout=TokenLayout(), backend="flex"):
            model(x)
    if how != "dropout":  # twin: auto masks the same call (dropout is random: compared in no way)
        with torch.no_grad(), mask_dynamic(model, masks, patch_size=1, layout=TokenLayout(), audit=True) as s:
            model(x)
        assert s.max_masked_weight() == 0.0


def test_a_plain_call_runs_as_flex_scale_and_all():
    masks = torch.zeros(1, 1, 6, 6, dtype=torch.bool)
    masks[..., :2, :] = True
    x = torch.randn(1, 36, 8)
    model = _One("plain")
    with torch.no_grad(), mask_dynamic(model, masks, patch_size=1, layout=TokenLayout(), backend="flex") as s:
        out = model(x)
    with torch.no_grad(), mask_dynamic(model, masks, patch_size=1, layout=TokenLayout(), backend="bias"):
        ref = model(x)
    assert s.report()[0]["backends"] == ["flex"] and torch.allclose(out, ref, atol=1e-6)


def test_torchs_own_refusal_becomes_ours(monkeypatch):
    def refuse(*a, **k):
        raise NotImplementedError("NYI: this head dim")

    monkeypatch.setattr(fa, "flex_attention", refuse)
    q = torch.randn(1, 1, 4, 8)
    with pytest.raises(MaskAttnError) as err:
        backends.flex_sdpa(q, q, q, backends.flex_block_mask(torch.ones(1, 4, dtype=torch.bool), 4))
    assert "NYI: this head dim" in str(err.value) and 'backend="auto"' in str(err.value)


# ---------------------------------------------------------------- on CUDA: the compiled kernel
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_flex_on_cuda_is_compiled_exact_and_close_to_bias():
    rng = np.random.default_rng(5)
    model = TinyReconstructor(patch_size=P, dim=64, heads=4, depth=2, global_tokens=1).cuda().eval()
    images, masks = _case(rng, 1, 4, 8, 8)
    images = images.cuda()
    tok = token_grid(masks, P).cuda()
    with torch.no_grad():
        with mask_dynamic(model, masks, backend="bias"):
            a = model(images)
        with mask_dynamic(model, masks, backend="flex") as s:
            b, c = model(images), model(perturb(images.cpu(), masks, 1).cuda())
    assert all(r["backends"] == ["flex"] for r in s.report())
    assert torch.allclose(a["pose"], b["pose"], rtol=1e-3, atol=1e-3)
    assert torch.equal(b["patch_tokens"][~tok], c["patch_tokens"][~tok])
    assert "cuda" in backends._COMPILED
