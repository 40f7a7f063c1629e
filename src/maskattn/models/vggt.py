"""VGGT: its chunk reconstructor (``load_and_preprocess_images`` replayed, its cameras to cam2world)
and its small random-weight build (``maskattn.models.upstream.build``)."""

from __future__ import annotations

from functools import partial

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.geometry import backproject
from maskattn.recon.types import ChunkOutput
from maskattn.models.inputs import (
    InputGeometry,
    _PATCH,
    _forward,
    _model_name,
    _size,
    check_focal,
    chosen_intrinsics,
    frames_intrinsics,
)
from maskattn.models.family import Family, _import, _on_path, _patched

__all__ = ["vggt_geometry", "vggt_cameras", "VGGTReconstructor"]


def vggt_geometry(size_hw, mode: str = "crop", target_size: int = 518) -> InputGeometry:
    """VGGT's ``load_and_preprocess_images(mode=...)`` for frames of ``size_hw``.

    ``crop``: width to ``target_size``, height to the aspect-kept multiple of 14 (Python ``round``),
    centre-cropped to ``target_size`` if taller. ``pad``: the longer side to ``target_size``, then
    padded to a white ``target_size`` square. PIL bicubic. Upstream fixes ``target_size`` = 518; another
    multiple of 14 replays the same rule at that size (for small trials and tests).
    """
    if mode not in ("crop", "pad"):
        raise MaskAttnError("mode 'crop' or 'pad' (load_and_preprocess_images' modes)", got=repr(mode))
    if not isinstance(target_size, int) or target_size < _PATCH or target_size % _PATCH:
        raise MaskAttnError("target_size a positive multiple of 14", got=repr(target_size), fix="use 518 (upstream's)")
    H, W = _size(size_hw)
    if mode == "pad" and W < H:
        new_h = target_size
        new_w = round(W * (new_h / H) / 14) * 14
    else:
        new_w = target_size
        new_h = round(H * (new_w / W) / 14) * 14
    if new_h < 1 or new_w < 1:
        raise MaskAttnError("frames whose shorter side still gives one 14-pixel patch after VGGT's resize",
                            got=f"{H}×{W} → {new_h}×{new_w}", fix="use mode='pad' or a larger target_size")
    if mode == "crop":
        crop = max(0, (new_h - target_size) // 2)
        return InputGeometry((H, W), (new_h, new_w), "bicubic", (min(new_h, target_size), new_w), crop_top=crop)
    dh, dw = target_size - new_h, target_size - new_w
    pad = (dh // 2, dh - dh // 2, dw // 2, dw - dw // 2)
    return InputGeometry((H, W), (new_h, new_w), "bicubic", (target_size, target_size), pad=pad, pad_value=1.0)


def vggt_cameras(pose_enc, size_hw, decode=None) -> tuple[np.ndarray, np.ndarray]:
    """VGGT's pose encoding (S, 9) → OpenCV cam2world (S, 4, 4) and intrinsics (S, 3, 3) of its (h, w) input.

    Decoded by upstream's ``pose_encoding_to_extri_intri`` (world-to-camera [R|t], OpenCV axes), then
    inverted as [Rᵀ | −Rᵀt]. Upstream places the principal point at (W/2, H/2) on integer pixel indices
    (its ``unproject_depth_map_to_point_map`` uses u = 0 … W−1); maskattn puts pixel centres at +0.5, so
    the principal point moves by half a pixel and both unprojections give the same points. ``decode``: another
    copy of ``pose_encoding_to_extri_intri`` (StreamVGGT's), else VGGT's.
    """
    if decode is None:
        from maskattn.models.family import _import

        decode = _import("vggt", "vggt.utils.pose_enc")[1][0].pose_encoding_to_extri_intri
    enc = torch.as_tensor(pose_enc).float()
    if enc.ndim != 2 or enc.shape[-1] != 9:
        raise MaskAttnError("a VGGT pose encoding of shape (S, 9)", got=f"shape {tuple(enc.shape)}")
    extr, intr = decode(enc[None], tuple(size_hw))
    R, t = extr[0, :, :3, :3].double().numpy(), extr[0, :, :3, 3].double().numpy()
    cam = np.tile(np.eye(4), (len(R), 1, 1))
    cam[:, :3, :3] = R.transpose(0, 2, 1)
    cam[:, :3, 3] = -np.einsum("sji,sj->si", R, t)
    K = intr[0].double().numpy().copy()
    K[:, 0, 2] += 0.5
    K[:, 1, 2] += 0.5
    return cam, K


class VGGTReconstructor:
    """VGGT (github.com/facebookresearch/vggt) on one chunk, masked with ``mask_dynamic`` for the gating variants.

    ``model``: a ``vggt.models.vggt.VGGT`` (``maskattn.models.upstream.build("vggt").model`` for a small
    random-weight one). Frames go through ``load_and_preprocess_images``' steps (``vggt_geometry``:
    ``mode`` crop or pad, width ``target_size``), masks through the same geometry. Poses: upstream's
    world-to-camera extrinsics inverted to OpenCV cam2world (``vggt_cameras``). Depth and its confidence
    come back at the frames' resolution (rows a crop removed: depth 0, i.e. invalid), the intrinsics
    with them, and the points are the depth unprojected with those cameras (what VGGT's authors
    recommend over its point head). ``intrinsics`` (a (3, 3) or (S, 3, 3) K of the frames) replaces
    the network's own; a field of view that decodes to a non-finite or non-positive focal length is
    refused. ``placement``: device and precision (``maskattn.recon.device.resolve``; default the CPU in
    float32; upstream's demo runs bf16 autocast on CUDA). ``checkpoint``, ``heads`` and the placement are
    recorded in every saved chunk.
    """

    is_network = True
    name = "vggt"

    def __init__(self, model, mode: str = "crop", target_size: int = 518, intrinsics=None,
                 checkpoint: str | None = None, heads: bool = False, placement=None):
        from maskattn.recon.device import Placement

        vggt_geometry((target_size, target_size), mode, target_size)  # refuses a bad mode / size now
        self.model, self.mode, self.target_size, self.checkpoint, self.heads = model, mode, target_size, checkpoint, heads
        self.intrinsics, self.intrinsics_source = chosen_intrinsics(intrinsics, "network")
        self.placement = placement or Placement("cpu", "fp32")

    def provenance(self) -> dict:
        return _model_name(self.model)

    def geometry(self, size_hw) -> InputGeometry:
        return vggt_geometry(size_hw, self.mode, self.target_size)

    def __call__(self, frames, images, masks, suppression="none") -> ChunkOutput:
        from maskattn.recon.protocol import check_inputs, suppress

        check_inputs(images, masks, suppression)
        geo = self.geometry(images.shape[1:3])
        x = geo.images(suppress(images, masks, suppression))[None]
        out = _forward("vggt", self.placement, self.model, x, geo.masks(masks) if suppression == "gating" else None, self.heads)
        cam, K_net = vggt_cameras(out["pose_enc"][0], geo.network)
        if self.intrinsics is not None:
            K = frames_intrinsics(self.intrinsics, len(images), images.shape[1:3])
        else:
            check_focal(K_net, frames, "VGGT fields of view that decode to finite positive focal lengths",
                        fix="pass intrinsics=K (the frames' camera) to VGGTReconstructor")
            K = geo.intrinsics_to_frames(K_net)
        depth = geo.to_frames(out["depth"][0, ..., 0].float().numpy(), 0.0)
        conf = geo.to_frames(out["depth_conf"][0].float().numpy(), 0.0)
        pts = np.stack([backproject(d.astype(np.float64), k, c) for d, k, c in zip(depth, K, cam)]).astype(np.float32)
        return ChunkOutput(frames, depth.astype(np.float32), K, cam, pts, conf.astype(np.float32), images)


# ------------------------------------------------------------------ VGGT
def small_vggt(vm, th, cls: str, seed: int) -> torch.nn.Module:
    """``vm.<cls>(embed_dim=384)`` (VGGT, or StreamVGGT's copy of it) built small from ``seed``: the names
    ``Aggregator``, ``CameraHead``, ``DPTHead``, ``TrackHead`` of its model module ``vm`` (and ``DPTHead`` of its track
    head module ``th``) replaced by partials for the build only — 4 aggregator blocks, a ViT-S/14-reg patch
    embedding cut to 2 blocks, one camera-trunk block, DPT widths 32. The global RNG is left as it was."""
    depth = 4
    idx = list(range(depth))
    small_dpt = dict(features=32, out_channels=[32, 64, 128, 128], intermediate_layer_idx=idx)
    with torch.random.fork_rng(), _patched(vm, Aggregator=vm.Aggregator, CameraHead=vm.CameraHead,
                                           DPTHead=vm.DPTHead, TrackHead=vm.TrackHead) as orig, \
            _patched(th, DPTHead=th.DPTHead) as orig_th:
        torch.manual_seed(seed)
        vm.Aggregator = partial(orig["Aggregator"], depth=depth, num_heads=6, patch_embed="dinov2_vits14_reg")
        vm.CameraHead = partial(orig["CameraHead"], trunk_depth=1, num_heads=8)
        vm.DPTHead = partial(orig["DPTHead"], **small_dpt)
        th.DPTHead = partial(orig_th["DPTHead"], out_channels=[32, 64, 128, 128], intermediate_layer_idx=idx)
        vm.TrackHead = partial(orig["TrackHead"], features=32, iters=1, hidden_size=64, corr_levels=2, corr_radius=1)
        model = getattr(vm, cls)(embed_dim=384)  # ViT-S/14-reg patch embed: width 384, heads read 2*384
        embed = model.aggregator.patch_embed
        embed.blocks = embed.blocks[:2]
        embed.n_blocks = len(embed.blocks)
    return model


def _build_vggt(seed: int) -> Family:
    path, (vm, th) = _import("vggt", "vggt.models.vggt", "vggt.heads.track_head")
    model = small_vggt(vm, th, "VGGT", seed)
    model.eval()

    def run(model, images, query_points=None):
        with torch.no_grad(), _on_path(path):
            return model(images, query_points=query_points)

    return Family("vggt", model, run, "(B, S, 3, H, W) or (S, 3, H, W) in [0, 1]",
                  ("pose_enc", "pose_enc_list", "depth", "depth_conf", "world_points", "world_points_conf", "images",
                   "track", "vis", "conf"), 14, path or "vggt (installed)", seed,
                  ("track, vis, conf only when query_points (B, N, 2) pixel coordinates are passed to run",))
