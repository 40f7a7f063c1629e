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

    >>> from maskattn.models.vggt import vggt_geometry
    >>> from maskattn.models.pi3 import pi3_geometry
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
``maskattn.models.upstream``); ``network_reconstructor`` builds either, small with random weights or
at full size from a local checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.recon.resample import at_frame_pixels

__all__ = ["InputGeometry", "fit_pinhole", "nominal_intrinsics", "IntrinsicsFitWarning", "INTRINSICS_SOURCES", "chosen_intrinsics", "frames_intrinsics", "check_focal"]

_PATCH = 14
_FIT_TOLERANCE = 0.005  # π³'s pinhole fit: largest RMS residual, as a fraction of the network image's diagonal


class IntrinsicsFitWarning(UserWarning):
    """π³'s pinhole fit was accepted although it does not explain its local points (``fit_tolerance=None``)."""


@dataclass(frozen=True)
class InputGeometry:
    """How a frame of size ``frame`` (H, W) becomes the network input of size ``network`` (h, w).

    Resized to ``resized`` with PIL's ``interpolation``, then ``crop_top`` rows cut from the top of a
    centre crop of the height to ``network[0]`` (and ``crop_left`` columns from the left of a centre crop of
    the width to ``network[1]``, DUSt3R's loader), or padded by ``pad`` (top, bottom, left, right) with
    ``pad_value`` (in [0, 1]). Padding carries no scene content: it is static in the masks.
    """

    frame: tuple[int, int]
    resized: tuple[int, int]
    interpolation: str
    network: tuple[int, int]
    crop_top: int = 0
    pad: tuple[int, int, int, int] = (0, 0, 0, 0)
    pad_value: float = 1.0
    crop_left: int = 0

    def steps(self) -> list:
        """The mask replay: ``maskattn.tokens`` steps, in upstream's order (no resize where the size stays)."""
        from maskattn.tokens import CenterCrop, Pad, Resize

        # PIL's resize to the image's own size returns it unchanged: the masks then stay exactly as they are
        steps = [] if self.resized == self.frame else [Resize(self.resized, self.interpolation)]
        if self.network[0] < self.resized[0] or self.network[1] < self.resized[1]:
            size = (min(self.network[0], self.resized[0]), min(self.network[1], self.resized[1]))
            if (self.crop_top, self.crop_left) == ((self.resized[0] - size[0]) // 2, (self.resized[1] - size[1]) // 2):
                steps.append(CenterCrop(size))  # top = (h1 - h) // 2 = crop_top, left = (w1 - w) // 2 = crop_left
            else:  # a loader that rounds its offsets otherwise (Spann3R's np.round of half the margin)
                steps.append(_Crop(self.crop_top, self.crop_left, size))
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
            x = x[:, self.crop_top:self.crop_top + self.network[0], self.crop_left:self.crop_left + self.network[1]]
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
        if a.shape[1] != h1 or a.shape[2] != w1:  # rows / columns a centre crop removed
            canvas = np.full((a.shape[0], h1, w1) + a.shape[3:], fill, a.dtype)
            canvas[:, self.crop_top:self.crop_top + a.shape[1], self.crop_left:self.crop_left + a.shape[2]] = a
            a = canvas
        return at_frame_pixels(a, self.frame)

    def intrinsics_to_frames(self, K: np.ndarray) -> np.ndarray:
        """(S, 3, 3) intrinsics of the network image (pixel centres at +0.5) → of the frames."""
        K = np.array(K, dtype=np.float64, copy=True)
        top, _, left, _ = self.pad
        K[:, 0, 2] += self.crop_left - left
        K[:, 1, 2] += self.crop_top - top
        K[:, 0] *= self.frame[1] / self.resized[1]
        K[:, 1] *= self.frame[0] / self.resized[0]
        return K

    def intrinsics_to_network(self, K: np.ndarray) -> np.ndarray:
        """(S, 3, 3) intrinsics of the frames → of the network image (pixel centres at +0.5): ``intrinsics_to_frames``
        undone, so a known camera reaches the family's own fit at the resolution the network saw.

        >>> g = InputGeometry((40, 60), (80, 120), "bilinear", (64, 112), crop_top=8, crop_left=4)
        >>> K = np.array([[[50.0, 0, 30], [0, 50, 20], [0, 0, 1]]])
        >>> bool(np.allclose(g.intrinsics_to_frames(g.intrinsics_to_network(K)), K))
        True
        """
        K = np.array(K, dtype=np.float64, copy=True)
        top, _, left, _ = self.pad
        K[:, 0] *= self.resized[1] / self.frame[1]
        K[:, 1] *= self.resized[0] / self.frame[0]
        K[:, 0, 2] -= self.crop_left - left
        K[:, 1, 2] -= self.crop_top - top
        return K


@dataclass(frozen=True)
class _Crop:
    """The window (top, left, size) of a mask, as ``InputGeometry.images`` cuts it from the image."""

    top: int
    left: int
    size: tuple[int, int]

    def __call__(self, mask: np.ndarray) -> np.ndarray:
        h, w = self.size
        if self.top < 0 or self.left < 0 or self.top + h > mask.shape[-2] or self.left + w > mask.shape[-1]:
            raise MaskAttnError(f"a crop window inside the mask ({mask.shape[-2]}×{mask.shape[-1]})",
                                got=f"{h}×{w} at ({self.top}, {self.left})")
        return mask[..., self.top:self.top + h, self.left:self.left + w]


def _size(size_hw) -> tuple[int, int]:
    H, W = (int(v) for v in size_hw)
    if H < 1 or W < 1:
        raise MaskAttnError("a frame size (H, W) with positive sides", got=repr(tuple(size_hw)))
    return H, W


def fit_pinhole(local_points) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the pinhole (fx, fy, cx, cy) that best projects camera-frame points (S, h, w, 3) onto their pixels.

    Linear least squares of u = fx·X/Z + cx and v = fy·Y/Z + cy over the pixels with finite Z > 0
    (pixel centres at +0.5). Returns K (S, 3, 3) and the RMS reprojection residual in pixels (S,);
    a frame with fewer than 3 usable pixels or no spread in X/Z or Y/Z gets NaN and an infinite residual.

    Example::

        >>> K = np.array([[50.0, 0, 30], [0, 40, 20], [0, 0, 1]])
        >>> from maskattn.geometry import backproject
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
    from maskattn.models.family import _checkout, _on_path
    from maskattn.recon.device import forward

    with _on_path(_checkout(family)):  # upstream code may import lazily
        return forward(placement, model, x, masks=None if masks is None else masks[None], heads=heads)


def _model_name(model) -> dict:
    return {"model": f"{type(model).__module__}.{type(model).__qualname__}"}
