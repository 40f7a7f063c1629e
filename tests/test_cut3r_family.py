"""CUT3R (CUT3R/CUT3R) under the plain ``with mask_dynamic(model, masks):`` on its own code (a small random build,
CPU; ``maskattn.models.cut3r``), called as it is: ``model(views)`` and ``model.forward_recurrent(views, device)``,
its own loops over the frames.

What holds, per output:

- One frame: every output (``pts3d_in_self_view``, ``conf_self``, ``rgb``, ``camera_pose``,
  ``pts3d_in_other_view``, ``conf``) is bit-identical at static pixels when only dynamic pixels change — the
  image decoder's self-attention over [pose token, patches], the state ← image cross-attention and the head's
  attention are masked from the keys' origins (the encoder's ``full_out[i][img_masks_flat] += …`` followed) —
  once the local memory's calls are left unmasked on purpose (``skip``; a single frame never reads the memory).
- A stream (4 frames, B ∈ {1, 2}, either loop, plain block and ``heads=True``): every output of every frame is
  bit-identical at its static pixels. ``_get_img_level_feat``'s mean over a frame's patch tokens, which queries and
  writes the local memory, is taken over its static tokens under a block (``maskattn.masking.adapters.cut3r``;
  upstream's own where none is dynamic). The twins: without a block frame 0's dynamic pixels move every later
  frame's outputs; with upstream's mean under the block the memory write is refused, naming the mean.

Skipped unless ``MASKATTN_CUT3R_PATH`` names a checkout (docs/MODELS.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import os

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn import mask_dynamic, verify
from maskattn.errors import MaskAttnError
from maskattn.models.upstream import availability, build

pytestmark = pytest.mark.exactness

AVAILABLE = availability(("cut3r",))["cut3r"]
H, W, P = 32, 48, 16
OUTPUTS = ("pts3d_in_self_view", "conf_self", "rgb", "camera_pose", "pts3d_in_other_view", "conf")
MEMORY = ["pose_retriever.*"]  # the local memory's read and write blocks


@pytest.fixture(scope="module")
def fam():
    if AVAILABLE is not None:
        pytest.skip(AVAILABLE)
    return build("cut3r", seed=0)


def _masks(B, S, dynamic_frames=None):
    masks = torch.zeros(B, S, H, W, dtype=torch.bool)
    frames = range(S) if dynamic_frames is None else dynamic_frames
    for s in frames:
        masks[0, s, (s % 2) * P:(s % 2 + 1) * P, (s % 3) * P:(s % 3 + 1) * P] = True
    if B > 1:
        masks[1, 0, P:, P:2 * P] = True
    return masks


def _changed(images, masks, seed=7):
    other = images.clone()
    noise = torch.rand(images.shape, generator=torch.Generator().manual_seed(seed))
    m = masks[:, :, None].expand_as(images)
    other[m] = noise[m]
    return other


def _moved(a, b, masks):
    """Per '[frame].output': whether it differs at the frame's static pixels (camera_pose: when any pixel is static)."""
    out = {}
    for s in range(len(a)):
        static = ~masks[:, s]
        for k in OUTPUTS:
            x, y = a[s][k], b[s][k]
            if x.ndim == 2:  # camera_pose (B, 7): one per frame
                out[f"[{s}].{k}"] = not torch.equal(x, y)
                continue
            sel = static[..., None].expand_as(x) if x.ndim == 4 else static
            out[f"[{s}].{k}"] = not torch.equal(x[sel], y[sel])
    return out


def _recurrent(fam, images):
    with torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):
        return fam.model.forward_recurrent(fam.inputs(images), "cpu")[0]


@pytest.mark.parametrize("B", [1, 2])
def test_one_frame_every_output_exact_at_static_pixels(fam, B):
    images = fam.example(frames=1, height=H, width=W, batch=B)
    masks = _masks(B, 1)
    other = _changed(images, masks)
    with mask_dynamic(fam.model, masks, skip=MEMORY) as session:
        a, b = fam.run(fam.model, images), fam.run(fam.model, other)
    moved = _moved(a, b, masks)
    assert len(moved) == len(OUTPUTS) and not any(moved.values()), moved
    # the calls whose keys hold patches were masked; those whose keys are the state passed, proven patch-free
    for name in ("enc_blocks.0.attn", "dec_blocks.0.attn", "dec_blocks.1.attn", "dec_blocks_state.0.cross_attn",
                 "dec_blocks_state.1.cross_attn", "downstream_head.final_transform.0.attn"):
        assert session.stats[name].masked > 0, (name, session.stats[name])
    for name in ("dec_blocks.0.cross_attn", "dec_blocks.1.cross_attn", "dec_blocks_state.0.attn"):
        stats = session.stats[name]
        assert stats.calls == stats.passed > 0 and any("proven" in x for x in stats.layouts), (name, stats)
    c, d = fam.run(fam.model, images), fam.run(fam.model, other)
    assert all(_moved(c, d, masks).values())  # twin: without the block every output moves


@contextlib.contextmanager
def _upstreams_mean():
    """The twin's setting: the adapter without its static mean (upstream's ``_get_img_level_feat`` under the block)."""
    from maskattn.masking.adapters import cut3r as adapter

    plan = adapter.plan
    adapter.plan = lambda model: dataclasses.replace(plan(model), scopes=[])
    try:
        yield
    finally:
        adapter.plan = plan


@pytest.mark.parametrize("loop, B, heads", [("forward", 1, False), ("forward", 2, False), ("forward_recurrent", 1, False),
                                             ("forward_recurrent", 2, True), ("forward", 1, True)])
def test_a_stream_is_exact_at_every_frames_static_pixels(fam, loop, B, heads):
    """Four frames through either loop: every output of every frame bit-identical at its static pixels, the pose
    token included — the image-level mean that queries and writes the local memory is taken over static tokens."""
    S = 4
    images = fam.example(frames=S, height=H, width=W, batch=B)
    masks = _masks(B, S)
    other = _changed(images, masks)

    def run(x):
        return _recurrent(fam, x) if loop == "forward_recurrent" else fam.run(fam.model, x)

    with mask_dynamic(fam.model, masks, heads=heads, images=images if loop == "forward_recurrent" else None) as session:
        a = run(images)
    with mask_dynamic(fam.model, masks, heads=heads, images=other if loop == "forward_recurrent" else None):
        b = run(other)
    moved = _moved(a, b, masks)
    assert len(moved) == S * len(OUTPUTS) and not any(moved.values()), moved
    assert session.stats["pose_retriever.write_blocks.0.cross_attn"].calls > 0
    assert all(_moved(run(images), run(other), masks).values())  # twin: without the block every output moves


def test_twin_upstreams_mean_under_the_block_is_refused_naming_it(fam):
    """Without the static mean the block meets upstream's mean at the memory write and refuses it: no key mask can
    keep the dynamic tokens out of one token that averages them."""
    images = fam.example(frames=3, height=H, width=W)
    with _upstreams_mean(), pytest.raises(MaskAttnError) as caught:
        with mask_dynamic(fam.model, _masks(1, 3)):
            fam.run(fam.model, images)
    text = str(caught.value)
    assert "pose_retriever.write_blocks.0.cross_attn" in text and "mean over patch tokens" in text, text
    assert "no key mask can keep the dynamic ones out" in text and "Fix:" in text, text


def test_the_static_mean_is_upstreams_where_no_pixel_is_dynamic(fam):
    images = fam.example(frames=3, height=H, width=W)
    with mask_dynamic(fam.model, torch.zeros(1, 3, H, W, dtype=torch.bool)):
        a = fam.run(fam.model, images)
    b = fam.run(fam.model, images)
    assert all(torch.equal(a[s][k], b[s][k]) for s in range(3) for k in OUTPUTS)
    with mask_dynamic(fam.model, _masks(1, 3)):  # twin: with dynamic pixels the outputs differ from upstream's
        c = fam.run(fam.model, images)
    assert any(not torch.equal(c[s][k], b[s][k]) for s in range(1, 3) for k in OUTPUTS)


def test_a_frame_with_every_patch_dynamic_is_refused(fam):
    images = fam.example(frames=2, height=H, width=W)
    masks = torch.zeros(1, 2, H, W, dtype=torch.bool)
    masks[0, 1] = True
    with pytest.raises(MaskAttnError, match=r"at least one static patch.*every patch dynamic in frame 1 \(batch row 0\)"):
        with mask_dynamic(fam.model, masks):
            fam.run(fam.model, images)
    masks[0, 1, :P, :P] = False  # twin: one static patch is enough
    with mask_dynamic(fam.model, masks):
        fam.run(fam.model, images)


def test_a_second_block_on_the_same_geometry_is_exact_again(fam):
    images = fam.example(frames=3, height=H, width=W)
    masks = _masks(1, 3)
    other = _changed(images, masks)
    outs = []
    for x in (images, other, images):
        with mask_dynamic(fam.model, masks):
            outs.append(fam.run(fam.model, x))
    assert not any(_moved(outs[0], outs[1], masks).values())
    assert all(torch.equal(outs[0][s][k], outs[2][s][k]) for s in range(3) for k in OUTPUTS)


def test_twin_frame_0s_dynamic_pixels_move_every_later_frames_outputs(fam):
    """Why a stream must be refused: only frame 0 has dynamic pixels, and they reach every output of frames 1, 2
    (through the state and through the mean written into the memory) when nothing is masked."""
    S = 3
    images = fam.example(frames=S, height=H, width=W)
    masks = _masks(1, S, dynamic_frames=[0])
    other = _changed(images, masks)
    moved = _moved(fam.run(fam.model, images), fam.run(fam.model, other), masks)
    assert all(v for k, v in moved.items() if not k.startswith("[0]")), moved


# ------------------------------------------------------------------ the CPU RoPE
def _croco_fallback_rope():
    """croco's PyTorch RoPE2D from the checkout (its table lookup; the CUDA cuRoPE2D is not built here)."""
    from maskattn.models.croco import _own_modules

    if AVAILABLE is not None:
        pytest.skip(AVAILABLE)
    with _own_modules(os.path.join(os.environ["MASKATTN_CUT3R_PATH"], "src", "croco")), \
            contextlib.redirect_stdout(io.StringIO()):
        return importlib.import_module("models.pos_embed").RoPE2D


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 9), heads=st.integers(1, 3), quarter=st.integers(1, 4))
def test_cpu_rope_is_croco_fallback_bit_for_bit_at_nonnegative_positions_and_inverts_at_negative_ones(seed, n, heads, quarter):
    from maskattn.models.cut3r import _RoPE2D

    Fallback = _croco_fallback_rope()
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(2, heads, n, 4 * quarter, generator=g)
    pos = torch.randint(0, 12, (2, n, 2), generator=g)
    ours, theirs = _RoPE2D(100.0), Fallback(freq=100.0)
    assert torch.equal(ours(tokens, pos), theirs(tokens, pos))  # the same float32 arithmetic, bit for bit
    # a position −1 (CUT3R's pose token) rotates back what +1 rotated; croco's table lookup cannot take it
    back = ours(ours(tokens, pos.abs() + 1), -(pos.abs() + 1))
    assert torch.allclose(back, tokens, atol=1e-5, rtol=0)
    with pytest.raises((IndexError, RuntimeError)):
        theirs(tokens, -torch.ones_like(pos))
    # twin: the check can fail — y and x positions swapped rotate differently unless they agree
    if not torch.equal(pos[..., 0], pos[..., 1]):
        assert not torch.equal(ours(tokens, pos.flip(-1)), theirs(tokens, pos))


@pytest.mark.parametrize("heads", [False, True])
def test_verify_certifies_a_stream(fam, heads):
    """``verify`` on four frames: every output exact at static pixels, no weight on a masked key, and its independent
    audit (keys that change with the dynamic pixels, found from the pixels) finds none weighted."""
    report = verify(fam.model, fam.example(frames=4, height=H, width=W), _masks(1, 4), call=fam.run, seeds=1,
                    heads=heads)
    assert report.exact and report.max_weight_on_changed_keys == 0.0, str(report)
    assert all(o.identical and o.moves_unmasked for o in report.outputs), str(report)


def test_twin_verify_sees_upstreams_mean_with_the_memory_skipped(fam):
    """The audit can fail: with upstream's mean and the local memory left unmasked on purpose (``skip``), one frame's
    outputs are bit-identical at static pixels, but the memory write gives the mean — its one key, which changes
    with the dynamic pixels — weight > 0, so ``verify`` does not vouch for it."""
    with _upstreams_mean():
        report = verify(fam.model, fam.example(frames=1, height=H, width=W), _masks(1, 1), call=fam.run, seeds=1,
                        skip=MEMORY)
    assert all(o.identical for o in report.outputs), str(report)
    assert report.max_weight_on_changed_keys > 0 and not report.exact, str(report)


def test_cli_verify(capsys):
    """``maskattn verify --model cut3r`` (4 frames through its loop; ``verify``'s own twin, unmasked, moves every
    output): exit 0 with every output of every frame exact, the pose token included."""
    if AVAILABLE is not None:
        pytest.skip(AVAILABLE)
    from maskattn.cli.main import main

    assert main(["verify", "--model", "cut3r", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "exact: True" in out and "largest weight on a masked key 0.0" in out and "[3].camera_pose" in out
