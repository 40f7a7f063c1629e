"""``heads=True`` where head inputs are per-view grids cut from a global sequence and stacked view-major (MapAnything):
the patch tokens are followed through ``chunk`` / ``split`` / ``stack`` / view-major ``cat`` / frame-boundary slices
into a dataclass head input, so pooled poses and convolutional outputs at static pixels are bit-identical — with the
twins: ``heads=False`` moves them, a misread row order moves them, a dropped rule or an unfollowed op refuses.

``ViewMajor`` is a CPU stand-in for MapAnything's structure (``mapanything.models.MapAnything.forward`` and
UniCeption's alternating-attention transformer, commit f7ebafb); the last tests run the real code when it is there.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from maskattn import MaskAttnError, TokenLayout, verify
from maskattn.masking import provenance
from maskattn.testing.families import availability, build
from tests.conftest import as_test_layout  # noqa: E402

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

P, C = 8, 16


@dataclass
class LayeredInput:  # as uniception's PredictionHeadLayeredInput
    list_features: list
    target_output_shape: tuple


class Attention(nn.Module):
    def __init__(self):
        super().__init__()
        self.qkv, self.proj = nn.Linear(C, 3 * C), nn.Linear(C, C)

    def forward(self, x):
        R, N, _ = x.shape
        q, k, v = self.qkv(x).reshape(R, N, 3, 2, C // 2).permute(2, 0, 3, 1, 4).unbind(0)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(R, N, C))


class Head(nn.Module):
    """A DPT-like convolution over two layers of grids, upsampled, and a pose pooled over all patch tokens."""

    def __init__(self):
        super().__init__()
        self.conv, self.pose = nn.Conv2d(2 * C, 2, 3, padding=1), nn.Linear(C, 7)

    def forward(self, inp: LayeredInput):
        first, last = inp.list_features
        dense = F.interpolate(self.conv(torch.cat([first, last], dim=1)), size=inp.target_output_shape, mode="bilinear")
        return dense, self.pose(last.mean((2, 3)))


class ViewMajor(nn.Module):
    """Images (B, V, 3, H, W) → per-view dicts; inside, MapAnything's layout moves (rows v·B + b at the heads)."""

    def __init__(self, seed=0, lose=None):
        super().__init__()
        torch.manual_seed(seed)
        self.patch = nn.Conv2d(3, C, P, P)
        self.cls, self.scale = nn.Parameter(torch.randn(1, C, 1)), nn.Parameter(torch.randn(1, 1, C))
        self.global_attn, self.frame_attn, self.head = Attention(), Attention(), Head()
        self.lose = lose  # None, or "roll": one head input computed by an op maskattn does not follow

    def forward(self, images):
        B, V, _, H, W = images.shape
        x = self.patch(images.flatten(0, 1))  # rows b·V + v
        h, w = x.shape[-2:]
        x = x.view(B, V, C, h, w).transpose(0, 1).reshape(V * B, C, h, w)  # view-major, as torch.cat(views)
        feats = x.chunk(V, dim=0)
        per_view = [torch.cat([f.reshape(B, C, h * w), self.cls.expand(B, -1, -1)], dim=2) for f in feats]
        N = h * w + 1  # patches, then the view's cls
        seq = torch.stack(per_view, dim=1).permute(0, 1, 3, 2).reshape(B, V * N, C)
        seq = torch.cat([seq, self.scale.expand(B, -1, -1)], dim=1)
        seq = torch.cat([seq[:, :N] + 1.0, seq[:, N:V * N], seq[:, V * N:]], dim=1)  # the reference view marked
        seq = seq + self.global_attn(seq)
        frames = seq[:, :V * N].reshape(B * V, N, C)
        frames = frames + self.frame_attn(frames)
        seq = torch.cat([frames.reshape(B, V * N, C), seq[:, V * N:]], dim=1)
        grids = seq[:, :V * N].reshape(B, V, N, C)[:, :, :h * w].reshape(B, V, h, w, C).permute(0, 1, 4, 2, 3)
        last = torch.cat([g.squeeze(1) for g in grids.split(1, dim=1)], dim=0)
        if self.lose == "roll":
            last = last.roll(1, dims=-1)
        dense, pose = self.head(LayeredInput([torch.cat(feats, dim=0), last], (H, W)))
        return [{"depth": dense[v * B:(v + 1) * B], "pose": pose[v * B:(v + 1) * B]} for v in range(V)]


def _case(seed, B, V=3, h=3, w=4):
    rng = np.random.default_rng(seed)
    images = as_test_layout(torch.from_numpy(rng.random((B, V, 3, h * P, w * P), dtype=np.float32)))
    tokens = rng.random((B, V, h, w)) < 0.3
    tokens[:, :, -1, -1] = False  # a static patch in every frame
    tokens[B - 1, 0, 0, 0] = True  # and a dynamic one in the last batch element's first view only
    masks = torch.from_numpy(tokens).repeat_interleave(P, 2).repeat_interleave(P, 3)
    return images, masks


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([1, 2]))
def test_view_major_heads_are_exact_and_the_paper_method_moves_them(seed, B):
    model = ViewMajor(seed % 7)
    images, masks = _case(seed, B)
    report = verify(model, images, masks, heads=["head"], seeds=1)
    assert report.exact, str(report)
    moved = {o.name for o in verify(model, images, masks, seeds=1).outputs if not o.identical}
    assert "[0].pose" in moved and "[0].depth" in moved  # twin: heads=False lets the head see dynamic features


def _spans_only(monkeypatch):
    """The heads' inputs placed by spans alone (no fallback to the origin maps), so a span rule's twin shows."""
    from maskattn.masking import heads as heads_door

    monkeypatch.setattr(heads_door, "_by_origins", lambda session, name, path, t, lost: (t, False))


def test_a_misread_row_order_would_move_them(monkeypatch):
    """Twin of the view-major rule: read the rows v·B + b as b·V + v and the outputs at static pixels move."""
    _spans_only(monkeypatch)
    model = ViewMajor(1)
    images, masks = _case(5, 2)
    original = provenance._cat_views

    def misread(spans, axis, out):
        ok = original(spans, axis, out)
        span = provenance.span_of(out)
        if ok and span is not None:
            provenance.carry(out, replace(span, axes=tuple("bs" if a == "sb" else a for a in span.axes)))
        return ok

    monkeypatch.setattr(provenance, "_cat_views", misread)
    assert not verify(model, images, masks, heads=["head"], seeds=1).exact


@pytest.mark.parametrize("rule", ["_follow_stack", "_follow_pieces", "_cat_views"])
def test_a_dropped_rule_refuses_instead_of_leaving_dynamic_tokens_in(monkeypatch, rule):
    model = ViewMajor(2)
    images, masks = _case(3, 2)
    layout = TokenLayout(suffix=1, global_end=1)  # given, so that only the heads depend on following the tokens
    assert verify(model, images, masks, heads=["head"], seeds=1, layout=layout).exact
    monkeypatch.setattr(provenance, rule, lambda *a, **k: False)
    assert verify(model, images, masks, heads=["head"], seeds=1, layout=layout).exact  # the origin maps place them
    _spans_only(monkeypatch)  # twin: without that fallback the dropped rule refuses
    with pytest.raises(MaskAttnError, match="head head.*does not follow"):
        verify(model, images, masks, heads=["head"], seeds=1, layout=layout)


def test_one_unfollowed_input_among_followed_ones_is_refused_by_name(monkeypatch):
    model = ViewMajor(3, lose="roll")
    images, masks = _case(4, 1)
    assert verify(model, images, masks, heads=["head"], seeds=1).exact  # spans lose the roll; origin maps follow it
    _spans_only(monkeypatch)
    with pytest.raises(MaskAttnError, match=r"list_features\[1\]"):
        verify(model, images, masks, heads=["head"], seeds=1)


# ---- the real MapAnything code (random init) --------------------------------------------------------------------
AVAILABLE = availability()
POSE = ("cam_trans", "cam_quats")
PIXELS = ("ray_directions", "depth_along_ray", "conf", "pts3d_cam")


def _mapanything_case(B):
    H, W, S = 28, 42, 3
    g = torch.Generator().manual_seed(B)
    images = as_test_layout(torch.rand(B, S, 3, H, W, generator=g))
    masks = torch.zeros(B, S, H, W, dtype=torch.bool)
    masks[B - 1, 0, :14, :14] = True
    masks[0, 2, 14:, 14:28] = True
    return images, masks


@pytest.fixture(scope="module")
def mapanything():
    if AVAILABLE["mapanything"] is not None:
        pytest.skip(AVAILABLE["mapanything"])
    return build("mapanything", seed=0)


def _run(fam, **kw):
    def run(model, images):
        with torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):
            return model(fam.inputs(images), **kw)
    return run


def _infer(fam):
    def run(model, images):
        with torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):  # infer prints its mini-batch size on CPU
            return model.infer(fam.inputs(images))
    return run


def test_mapanything_infer_with_heads_true_is_exact(mapanything):
    """The README's usage: ``model.infer`` (amp, mini-batched heads, post-processing) with camera poses and intrinsics."""
    images, masks = _mapanything_case(1)
    report = verify(mapanything.model, images, masks, call=_infer(mapanything), seeds=1, heads=True)
    assert report.exact, str(report)
    assert {"[0].camera_poses", "[0].intrinsics", "[0].depth_z"} <= {o.name for o in report.outputs}


@pytest.mark.parametrize("B, kw", [(1, {}), (2, {"memory_efficient_inference": True, "minibatch_size": 1}),
                                   (2, {"memory_efficient_inference": True, "minibatch_size": 5})])
def test_mapanything_heads_true_is_exact(mapanything, B, kw):
    """Whole, and with the heads run on mini-batches of view-major rows that cut views apart (rows 0–4, then 5)."""
    images, masks = _mapanything_case(B)
    report = verify(mapanything.model, images, masks, call=_run(mapanything, **kw), seeds=1, heads=True)
    assert report.exact, str(report)
    names = {o.name for o in report.outputs}
    assert {f"[0].{k}" for k in POSE + PIXELS} <= names
    if B == 1:  # twin: the paper's method moves the pose and the per-pixel outputs of the view with dynamic pixels
        plain = verify(mapanything.model, images, masks, call=_run(mapanything, **kw), seeds=1)
        assert {f"[0].{k}" for k in POSE + PIXELS} <= set(plain.not_exact())
