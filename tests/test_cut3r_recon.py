"""``maskattn reconstruct --model cut3r`` (``maskattn.models.cut3r_recon``) on CUT3R's own code (a small random build,
CPU): its loader (``dust3r_geometry``) pixel for pixel against CUT3R's own ``load_images``, the chunk's geometry
against ``demo.py``'s ``prepare_output`` recipe on the same network outputs (upstream's ``pose_encoding_to_camera``,
``geotrf``, ``estimate_focal_knowing_depth``) and a hand check of the quaternion, the CLI end to end for variants
none, blackout and cumulative (resume, eval), and a gated chunk exact at static pixels (one frame and a stream). Skipped unless
``MASKATTN_CUT3R_PATH`` names a checkout."""

from __future__ import annotations

import importlib
import json
import os

import numpy as np
import pytest
import torch
from PIL import Image

from maskattn.testing.families import availability
from tests.conftest import synth_clip

AVAILABLE = availability(("cut3r",))["cut3r"]
pytestmark = pytest.mark.skipif(AVAILABLE is not None, reason=str(AVAILABLE))


@pytest.fixture(scope="module")
def upstream():
    from maskattn.models.croco import _own_modules
    from maskattn.models.cut3r import _import, checkout

    path = checkout()
    with _own_modules(os.path.join(path, "src")):
        _import(path)
        return (importlib.import_module("dust3r.utils.image").load_images,
                importlib.import_module("dust3r.utils.camera").pose_encoding_to_camera,
                importlib.import_module("dust3r.post_process").estimate_focal_knowing_depth,
                importlib.import_module("dust3r.utils.geometry").geotrf)


@pytest.fixture(scope="module")
def recon():
    from maskattn.models.pointmaps import reconstructor

    return reconstructor("cut3r", input_size=64)


@pytest.mark.parametrize("H, W, size", [(48, 64, 64), (480, 640, 512), (480, 640, 224), (100, 70, 64)])
def test_geometry_is_cut3rs_load_images_pixel_for_pixel(upstream, tmp_path, H, W, size):
    from maskattn.models.pointmaps import dust3r_geometry

    image = np.random.default_rng(H + W).integers(0, 256, (H, W, 3), dtype=np.uint8)
    Image.fromarray(image).save(tmp_path / "f.png")
    (theirs,) = upstream[0]([str(tmp_path / "f.png")], size=size, verbose=False)
    ours = (dust3r_geometry((H, W), size).images(image[None]) - 0.5) / 0.5
    assert torch.equal(ours, theirs["img"])
    shifted = (dust3r_geometry((H, W), size + 16).images(image[None]) - 0.5) / 0.5
    assert shifted.shape != theirs["img"].shape or not torch.equal(shifted, theirs["img"])  # twin: another size


def _clip(S=3, H=48, W=64):
    return np.random.default_rng(0).integers(0, 256, (S, H, W, 3), dtype=np.uint8)


def test_the_chunk_is_prepare_outputs_recipe_on_the_same_outputs(recon, upstream):
    _, to_camera, focal_of, geotrf = upstream
    images = _clip()
    x = recon.geometry(images.shape[1:3]).images(images)
    p = recon.predict(x, None)
    res = recon._run(recon.model, x[None])
    self_pts = torch.cat([r["pts3d_in_self_view"] for r in res])
    poses = [to_camera(r["camera_pose"].clone()) for r in res]
    pts = torch.cat([geotrf(pose, pself.unsqueeze(0)) for pose, pself in zip(poses, self_pts)])
    B, H, W, _ = self_pts.shape
    pp = torch.tensor([W // 2, H // 2]).float().repeat(B, 1)
    focal = focal_of(self_pts, pp, focal_mode="weiszfeld")
    assert np.array_equal(p.points, pts.numpy()) and np.array_equal(p.cam2world, torch.cat(poses).double().numpy())
    assert np.array_equal(p.depth, self_pts[..., 2].numpy())
    assert np.array_equal(p.conf, torch.cat([r["conf_self"] for r in res]).numpy())
    assert np.allclose(p.intrinsics[:, 0, 0], focal.numpy()) and np.allclose(p.intrinsics[:, :2, 2], (W // 2 + 0.5, H // 2 + 0.5))
    # hand check: camera_pose is (t, quaternion real first); points are R·p + t of the self-view points
    q = res[1]["camera_pose"][0, 3:].double().numpy()
    w, i, j, k = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (j * j + k * k), 2 * (i * j - k * w), 2 * (i * k + j * w)],
                  [2 * (i * j + k * w), 1 - 2 * (i * i + k * k), 2 * (j * k - i * w)],
                  [2 * (i * k - j * w), 2 * (j * k + i * w), 1 - 2 * (i * i + j * j)]])
    assert np.allclose(p.cam2world[1, :3, :3], R, atol=1e-5)
    assert np.allclose(p.cam2world[1, :3, 3], res[1]["camera_pose"][0, :3].numpy())
    hand = self_pts[1].double().numpy() @ R.T + p.cam2world[1, :3, 3]
    assert np.allclose(p.points[1], hand, atol=1e-4)
    assert not np.allclose(p.points[1], self_pts[1].numpy(), atol=1e-4)  # twin: the pose moved them


@pytest.mark.parametrize("S", [1, 4])
def test_gating_a_chunk_is_exact_at_static_pixels(recon, S):
    """One frame and a stream of four: points, depth, confidence at static pixels and every camera bit-identical when
    only dynamic pixels change; the twin (no gating) moves them. (The stream runs with a nominal K: random weights
    give some frames a zero focal, which is refused; the gated focal fit is checked on the one frame.)"""
    if S > 1:
        from maskattn.models.pointmaps import reconstructor

        recon = reconstructor("cut3r", input_size=64, intrinsics="nominal")
    rng = np.random.default_rng(1)
    images = _clip(S=S)
    masks = np.zeros((S, 48, 64), bool)
    for s in range(S):
        masks[s, 16:32, 16:32] = True  # a 16-pixel patch at --input-size 64 (48 × 64, no resize)
    other = images.copy()
    other[masks] = rng.integers(0, 256, (int(masks.sum()), 3), dtype=np.uint8)
    frames = np.arange(S)
    a, b = recon(frames, images, masks, "gating"), recon(frames, other, masks, "gating")
    c, d = recon(frames, images, masks, "none"), recon(frames, other, masks, "none")
    for k in ("points", "depth", "conf"):
        assert np.array_equal(getattr(a, k)[~masks], getattr(b, k)[~masks]), k
        assert not np.array_equal(getattr(c, k)[~masks], getattr(d, k)[~masks]), k  # twin
    assert np.array_equal(a.cam2world, b.cam2world) and np.array_equal(a.intrinsics, b.intrinsics)
    if S > 1:
        assert not np.array_equal(c.cam2world, d.cam2world)  # twin: frame 0's dynamic pixels reach later poses
    assert recon.state_across_chunks is False


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cut3r")
    synth_clip(tmp)
    return tmp


def _argv(clip, variant, out):
    return ["reconstruct", "--frames", str(clip / "s" / "frames"), "--masks", str(clip / "p" / "cumulative"),
            "--model", "cut3r", "--random-init", "--input-size", "32", "--variant", variant,
            "--chunk", "6", "--overlap", "3", "--out", str(out)]


@pytest.mark.parametrize("variant", ["none", "blackout", "cumulative"])
def test_cli_end_to_end_resume_and_eval(clip, tmp_path, capsys, variant):
    from maskattn.cli.main import main

    run = tmp_path / "run"
    argv = _argv(clip, variant, run)
    if variant == "none":
        argv = [a for a in argv if a not in ("--masks", str(clip / "p" / "cumulative"))]
    if variant == "cumulative":  # 3×4 patches: at --input-size 32 (1×2) the cumulative masks cover whole frames
        argv[argv.index("--input-size") + 1] = "64"
    assert main(argv) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reconstructor"] == "cut3r" and summary["num_chunks"] >= 2 and summary["variant"] == variant
    assert summary["state_across_chunks"] is False
    stamps = {p.name: p.stat().st_mtime_ns for p in (run / "chunks").glob("chunk_*.safetensors")}
    capsys.readouterr()
    assert main(argv) == 0  # the same command again: the run is found complete, nothing recomputed
    assert "unchanged" in capsys.readouterr().out and len(stamps) == summary["num_chunks"]
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (run / "chunks").glob("chunk_*.safetensors")}
    assert main(["eval", str(run), "--masks-instant", str(clip / "p" / "instantaneous"),
                 "--masks-footprint", str(clip / "p" / "footprint")]) == 0
    assert json.loads((run / "metrics.json").read_text())
