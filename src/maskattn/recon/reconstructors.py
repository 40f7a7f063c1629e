"""Reconstructors: what runs on one chunk, under one of the four variants of the paper.

A reconstructor is a callable ``(frames, images, masks, suppression) -> ChunkOutput`` where ``frames`` are
the chunk's original frame indices, ``images`` (S, H, W, 3) uint8, ``masks`` (S, H, W) bool or None and
``suppression`` one of ``"none"`` (the baseline), ``"blackout"`` (masked pixels blanked, attention
untouched) or ``"gating"`` (attention masking via ``mask_dynamic``). ``VARIANTS`` maps the paper's
variant names to a suppression and the prior mode whose masks go with it. A reconstructor's plain
attributes, its ``checkpoint``, ``heads`` and ``provenance()`` identify it in every saved chunk
(``maskattn.recon.provenance``), so a rerun reuses a chunk only if it was made the same way.

- ``MapAnythingReconstructor``: ``model.infer`` on MapAnything (cam2world OpenCV poses, pts3d, conf,
  intrinsics), needs the ``mapanything`` package;
- ``DA3Reconstructor``: Depth Anything 3 (PyPI ``depth-anything-3``);
- ``LearnedChunkReconstructor``: the small model maskattn ships with weights (``maskattn.recon.learned``).

Things to test with live beside what they wrap, in ``maskattn.testing`` (``recon`` never imports it):
``StandinReconstructor`` (the random-weight stand-in network) and ``SimulatedReconstructor`` (the chunk
simulator on a synthetic sequence).

Example::

    >>> VARIANTS["cumulative"]
    ('gating', 'cumulative')
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.geometry import backproject
from maskattn.recon.resample import at_frame_pixels
from maskattn.recon.types import ChunkOutput

__all__ = ["VARIANTS", "MapAnythingReconstructor", "DA3Reconstructor", "suppress", "check_inputs"]

# variant -> (suppression, prior mode of its masks)
VARIANTS = {"none": ("none", None), "blackout": ("blackout", "cumulative"), "dynamic": ("gating", "dynamic"),
            "cumulative": ("gating", "cumulative")}
SUPPRESSIONS = ("none", "blackout", "gating")


def check_inputs(images, masks, suppression) -> None:
    """Refuse an unknown suppression, or a gating / blackout call without masks of the frames' shape."""
    if suppression not in SUPPRESSIONS:
        raise MaskAttnError(f"suppression in {SUPPRESSIONS}", got=repr(suppression))
    if suppression != "none":
        if masks is None:
            raise MaskAttnError(f"masks for suppression={suppression!r}", got="None",
                                fix="build a prior with maskattn.prior.dynamic_prior or `maskattn prior`")
        if np.shape(masks) != np.shape(images)[:3]:
            raise MaskAttnError("one mask per frame at the frames' resolution", got=f"masks {np.shape(masks)} for frames {np.shape(images)}")


def suppress(images: np.ndarray, masks, suppression: str) -> np.ndarray:
    """The pixel side of a variant: ``blackout`` blanks masked pixels; the others pass images through."""
    if suppression == "blackout":
        out = images.copy()
        out[np.asarray(masks, bool)] = 0
        return out
    return images


class MapAnythingReconstructor:
    """MapAnything's ``infer`` on one chunk, masked with ``mask_dynamic`` for the gating variants.

    ``model``: a loaded ``mapanything.models.MapAnything``. Frames are resized + centre-cropped exactly as
    ``load_images(resize_mode="fixed_mapping")`` does; masks follow through ``mapanything_masks``.
    Outputs (depth, pts3d, conf, camera_poses) come back at the frames' resolution (nearest; pixels the
    crop removed are invalid, depth 0), intrinsics moved by the crop, scaled, and their principal point
    shifted by half a pixel (MapAnything's rays put pixel centres at u = 0 … W−1, maskattn at +0.5).
    Predicted intrinsics with a non-finite or non-positive focal length are refused; ``intrinsics`` (a
    (3, 3) or (S, 3, 3) K of the frames, or ``"nominal"``: ``nominal_intrinsics`` of the frames, for
    random weights) replaces them.
    ``placement``: device and precision (``maskattn.recon.device.resolve``; default the CPU in float32):
    ``infer`` gets ``use_amp`` / ``amp_dtype`` from it (an ``infer_kwargs`` that contradicts it is refused).
    """

    is_network = True
    name = "mapanything"

    def __init__(self, model, resolution_set: int = 518, checkpoint: str | None = None, heads: bool = False,
                 intrinsics=None, placement=None, **infer_kwargs):
        from maskattn.recon.device import Placement
        from maskattn.recon.networks import chosen_intrinsics

        self.placement = placement or Placement("cpu", "fp32")
        amp = {"use_amp": self.placement.precision != "fp32"}
        if amp["use_amp"]:
            amp["amp_dtype"] = self.placement.precision
        for key, value in amp.items():
            if key in infer_kwargs and infer_kwargs[key] != value:
                raise MaskAttnError(f"MapAnything's {key} as the placement says ({value!r} for {self.placement.precision})",
                                    got=f"{key}={infer_kwargs[key]!r}", fix=f"leave {key} out and pick the precision")
        self.model, self.resolution_set, self.infer_kwargs = model, resolution_set, {**infer_kwargs, **amp}
        self.intrinsics, self.intrinsics_source = chosen_intrinsics(intrinsics, "network")
        self.checkpoint = checkpoint  # recorded in every saved chunk, so resume never mixes checkpoints
        self.heads = heads  # mask_dynamic(heads=...) for the gating variants; recorded in every saved chunk

    def provenance(self) -> dict:
        return {"model": f"{type(self.model).__module__}.{type(self.model).__qualname__}"}

    def _geometry(self, images):
        """(target (W, H), resized (W, H), (left, top)) of ``load_images``' resize-to-cover and centre crop."""
        from maskattn.masking.adapters.mapanything import fixed_mapping_size

        target = fixed_mapping_size([im.shape[:2] for im in images], self.resolution_set)
        H, W = images.shape[1:3]
        scale = max(target[0] / W, target[1] / H) + 1e-8
        size = (int(W * scale), int(H * scale))
        return target, size, ((size[0] - target[0]) // 2, (size[1] - target[1]) // 2)

    def _to_frames(self, a, images, fill=0.0):
        """(S, h, w, …) outputs at the network's resolution → (S, H, W, …) at the frames'."""
        target, (w1, h1), (left, top) = self._geometry(images)
        canvas = np.full((a.shape[0], h1, w1) + a.shape[3:], fill, a.dtype)
        canvas[:, top:top + target[1], left:left + target[0]] = a
        return at_frame_pixels(canvas, images.shape[1:3])

    def _intrinsics_to_frames(self, K, images):
        _, (w1, h1), (left, top) = self._geometry(images)
        H, W = images.shape[1:3]
        K = np.array(K, dtype=np.float64, copy=True)
        K[:, 0, 2] += 0.5 + left
        K[:, 1, 2] += 0.5 + top
        K[:, 0] *= W / w1
        K[:, 1] *= H / h1
        return K

    def _views(self, images):
        from PIL import Image

        target, size, (left, top) = self._geometry(images)
        mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
        scale = max(target[0] / images.shape[2], target[1] / images.shape[1]) + 1e-8  # upstream's, for the filter
        views = []
        for im in images:
            pil = Image.fromarray(im)
            pil = pil.resize(size, Image.LANCZOS if scale < 1 else Image.BICUBIC)
            pil = pil.crop((left, top, left + target[0], top + target[1]))
            img = (torch.from_numpy(np.asarray(pil)).permute(2, 0, 1).contiguous().float() / 255 - mean) / std  # ToTensor's NCHW
            views.append({"img": img[None], "data_norm_type": ["dinov2"]})
        return views

    def __call__(self, frames, images, masks, suppression="none") -> ChunkOutput:
        from maskattn.masking import mapanything_masks
        from maskattn.recon.device import forward
        from maskattn.recon.networks import check_focal, frames_intrinsics

        check_inputs(images, masks, suppression)
        views = self._views(suppress(images, masks, suppression))
        small = mapanything_masks(masks, self.resolution_set) if suppression == "gating" else None
        preds = forward(self.placement, self.model, views, masks=small, heads=self.heads,
                        call=lambda v: self.model.infer(v, **self.infer_kwargs))
        get = lambda key: np.stack([p[key][0].numpy() for p in preds])  # noqa: E731
        back = lambda a: self._to_frames(a, images)  # noqa: E731
        if self.intrinsics is not None:
            K = frames_intrinsics(self.intrinsics, len(images), images.shape[1:3])
        else:
            K = get("intrinsics")
            check_focal(K, frames, "MapAnything intrinsics with finite positive focal lengths",
                        fix="pass intrinsics=K (the frames' camera) to MapAnythingReconstructor")
            K = self._intrinsics_to_frames(K, images)
        return ChunkOutput(frames, back(get("depth_z")[..., 0]), K, get("camera_poses").astype(np.float64),
                           back(get("pts3d")), back(get("conf")), images)


class DA3Reconstructor:
    """Depth Anything 3 (PyPI ``depth-anything-3``) on one chunk, masked with ``mask_dynamic`` for the gating variants.

    ``model``: a built DA3 network (``maskattn.families.build("da3").model`` for random weights, or one
    with weights loaded by the caller). Frames become exactly the tensor DA3's ``InputProcessor``
    (``process_res_method="upper_bound_resize"``) makes of them: ``upper_bound_resize`` to ``process_res``,
    then each side to the nearest multiple of 14 (OpenCV cubic / area), ``ToTensor`` + ImageNet
    normalisation, a contiguous (1, S, 3, h, w) float32 (``inputs``); masks follow through
    ``maskattn.masking.adapters.da3.da3_masks``.

    The outputs are brought to the frames as DA3 defines its geometry: its intrinsics put pixel centres
    at integer u = 0 … w−1 (``depth_anything_3.utils.geometry.unproject_depth``), maskattn at +0.5, so
    the principal point moves by half a network pixel before the intrinsics scale to the frames; depth
    and confidence are sampled at the network pixel holding each frame pixel's centre
    (``maskattn.recon.resample``); the points are that depth unprojected at each frame pixel's own
    position, which is ``unproject_depth`` at the frame pixel's position in the network image. DA3's
    world-to-camera extrinsics are inverted to cam2world. ``intrinsics`` (a (3, 3) or (S, 3, 3) K of
    the frames, or ``"nominal"``: ``nominal_intrinsics`` of the frames) replaces the network's own;
    network intrinsics with a non-finite or non-positive focal length are refused.
    ``placement``: device and precision (``maskattn.recon.device.resolve``; default the CPU in float32).
    """

    is_network = True
    name = "da3"

    def __init__(self, model, process_res: int = 504, checkpoint: str | None = None, heads: bool = False,
                 intrinsics=None, placement=None):
        from maskattn.recon.device import Placement
        from maskattn.recon.networks import chosen_intrinsics

        self.model, self.process_res, self.checkpoint, self.heads = model, process_res, checkpoint, heads
        self.intrinsics, self.intrinsics_source = chosen_intrinsics(intrinsics, "network")
        self.placement = placement or Placement("cpu", "fp32")

    def provenance(self) -> dict:
        return {"model": f"{type(self.model).__module__}.{type(self.model).__qualname__}"}

    def _images(self, images: np.ndarray) -> np.ndarray:
        from maskattn.masking.adapters.da3 import da3_steps

        out = []
        for im in images:
            x = im
            for step in da3_steps(im.shape[:2], self.process_res):
                flag = cv2.INTER_CUBIC if step.interpolation == "bicubic" else cv2.INTER_AREA
                x = cv2.resize(x, (step.size[1], step.size[0]), interpolation=flag)
            out.append(x)
        return np.stack(out)

    def inputs(self, images: np.ndarray) -> torch.Tensor:
        """(S, H, W, 3) uint8 → the network's (1, S, 3, h, w) input, value for value and stride for stride what
        ``InputProcessor`` gives ``DepthAnything3`` (torchvision's ``ToTensor`` makes it contiguous NCHW)."""
        x = torch.from_numpy(self._images(images)).permute(0, 3, 1, 2).contiguous().float().div(255)
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        return x.sub(mean).div(std)[None]

    def __call__(self, frames, images, masks, suppression="none") -> ChunkOutput:
        from maskattn.masking.adapters.da3 import da3_masks
        from maskattn.recon.device import forward
        from maskattn.recon.networks import check_focal, frames_intrinsics

        check_inputs(images, masks, suppression)
        x = self.inputs(suppress(images, masks, suppression))
        small = da3_masks(masks, self.process_res)[None] if suppression == "gating" else None
        out = forward(self.placement, self.model, x, masks=small, heads=self.heads)
        S, H, W = images.shape[:3]
        h, w = x.shape[-2:]
        depth = at_frame_pixels(out["depth"][0].float().numpy(), (H, W))
        conf = at_frame_pixels(out["depth_conf"][0].float().numpy(), (H, W)) if "depth_conf" in out else np.ones_like(depth)
        if self.intrinsics is not None:
            K = frames_intrinsics(self.intrinsics, S, (H, W))
        else:
            K = out["intrinsics"][0].double().numpy().copy()
            check_focal(K, frames, "DA3 intrinsics with finite positive focal lengths",
                        fix="pass intrinsics=K (the frames' camera) to DA3Reconstructor")
            K[:, :2, 2] += 0.5  # DA3's integer pixel centres → maskattn's +0.5
            K[:, 0] *= W / w
            K[:, 1] *= H / h
        w2c = np.tile(np.eye(4), (S, 1, 1))
        w2c[:, :3, :4] = out["extrinsics"][0].double().numpy()
        cam = np.linalg.inv(w2c)
        pts = np.stack([backproject(d.astype(np.float64), k, c) for d, k, c in zip(depth, K, cam)]).astype(np.float32)
        return ChunkOutput(frames, depth.astype(np.float32), K, cam, pts, conf.astype(np.float32), images)


# VGGT and π³ live in their own module (recon/networks.py), the learned model in recon/learned.py; re-exported here.
from maskattn.recon.learned import LearnedChunkReconstructor  # noqa: E402
from maskattn.recon.networks import Pi3Reconstructor, VGGTReconstructor  # noqa: E402

__all__ += ["VGGTReconstructor", "Pi3Reconstructor", "LearnedChunkReconstructor"]
