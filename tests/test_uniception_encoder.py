"""mask_dynamic on UniCeption's DINOv2 encoder — MapAnything's image encoder — built offline.

``DINOv2Encoder`` always calls ``torch.hub.load("facebookresearch/dinov2", …)``, which would go to
GitHub. Here ``torch.hub.load`` is redirected (for this test only) to a local hub directory whose
``hubconf.py`` builds the real DINOv2 ``DinoVisionTransformer`` from the PyPI ``dinov2`` package with
random weights. The current hub version also returns ``x_norm_regtokens`` (empty without registers),
which the 2023 PyPI release lacks; the hubconf adds that one key. UniCeption then wraps every
attention in its ``_AttentionWrapper`` (SDPA with ``attn_bias`` passed positionally), which is what
maskattn must mask.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch

from tests.conftest import (as_test_layout, WeightSpy, masked_twin_runs, no_hooks_left, oracle_key_mask, perturb, random_masks,
                            token_grid)

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

pytest.importorskip("uniception.models.encoders.dinov2", reason="uniception is not installed")
pytest.importorskip("dinov2.models.vision_transformer", reason="the dinov2 package (PyPI) is not installed")

HUBCONF = textwrap.dedent('''
    dependencies = ["torch"]
    import torch
    from dinov2.models import vision_transformer as vt

    def _with_reg_key(model):
        forward_features = model.forward_features
        def patched(x, masks=None):
            out = forward_features(x, masks)
            out["x_norm_regtokens"] = out["x_norm_patchtokens"][:, :0]
            return out
        model.forward_features = patched
        return model

    def dinov2_vits14(pretrained=False, **kw):
        return _with_reg_key(vt.vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0))
''')


@pytest.fixture
def encoder(tmp_path, monkeypatch):
    (tmp_path / "hubconf.py").write_text(HUBCONF)
    real_load = torch.hub.load

    def offline_load(repo, model, *args, **kwargs):
        assert repo == "facebookresearch/dinov2", repo
        kwargs.pop("force_reload", None)
        return real_load(str(tmp_path), model, *args, source="local", **kwargs)

    monkeypatch.setattr(torch.hub, "load", offline_load)
    from uniception.models.encoders.dinov2 import DINOv2Encoder

    torch.manual_seed(0)
    enc = DINOv2Encoder(name="enc", size="small", torch_hub_pretrained=False, keep_first_n_layers=3).eval()
    return enc


def test_uniception_dinov2_encoder(encoder):
    from uniception.models.encoders.base import ViTEncoderInput

    P, S, h, w = 14, 3, 3, 4
    rng = np.random.default_rng(0)
    images = as_test_layout(torch.from_numpy(rng.random((1, S, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, 1, S, h * P, w * P, 0.4)
    masks[0, 0, :P, :P] = True
    masks[0, -1, -P:, -P:] = False
    tok = token_grid(masks, P)

    def run(imgs):
        out = encoder(ViTEncoderInput(image=imgs[0], data_norm_type="dinov2"))
        return out.features, out.registers

    other = perturb(images, masks, 1)
    spy = WeightSpy(lambda rows, n: oracle_key_mask(tok, rows, n, prefix=1))
    session, (fa, ra), (fb, rb), (pa, _), (pb, _) = masked_twin_runs(encoder, masks, run, images, other, spy)
    static = (~tok[0]).unsqueeze(1).expand_as(fa)  # (S, C, h, w)
    assert torch.equal(fa[static], fb[static]) and torch.equal(ra, rb)
    assert not torch.equal(pa[static], pb[static])  # twin
    assert spy.calls == 3 and max(spy.max_on_dynamic) == 0.0
    assert [type(s.module).__name__ for s in session.sites] == ["_AttentionWrapper"] * 3
    session.assert_covered()
    assert no_hooks_left(encoder)


class MiniMapAnything(torch.nn.Module):
    """UniCeption's real encoder and info-sharing transformer arranged as MapAnything arranges them
    (its forward is not copied: only the documented wiring): the encoder runs on ``torch.cat(views)``
    (rows v·B + b), each view's cls goes *after* its patches, one scale token ends the global sequence."""

    def __init__(self, encoder, info_sharing):
        super().__init__()
        self.encoder, self.info_sharing = encoder, info_sharing
        self.scale_token = torch.nn.Parameter(torch.randn(encoder.enc_embed_dim))

    def forward(self, views):
        from uniception.models.encoders.base import ViTEncoderInput
        from uniception.models.info_sharing.base import MultiViewTransformerInput

        B = views[0].shape[0]
        out = self.encoder(ViTEncoderInput(image=torch.cat(views), data_norm_type="dinov2"))
        feats, regs = list(out.features.split(B)), list(out.registers.split(B))
        scale = self.scale_token[None, :, None].expand(B, -1, 1)
        res = self.info_sharing(MultiViewTransformerInput(features=feats, additional_input_tokens_per_view=regs,
                                                          additional_input_tokens=scale))
        res = res[0] if isinstance(res, tuple) else res  # the IFR variant also returns intermediates
        return torch.stack(res.features, 1), res.additional_token_features


MiniMapAnything.__module__ = "mapanything.models.mini"  # so the MapAnything adapter recognises it


def test_mapanything_adapter_on_mapanything_wiring(encoder):
    from uniception.models.info_sharing.alternating_attention_transformer import (
        MultiViewAlternatingAttentionTransformerIFR)

    torch.manual_seed(1)
    info = MultiViewAlternatingAttentionTransformerIFR(name="info", input_embed_dim=384, depth=4, dim=32, num_heads=2,
                                                       indices=[1, 2], use_rand_idx_pe_for_non_reference_views=False)
    model = MiniMapAnything(encoder, info).eval()
    P, B, V, h, w = 14, 2, 3, 3, 3
    rng = np.random.default_rng(2)
    images = as_test_layout(torch.from_numpy(rng.random((B, V, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, B, V, h * P, w * P, 0.4)
    masks[:, 0, :P, :P] = True
    masks[:, -1, -P:, -P:] = False
    tok = token_grid(masks, P)
    other = perturb(images, masks, 3)
    calls = []

    def oracle(rows, n):
        calls.append(rows)
        if len(calls) <= 3:  # the encoder's three blocks run first, on torch.cat(views)
            return oracle_key_mask(tok, rows, n, prefix=1, order="sb")
        return oracle_key_mask(tok, rows, n, suffix=1, global_end=1 if rows == B else 0)

    spy = WeightSpy(oracle)
    run = lambda imgs: model([imgs[:, v] for v in range(V)])  # noqa: E731
    session, (fa, sa), (fb, sb), (pa, _), (pb, _) = masked_twin_runs(model, masks, run, images, other, spy)
    static = (~tok).unsqueeze(2).expand_as(fa)
    assert session.plan.adapter == "mapanything"
    assert torch.equal(fa[static], fb[static]) and torch.equal(sa, sb)
    assert not torch.equal(pa[static], pb[static])
    assert spy.calls == 7 and max(spy.max_on_dynamic) == 0.0
    session.assert_covered()
    assert no_hooks_left(model)
