"""Issue 12: ``heads=True`` keeps dynamic tokens out of the prediction heads, so pooled poses and convolutional
per-pixel outputs at static pixels are bit-identical — on the stand-in's pooled / convolutional heads (with the
twin: ``heads=False`` moves them) and on the real families whose heads take followed patch tokens."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError, mask_dynamic, verify
from maskattn.testing import TinyReconstructor
from maskattn.testing.families import availability, build
from tests.conftest import as_test_layout, random_masks

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

P = 8


def _case(seed, S=3, h=3, w=4):
    rng = np.random.default_rng(seed)
    images = as_test_layout(torch.from_numpy(rng.random((1, S, 3, h * P, w * P), dtype=np.float32)))
    masks = random_masks(rng, 1, S, h * P, w * P, 0.3)
    masks[0, 0, :P, :P] = True
    masks[0, :, -P:, -P:] = False  # a static patch in every frame
    return images, masks


def _model(pose="pooled", dense="conv", **kw):
    return TinyReconstructor(patch_size=P, dim=32, heads=2, depth=1, pose_head=pose, dense_head=dense, **kw)


@given(st.integers(0, 2**31 - 1), st.sampled_from(["sdpa", "manual"]), st.booleans())
def test_heads_true_makes_pooled_pose_and_conv_depth_exact(seed, attention, cross):
    model = _model(attention=attention, cross_attention=cross)
    images, masks = _case(seed)
    report = verify(model, images, masks, heads=True, seeds=1)
    assert report.exact, str(report)
    moved = {o.name for o in verify(model, images, masks, seeds=1).outputs if not o.identical}
    assert {"pose", "depth"} <= moved  # twin: the paper's method (heads=False) lets them see dynamic features


def test_heads_value_is_the_frames_static_mean():
    """The pooled pose with heads=True equals the pose computed from the static patch tokens' average alone."""
    model = _model(dense="linear")
    images, masks = _case(3)
    seen = {}
    with torch.no_grad(), mask_dynamic(model, masks, heads=True):
        # registered after the block's own hook, so it sees the input as the head receives it
        handle = model.pose_head.register_forward_pre_hook(lambda m, a: seen.setdefault("in", a[0].detach().clone()))
        try:
            out = model(images)
        finally:
            handle.remove()
    from tests.conftest import token_grid

    dyn = token_grid(masks, P).reshape(3, -1)
    x = seen["in"]  # (B·S, hw, C) as the head saw it
    for f in range(3):
        static_mean = x[f][~dyn[f]].mean(0)
        assert torch.allclose(x[f][dyn[f]], static_mean.expand_as(x[f][dyn[f]]), atol=1e-6)
    assert torch.isfinite(out["pose"]).all()


def test_heads_true_refuses_a_model_without_named_heads_and_bad_values():
    timm = pytest.importorskip("timm")
    vit = timm.create_model("vit_small_patch14_dinov2", pretrained=False, img_size=28, num_classes=0).eval()
    with pytest.raises(MaskAttnError, match="heads="):
        mask_dynamic(vit, torch.zeros(1, 28, 28, dtype=torch.bool), heads=True)
    with pytest.raises(MaskAttnError, match="heads="):
        mask_dynamic(_model(), torch.zeros(1, 2, 16, 16, dtype=torch.bool), heads="depth_head")
    with pytest.raises(MaskAttnError, match="no module"):
        mask_dynamic(_model(), torch.zeros(1, 2, 16, 16, dtype=torch.bool), heads=["nothing*"])


def test_a_head_whose_patch_tokens_cannot_be_followed_is_refused():
    class Opaque(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = _model()
            self.head = torch.nn.Linear(32, 1)

        def forward(self, images):
            # positions lost on purpose: an op the origins do not follow (a roll is followed: its tokens are placed)
            tokens = torch.fft.fft(self.inner(images)["patch_tokens"].flatten(1, 3), dim=1).real
            return self.head(tokens)

    model = Opaque()
    images, masks = _case(1)
    with pytest.raises(MaskAttnError, match="head head"):
        with torch.no_grad(), mask_dynamic(model, masks, heads=["head"]):
            model(images)


AVAILABLE = availability()


@pytest.mark.parametrize("name, exact", [("da3", ["depth", "depth_conf", "extrinsics", "intrinsics"]),
                                         ("pi3", ["points", "local_points", "conf", "camera_poses"]),
                                         ("vggt", ["pose_enc", "depth", "world_points"])])
def test_heads_true_on_real_families(name, exact):
    if AVAILABLE[name] is not None:
        pytest.skip(AVAILABLE[name])
    fam = build(name, seed=0)
    H, W, S = 56, 70, 3
    images = as_test_layout(fam.example(frames=S, height=H, width=W))
    masks = torch.zeros(1, S, H, W, dtype=torch.bool)
    masks[0, 0, :14, :28] = True
    with_heads = verify(fam.model, images, masks, call=fam.run, seeds=1, heads=True)
    for out in exact:
        check = next(o for o in with_heads.outputs if o.name == out)
        assert check.identical, str(with_heads)
    assert with_heads.attention_exact and with_heads.tokens_exact


def test_reconstruct_heads_flag_reaches_the_model_and_the_summary(tmp_path):
    import json

    from maskattn.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "12", "--size", "28", "28"]) == 0
    prior = ["prior", "--instances", str(tmp_path / "s" / "instances"), "--hands", "hand",
             "--onsets", str(tmp_path / "s" / "onsets.json"), "--out", str(tmp_path / "p")]
    assert main(prior) == 0
    run = ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--masks", str(tmp_path / "p" / "cumulative"),
           "--model", "standin", "--variant", "cumulative", "--chunk", "8", "--overlap", "4", "--stitch", "centers"]
    assert main(run + ["--heads", "--out", str(tmp_path / "r1")]) == 0
    assert json.loads((tmp_path / "r1" / "summary.json").read_text())["heads"] is True
    assert main(run + ["--out", str(tmp_path / "r0")]) == 0  # twin: off by default
    assert json.loads((tmp_path / "r0" / "summary.json").read_text())["heads"] is False


def test_cli_verify_heads_fails_when_an_output_moved(monkeypatch, capsys):
    """`maskattn verify --heads` exits 1 when an output at static pixels moved, though attention and tokens are exact;
    without --heads (the paper's method, heads read dynamic tokens) the same report passes."""
    import maskattn
    from maskattn.cli.main import main

    class Report:
        attention_exact = tokens_exact = True
        exact = False
        summary = "moved: pose"

        def __str__(self):
            return "table"

    monkeypatch.setattr(maskattn, "verify", lambda *a, **k: Report())
    assert main(["verify", "--model", "standin", "--heads"]) == 1
    assert main(["verify", "--model", "standin"]) == 0
    Report.exact = True
    assert main(["verify", "--model", "standin", "--heads"]) == 0


class _Scaling(torch.nn.Module):
    """A head that doubles its input in place before reading it (``edits``), or only reads it."""

    def __init__(self, edits):
        super().__init__()
        self.edits, self.linear = edits, torch.nn.Linear(32, 2)

    def forward(self, tokens):
        return self.linear(tokens.mul_(2) if self.edits else tokens).mean(dim=(2, 3))  # pooled over each frame


class _TwoHeadsOneInput(torch.nn.Module):
    """Two heads reading the same patch tokens (as VGGT's depth and point heads read the same block outputs)."""

    def __init__(self, edits=False):
        super().__init__()
        self.inner = _model()
        self.first, self.second = _Scaling(edits), _Scaling(False)

    def forward(self, images):
        tokens = self.inner(images)["patch_tokens"]
        return {"a": self.first(tokens), "b": self.second(tokens)}


def _outputs(model, images, masks):
    with torch.no_grad(), mask_dynamic(model, masks, heads=["first", "second"]) as session:
        return model(images), session


@pytest.mark.parametrize("edits", [False, True])
def test_heads_reading_one_tensor_share_its_replacement_with_the_same_outputs(monkeypatch, edits):
    from maskattn.masking import heads as heads_door

    model = _TwoHeadsOneInput(edits)
    images, masks = _case(3)
    assert verify(model, images, masks, heads=["first", "second"], seeds=1).exact
    made, remember = [], heads_door._remember  # called once per replacement made
    monkeypatch.setattr(heads_door, "_remember", lambda *a: made.append(1) or remember(*a))
    shared, session = _outputs(model, images, masks)
    # one replacement for both heads; a head that wrote into it leaves the next one a fresh replacement
    assert len(made) == (2 if edits else 1) and session.stats_heads == {"first": 1, "second": 1}
    monkeypatch.setattr(heads_door, "_reused", lambda *a: None)  # every head its own replacement
    alone, _ = _outputs(model, images, masks)
    assert all(torch.equal(shared[k], alone[k]) for k in alone)


def test_twin_a_replacement_reused_after_a_head_wrote_into_it_changes_the_next_heads_output(monkeypatch):
    from maskattn.masking import heads as heads_door

    model = _TwoHeadsOneInput(edits=True)
    images, masks = _case(3)
    monkeypatch.setattr(heads_door, "_reused", lambda *a: None)
    alone, _ = _outputs(model, images, masks)

    def stale(session, t, span):  # whatever was made for this tensor, even after a head wrote into it
        hit = session._tls.replaced.get(id(t))
        return None if hit is None else hit[3]

    monkeypatch.setattr(heads_door, "_reused", stale)
    stale, _ = _outputs(model, images, masks)  # the second head reads the first head's doubled tokens
    assert torch.equal(stale["a"], alone["a"]) and not torch.equal(stale["b"], alone["b"])
