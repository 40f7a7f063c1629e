"""Spann3R as a chunk reconstructor: a chunk's frames as one stream through its own ``forward(frames)``, cameras as
its ``demo.py`` derives them.

Input (``spann3r_geometry``): its demo loads frames with ``spann3r.datasets.Demo(resolution=224)``, i.e. DUSt3R's
``BaseStereoViewDataset._crop_resize_if_necessary``: a crop centred on the principal point (the frame's centre
``(W//2, H//2)``: the whole of an even-sided frame), a LANCZOS rescale by ``max(224/W, 224/H) + 1e-8`` (sizes
floored, ``cropping.rescale_image_depthmap``), then the 224×224 window whose offset is ``np.round`` of half the
margin, read off its intrinsics (``camera_matrix_of_crop`` / ``bbox_from_intrinsics_in_out``), and ``ImgNorm``.

Outputs: frame 0's ``pts3d``, later frames' ``pts3d_in_other_view`` (all in frame 0's camera: the chunk's frame),
``conf``. Cameras as ``demo.py`` (:148-185): one focal for every frame from upstream's
``dust3r.post_process.estimate_focal_knowing_depth(pts3d of frame 0, pp=(w/2, h/2), focal_mode="weiszfeld")``, each
pose from ``cv2.solvePnPRansac(points, integer pixel grid, K, zeros(4))`` inverted to cam2world; upstream's pixel
grid has its centres at integers, so the principal point is ``(w/2 + 0.5, h/2 + 0.5)`` here. Given ``intrinsics``
(a K of the frames, or ``"nominal"``) replace that focal in PnP too, so the poses agree with the K the chunk
carries. Depth is the z of each frame's points in its own camera from that pose. Under gating the dynamic pixels are left out of the focal (their
points set to (0, 0, 1), which adds nothing to either sum of the Weiszfeld fit) and of PnP, so poses and depth
at static pixels depend on static content only, as the points do.

Example::

    >>> g = spann3r_geometry((480, 640))
    >>> g.resized, g.network, (g.crop_top, g.crop_left), g.interpolation
    ((224, 298), (224, 224), (0, 37), 'lanczos')
"""

from __future__ import annotations

import importlib

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.models.inputs import InputGeometry, _size, check_focal
from maskattn.models.pointmaps import PointmapReconstructor, Prediction

__all__ = ["spann3r_geometry", "Spann3RReconstructor", "reconstructor"]


def _crop_matrix(K, input_resolution, output_resolution, scaling=1, offset_factor=0.5):
    """DUSt3R's ``cropping.camera_matrix_of_crop``, the same operations in the same dtypes (the offsets are read off it)."""
    margins = np.asarray(input_resolution) * scaling - output_resolution
    offset = offset_factor * margins
    colmap = K.copy()
    colmap[0, 2] += 0.5
    colmap[1, 2] += 0.5
    colmap[:2, :] *= scaling
    colmap[:2, 2] -= offset
    out = colmap.copy()
    out[0, 2] -= 0.5
    out[1, 2] -= 0.5
    return out


def spann3r_geometry(size_hw, resolution: int = 224) -> InputGeometry:
    """Spann3R's ``Demo(resolution=...)`` loader for frames of ``size_hw`` (H, W) (module docstring).

    Odd sides are refused: its first crop, centred on ``(W//2, H//2)``, drops the last row or column, which
    ``InputGeometry`` (resize, then crop) cannot replay.
    """
    H, W = _size(size_hw)
    if not isinstance(resolution, int) or isinstance(resolution, bool) or resolution < 16 or resolution % 16:
        raise MaskAttnError("an input size that is a multiple of Spann3R's 16-pixel patch", got=repr(resolution),
                            fix="use 224 (upstream's)")
    if H % 2 or W % 2:
        raise MaskAttnError("frames with even sides for Spann3R (its loader's centre crop drops the last row or "
                            "column of an odd side)", got=f"{H}×{W}", fix="crop the frames to even sides first")
    K = np.array([[1.0, 0, W // 2], [0, 1.0, H // 2], [0, 0, 1]], dtype=np.float32)  # Demo's pseudo intrinsics
    inp = np.array((W, H))
    target = np.array((resolution, resolution))
    scale = max(target / (W, H)) + 1e-8
    out = np.floor(inp * scale).astype(int)
    K1 = _crop_matrix(K, inp, out, scaling=scale)
    K2 = _crop_matrix(K1, tuple(int(v) for v in out), (resolution, resolution), offset_factor=0.5)
    left, top = (int(v) for v in np.int32(np.round(K1[:2, 2] - K2[:2, 2])))
    w1, h1 = (int(v) for v in out)
    if not (0 <= top <= h1 - resolution and 0 <= left <= w1 - resolution):  # pragma: no cover - upstream asserts it
        raise MaskAttnError("a crop window inside the rescaled frame", got=f"{resolution} at ({top}, {left}) of {h1}×{w1}")
    return InputGeometry((H, W), (h1, w1), "lanczos", (resolution, resolution), crop_top=top, crop_left=left)


class Spann3RReconstructor(PointmapReconstructor):
    """Spann3R on one chunk: its frames as one stream (the spatial memory starts empty in every chunk).

    ``heads=True`` is needed for the gating variants (its memory values are encoded from the DPT heads' ``pts3d``);
    without it the masking core refuses the forward naming it. A chunk needs at least two frames.
    """

    name = "spann3r"
    own_intrinsics = "fit"
    state_across_chunks = False

    def __init__(self, model, *, run, focal, input_size: int = 224, **options):
        self._run, self._focal = run, focal
        super().__init__(model, input_size=input_size, **options)

    def geometry(self, size_hw) -> InputGeometry:
        return spann3r_geometry(size_hw, self.input_size)

    def check_chunks(self, chunks, suppression) -> None:
        """Refuse, before anything is written, a plan with a one-frame chunk (Spann3R decodes consecutive pairs)."""
        short = [i for i, c in enumerate(chunks) if len(c) < 2]
        if short:
            raise MaskAttnError("chunks of at least two frames for Spann3R (its forward decodes consecutive pairs)",
                                got=f"chunk {short[0]} of {len(chunks[short[0]])} frame", fix="pass a larger --chunk")

    def predict(self, x, masks, known=None) -> Prediction:
        from maskattn.recon.device import forward

        S, _, h, w = x.shape
        self.check_chunks([range(S)], None)
        preds = forward(self.placement, self.model, x[None], masks=None if masks is None else masks[None],
                        heads=self.heads, call=lambda v: self._run(self.model, v))
        pts = torch.stack([p["pts3d" if s == 0 else "pts3d_in_other_view"][0] for s, p in enumerate(preds)]).double()
        conf = torch.stack([p["conf"][0] for p in preds]).numpy()
        static = np.ones((S, h, w), bool) if masks is None else ~np.asarray(masks, bool)
        if known is not None:  # the given camera, at the network's pixels: poses agree with the K output
            K = np.array(known, np.float64)
            K[:, :2, 2] -= 0.5  # upstream's pixel grid: centres at integers
        else:
            first = pts[0].float().clone()
            first[torch.from_numpy(~static[0])] = torch.tensor([0.0, 0.0, 1.0])  # adds nothing to the fit's sums
            focal = float(self._focal(first[None], torch.tensor((w / 2, h / 2)), focal_mode="weiszfeld"))
            K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]])  # upstream's: pixel centres at integers
            check_focal(K[None], [0], "a Spann3R focal length > 0 (estimate_focal_knowing_depth on frame 0's points)",
                        fix="pass intrinsics=K (the frames' camera), or check the weights")
            K = np.broadcast_to(K, (S, 3, 3))
        cam2world, depth = _poses(pts.numpy(), K, static)
        Kh = K.copy()
        Kh[:, :2, 2] += 0.5  # the same camera with pixel centres at +0.5
        return Prediction(pts.numpy(), depth, conf, Kh, cam2world)

def _poses(pts: np.ndarray, K: np.ndarray, static: np.ndarray):
    """demo.py's PnP-RANSAC per frame (K (S, 3, 3), pixel centres at integers) on its static pixels → (cam2world (S, 4, 4), depth (S, h, w))."""
    import cv2

    S, h, w, _ = pts.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    grid = np.stack((u, v), axis=-1)
    c2w, depth = np.zeros((S, 4, 4)), np.zeros((S, h, w))
    for s in range(S):
        sel = static[s]
        if sel.sum() < 6:
            raise MaskAttnError("at least 6 static pixels per frame for Spann3R's PnP pose", got=f"{int(sel.sum())}",
                                fix="use a prior that leaves part of each frame static, or variant none / blackout")
        ok, rvec, tvec, _ = cv2.solvePnPRansac(pts[s][sel].reshape(-1, 3).astype(np.float32),
                                               grid[sel].reshape(-1, 2).astype(np.float32), K[s].astype(np.float32),
                                               np.zeros(4).astype(np.float32))
        if not ok:
            raise MaskAttnError("a PnP-RANSAC pose for every frame of a Spann3R chunk (demo.py's)",
                                got=f"cv2.solvePnPRansac failed on frame {s} of the chunk",
                                fix="check the weights and the frames; pass a K of the frames as intrinsics")
        R, _ = cv2.Rodrigues(rvec)
        ext = np.eye(4)
        ext[:3, :3], ext[:3, 3] = R, tvec.reshape(3)
        c2w[s] = np.linalg.inv(ext)
        depth[s] = (pts[s] @ R[2] + ext[2, 3])
    return c2w, depth


def reconstructor(name, family, *, checkpoint, input_size: int = 224, heads: bool = False, placement=None,
                  intrinsics=None) -> Spann3RReconstructor:
    """``Spann3RReconstructor`` of the built ``family`` (``maskattn.models.upstream.build("spann3r")``), with
    upstream's own ``estimate_focal_knowing_depth`` (its vendored ``dust3r.post_process``)."""
    from maskattn.models.croco import _own_modules

    with _own_modules(family.source, extra=("spann3r",)):
        focal = importlib.import_module("dust3r.post_process").estimate_focal_knowing_depth
    return Spann3RReconstructor(family.model, run=family.run, focal=focal, input_size=input_size, checkpoint=checkpoint,
                                heads=heads, placement=placement, intrinsics=intrinsics)
