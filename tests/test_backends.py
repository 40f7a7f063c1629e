"""Backends: compact (drop masked keys) equals bias to float tolerance, keeps the guarantees, and auto picks per call."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st

from maskattn import TokenLayout, mask_dynamic
from maskattn.masking import backends
from maskattn.testing import TinyReconstructor
from tests.conftest import as_test_layout, perturb, random_masks, token_grid

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

P = 8


@given(st.integers(1, 3), st.integers(1, 4), st.integers(1, 4), st.integers(1, 4), st.booleans(), st.booleans(),
       st.integers(0, 2**31 - 1))
def test_compact_equals_bias_on_the_stand_in(B, S, h, w, suffix, cross, seed):
    rng = np.random.default_rng(seed)
    model = TinyReconstructor(patch_size=P, dim=32, heads=2, special="suffix" if suffix else "prefix",
                              global_tokens=1, cross_attention=cross, seed=seed % 5)
    images = as_test_layout(torch.from_numpy(rng.random((B, S, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, B, S, h * P, w * P, 0.4)
    with torch.no_grad():
        with mask_dynamic(model, masks, backend="bias") as sb:
            a = model(images)
        with mask_dynamic(model, masks, backend="compact") as sc:
            b = model(images)
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-5, atol=1e-5), k
    if masks.any() and not any(r["unmasked_full_rows"] for r in sb.report()):
        assert any("compact" in r["backends"] for r in sc.report())


def test_compact_keeps_static_outputs_bit_identical():
    rng = np.random.default_rng(3)
    model = TinyReconstructor(patch_size=P, dim=32, heads=2, global_tokens=1)
    images = as_test_layout(torch.from_numpy(rng.random((2, 3, 3, 4 * P, 4 * P), dtype=np.float32)))
    masks = random_masks(rng, 2, 3, 4 * P, 4 * P, 0.5)
    masks[:, :, :P, :P] = True
    tok = token_grid(masks, P)
    with torch.no_grad(), mask_dynamic(model, masks, backend="compact") as session:
        a, b = model(images), model(perturb(images, masks, 4))
    assert all("compact" in r["backends"] for r in session.report())
    assert torch.equal(a["pose"], b["pose"]) and torch.equal(a["patch_tokens"][~tok], b["patch_tokens"][~tok])
    assert torch.equal(a["latent_tokens"], b["latent_tokens"])


def test_compact_sdpa_ragged_rows_match_a_masked_sdpa():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 2, 7, 4, generator=g) for _ in range(3))
    keymask = torch.tensor([[1, 0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1], [1, 1, 1, 1, 1, 1, 0]], dtype=torch.bool)
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=~keymask[:, None, None, :])
    out = backends.compact_sdpa(F.scaled_dot_product_attention, q, k, v, keymask)
    assert torch.allclose(out, ref, atol=1e-6)
    one = backends.compact_sdpa(F.scaled_dot_product_attention, q[:1], k[:1], v[:1], keymask[:1])
    assert torch.allclose(one, ref[:1], atol=1e-6)


def test_auto_rule_and_fallbacks():
    assert backends.choose("auto", 4096, 0.2, model_mask=False) == "compact"
    assert backends.choose("auto", 261, 0.5, model_mask=False) == "bias"
    assert backends.choose("auto", 4096, 0.01, model_mask=False) == "bias"
    assert backends.choose("auto", 4096, 0.5, model_mask=True) == "bias"
    assert backends.choose("compact", 100, 0.5, model_mask=True) == "bias"  # a model mask needs the bias path


class _Global(torch.nn.Module):
    """One global attention over 1 row of N keys (for the auto rule at a long sequence)."""

    def __init__(self):
        super().__init__()
        self.attention = _SDPAAttention()

    def forward(self, x):
        return self.attention(x)


class _SDPAAttention(torch.nn.Module):
    def forward(self, x):
        q = x.unsqueeze(1)
        return F.scaled_dot_product_attention(q, q, q)


def test_auto_uses_compact_for_long_global_sequences_and_bias_for_short():
    for n, expect in ((64 * 64, "compact"), (16 * 16, "bias")):
        side = int(n ** 0.5)
        masks = torch.zeros(1, 1, side, side, dtype=torch.bool)
        masks[..., : side // 3, :] = True
        model = _Global()
        x = torch.randn(1, n, 8)
        with mask_dynamic(model, masks, patch_size=1, layout=TokenLayout()) as session:
            out = model(x)
        with mask_dynamic(model, masks, patch_size=1, layout=TokenLayout(), backend="bias"):
            ref = model(x)
        assert session.report()[0]["backends"] == [expect]
        assert torch.allclose(out, ref, rtol=1e-5, atol=1e-5)


def _layouts(rows=3, H=2, N=7, D=4):
    g = torch.Generator().manual_seed(1)
    yield "contiguous", torch.randn(rows, H, N, D, generator=g)
    yield "split from one qkv", torch.randn(rows, N, 3, H, D, generator=g).permute(2, 0, 3, 1, 4)[1]
    yield "3-d", torch.randn(rows, N, D, generator=g)
    yield "neither (head dim strided)", torch.randn(rows, H, D, N, generator=g).transpose(-1, -2)


def test_compact_takes_the_same_keys_whatever_the_memory_layout():
    keymask = torch.tensor([[1, 0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1], [1, 1, 0, 1, 1, 1, 0]], dtype=torch.bool)
    _, order, _ = backends.compact_plan(keymask)
    for name, t in _layouts():
        index = order.view((3,) + (1,) * (t.ndim - 3) + (order.shape[1], 1)).expand(*t.shape[:-2], order.shape[1], t.shape[-1])
        assert torch.equal(backends._gather_keys(t, order), t.gather(-2, index)), name
        assert not torch.equal(backends._gather_keys(t, order.flip(1)), t.gather(-2, index)), name  # the check can fail


def test_a_prepared_compact_plan_gives_what_compact_sdpa_gives():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 2, 7, 4, generator=g) for _ in range(3))
    for keymask in (torch.tensor([[1, 0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1], [1, 1, 1, 1, 1, 1, 0]], dtype=torch.bool),
                    torch.tensor([[1, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1], [0, 0, 1, 0, 0, 0, 0]], dtype=torch.bool)):
        plan = backends.compact_plan(keymask)
        assert (plan[2] is None) == bool(((~keymask).sum(1) == (~keymask).sum(1).max()).all())
        ref = F.scaled_dot_product_attention(q, k, v, attn_mask=~keymask[:, None, None, :])
        assert torch.allclose(backends.compact_with(plan, F.scaled_dot_product_attention, q, k, v), ref, atol=1e-6)


def test_a_key_masks_kept_backend_choice_is_per_kind_of_call():
    """``KeyMask.chosen`` keeps ``backends.choose``'s answer per (backend, keys, model mask, device type): the same
    key mask in a call that also carries the model's own mask still gets the bias path (the twin of the first)."""
    from maskattn.masking import keymask
    km = torch.zeros(4, 4096, dtype=torch.bool)
    km[:, :1000] = True
    entry = keymask.build("t", km, "cpu", where="attn", policy="unmask", seen_warnings=[])
    want = backends.choose("auto", 4096, entry.fraction, model_mask=False)
    assert entry.chosen("auto", 4096, False, "cpu") == want == "compact"
    assert entry.chosen("auto", 4096, True, "cpu") == "bias"  # a model mask: never compact
    assert entry.chosen("bias", 4096, False, "cpu") == "bias"
    assert entry.chosen("auto", 4096, False, "cpu") == want  # kept apart, not overwritten by the other kinds
