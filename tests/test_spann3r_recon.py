"""``maskattn reconstruct --model spann3r`` (``maskattn.models.spann3r_recon``) on Spann3R's own code (a small random
build, CPU): its loader's geometry pixel for pixel against upstream's ``_crop_resize_if_necessary`` (and the mask
replay against what that loader does to changed pixels), the cameras against ``demo.py``'s own recipe (upstream's
``estimate_focal_knowing_depth``, ``cv2.solvePnPRansac``) on the same network outputs, a gating chunk exact at static
pixels with ``heads=True`` (twin: unmasked, they move), the plain block refused naming ``--heads``, and the CLI end to
end (cumulative with ``--heads``, resume, eval). Skipped unless ``MASKATTN_SPANN3R_PATH`` names a checkout."""

from __future__ import annotations

import dataclasses
import importlib
import json

import numpy as np
import pytest
import torch

from maskattn.errors import MaskAttnError
from maskattn.testing.families import availability
from tests.conftest import synth_clip

AVAILABLE = availability(("spann3r",))["spann3r"]
pytestmark = pytest.mark.skipif(AVAILABLE is not None, reason=str(AVAILABLE))
# (H, W, resolution): the last two round half the crop margin up (np.round to even), off the centred crop
SIZES = [(48, 64, 64), (480, 640, 224), (64, 48, 64), (226, 1000, 224), (250, 262, 64)]


@pytest.fixture(scope="module")
def upstream():
    from maskattn.models.croco import _own_modules
    from maskattn.models.spann3r import checkout

    with _own_modules(checkout(), extra=("spann3r",)):
        base = importlib.import_module("dust3r.datasets.base.base_stereo_view_dataset").BaseStereoViewDataset
        norm = importlib.import_module("dust3r.datasets.utils.transforms").ImgNorm
        focal = importlib.import_module("dust3r.post_process").estimate_focal_knowing_depth

    class Demo:  # what _crop_resize_if_necessary reads of Demo(resolution=..., aug_crop=False)
        aug_crop = False

    def load(image, resolution):  # spann3r.datasets.demo.Demo._get_views on one frame, then ImgNorm
        H, W = image.shape[:2]
        K = np.array([[1.0, 0, W // 2], [0, 1.0, H // 2], [0, 0, 1]], dtype=np.float32)
        out, _, _ = base._crop_resize_if_necessary(Demo(), image, np.ones((H, W), np.float32), K,
                                                   (resolution, resolution), rng=np.random.default_rng(0))
        return norm(out)

    return load, focal


@pytest.fixture(scope="module")
def recon():
    from maskattn.models.pointmaps import reconstructor

    return reconstructor("spann3r", input_size=32, heads=True)


@pytest.fixture(scope="module")
def nominal():
    from maskattn.models.pointmaps import reconstructor

    return reconstructor("spann3r", input_size=32, heads=True, intrinsics="nominal")


@pytest.mark.parametrize("H, W, res", SIZES)
def test_geometry_is_upstreams_loader_pixel_for_pixel(upstream, H, W, res):
    from maskattn.models.spann3r_recon import spann3r_geometry

    image = np.random.default_rng(H * W).integers(0, 256, (H, W, 3), dtype=np.uint8)
    geo = spann3r_geometry((H, W), res)
    assert torch.equal((geo.images(image[None])[0] - 0.5) / 0.5, upstream[0](image, res))
    h1, w1 = geo.resized
    centred = dataclasses.replace(geo, crop_top=(h1 - res) // 2, crop_left=(w1 - res) // 2)
    if (centred.crop_top, centred.crop_left) != (geo.crop_top, geo.crop_left):  # twin: the centred window differs
        assert not torch.equal((centred.images(image[None])[0] - 0.5) / 0.5, upstream[0](image, res))


@pytest.mark.parametrize("H, W, res", SIZES[-2:] + SIZES[:1])
def test_the_mask_replay_covers_every_pixel_upstreams_loader_changes(upstream, H, W, res):
    """Pixels changed only inside the mask move upstream's network image only where the replayed mask is True
    (twin: the same replay shifted misses some); where upstream rounds the margin up, the replay is not the centred
    crop's."""
    from maskattn.models.spann3r_recon import spann3r_geometry
    from maskattn.tokens import CenterCrop, Resize, replay

    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mask = np.zeros((H, W), bool)
    mask[H // 3:H // 2, W // 3:W // 2] = True
    other = image.copy()
    other[mask] = rng.integers(0, 256, (int(mask.sum()), 3), dtype=np.uint8)
    changed = (upstream[0](image, res) != upstream[0](other, res)).any(0).numpy()
    geo = spann3r_geometry((H, W), res)
    replayed = geo.masks(mask[None])[0]
    assert changed.any() and not (changed & ~replayed).any()
    assert (changed & ~np.roll(replayed, 8, axis=1)).any()  # twin: a window off by 8 columns misses some
    centred = replay(mask, [Resize(geo.resized, "lanczos"), CenterCrop(geo.network)])
    if (geo.crop_top, geo.crop_left) != ((geo.resized[0] - res) // 2, (geo.resized[1] - res) // 2):
        assert not np.array_equal(centred, replayed)  # the replay follows upstream's rounding, not the centre's


def test_odd_sides_and_sizes_off_the_patch_are_refused():
    from maskattn.models.spann3r_recon import spann3r_geometry

    with pytest.raises(MaskAttnError, match="even sides"):
        spann3r_geometry((47, 64))
    with pytest.raises(MaskAttnError, match="multiple of Spann3R's 16-pixel patch"):
        spann3r_geometry((48, 64), 100)
    assert spann3r_geometry((48, 64), 64).network == (64, 64)  # twin


def _clip(S=4, H=48, W=64, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (S, H, W, 3), dtype=np.uint8)
    masks = np.zeros((S, H, W), bool)  # at --input-size 32 each lands in one 16-pixel patch (of 2 × 2)
    masks[0::3, 0:10, 8:20] = True
    masks[2, 30:44, 40:56] = True
    other = images.copy()
    other[masks] = rng.integers(0, 256, (int(masks.sum()), 3), dtype=np.uint8)
    return images, masks, other


def test_cameras_are_demos_recipe_on_the_same_outputs(recon, upstream):
    """demo.py:148-185 written out on the network's own outputs: one focal (upstream's function, pp = (w/2, h/2)),
    PnP-RANSAC on the integer pixel grid, inverted; K here is the same camera with pixel centres at +0.5; depth is
    the z of each frame's points in its own camera."""
    import cv2

    images, _, _ = _clip()
    geo = recon.geometry(images.shape[1:3])
    x = geo.images(images)
    p = recon.predict(x, None)
    preds = recon._run(recon.model, x[None])
    pts = [preds[0]["pts3d"]] + [q["pts3d_in_other_view"] for q in preds[1:]]
    _, H, W, _ = preds[0]["pts3d"].shape
    focal = upstream[1](preds[0]["pts3d"].cpu(), torch.tensor((W / 2, H / 2)), focal_mode="weiszfeld")
    intrinsic = np.eye(3)
    intrinsic[0, 0] = intrinsic[1, 1] = focal
    intrinsic[:2, 2] = (W / 2, H / 2)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    for j, q in enumerate(pts):
        q = q[0].numpy()
        ok, rvec, tvec, _ = cv2.solvePnPRansac(q.reshape(-1, 3).astype(np.float32),
                                               np.stack((u, v), -1).reshape(-1, 2).astype(np.float32),
                                               intrinsic.astype(np.float32), np.zeros(4).astype(np.float32))
        ext = np.vstack((np.hstack((cv2.Rodrigues(rvec)[0], tvec.reshape(-1, 1))), [0, 0, 0, 1]))
        assert ok and np.allclose(p.cam2world[j], np.linalg.inv(ext), atol=1e-9)
        assert np.array_equal(p.points[j], q.astype(np.float64))
        cam = q @ ext[:3, :3].T + ext[:3, 3]
        assert np.allclose(p.depth[j], cam[..., 2], atol=1e-6)
    assert np.allclose(p.intrinsics[:, :2, 2], (W / 2 + 0.5, H / 2 + 0.5)) and np.allclose(p.intrinsics[:, 0, 0], focal)
    assert not np.allclose(p.intrinsics[:, :2, 2], (W / 2, H / 2))  # twin: upstream's integer-centre convention


def test_a_gating_chunk_is_exact_at_static_pixels_with_heads(nominal):
    recon = nominal
    images, masks, other = _clip()
    frames = np.arange(len(images))
    a, b = recon(frames, images, masks, "gating"), recon(frames, other, masks, "gating")
    geo = recon.geometry(images.shape[1:3])
    m = geo.masks(masks)  # the frames' pixels whose network patch holds no dynamic pixel
    S, h, w = m.shape
    tokens = m.reshape(S, h // 16, 16, w // 16, 16).any((2, 4))
    static = ~geo.to_frames(np.repeat(np.repeat(tokens, 16, 1), 16, 2), False)
    assert 0 < tokens.sum() < tokens.size and static.mean() > 0.5
    for k in ("points", "depth", "conf"):
        assert np.array_equal(getattr(a, k)[static], getattr(b, k)[static]), k
    assert np.array_equal(a.cam2world, b.cam2world) and np.array_equal(a.intrinsics, b.intrinsics)
    c, d = recon(frames, images, masks, "none"), recon(frames, other, masks, "none")
    for k in ("points", "depth", "conf"):  # twin: without gating they move
        assert not np.array_equal(getattr(c, k)[static], getattr(d, k)[static]), k


def test_without_heads_gating_is_refused_naming_heads_and_one_frame_is_refused(recon):
    from maskattn.models.pointmaps import reconstructor

    images, masks, _ = (a[:2] for a in _clip())
    plain = reconstructor("spann3r", input_size=32)
    with pytest.raises(MaskAttnError, match="--heads"):
        plain(np.arange(2), images, masks, "gating")
    with pytest.raises(MaskAttnError, match="at least two frames"):
        recon(np.arange(1), images[:1], masks[:1], "none")
    assert plain.state_across_chunks is False


def test_cli_end_to_end_cumulative_with_heads_resume_and_eval(tmp_path, capsys):
    from maskattn.cli.main import main

    synth_clip(tmp_path)
    run = tmp_path / "run"
    argv = ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--masks", str(tmp_path / "p" / "cumulative"),
            "--model", "spann3r", "--random-init", "--input-size", "32", "--variant", "cumulative",
            "--chunk", "6", "--overlap", "3", "--out", str(run)]
    assert main(argv + ["--heads"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reconstructor"] == "spann3r" and summary["num_chunks"] >= 2 and summary["heads"] is True
    assert summary["state_across_chunks"] is False and summary["intrinsics_source"] == "nominal"
    stamps = {p.name: p.stat().st_mtime_ns for p in (run / "chunks").glob("chunk_*.safetensors")}
    capsys.readouterr()
    assert main(argv + ["--heads"]) == 0  # the same command again: the run is found complete, nothing recomputed
    assert "unchanged" in capsys.readouterr().out and len(stamps) == summary["num_chunks"]
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (run / "chunks").glob("chunk_*.safetensors")}
    assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                 "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
    assert json.loads((run / "metrics.json").read_text())
    capsys.readouterr()
    assert main(argv[:-1] + [str(tmp_path / "plain")]) == 2  # twin: without --heads the gating run is refused
    err = capsys.readouterr().err
    assert "--heads" in err and "Traceback" not in err
