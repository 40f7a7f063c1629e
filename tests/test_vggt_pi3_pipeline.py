"""Issue 17: VGGT and π³ in the pipeline — ``maskattn reconstruct --model vggt | pi3 --random-init`` → ``maskattn eval``
on the real upstream code (small random-weight builds), the gating verified on a real chunk input, the cam2world
conversion checked against upstream's own functions and known poses, and the mask replay checked against upstream's
own loaders pixel for pixel. Runs where ``MASKATTN_VGGT_PATH`` / ``MASKATTN_PI3_PATH`` name the checkouts; skips
with that reason elsewhere."""

from __future__ import annotations

import contextlib
import json
import warnings

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from maskattn.errors import MaskAttnError
from maskattn.geometry import backproject, transform_points
from maskattn.testing.families import availability

AVAILABLE = availability()
SIZES = {"vggt": "112", "pi3": "10000"}  # --input-size: a 48×64 frame becomes 84×112 for both (6×8 patches)


def needs(family):
    return pytest.mark.skipif(AVAILABLE[family] is not None, reason=str(AVAILABLE[family]))


def _families():
    return [pytest.param(f, marks=needs(f)) for f in ("vggt", "pi3")]


@contextlib.contextmanager
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # VGGT's torch.cuda.amp.autocast
        yield


# ------------------------------------------------------------------ the whole path, through the CLI
@pytest.mark.parametrize("family", _families())
def test_reconstruct_and_eval_end_to_end(tmp_path, family):
    from maskattn.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "12", "--size", "48", "64"]) == 0
    assert main(["prior", "--instances", str(tmp_path / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(tmp_path / "s" / "onsets.json"), "--out", str(tmp_path / "p")]) == 0
    run = tmp_path / "run"
    with _quiet():
        rc = main(["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--masks", str(tmp_path / "p" / "cumulative"),
                   "--model", family, "--random-init", "--input-size", SIZES[family], "--variant", "cumulative",
                   "--chunk", "8", "--overlap", "4", "--stitch", "dense", "--out", str(run)])
    assert rc == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reconstructor"] == family and summary["num_chunks"] >= 2 and summary["variant"] == "cumulative"
    assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                 "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
    assert json.loads((run / "metrics.json").read_text())  # strict JSON: json.loads would refuse NaN


@pytest.mark.parametrize("family", ["vggt", "pi3"])
def test_cli_says_which_variable_to_set_when_the_code_is_not_importable(tmp_path, capsys, monkeypatch, family):
    from maskattn.cli.main import main

    var = {"vggt": "MASKATTN_VGGT_PATH", "pi3": "MASKATTN_PI3_PATH"}[family]
    monkeypatch.setenv(var, str(tmp_path))  # a folder without the package
    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "6", "--size", "32", "40"]) == 0
    rc = main(["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--model", family, "--random-init",
               "--variant", "none", "--chunk", "6", "--overlap", "3", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2 and var in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv, says", [(["--random-init", "--checkpoint", "w.pt"], "both"), ([], "neither"),
                                        (["--checkpoint", "/no/such/weights.pt"], "a local weights file"),
                                        (["--random-init", "--input-size", "100"], "multiple of 14")])
def test_cli_refuses_bad_network_options(tmp_path, capsys, argv, says):
    from maskattn.cli.main import main

    if "100" in argv and AVAILABLE["vggt"] is not None:
        pytest.skip(AVAILABLE["vggt"])
    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "6", "--size", "32", "40"]) == 0
    rc = main(["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--model", "vggt", *argv,
               "--variant", "none", "--chunk", "6", "--overlap", "3", "--out", str(tmp_path / "run")])
    assert rc == 2 and says in capsys.readouterr().err


# ------------------------------------------------------------------ gating on a real chunk input
@pytest.mark.parametrize("family", _families())
def test_gating_verified_on_a_real_chunk_input(family):
    from maskattn import verify
    from maskattn.models.pi3 import Pi3Reconstructor
    from maskattn.models.vggt import VGGTReconstructor
    from maskattn.testing import synthetic_sequence
    from maskattn.testing.families import build

    seq = synthetic_sequence(6, (48, 64), seed=1)
    model = build(family, seed=0).model
    recon = VGGTReconstructor(model, target_size=112) if family == "vggt" else Pi3Reconstructor(model, pixel_limit=10000)
    geo = recon.geometry((48, 64))
    x = geo.images(seq.rgb[:3])[None]
    masks = torch.from_numpy(geo.masks(seq.dynamic()[:3]))[None]  # hands and objects: the widest prior
    assert masks.any() and tuple(masks.shape[-2:]) == tuple(x.shape[-2:]) == (84, 112)
    # π³'s camera head pools every patch token: its poses are exact with heads=True (VGGT's read the camera token)
    heads = family == "pi3"
    with _quiet():
        report = verify(recon.model, x, masks, call=lambda m, inp: m(inp), seeds=1, heads=heads)
    assert report.attention_exact and report.tokens_exact, str(report)
    pose = next(o for o in report.outputs if o.name == ("pose_enc" if family == "vggt" else "camera_poses"))
    assert pose.identical and pose.moves_unmasked


@pytest.mark.parametrize("family", _families())
def test_the_reconstructor_keeps_poses_exact_when_masked_pixels_change(family):
    """End to end at the frames' resolution: the real resize blends masked pixels into their neighbours, so this holds
    only if the replayed masks cover every pixel the image resize reaches; ``heads=`` must reach mask_dynamic (π³)."""
    from maskattn.models.pi3 import Pi3Reconstructor
    from maskattn.models.vggt import VGGTReconstructor
    from maskattn.testing import synthetic_sequence
    from maskattn.testing.families import build

    seq = synthetic_sequence(6, (48, 64), seed=2)
    rgb, masks = seq.rgb[:3], seq.dynamic()[:3]
    other = rgb.copy()
    other[masks] = np.random.default_rng(0).integers(0, 256, (int(masks.sum()), 3), dtype=np.uint8)
    model = build(family, seed=0).model
    K = np.array([[64.0, 0, 32], [0, 64, 24], [0, 0, 1]])

    def make(heads):
        if family == "vggt":
            return VGGTReconstructor(model, target_size=112, intrinsics=K, heads=heads)
        return Pi3Reconstructor(model, pixel_limit=10000, intrinsics=K, heads=heads)

    frames = np.arange(3)
    with _quiet():
        r = make(heads=family == "pi3")
        a, b = r(frames, rgb, masks, "gating"), r(frames, other, masks, "gating")
        assert np.array_equal(a.cam2world, b.cam2world)
        assert not np.array_equal(r(frames, rgb, masks, "none").cam2world, r(frames, other, masks, "none").cam2world)
        if family == "pi3":  # the twin: without heads=True its pooled camera head sees the dynamic tokens
            r = make(heads=False)
            assert not np.array_equal(r(frames, rgb, masks, "gating").cam2world, r(frames, other, masks, "gating").cam2world)


@needs("vggt")
def test_masks_at_the_wrong_resolution_are_refused_by_the_image_consumer():
    from maskattn import mask_dynamic
    from maskattn.models.vggt import vggt_geometry
    from maskattn.testing.families import build

    fam = build("vggt", seed=0)
    x = vggt_geometry((48, 64), target_size=112).images(np.zeros((2, 48, 64, 3), np.uint8))[None]
    wrong = torch.from_numpy(vggt_geometry((48, 64), target_size=140).masks(np.ones((2, 48, 64), bool)))[None]
    with pytest.raises(MaskAttnError), mask_dynamic(fam.model, wrong):
        fam.run(fam.model, x)


# ------------------------------------------------------------------ the mask replay vs upstream's own loaders
def _pattern(H, W):
    """An asymmetric white pattern on black: an L near the top-left and a dot right of centre, lower down."""
    m = np.zeros((H, W), bool)
    m[2:H // 2, 3:5] = True
    m[H // 2 - 2:H // 2, 3:W // 3] = True
    m[H * 2 // 3, W - 4] = True  # kept by every crop here
    return m


def _check_replay(geo, upstream, H, W, tmp_path, support, scale):
    """geo.images equals upstream's loader exactly; the replayed mask covers every pixel the pattern reaches in the
    loaded image and lies within the kernel's ``support`` (+ 1 for rounding) source pixels of one, ``scale`` output
    pixels per source pixel (the resize's negative lobes clip to black, so the visible reach is narrower)."""
    radius = int(np.ceil((support + 1) * max(scale, 1.0))) + 1
    mask = _pattern(H, W)
    img = np.where(mask[..., None], 255, 0).astype(np.uint8) * np.ones(3, np.uint8)
    black = np.zeros_like(img)
    loaded, loaded_black = upstream(img, tmp_path / "a"), upstream(black, tmp_path / "b")
    ours = geo.images(img[None])[0]
    assert torch.equal(ours, loaded)  # the images: pixel for pixel upstream's
    reach = (loaded != loaded_black).any(0).numpy()
    replayed = geo.masks(mask[None])[0]
    assert replayed.shape == reach.shape == tuple(geo.network)
    assert reach.any() and not (reach & ~replayed).any(), "a pixel the pattern reaches is called static"
    near = cv2.dilate(reach.astype(np.uint8), np.ones((2 * radius + 1,) * 2, np.uint8)) > 0
    assert not (replayed & ~near).any(), "the replay marks pixels far from anything the pattern reaches"
    return replayed


def _png(img, folder):
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(folder / "0000.png")
    return folder / "0000.png"


@needs("vggt")
@pytest.mark.parametrize("mode", ["crop", "pad"])
@pytest.mark.parametrize("size", [(30, 44), (44, 30), (20, 44)])  # landscape, portrait (crop: centre crop), wide
def test_vggt_mask_replay_matches_load_and_preprocess_images(tmp_path, mode, size):
    from maskattn.models.vggt import vggt_geometry
    from maskattn.testing.families import _checkout, _import, _on_path

    _, (load_fn,) = _import("vggt", "vggt.utils.load_fn")

    def upstream(img, folder):
        with _on_path(_checkout("vggt")), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return load_fn.load_and_preprocess_images([str(_png(img, folder))], mode=mode)[0]

    H, W = size
    geo = vggt_geometry(size, mode)
    scale = 518 / min(W, H) if mode == "crop" else 518 / max(W, H)
    _check_replay(geo, upstream, H, W, tmp_path, support=2, scale=scale)
    if mode == "crop" and H > W:
        assert geo.crop_top > 0  # the centre crop ran
    if mode == "pad":
        assert any(geo.pad)


def test_the_replay_check_can_fail():
    """The twin of the check above: a naive nearest-neighbour replay misses pixels the bicubic resize reaches."""
    from maskattn.models.vggt import vggt_geometry
    from maskattn.tokens import Resize, replay

    H, W = 30, 44
    geo = vggt_geometry((H, W))
    mask = _pattern(H, W)
    img = np.where(mask[..., None], 255, 0).astype(np.uint8) * np.ones(3, np.uint8)
    reach = (geo.images(img[None])[0] != geo.images(np.zeros_like(img)[None])[0]).any(0).numpy()
    naive = replay(mask, [Resize(geo.resized, "nearest")])
    assert (reach & ~naive).any()


@needs("pi3")
@pytest.mark.parametrize("size, limit", [((30, 44), 255000), ((44, 30), 20000), ((48, 64), 10000)])
def test_pi3_mask_replay_matches_load_images_as_tensor(tmp_path, size, limit):
    from maskattn.models.pi3 import pi3_geometry
    from maskattn.testing.families import _checkout, _import, _on_path

    _, (basic,) = _import("pi3", "pi3.utils.basic")

    def upstream(img, folder):
        _png(img, folder)
        with _on_path(_checkout("pi3")):
            return basic.load_images_as_tensor(str(folder), PIXEL_LIMIT=limit, verbose=False)[0]

    H, W = size
    geo = pi3_geometry(size, limit)
    scale = geo.network[1] / W
    _check_replay(geo, upstream, H, W, tmp_path, support=3, scale=scale)


# ------------------------------------------------------------------ cameras: cam2world, intrinsics
def _known(S=3, size=(42, 56)):
    from maskattn.testing import synthetic_sequence

    seq = synthetic_sequence(S + 2, size, seed=3)
    return seq.cam2world[:S].astype(np.float64), seq.intrinsics.astype(np.float64), seq.depth[:S].astype(np.float64), seq


@needs("vggt")
def test_vggt_cam2world_recovers_a_known_pose_through_upstreams_encoding():
    from maskattn.models.vggt import vggt_cameras
    from maskattn.testing.families import _import

    _, (pe,) = _import("vggt", "vggt.utils.pose_enc")
    cam, K, _, _ = _known()
    w2c = np.linalg.inv(cam)[:, :3, :4]  # the world-to-camera extrinsics VGGT is trained to predict
    enc = pe.extri_intri_to_pose_encoding(torch.from_numpy(w2c)[None].float(), torch.from_numpy(K[None, None]).float()
                                          .expand(1, len(cam), 3, 3), (42, 56))[0]
    got_cam, got_K = vggt_cameras(enc, (42, 56))
    assert np.allclose(got_cam, cam, atol=1e-5)
    assert np.allclose(got_K[:, 0, 0], K[0, 0], rtol=1e-5) and np.allclose(got_K[:, 1, 1], K[1, 1], rtol=1e-5)


@needs("vggt")
def test_vggt_unprojection_equals_upstreams():
    """Our cameras + maskattn's backproject give the points upstream's unproject_depth_map_to_point_map gives."""
    from maskattn.models.vggt import vggt_cameras
    from maskattn.testing.families import _import

    _, (pe, geom) = _import("vggt", "vggt.utils.pose_enc", "vggt.utils.geometry")
    g = torch.Generator().manual_seed(0)
    enc = torch.cat([torch.randn(4, 3, generator=g), torch.nn.functional.normalize(torch.randn(4, 4, generator=g), dim=-1),
                     torch.rand(4, 2, generator=g) + 0.5], -1)
    hw = (28, 42)
    extr, intr = pe.pose_encoding_to_extri_intri(enc[None], hw)
    depth = torch.rand(4, *hw, generator=g).double().numpy() + 0.5
    theirs = geom.unproject_depth_map_to_point_map(depth[..., None], extr[0].double().numpy(), intr[0].double().numpy())
    cam, K = vggt_cameras(enc, hw)
    ours = np.stack([backproject(d, k, c) for d, k, c in zip(depth, K, cam)])
    assert np.allclose(ours, theirs, atol=1e-5)
    assert np.allclose(cam, geom.closed_form_inverse_se3(extr[0].double().numpy()), atol=1e-6)


class _FakeVGGT(torch.nn.Module):
    """Returns what VGGT would for known cameras (through upstream's own encoding) and known depth."""

    def __init__(self, enc, depth):
        super().__init__()
        self.enc, self.depth = enc, depth

    def forward(self, x):
        S, h, w = x.shape[1], x.shape[-2], x.shape[-1]
        assert (h, w) == self.depth.shape[-2:]
        return {"pose_enc": self.enc[None], "depth": self.depth[None, ..., None], "depth_conf": torch.ones(1, S, h, w)}


@needs("vggt")
def test_vggt_reconstructor_gives_the_known_cameras_and_depth_at_the_frames_resolution():
    from maskattn.models.vggt import VGGTReconstructor
    from maskattn.testing.families import _import

    _, (pe,) = _import("vggt", "vggt.utils.pose_enc")
    cam, K, depth, seq = _known()  # frames 42×56 → network 84×112 (exactly 2×)
    K_net = K.copy()
    K_net[:2] *= 2
    enc = pe.extri_intri_to_pose_encoding(torch.from_numpy(np.linalg.inv(cam)[:, :3, :4])[None].float(),
                                          torch.from_numpy(K_net)[None, None].float().expand(1, 3, 3, 3), (84, 112))[0]
    depth_net = torch.from_numpy(np.repeat(np.repeat(depth, 2, 1), 2, 2)).float()
    out = VGGTReconstructor(_FakeVGGT(enc, depth_net), target_size=112)(np.arange(3), seq.rgb[:3], None)
    assert np.allclose(out.cam2world, cam, atol=1e-5)
    assert np.allclose(out.depth, depth, rtol=1e-6)
    assert np.allclose(out.intrinsics[:, 0, 0], K[0, 0], rtol=1e-5) and np.allclose(out.intrinsics[:, 1, 1], K[1, 1], rtol=1e-5)
    # upstream's principal point sits at (w/2, h/2) on integer pixel indices: half a network pixel past the centre
    assert np.allclose(out.intrinsics[:, 0, 2], (56 + 0.5) / 2) and np.allclose(out.intrinsics[:, 1, 2], (42 + 0.5) / 2)
    assert np.allclose(out.points, np.stack([backproject(d, k, c) for d, k, c in zip(out.depth, out.intrinsics, cam)]),
                       atol=1e-4)


def test_vggt_crop_rows_come_back_invalid():
    from maskattn.models.vggt import vggt_geometry

    geo = vggt_geometry((70, 28), "crop", target_size=56)  # portrait: resized 140×56, centre crop 56×56
    assert geo.resized == (140, 56) and geo.network == (56, 56) and geo.crop_top == 42
    back = geo.to_frames(np.ones((1, 56, 56), np.float32), 0.0)[0]
    seen = np.flatnonzero(back.any(1))
    assert (seen.min(), seen.max()) == (21, 48)  # frame rows 21–48 hold resized rows 42–97
    K = geo.intrinsics_to_frames(np.array([[[40.0, 0, 28], [0, 40, 28], [0, 0, 1]]]))[0]
    assert np.allclose(K, [[20, 0, 14], [0, 20, 35], [0, 0, 1]])  # the crop's centre is the frame's centre


def test_vggt_padding_is_cut_off_on_the_way_back():
    from maskattn.models.vggt import vggt_geometry

    geo = vggt_geometry((28, 70), "pad", target_size=56)  # resized 28×56, padded 14 + 14 rows to 56×56
    assert geo.resized == (28, 56) and geo.network == (56, 56) and geo.pad == (14, 14, 0, 0)
    net = np.full((1, 56, 56), -1.0)
    net[0, 14:42] = np.arange(28)[:, None]  # the image rows, numbered
    back = geo.to_frames(net)[0]
    assert (back >= 0).all() and np.array_equal(back[:, 0], np.arange(28))
    K = geo.intrinsics_to_frames(np.array([[[40.0, 0, 28], [0, 40, 28], [0, 0, 1]]]))[0]
    assert np.allclose(K, [[50, 0, 35], [0, 40, 14], [0, 0, 1]])  # the padded square's centre is the frame's centre


class _FakePi3(torch.nn.Module):
    """Returns π³'s outputs for known cameras and pinhole local points (``points`` = poses · local, as upstream)."""

    def __init__(self, cam, local):
        super().__init__()
        self.cam, self.local = torch.from_numpy(cam).float(), torch.from_numpy(local).float()

    def forward(self, x):
        pts = torch.einsum("nij,nhwj->nhwi", self.cam[:, :3, :3], self.local) + self.cam[:, None, None, :3, 3]
        return {"local_points": self.local[None], "camera_poses": self.cam[None], "points": pts[None],
                "conf": torch.zeros(1, *self.local.shape[:3], 1)}


@pytest.mark.parametrize("limit, factor", [(2352, 1), (9408, 2)])  # 42×56 frames → network 42×56 or 84×112
def test_pi3_reconstructor_recovers_known_cameras_and_intrinsics(limit, factor):
    from maskattn.models.pi3 import Pi3Reconstructor, pi3_geometry

    cam, K, depth, seq = _known()
    assert pi3_geometry((42, 56), limit).network == (42 * factor, 56 * factor)
    K_net = K.copy()
    K_net[:2] *= factor
    depth_net = np.repeat(np.repeat(depth, factor, 1), factor, 2)
    local = np.stack([backproject(d, K_net) for d in depth_net])
    out = Pi3Reconstructor(_FakePi3(cam, local), pixel_limit=limit)(np.arange(3), seq.rgb[:3], None)
    assert np.allclose(out.cam2world, cam, atol=1e-6)
    assert np.allclose(out.intrinsics, K, rtol=1e-4, atol=1e-3)
    assert np.allclose(out.depth, depth, rtol=1e-6)
    assert np.allclose(out.conf, 0.5)  # sigmoid of its logits
    if factor == 1:
        true = np.stack([backproject(d, K, c) for d, c in zip(depth, cam)])
        assert np.allclose(out.points, true, atol=1e-4)


def test_pi3_refuses_a_fit_that_does_not_explain_its_points_and_warns_when_told_to_accept():
    from maskattn.models.inputs import IntrinsicsFitWarning
    from maskattn.models.pi3 import Pi3Reconstructor

    cam, K, depth, seq = _known()
    local = np.stack([backproject(d, K) for d in depth])
    local[..., :2] += np.random.default_rng(0).normal(0, 0.2, local[..., :2].shape) * local[..., 2:]
    with pytest.raises(MaskAttnError, match="intrinsics=K"):
        Pi3Reconstructor(_FakePi3(cam, local), pixel_limit=2352)(np.arange(3), seq.rgb[:3], None)
    with pytest.warns(IntrinsicsFitWarning):
        Pi3Reconstructor(_FakePi3(cam, local), pixel_limit=2352, fit_tolerance=None)(np.arange(3), seq.rgb[:3], None)
    mirrored = local * np.array([-1.0, 1, 1])  # x left: a negative focal, never accepted
    with pytest.raises(MaskAttnError, match="positive focal"):
        Pi3Reconstructor(_FakePi3(cam, mirrored), pixel_limit=2352, fit_tolerance=None)(np.arange(3), seq.rgb[:3], None)
    out = Pi3Reconstructor(_FakePi3(cam, mirrored), pixel_limit=2352, intrinsics=K)(np.arange(3), seq.rgb[:3], None)
    assert np.allclose(out.intrinsics, K)


@needs("pi3")
def test_pi3_cam2world_is_what_its_own_forward_applies():
    """On the real network: inv(cam2world) maps π³'s own ``points`` onto its local depth (upstream computes
    points = camera_poses · local_points), so the poses are used as cam2world, not inverted."""
    from maskattn.models.pi3 import Pi3Reconstructor
    from maskattn.recon.provenance import reconstructor_identity
    from maskattn.testing import synthetic_sequence
    from maskattn.testing.families import build

    seq = synthetic_sequence(4, (48, 64), seed=4)
    K = np.array([[64.0, 0, 32], [0, 64, 24], [0, 0, 1]])
    recon = Pi3Reconstructor(build("pi3", seed=1).model, pixel_limit=10000, intrinsics=K, checkpoint="random-init")
    out = recon(np.arange(4), seq.rgb, None)
    local = np.stack([transform_points(np.linalg.inv(c), p.astype(np.float64)) for c, p in zip(out.cam2world, out.points)])
    assert np.allclose(local[..., 2], out.depth, rtol=1e-4, atol=1e-5)
    ident = reconstructor_identity(recon)
    assert ident["checkpoint"] == "random-init" and "sha256" in ident["params"]["intrinsics"]
    with pytest.raises(MaskAttnError, match="intrinsics=K"):  # random weights: their local points follow no camera
        Pi3Reconstructor(recon.model, pixel_limit=10000)(np.arange(4), seq.rgb, None)


@pytest.mark.parametrize("family", _families())
def test_checkpoint_loads_a_state_dict_and_is_recorded(tmp_path, monkeypatch, family):
    """The --checkpoint path: upstream's constructor (here swapped for the small build, the full size is ~1 B
    parameters) gets the file's weights; another architecture's state dict is refused, not half-loaded."""
    import copy

    from safetensors.torch import save_file

    from maskattn.models.networks import network_reconstructor
    from maskattn.recon.provenance import reconstructor_identity
    from maskattn.testing.families import _import, build

    _, (mod,) = _import(family, "vggt.models.vggt" if family == "vggt" else "pi3.models.pi3")
    trained = build(family, seed=5).model
    fresh = copy.deepcopy(trained)
    with torch.no_grad():
        for p in fresh.parameters():
            p.add_(1.0)
    monkeypatch.setattr(mod, "VGGT" if family == "vggt" else "Pi3", lambda: copy.deepcopy(fresh))
    path = tmp_path / "weights.safetensors"
    save_file({k: v.contiguous() for k, v in trained.state_dict().items()}, str(path))
    recon = network_reconstructor(family, checkpoint=str(path))
    got, want = recon.model.state_dict(), trained.state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert not all(torch.equal(fresh.state_dict()[k], want[k]) for k in want)  # the load did something
    assert reconstructor_identity(recon)["checkpoint"] == str(path)
    torch.save({"blocks.0.weight": torch.zeros(2)}, str(tmp_path / "other.pt"))  # another model's keys
    with pytest.raises(MaskAttnError, match=r"state dict of the (vggt|pi3) full-size architecture .* missing .* unexpected"):
        network_reconstructor(family, checkpoint=str(tmp_path / "other.pt"))
