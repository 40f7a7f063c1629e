"""Issue 26 (items 2 and 4): DA3 gets the tensor its own ``InputProcessor`` makes, and its outputs come back at
the frames' resolution as DA3 defines its geometry — depth sampled at the network pixel holding each frame
pixel's centre, intrinsics on DA3's integer pixel centres, points = ``unproject_depth`` at each frame pixel's
network position. Each check has a twin: the old rule (channels-last input, ``cv2.INTER_NEAREST``, plain c·s)
fails it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from maskattn.recon.resample import centre_pixels


# ------------------------------------------------------------------ DA3's own code
pytest.importorskip("depth_anything_3")
geometry = pytest.importorskip("depth_anything_3.utils.geometry")


class _Net(torch.nn.Module):
    """A stand-in DA3 network: fixed outputs of DA3's shapes and conventions for the input it is given."""

    def __init__(self, seed=0):
        super().__init__()
        self.seed = seed

    def forward(self, x):
        B, S, _, h, w = x.shape
        g = torch.Generator().manual_seed(self.seed)
        K = torch.zeros(B, S, 3, 3)
        K[..., 0, 0], K[..., 1, 1] = 0.9 * w + torch.rand(B, S, generator=g), 0.8 * w + torch.rand(B, S, generator=g)
        K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = w / 2 - 0.3, h / 2 + 0.2, 1.0  # DA3's: integer pixel centres
        ext = torch.eye(4)[:3].repeat(B, S, 1, 1)
        ext[..., :3, 3] = torch.rand(B, S, 3, generator=g)
        return {"depth": 1 + torch.rand(B, S, h, w, generator=g), "depth_conf": torch.rand(B, S, h, w, generator=g),
                "intrinsics": K, "extrinsics": ext}


def _run(H, W, res, seed=0):
    from maskattn.models.da3 import DA3Reconstructor

    images = np.random.default_rng(seed).integers(0, 256, (2, H, W, 3), dtype=np.uint8)
    recon = DA3Reconstructor(_Net(seed), process_res=res)
    x = recon.inputs(images)
    return recon(np.arange(2), images, None), recon.model(x), x.shape[-2:]


def _network_positions(H, W, h, w) -> torch.Tensor:
    """(H, W, 2): each frame pixel's centre in the network image, on DA3's integer pixel centres."""
    u = (torch.arange(W, dtype=torch.float64) + 0.5) * w / W - 0.5
    v = (torch.arange(H, dtype=torch.float64) + 0.5) * h / H - 0.5
    return torch.stack(torch.meshgrid(u, v, indexing="xy"), -1)


def _da3_points(depth, net, H, W, h, w) -> np.ndarray:
    """``unproject_depth``'s two steps (pixel → camera → world) at each frame pixel's network position."""
    K = net["intrinsics"].double()
    w2c = torch.eye(4, dtype=torch.float64).repeat(*K.shape[:2], 1, 1)
    w2c[..., :3, :] = net["extrinsics"].double()
    cam = geometry.pixel_space_to_camera_space(_network_positions(H, W, h, w), torch.as_tensor(depth).double()[None, ..., None], K)
    return geometry.camera_space_to_world_space(cam, torch.linalg.inv(w2c))[0].numpy()


@settings(max_examples=25, deadline=None)
@given(st.integers(8, 90), st.integers(8, 90), st.sampled_from([28, 42, 56, 70]))
def test_da3_depth_conf_and_points_are_da3s_geometry(H, W, res):
    out, net, (h, w) = _run(H, W, res)
    rows, cols = centre_pixels(H, h), centre_pixels(W, w)
    assert np.array_equal(out.depth, net["depth"][0].numpy()[:, rows][:, :, cols])
    assert np.array_equal(out.conf, net["depth_conf"][0].numpy()[:, rows][:, :, cols])
    np.testing.assert_allclose(out.points, _da3_points(out.depth, net, H, W, h, w), rtol=1e-5, atol=1e-5)


def test_da3_points_are_unproject_depth_when_frames_are_the_network_size():
    from maskattn.models.da3 import DA3Reconstructor

    images = np.random.default_rng(3).integers(0, 256, (2, 42, 56, 3), dtype=np.uint8)  # 56 = process_res: no resize
    recon = DA3Reconstructor(_Net(3), process_res=56)
    out, net = recon(np.arange(2), images, None), recon.model(recon.inputs(images))
    w2c = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    w2c[..., :3, :] = net["extrinsics"].double()
    pts = geometry.unproject_depth(net["depth"].double()[..., None], net["intrinsics"].double(), torch.linalg.inv(w2c))
    np.testing.assert_allclose(out.points, pts[0].numpy(), rtol=1e-5, atol=1e-5)
    # twin: DA3's K taken as it is (plain c·s, here s = 1: no half-pixel move) is off by depth·0.5/f
    K = net["intrinsics"][0].double().numpy()
    plain = np.stack([_backproject(d, k, c) for d, k, c in zip(net["depth"][0].double().numpy(), K, np.linalg.inv(w2c[0].numpy()))])
    assert not np.allclose(plain, pts[0].numpy(), rtol=1e-5, atol=1e-5)


def _backproject(d, K, c2w):
    from maskattn.geometry import backproject

    return backproject(d, K, c2w)


def test_da3_old_rules_fail_the_geometry_checks():  # twins: INTER_NEAREST depth and plain c·s intrinsics
    H, W, res = 48, 64, 56
    out, net, (h, w) = _run(H, W, res)
    nearest = np.stack([cv2.resize(f, (W, H), interpolation=cv2.INTER_NEAREST) for f in net["depth"][0].numpy()])
    assert not np.array_equal(nearest, out.depth)
    K = net["intrinsics"][0].double().numpy().copy()
    K[:, 0] *= W / w
    K[:, 1] *= H / h
    w2c = np.tile(np.eye(4), (2, 1, 1))
    w2c[:, :3] = net["extrinsics"][0].double().numpy()
    plain = np.stack([_backproject(d.astype(np.float64), k, c) for d, k, c in zip(out.depth, K, np.linalg.inv(w2c))])
    assert not np.allclose(plain, _da3_points(out.depth, net, H, W, h, w), rtol=1e-5, atol=1e-5)
    assert not np.allclose(K[:, :2, 2], out.intrinsics[:, :2, 2], atol=0.1)


# ------------------------------------------------------------------ the input DA3's InputProcessor makes
def _upstream_input(images, res) -> torch.Tensor:
    pytest.importorskip("imageio")  # InputProcessor's module imports it
    from depth_anything_3.utils.io.input_processor import InputProcessor

    x, _, _ = InputProcessor()(list(images), process_res=res, process_res_method="upper_bound_resize",
                               num_workers=1, sequential=True)
    return x[None].float()  # DepthAnything3._prepare_model_inputs


@pytest.mark.parametrize("size", [(48, 64), (64, 48), (37, 90)])
def test_da3_input_is_input_processors_bit_for_bit_and_stride_for_stride(size):
    from maskattn.models.da3 import DA3Reconstructor

    images = np.random.default_rng(1).integers(0, 256, (3,) + size + (3,), dtype=np.uint8)
    ours, theirs = DA3Reconstructor(_Net(), process_res=56).inputs(images), _upstream_input(images, 56)
    assert ours.dtype == theirs.dtype and ours.shape == theirs.shape and ours.stride() == theirs.stride()
    assert torch.equal(ours, theirs)


def test_channels_last_input_is_told_apart():  # twin: the old construction has InputProcessor's values, not its layout
    from maskattn.models.da3 import DA3Reconstructor

    images = np.random.default_rng(1).integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    recon = DA3Reconstructor(_Net(), process_res=56)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1)
    old = (torch.from_numpy(recon._images(images)).permute(0, 3, 1, 2).float().div(255).unsqueeze(0) - mean) / std
    theirs = _upstream_input(images, 56)
    assert torch.allclose(old, theirs, atol=1e-6) and old.stride() != theirs.stride()


def test_da3_forward_is_da3s_own_forward_bit_for_bit():
    from maskattn.models.upstream import build
    from maskattn.models.da3 import DA3Reconstructor

    images = np.random.default_rng(2).integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    model = build("da3", seed=0).model
    seen = []
    hook = model.register_forward_hook(lambda m, args, out: seen.append((args[0], out)))
    try:
        DA3Reconstructor(model, process_res=56)(np.arange(3), images, None)
    finally:
        hook.remove()
    (x, ours), = seen
    theirs_x = _upstream_input(images, 56)
    with torch.no_grad():
        theirs = model(theirs_x)
    assert x.stride() == theirs_x.stride() and torch.equal(x, theirs_x)
    for key in ("depth", "depth_conf", "extrinsics", "intrinsics"):
        assert torch.equal(ours[key], theirs[key]), key
