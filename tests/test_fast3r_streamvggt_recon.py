"""Fast3R and StreamVGGT as chunk reconstructors (``maskattn.models.fast3r_recon`` / ``streamvggt_recon``) on their own
code (small random builds, CPU): the geometry against upstream's functions and a hand check, the gating exact at
static pixels with ``heads=True`` (with its twin), and ``maskattn reconstruct --model <family> --random-init`` →
resume → ``maskattn eval`` through the CLI. Skipped unless the family's checkout variable is set (docs/MODELS.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from maskattn.models.upstream import availability
from tests.conftest import synth_clip

AVAILABLE = availability(("fast3r", "streamvggt"))
SIZE = {"fast3r": 64, "streamvggt": 56}  # a 48×64 frame: 48×64 (3×4 patches of 16), 42×56 (3×4 of 14)


def needs(family):
    return pytest.mark.skipif(AVAILABLE[family] is not None, reason=str(AVAILABLE[family]))


def _families():
    return [pytest.param(f, marks=needs(f)) for f in ("fast3r", "streamvggt")]


def _clip():
    from maskattn.testing import synthetic_sequence

    seq = synthetic_sequence(6, (48, 64), seed=2)
    rgb, masks = seq.rgb[:3], seq.dynamic()[:3]
    other = rgb.copy()
    other[masks] = np.random.default_rng(0).integers(0, 256, (int(masks.sum()), 3), dtype=np.uint8)
    assert masks.any() and (~masks).any()
    return rgb, other, masks


def _moved(a, b, static):
    return {"cam2world": not np.array_equal(a.cam2world, b.cam2world),
            **{k: not np.array_equal(getattr(a, k)[static], getattr(b, k)[static]) for k in ("depth", "conf", "points")}}


# ------------------------------------------------------------------ gating on a real chunk
@pytest.mark.parametrize("family", _families())
def test_gating_keeps_static_outputs_and_poses_exact_with_heads(family):
    """Only dynamic pixels change: with heads=True poses, depth, confidence and points at static pixels are bit-identical
    under gating; the twin (suppression none) moves all of them. Plain blocks (heads=False): the DPT heads' convolutions
    carry dynamic tokens into static pixels, so the outputs move (what verify reports for both families)."""
    from maskattn.models.pointmaps import reconstructor

    rgb, other, masks = _clip()
    frames = np.arange(len(rgb))
    r = reconstructor(family, input_size=SIZE[family], heads=True, intrinsics="nominal")
    moved = _moved(r(frames, rgb, masks, "gating"), r(frames, other, masks, "gating"), ~masks)
    assert not any(moved.values()), moved
    twin = _moved(r(frames, rgb, masks, "none"), r(frames, other, masks, "none"), ~masks)
    assert all(twin.values()), twin
    plain = r
    plain.heads = False  # the same build (building costs more than a chunk)
    moved = _moved(plain(frames, rgb, masks, "gating"), plain(frames, other, masks, "gating"), ~masks)
    assert moved["depth"] and moved["points"], moved
    if family == "streamvggt":  # its camera head reads the camera token only: exact without heads=True
        assert not moved["cam2world"], moved


# ------------------------------------------------------------------ geometry
@needs("fast3r")
def test_fast3r_cameras_recover_a_known_rig_by_hand():
    """A hand-made rig: local points = a scene in each camera (focal 40, pp at upstream's (W/2, H/2)), global points =
    the same in camera 0's frame. Upstream's focal estimate and PnP (through ``cameras``) give back the poses and the
    focal, the replicated Sim3 maps local onto global, and depth is the local z (the convention)."""
    from maskattn.models.fast3r_recon import align_local, cameras

    h, w, f = 48, 64, 40.0
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    preds, truth = [], []
    for i in range(3):
        z = 2.0 + rng.random((h, w))
        local = np.stack([(u - w / 2) * z / f, (v - h / 2) * z / f, z], -1)
        c2w = np.eye(4)
        if i:
            a = 0.1 * i
            c2w[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
            c2w[:3, 3] = [0.2 * i, -0.1 * i, 0.05]
        glob = local @ c2w[:3, :3].T + c2w[:3, 3]
        conf = 1.5 + rng.random((h, w))
        preds.append({"pts3d_in_other_view": glob.astype(np.float32), "conf": conf.astype(np.float32),
                      "pts3d_local": (0.5 * local).astype(np.float32), "conf_local": conf.astype(np.float32)})
        truth.append(c2w)
    cam, K = cameras(preds)
    assert np.allclose(K[0, 0, 0], f, rtol=1e-3) and np.allclose(K[0, :2, 2], (w / 2 + 0.5, h / 2 + 0.5))
    assert np.allclose(cam, np.stack(truth), atol=1e-3), cam
    aligned, (s, _, _) = align_local(preds[2]["pts3d_local"], preds[2]["pts3d_in_other_view"], preds[2]["conf"],
                                     np.ones((h, w), bool))
    assert abs(s - 2.0) < 1e-3 and np.allclose(aligned.numpy(), preds[2]["pts3d_in_other_view"], atol=1e-3)
    w2c = np.linalg.inv(cam[2])
    depth = aligned.double().numpy() @ w2c[2, :3] + w2c[2, 3]
    assert np.allclose(depth, 2 * preds[2]["pts3d_local"][..., 2], atol=1e-3)
    # twin: a rig whose global points are shifted in view 2 gives a different pose
    preds[2]["pts3d_in_other_view"] = preds[2]["pts3d_in_other_view"] + np.float32(0.5)
    assert not np.allclose(cameras(preds)[0][2], truth[2], atol=1e-3)


@needs("streamvggt")
def test_streamvggt_cameras_are_upstreams_decoding_inverted():
    """``streamvggt_cameras`` against StreamVGGT's own ``pose_encoding_to_extri_intri`` on an encoding: cam2world is the
    inverse of its world-to-camera, K its intrinsics moved by +0.5."""
    import importlib

    from maskattn.models.croco import _own_modules
    from maskattn.models.streamvggt import checkout
    from maskattn.models.streamvggt_recon import streamvggt_cameras

    enc = torch.tensor([[0.1, -0.2, 0.3, 0.1, 0.2, -0.1, 0.97, 0.9, 1.1], [0, 0, 0, 0, 0, 0, 1.0, 1.0, 1.2]])
    enc[:, 3:7] = enc[:, 3:7] / enc[:, 3:7].norm(dim=1, keepdim=True)
    cam, K = streamvggt_cameras(enc, (42, 56))
    with _own_modules(checkout(), extra=("streamvggt",)):
        pe = importlib.import_module("streamvggt.utils.pose_enc")
        extr, intr = pe.pose_encoding_to_extri_intri(enc[None], (42, 56))
    w2c = np.tile(np.eye(4), (2, 1, 1))
    w2c[:, :3] = extr[0].double().numpy()
    assert np.allclose(cam @ w2c, np.eye(4), atol=1e-6)
    assert np.allclose(K - intr[0].double().numpy(), [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]], atol=1e-6)


# ------------------------------------------------------------------ the whole path, through the CLI
@pytest.mark.parametrize("family", _families())
def test_reconstruct_resume_and_eval_end_to_end(tmp_path, family, capsys):
    from maskattn.cli.main import main

    synth_clip(tmp_path)
    run = tmp_path / "run"
    argv = ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--masks", str(tmp_path / "p" / "cumulative"),
            "--model", family, "--random-init", "--input-size", str(SIZE[family]), "--heads", "--variant", "cumulative",
            "--chunk", "6", "--overlap", "3", "--stitch", "dense", "--out", str(run)]
    assert main(argv) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reconstructor"] == family and summary["num_chunks"] >= 2 and summary["heads"] is True
    assert summary["state_across_chunks"] is (False if family == "streamvggt" else None)
    first = {p.name: p.stat().st_mtime_ns for p in (run / "chunks").glob("chunk_*.safetensors")}
    assert main(argv) == 0  # resume: every chunk reused, none rewritten
    again = json.loads((run / "summary.json").read_text())
    assert {p.name: p.stat().st_mtime_ns for p in (run / "chunks").glob("chunk_*.safetensors")} == first
    assert again["resume"] and again["files"]["chunks"] == summary["files"]["chunks"], again["resume"]
    assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                 "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
    assert json.loads((run / "metrics.json").read_text())
