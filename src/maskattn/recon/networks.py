"""VGGT and π³ as chunk reconstructors: each family's own input preprocessing replayed on the masks,
OpenCV cam2world poses, every output brought back to the frames' resolution.

The images go through exactly what upstream's loader does to a file (VGGT's
``vggt.utils.load_fn.load_and_preprocess_images``, π³'s ``pi3.utils.basic.load_images_as_tensor``), on
arrays; the masks go through the same geometry with ``maskattn.tokens.replay`` (conservative: a network
pixel is dynamic if the image resize blends it from any dynamic pixel). The masking core then checks
that the masks have the size of the images its patch embedding receives and refuses otherwise, so a
replay that disagreed with the images could not pass silently. ``InputGeometry`` also maps each output
back: padding is cut off, cropped-away rows come back invalid (depth 0, confidence 0), the rest is
resized to the frames (nearest, sampled at pixel centres) and the intrinsics move and scale with it.

Example::

    >>> g = vggt_geometry((480, 640))              # load_and_preprocess_images(mode="crop")
    >>> g.resized, g.network
    ((392, 518), (392, 518))
    >>> vggt_geometry((640, 480)).network            # portrait: width 518, height centre-cropped to 518
    (518, 518)
    >>> vggt_geometry((480, 640), mode="pad").pad    # (top, bottom, left, right), white
    (63, 63, 0, 0)
    >>> pi3_geometry((480, 640)).network            # load_images_as_tensor(PIXEL_LIMIT=255000)
    (434, 574)

The networks come from their upstream checkouts (``MASKATTN_VGGT_PATH``, ``MASKATTN_PI3_PATH``; see
``maskattn.families``); ``network_reconstructor`` builds either, small with random weights or
at full size from a local checkpoint.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.geometry import backproject
from maskattn.recon.resample import at_frame_pixels
from maskattn.recon.types import ChunkOutput

__all__ = ["InputGeometry", "vggt_geometry", "pi3_geometry", "vggt_cameras", "fit_pinhole", "nominal_intrinsics",
           "IntrinsicsFitWarning", "INTRINSICS_SOURCES", "chosen_intrinsics", "frames_intrinsics", "check_focal",
           "VGGTReconstructor", "Pi3Reconstructor", "network_reconstructor"]

_PATCH = 14
_FIT_TOLERANCE = 0.005  # π³'s pinhole fit: largest RMS residual, as a fraction of the network image's diagonal


class IntrinsicsFitWarning(UserWarning):
    """π³'s pinhole fit was accepted although it does not explain its local points (``fit_tolerance=None``)."""


@dataclass(frozen=True)
class InputGeometry:
    """How a frame of size ``frame`` (H, W) becomes the network input of size ``network`` (h, w).

    Resized to ``resized`` with PIL's ``interpolation``, then ``crop_top`` rows cut from the top of a
    centre crop of the height to ``network[0]``, or padded by ``pad`` (top, bottom, left, right) with
    ``pad_value`` (in [0, 1]). Padding carries no scene content: it is static in the masks.
    """

    frame: tuple[int, int]
    resized: tuple[int, int]
    interpolation: str
    network: tuple[int, int]
    crop_top: int = 0
    pad: tuple[int, int, int, int] = (0, 0, 0, 0)
    pad_value: float = 1.0

    def steps(self) -> list:
        """The mask replay: ``maskattn.tokens`` steps, in upstream's order (no resize where the size stays)."""
        from maskattn.tokens import CenterCrop, Pad, Resize

        # PIL's resize to the image's own size returns it unchanged: the masks then stay exactly as they are
        steps = [] if self.resized == self.frame else [Resize(self.resized, self.interpolation)]
        if self.network[0] < self.resized[0]:
            steps.append(CenterCrop((self.network[0], self.resized[1])))  # top = (h1 - h) // 2 = crop_top
        if any(self.pad):
            steps.append(Pad(*self.pad))
        return steps

    def images(self, images: np.ndarray) -> torch.Tensor:
        """(S, H, W, 3) uint8 → (S, 3, h, w) float in [0, 1], as upstream's loader makes it from the same pixels."""
        import torch.nn.functional as F
        from PIL import Image

        flag = {"bicubic": Image.Resampling.BICUBIC, "lanczos": Image.Resampling.LANCZOS}[self.interpolation]
        h1, w1 = self.resized
        out = []
        for im in images:
            pil = Image.fromarray(np.ascontiguousarray(im)).resize((w1, h1), flag)
            x = torch.from_numpy(np.array(pil)).permute(2, 0, 1).contiguous().float().div(255)  # ToTensor: NCHW
            x = x[:, self.crop_top:self.crop_top + self.network[0]]
            if any(self.pad):
                top, bottom, left, right = self.pad
                x = F.pad(x, (left, right, top, bottom), mode="constant", value=self.pad_value)
            out.append(x)
        return torch.stack(out).contiguous()  # the layout upstream's loader hands the network

    def masks(self, masks) -> np.ndarray:
        """(S, H, W) binary masks at the frames' resolution → (S, h, w) bool at the network's."""
        from maskattn.tokens import as_bool_masks, replay

        return np.stack([replay(as_bool_masks(m, name=f"mask {i}"), self.steps()) for i, m in enumerate(masks)])

    def to_frames(self, a, fill=0.0) -> np.ndarray:
        """(S, h, w, …) network-resolution outputs → (S, H, W, …) at the frames'; pixels the network never saw get ``fill``."""
        a = np.asarray(a)
        top, _, left, _ = self.pad
        h1, w1 = self.resized
        if any(self.pad):
            a = a[:, top:top + h1, left:left + w1]
        if a.shape[1] != h1:  # rows a centre crop removed
            canvas = np.full((a.shape[0], h1, w1) + a.shape[3:], fill, a.dtype)
            canvas[:, self.crop_top:self.crop_top + a.shape[1]] = a
            a = canvas
        return at_frame_pixels(a, self.frame)

    def intrinsics_to_frames(self, K: np.ndarray) -> np.ndarray:
        """(S, 3, 3) intrinsics of the network image (pixel centres at +0.5) → of the frames."""
        K = np.array(K, dtype=np.float64, copy=True)
        top, _, left, _ = self.pad
        K[:, 0, 2] -= left
        K[:, 1, 2] += self.crop_top - top
        K[:, 0] *= self.frame[1] / self.resized[1]
        K[:, 1] *= self.frame[0] / self.resized[0]
        return K


def _size(size_hw) -> tuple[int, int]:
    H, W = (int(v) for v in size_hw)
    if H < 1 or W < 1:
        raise MaskAttnError("a frame size (H, W) with positive sides", got=repr(tuple(size_hw)))
    return H, W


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


def pi3_geometry(size_hw, pixel_limit: int = 255000) -> InputGeometry:
    """π³'s ``load_images_as_tensor(PIXEL_LIMIT=pixel_limit)`` for frames of ``size_hw``: scaled to about
    ``pixel_limit`` pixels, each side a multiple of 14, shrunk until under the limit; PIL Lanczos."""
    if not isinstance(pixel_limit, int) or pixel_limit < _PATCH * _PATCH:
        raise MaskAttnError("pixel_limit an int of at least 196 (one 14×14 patch)", got=repr(pixel_limit),
                            fix="use 255000 (upstream's default)")
    H, W = _size(size_hw)
    scale = math.sqrt(pixel_limit / (W * H))
    w_t, h_t = W * scale, H * scale
    k, m = round(w_t / 14), round(h_t / 14)
    while (k * 14) * (m * 14) > pixel_limit and k > 0 and m > 0:
        if k / m > w_t / h_t:
            k -= 1
        else:
            m -= 1
    size = (max(1, m) * 14, max(1, k) * 14)
    return InputGeometry((H, W), size, "lanczos", size)


def vggt_cameras(pose_enc, size_hw) -> tuple[np.ndarray, np.ndarray]:
    """VGGT's pose encoding (S, 9) → OpenCV cam2world (S, 4, 4) and intrinsics (S, 3, 3) of its (h, w) input.

    Decoded by upstream's ``pose_encoding_to_extri_intri`` (world-to-camera [R|t], OpenCV axes), then
    inverted as [Rᵀ | −Rᵀt]. Upstream places the principal point at (W/2, H/2) on integer pixel indices
    (its ``unproject_depth_map_to_point_map`` uses u = 0 … W−1); maskattn puts pixel centres at +0.5, so
    the principal point moves by half a pixel and both unprojections give the same points.
    """
    from maskattn.families import _import

    _, (pe,) = _import("vggt", "vggt.utils.pose_enc")
    enc = torch.as_tensor(pose_enc).float()
    if enc.ndim != 2 or enc.shape[-1] != 9:
        raise MaskAttnError("a VGGT pose encoding of shape (S, 9)", got=f"shape {tuple(enc.shape)}")
    extr, intr = pe.pose_encoding_to_extri_intri(enc[None], tuple(size_hw))
    R, t = extr[0, :, :3, :3].double().numpy(), extr[0, :, :3, 3].double().numpy()
    cam = np.tile(np.eye(4), (len(R), 1, 1))
    cam[:, :3, :3] = R.transpose(0, 2, 1)
    cam[:, :3, 3] = -np.einsum("sji,sj->si", R, t)
    K = intr[0].double().numpy().copy()
    K[:, 0, 2] += 0.5
    K[:, 1, 2] += 0.5
    return cam, K


def fit_pinhole(local_points) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the pinhole (fx, fy, cx, cy) that best projects camera-frame points (S, h, w, 3) onto their pixels.

    Linear least squares of u = fx·X/Z + cx and v = fy·Y/Z + cy over the pixels with finite Z > 0
    (pixel centres at +0.5). Returns K (S, 3, 3) and the RMS reprojection residual in pixels (S,);
    a frame with fewer than 3 usable pixels or no spread in X/Z or Y/Z gets NaN and an infinite residual.

    Example::

        >>> K = np.array([[50.0, 0, 30], [0, 40, 20], [0, 0, 1]])
        >>> pts = backproject(np.full((40, 60), 2.0), K)[None]
        >>> Kf, rms = fit_pinhole(pts)
        >>> bool(np.allclose(Kf[0], K) and rms[0] < 1e-9)
        True
    """
    p = np.asarray(local_points, dtype=np.float64)
    S, h, w = p.shape[:3]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    K = np.tile(np.eye(3), (S, 1, 1))
    rms = np.full(S, np.inf)
    for s in range(S):
        X, Y, Z = p[s, ..., 0], p[s, ..., 1], p[s, ..., 2]
        ok = np.isfinite(p[s]).all(-1) & (Z > 0)
        if ok.sum() < 3:
            K[s, :2] = np.nan
            continue
        x, y = X[ok] / Z[ok], Y[ok] / Z[ok]
        res = []
        for row, (a, b) in enumerate(((x, u[ok]), (y, v[ok]))):
            if not np.ptp(a) > 0:
                K[s, :2] = np.nan
                break
            (f, c), *_ = np.linalg.lstsq(np.stack([a, np.ones_like(a)], 1), b, rcond=None)
            K[s, row, row], K[s, row, 2] = f, c
            res.append(f * a + c - b)
        else:
            rms[s] = float(np.sqrt(np.mean(res[0] ** 2 + res[1] ** 2)))
    return K, rms


def nominal_intrinsics(size_hw) -> np.ndarray:
    """A stand-in pinhole for frames of ``size_hw``: focal = the frame width (≈ 53° across), principal point at the centre.

    Only for the random-weight trials, whose networks predict no usable camera; recorded like any ``intrinsics``.

    Example::

        >>> nominal_intrinsics((48, 64)).tolist()
        [[64.0, 0.0, 32.0], [0.0, 64.0, 24.0], [0.0, 0.0, 1.0]]
    """
    H, W = _size(size_hw)
    return np.array([[W, 0.0, W / 2], [0.0, W, H / 2], [0.0, 0.0, 1.0]])


def _known_intrinsics(intrinsics):
    """Validate a user's K ((3, 3) or (S, 3, 3), at the frames' resolution); None passes."""
    if intrinsics is None:
        return None
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.ndim not in (2, 3) or K.shape[-2:] != (3, 3) or not np.isfinite(K).all() \
            or (K[..., 0, 0] <= 0).any() or (K[..., 1, 1] <= 0).any():
        raise MaskAttnError("intrinsics as a finite (3, 3) or (S, 3, 3) K of the frames with positive focal lengths",
                            got=f"shape {K.shape}" + ("" if K.shape[-2:] != (3, 3) else f", focal {K[..., 0, 0].ravel()[:3]}"))
    return K


INTRINSICS_SOURCES = ("network", "fit", "nominal", "given")


def chosen_intrinsics(intrinsics, own: str):
    """(what to keep, its source) for a reconstructor's ``intrinsics`` argument, its own cameras being ``own``.

    ``None``: the family's own (``own``: "network" or "fit"); ``"nominal"``: ``nominal_intrinsics`` of
    each chunk's frames; a K: validated by ``_known_intrinsics``, "given". The source goes into
    ``summary.json`` and every chunk's provenance.

    Example::

        >>> chosen_intrinsics(None, "fit"), chosen_intrinsics("nominal", "network")
        ((None, 'fit'), ('nominal', 'nominal'))
    """
    if intrinsics is None:
        return None, own
    if isinstance(intrinsics, str):
        if intrinsics != "nominal":
            raise MaskAttnError("intrinsics None, 'nominal' or a (3, 3) / (S, 3, 3) K of the frames", got=repr(intrinsics))
        return "nominal", "nominal"
    return _known_intrinsics(intrinsics), "given"


def frames_intrinsics(chosen, S: int, size_hw) -> np.ndarray:
    """(S, 3, 3): a ``chosen_intrinsics`` K (or ``"nominal"``) for the S frames of size ``size_hw`` of a chunk."""
    return _per_frame(nominal_intrinsics(size_hw) if isinstance(chosen, str) else chosen, S)


def check_focal(K, frames, expected: str, fix: str) -> None:
    """Refuse (``MaskAttnError``) intrinsics (S, 3, 3) with a non-finite entry or a non-positive focal length.

    The one check every family's own cameras pass before use (VGGT's decoded fields of view, π³'s fit,
    DA3's and MapAnything's predictions), naming the first bad frame.

    Example::

        >>> check_focal(np.diag([-0.0, 5, 1])[None], [7], "positive focal lengths", "pass intrinsics=K")
        Traceback (most recent call last):
        ...
        maskattn.errors.MaskAttnError: positive focal lengths; got fx=-0, fy=5 on frame 7. Fix: pass intrinsics=K
    """
    K = np.asarray(K, dtype=np.float64)
    bad = ~(np.isfinite(K).all((1, 2)) & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0))
    if bad.any():
        i = int(np.argmax(bad))
        raise MaskAttnError(expected, got=f"fx={K[i, 0, 0]:.4g}, fy={K[i, 1, 1]:.4g} on frame {int(frames[i])}", fix=fix)


def _per_frame(K: np.ndarray, S: int) -> np.ndarray:
    if K.ndim == 3 and len(K) != S:
        raise MaskAttnError(f"one K per frame of the chunk ({S})", got=f"{len(K)}", fix="pass a single (3, 3) K")
    return np.broadcast_to(K, (S, 3, 3)).copy()


def _forward(family: str, placement, model, x, masks, heads: bool):
    """``model(x)`` where ``placement`` says (``maskattn.recon.device.forward``), with the checkout on sys.path."""
    from maskattn.families import _checkout, _on_path
    from maskattn.recon.device import forward

    with _on_path(_checkout(family)):  # upstream code may import lazily
        return forward(placement, model, x, masks=None if masks is None else masks[None], heads=heads)


def _model_name(model) -> dict:
    return {"model": f"{type(model).__module__}.{type(model).__qualname__}"}


class VGGTReconstructor:
    """VGGT (github.com/facebookresearch/vggt) on one chunk, masked with ``mask_dynamic`` for the gating variants.

    ``model``: a ``vggt.models.vggt.VGGT`` (``maskattn.families.build("vggt").model`` for a small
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
        from maskattn.recon.reconstructors import check_inputs, suppress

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


class Pi3Reconstructor:
    """π³ (github.com/yyfz/Pi3) on one chunk, masked with ``mask_dynamic`` for the gating variants.

    ``model``: a ``pi3.models.pi3.Pi3`` (``maskattn.families.build("pi3").model`` for a small
    random-weight one). Frames go through ``load_images_as_tensor``' steps (``pi3_geometry``: about
    ``pixel_limit`` pixels, sides multiples of 14, Lanczos), masks through the same geometry.

    π³ returns ``camera_poses`` that are already cam2world — its own forward computes
    ``points = camera_poses · local_points`` — in OpenCV axes (x right, y down, z forward; its local
    depth is ``exp`` > 0), so they are used as they are. Points are π³'s own ``points``, depth the z of
    its ``local_points``, confidence ``sigmoid(conf)`` (its logits), all at the frames' resolution.

    **π³ predicts no intrinsics.** Unless ``intrinsics`` (a (3, 3) or (S, 3, 3) K of the frames) is
    given, they are *derived*: a per-frame least-squares pinhole fit to its local points
    (``fit_pinhole``), at the network resolution, then scaled to the frames. The fit must explain the
    points: an RMS residual above ``fit_tolerance`` × the network image's diagonal (default 0.5 %; not
    measured here on the released weights) or a non-positive focal length is refused; with
    ``fit_tolerance=None`` a poor fit is accepted with an ``IntrinsicsFitWarning``. ``placement``: device and
    precision (``maskattn.recon.device.resolve``; default the CPU in float32). ``checkpoint``, ``heads`` and the
    placement are recorded in every saved chunk.
    """

    is_network = True
    name = "pi3"

    def __init__(self, model, pixel_limit: int = 255000, intrinsics=None, fit_tolerance: float | None = _FIT_TOLERANCE,
                 checkpoint: str | None = None, heads: bool = False, placement=None):
        from maskattn.recon.device import Placement

        pi3_geometry((64, 64), pixel_limit)  # refuses a bad limit now
        intrinsics, self.intrinsics_source = chosen_intrinsics(intrinsics, "fit")
        if fit_tolerance is not None and not fit_tolerance > 0:
            raise MaskAttnError("fit_tolerance > 0 (a fraction of the image diagonal) or None", got=repr(fit_tolerance))
        self.model, self.pixel_limit, self.intrinsics, self.fit_tolerance = model, pixel_limit, intrinsics, fit_tolerance
        self.checkpoint, self.heads = checkpoint, heads
        self.placement = placement or Placement("cpu", "fp32")

    def provenance(self) -> dict:
        return _model_name(self.model)

    def geometry(self, size_hw) -> InputGeometry:
        return pi3_geometry(size_hw, self.pixel_limit)

    def _intrinsics(self, geo: InputGeometry, local: np.ndarray, frames) -> np.ndarray:
        if self.intrinsics is not None:
            return frames_intrinsics(self.intrinsics, len(local), geo.frame)
        K, rms = fit_pinhole(local)
        diag = math.hypot(*geo.network)
        worst = int(np.argmax(np.where(np.isfinite(rms), rms, np.inf)))
        fix = "pass intrinsics=K (the frames' camera) to Pi3Reconstructor"
        check_focal(K, frames, "π³ local points that a pinhole camera with finite positive focal lengths explains (fit)",
                    fix=fix)
        if rms[worst] > (self.fit_tolerance or np.inf) * diag:
            raise MaskAttnError(f"a pinhole fit to π³'s local points with RMS ≤ {self.fit_tolerance:g} of the diagonal "
                                f"({self.fit_tolerance * diag:.2f} px at {geo.network[0]}×{geo.network[1]})",
                                got=f"{rms[worst]:.2f} px on frame {int(frames[worst])}",
                                fix=fix + ", or fit_tolerance=None to accept the fit with a warning")
        if self.fit_tolerance is None and rms[worst] > _FIT_TOLERANCE * diag:
            warnings.warn(f"π³ intrinsics are a least-squares pinhole fit whose RMS residual is {rms[worst]:.2f} px "
                          f"at {geo.network[0]}×{geo.network[1]} (frame {int(frames[worst])}): they only approximate "
                          "its local points", IntrinsicsFitWarning, stacklevel=3)
        return geo.intrinsics_to_frames(K)

    def __call__(self, frames, images, masks, suppression="none") -> ChunkOutput:
        from maskattn.recon.reconstructors import check_inputs, suppress

        check_inputs(images, masks, suppression)
        geo = self.geometry(images.shape[1:3])
        x = geo.images(suppress(images, masks, suppression))[None]
        out = _forward("pi3", self.placement, self.model, x, geo.masks(masks) if suppression == "gating" else None, self.heads)
        local = out["local_points"][0].double().numpy()
        K = self._intrinsics(geo, local, frames)
        cam = out["camera_poses"][0].double().numpy()
        depth = geo.to_frames(local[..., 2].astype(np.float32), 0.0)
        pts = geo.to_frames(out["points"][0].float().numpy(), 0.0)
        conf = geo.to_frames(torch.sigmoid(out["conf"][0, ..., 0].float()).numpy(), 0.0)
        return ChunkOutput(frames, depth, K, cam, pts, conf, images)


def network_reconstructor(family: str, *, checkpoint: str | None = None, seed: int = 0, heads: bool = False,
                          input_size: int | None = None, intrinsics=None, placement=None):
    """A ``VGGTReconstructor`` or ``Pi3Reconstructor`` built from upstream's code.

    ``checkpoint=None``: the small random-weight build of ``maskattn.families.build`` (for trials
    and tests; its geometry is meaningless), recorded as ``checkpoint="random-init"``. Otherwise the
    full-size upstream architecture (``VGGT()``, ``Pi3()``) with that local state dict.
    ``input_size``: VGGT's ``target_size`` (518) or π³'s ``pixel_limit`` (255000). ``intrinsics``: a K
    of the frames used instead of the network's (random weights predict no usable camera: pass
    ``"nominal"`` for trials, ``nominal_intrinsics`` of each chunk's frames). ``placement``: device and precision
    (``maskattn.recon.device.resolve``; default the CPU in float32). Raises ``MaskAttnError`` naming the environment
    variable to set when the upstream code is not importable.
    """
    from maskattn.families import _import, build

    if family not in ("vggt", "pi3"):
        raise MaskAttnError("family 'vggt' or 'pi3'", got=repr(family))
    if checkpoint is None:
        model = build(family, seed=seed).model
    else:
        from maskattn.recon.weights import load_weights, read_weights

        state = read_weights(checkpoint, family)  # checked, before the full-size build, which takes a while
        _, (mod,) = _import(family, "vggt.models.vggt" if family == "vggt" else "pi3.models.pi3")
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            model = mod.VGGT() if family == "vggt" else mod.Pi3()
        load_weights(model, state, family=family, configuration="full-size", path=checkpoint)
    model.eval()
    ckpt = checkpoint or "random-init"
    if family == "vggt":
        return VGGTReconstructor(model, target_size=input_size or 518, intrinsics=intrinsics, checkpoint=ckpt,
                                 heads=heads, placement=placement)
    return Pi3Reconstructor(model, pixel_limit=input_size or 255000, intrinsics=intrinsics, checkpoint=ckpt, heads=heads,
                            placement=placement)
