"""mask_dynamic on real, unmodified model code (random init, offline, CPU, tiny sizes).

Weights and hub downloads are avoided: timm models are built with ``pretrained=False``; Hugging Face
models from a small ``Dinov2Config`` (no ``from_pretrained``); UniCeption's multi-view transformers
are plain ``nn.Module``s built from their constructors. Each family runs through the core
properties — weight exactly 0 on masked keys (independent spy), static and special tokens
bit-identical when masked pixels change, the twin showing the same change moves them without the
mask — and a coverage check that every attention module of the model was seen and masked.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from maskattn import mask_dynamic
from tests.conftest import (as_test_layout, WeightSpy, masked_twin_runs, no_hooks_left, oracle_key_mask, perturb, random_masks,
                            token_grid)

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

timm = pytest.importorskip("timm", reason="timm (needs torchvision) is not installed")
transformers = pytest.importorskip("transformers", reason="transformers is not installed")

P = 14


def _frames_case(S: int, h: int, w: int, seed: int):
    rng = np.random.default_rng(seed)
    images = as_test_layout(torch.from_numpy(rng.random((1, S, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, 1, S, h * P, w * P, 0.4)
    masks[0, 0, :P, :P] = True  # at least one dynamic patch
    masks[0, -1, -P:, -P:] = False  # at least one static patch
    return images, masks


# ------------------------------------------------------------------ model builders (prefix tokens, runner)
def timm_vit(name: str, fused: bool):
    model = timm.create_model(name, pretrained=False, img_size=56, num_classes=0, dynamic_img_size=True).eval()
    for m in model.modules():
        if hasattr(m, "fused_attn"):
            m.fused_attn = fused
    return model, int(model.num_prefix_tokens), lambda imgs: model.forward_features(imgs[0])


def hf_dinov2(registers: bool, impl: str):
    from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    kw = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=P,
              image_size=56, attn_implementation=impl)
    if registers:
        model = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=4, **kw))
    else:
        model = Dinov2Model(Dinov2Config(**kw))
    model.eval()
    return model, 1 + (4 if registers else 0), lambda imgs: model(pixel_values=imgs[0]).last_hidden_state


FRAME_MODELS = {
    "timm vit_small_patch14_dinov2 fused": lambda: timm_vit("vit_small_patch14_dinov2", True),
    "timm vit_small_patch14_dinov2 manual": lambda: timm_vit("vit_small_patch14_dinov2", False),
    "timm vit_small_patch14_reg4_dinov2 fused": lambda: timm_vit("vit_small_patch14_reg4_dinov2", True),
    "timm vit_small_patch14_reg4_dinov2 manual": lambda: timm_vit("vit_small_patch14_reg4_dinov2", False),
    "hf Dinov2Model sdpa": lambda: hf_dinov2(False, "sdpa"),
    "hf Dinov2Model eager": lambda: hf_dinov2(False, "eager"),
    "hf Dinov2WithRegistersModel sdpa": lambda: hf_dinov2(True, "sdpa"),
    "hf Dinov2WithRegistersModel eager": lambda: hf_dinov2(True, "eager"),
}
_built: dict = {}


def frame_model(name):
    if name not in _built:
        with torch.random.fork_rng():
            torch.manual_seed(0)
            _built[name] = FRAME_MODELS[name]()
    return _built[name]


def n_attention_modules(model) -> int:
    """Counted independently of maskattn: one attention per transformer block."""
    blocks = getattr(model, "blocks", None)
    if blocks is None:
        blocks = model.encoder.layer
    return len(blocks)


@pytest.mark.parametrize("name", sorted(FRAME_MODELS))
@given(shape=st.tuples(st.integers(1, 3), st.integers(2, 4), st.integers(2, 4)), seed=st.integers(0, 2**31 - 1))
def test_frame_models_zero_weight_and_static_tokens_bit_identical(name, shape, seed):
    model, prefix, run = frame_model(name)
    S, h, w = shape
    images, masks = _frames_case(S, h, w, seed)
    tok = token_grid(masks, P)
    other = perturb(images, masks, seed + 1)
    spy = WeightSpy(lambda rows, n: oracle_key_mask(tok, rows, n, prefix=prefix))
    session, a, b, plain_a, plain_b = masked_twin_runs(model, masks, run, images, other, spy)
    static = torch.cat([torch.ones(1, S, prefix, dtype=torch.bool), ~tok.flatten(2)], dim=2)[0]  # (S, T)
    assert torch.equal(a[static], b[static])
    assert not torch.equal(plain_a[static], plain_b[static])  # twin: the same change moves them unmasked
    assert spy.calls == n_attention_modules(model) and max(spy.max_on_dynamic) == 0.0
    session.assert_covered()
    assert len(session.sites) == n_attention_modules(model)
    assert no_hooks_left(model)


def test_frame_model_zero_weight_check_can_fail():
    model, prefix, run = frame_model("timm vit_small_patch14_dinov2 manual")
    images, masks = _frames_case(2, 3, 3, seed=0)
    tok = token_grid(masks, P)
    spy = WeightSpy(lambda rows, n: oracle_key_mask(tok, rows, n, prefix=prefix))
    with torch.no_grad(), spy:
        run(images)
    assert max(spy.max_on_dynamic) > 0.0


@pytest.mark.parametrize("name", ["timm vit_small_patch14_dinov2 fused", "hf Dinov2Model sdpa"])
def test_frame_models_use_their_own_mask_door(name):
    model, _, run = frame_model(name)
    images, masks = _frames_case(2, 2, 2, seed=3)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        run(images)
    assert all(r["door"] == "attn_mask" for r in session.report())


# ------------------------------------------------------------------ UniCeption multi-view transformers
uniception_info = pytest.importorskip  # alias for readability below


def _uniception(kind: str, fused: bool):
    mod = pytest.importorskip("uniception.models.info_sharing", reason="uniception is not installed")
    from uniception.models.info_sharing.alternating_attention_transformer import (
        MultiViewAlternatingAttentionTransformer, MultiViewAlternatingAttentionTransformerIFR)
    from uniception.models.info_sharing.global_attention_transformer import MultiViewGlobalAttentionTransformer

    cls = {"alternating": MultiViewAlternatingAttentionTransformer,
           "alternating-ifr": MultiViewAlternatingAttentionTransformerIFR,
           "global": MultiViewGlobalAttentionTransformer}[kind]
    kw = dict(name="t", input_embed_dim=16, depth=4, dim=16, num_heads=2, use_rand_idx_pe_for_non_reference_views=False)
    if kind == "alternating-ifr":
        kw["indices"] = [1, 2]
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = cls(**kw).eval()
    for m in model.modules():
        if hasattr(m, "fused_attn"):
            m.fused_attn = fused
    return model, mod


@pytest.mark.parametrize("kind", ["alternating", "alternating-ifr", "global"])
@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("extra", [(0, 0), (1, 1)])  # (per-view tokens after patches, global tokens at the end)
def test_uniception_transformers(kind, fused, extra):
    from uniception.models.info_sharing.base import MultiViewTransformerInput

    model, _ = _uniception(kind, fused)
    B, V, h, w = 2, 3, 3, 4
    g = torch.Generator().manual_seed(1)
    feats = [torch.randn(B, 16, h, w, generator=g) for _ in range(V)]
    tok = torch.rand(B, V, h, w, generator=g) < 0.3
    tok[:, :, 0, 0] = True
    tok[:, :, -1, -1] = False
    per_view = [torch.randn(B, 16, extra[0], generator=g) for _ in range(V)] if extra[0] else None
    scale = torch.randn(B, 16, extra[1], generator=g) if extra[1] else None

    def run(features):
        out = model(MultiViewTransformerInput(features=features, additional_input_tokens_per_view=per_view,
                                              additional_input_tokens=scale))
        out = out[0] if isinstance(out, tuple) else out
        return torch.stack(out.features, 1), out  # (B, V, C, h, w)

    changed = [torch.where(tok[:, v].unsqueeze(1), torch.randn(B, 16, h, w, generator=g) * 5, feats[v]) for v in range(V)]
    spy = WeightSpy(lambda rows, n: oracle_key_mask(tok, rows, n, suffix=extra[0], global_end=extra[1]))
    session, (a, out_a), (b, out_b), (plain_a, _), (plain_b, _) = masked_twin_runs(model, tok, run, feats, changed, spy,
                                                                                     patch_size=1)
    static = (~tok).unsqueeze(2).expand_as(a)
    assert torch.equal(a[static], b[static])
    assert not torch.equal(plain_a[static], plain_b[static])
    if extra[1]:
        assert torch.equal(out_a.additional_token_features, out_b.additional_token_features)
    if extra[0]:
        assert all(torch.equal(x, y) for x, y in zip(out_a.additional_token_features_per_view,
                                                     out_b.additional_token_features_per_view))
    assert spy.calls == 4 and max(spy.max_on_dynamic) == 0.0
    roles = [r["role"] for r in session.report()]
    assert roles == (["global", "frame"] * 2 if kind.startswith("alternating") else ["global"] * 4)
    session.assert_covered()
    assert no_hooks_left(model)


# ------------------------------------------------------------------ VGGT-style through the generic path
class Wrapped(torch.nn.Module):
    """Hides the stand-in from its own adapter, so the generic fallback must infer the layout."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, x):
        return self.inner(x)


def test_vggt_style_layout_through_the_generic_path():
    from maskattn.testing import TinyReconstructor

    model = Wrapped(TinyReconstructor(patch_size=P, dim=32, heads=2, n_special=5, special="prefix"))
    images, masks = _frames_case(3, 3, 3, seed=11)
    tok = token_grid(masks, P)
    other = perturb(images, masks, 12)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        a, b = model(images), model(other)
    assert session.plan.adapter == "generic"
    assert torch.equal(a["pose"], b["pose"]) and torch.equal(a["patch_tokens"][~tok], b["patch_tokens"][~tok])
    assert all(r["calls"] and not r["passed"] and r["layouts"] == ["followed: every key's own origin"]
               for r in session.report())  # every call decided from its keys' origins, none passed
    session.assert_covered()
