"""The seven pointmap families — DUSt3R, MASt3R, MonST3R, Fast3R, CUT3R, StreamVGGT, Spann3R — as chunk reconstructors.

Each family's module says how its network turns a chunk's frames into a ``Prediction`` (points in the chunk's
frame, depth, confidence, intrinsics and OpenCV cam2world poses, at the network's resolution), with upstream's own
functions wherever upstream has one (DUSt3R's global aligner, CUT3R's pose decoding, ...). What they share lives
here: DUSt3R's image loader replayed on arrays and masks (``dust3r_geometry``: every family but StreamVGGT loads
frames with it), the chunk protocol (``PointmapReconstructor``: suppression, geometry, back to the frames'
resolution, ``ChunkOutput``) and the one entry point ``reconstructor(name, ...)`` that ``maskattn reconstruct
--model <family>`` calls.

Example::

    >>> g = dust3r_geometry((480, 640), size=512)          # load_images(size=512): long side 512, crop to 16s
    >>> g.resized, g.network, g.interpolation
    ((384, 512), (384, 512), 'lanczos')
    >>> dust3r_geometry((480, 640), size=224).network      # size=224: short side 224, centre square
    (224, 224)
    >>> dust3r_geometry((50, 70), size=64).network, dust3r_geometry((50, 70), size=64).crop_left
    ((32, 64), 0)
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.models.inputs import InputGeometry, _model_name, _size, chosen_intrinsics, frames_intrinsics
from maskattn.recon.types import ChunkOutput

__all__ = ["FAMILIES", "dust3r_geometry", "Prediction", "PointmapReconstructor", "consistent_points", "reconstructor"]

# family -> the module that holds its ``reconstructor(family, model, **options)``
_MODULES = {"dust3r": "croco_recon", "mast3r": "croco_recon", "monst3r": "croco_recon", "fast3r": "fast3r_recon",
            "cut3r": "cut3r_recon", "streamvggt": "streamvggt_recon", "spann3r": "spann3r_recon"}
FAMILIES = tuple(_MODULES)


def dust3r_geometry(size_hw, size: int = 512, square_ok: bool = False, patch: int = 16) -> InputGeometry:
    """DUSt3R's ``dust3r.utils.image.load_images(size=...)`` for frames of ``size_hw`` (H, W).

    ``size=224``: the short side to 224 (``_resize_pil_image`` to a long side of ``round(224·max(W/H, H/W))``),
    then the centre square ``2·min(W//2, H//2)``. Any other size: the long side to ``size``, then the centre
    crop to multiples of 16 (``halfw, halfh = ((2·cx)//16)·8, ((2·cy)//16)·8``); a square frame is cut to 4:3
    unless ``square_ok``. The resize is PIL LANCZOS when it shrinks the long side, BICUBIC otherwise; sizes are
    ``int(round(x·long / max(W, H)))``. (MASt3R, MonST3R, Spann3R, CUT3R and Fast3R load with copies of it.)
    """
    H, W = _size(size_hw)
    if not isinstance(size, int) or isinstance(size, bool) or size < patch:
        raise MaskAttnError(f"an input size of at least {patch} (one patch)", got=repr(size), fix="use 512 or 224 (upstream's)")
    long = round(size * max(W / H, H / W)) if size == 224 else size
    S = max(W, H)
    interpolation = "lanczos" if S > long else "bicubic"
    w1, h1 = (int(round(x * long / S)) for x in (W, H))
    cx, cy = w1 // 2, h1 // 2
    if size == 224:
        half = min(cx, cy)
        w, h = 2 * half, 2 * half
    else:
        halfw, halfh = ((2 * cx) // patch) * (patch // 2), ((2 * cy) // patch) * (patch // 2)
        if not square_ok and w1 == h1:
            halfh = 3 * halfw // 4
        w, h = 2 * halfw, 2 * halfh
    if h < patch or w < patch:
        raise MaskAttnError(f"frames that still hold one {patch}-pixel patch after DUSt3R's resize and crop",
                            got=f"{H}×{W} → {h}×{w}", fix="pass a larger --input-size")
    return InputGeometry((H, W), (h1, w1), interpolation, (h, w), crop_top=cy - h // 2, crop_left=cx - w // 2)


@dataclass
class Prediction:
    """One chunk's geometry at the network's resolution (S, h, w): ``points`` (S, h, w, 3) in the chunk's frame,
    ``depth`` (S, h, w) z in each camera (≤ 0 invalid), ``conf`` (S, h, w) ≥ 0, ``intrinsics`` (S, 3, 3) of the
    network image (pixel centres at +0.5), ``cam2world`` (S, 4, 4) OpenCV camera-to-chunk."""

    points: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    intrinsics: np.ndarray
    cam2world: np.ndarray


class PointmapReconstructor:
    """A pointmap family on one chunk, masked with ``mask_dynamic`` for the gating variants.

    A family's subclass sets ``name`` and implements ``predict(x, masks, known) -> Prediction`` (``x`` the chunk's
    network images (S, 3, h, w) in [0, 1], ``masks`` (S, h, w) bool for gating, else None, ``known`` the given K at
    the network's resolution (S, 3, 3), pixel centres at +0.5, or None); this class replays the input
    geometry on images and masks (``geometry``: DUSt3R's loader at ``input_size`` unless the family overrides it)
    and brings every output back to the frames' resolution (rows and columns a crop removed: depth 0, invalid).
    ``intrinsics`` (a (3, 3) or (S, 3, 3) K of the frames, or ``"nominal"``) is the chunk's camera: ``predict``
    gets it at the network's resolution as ``known`` (the families that fit a camera fit with it: the CroCo line's
    aligner, Fast3R's and Spann3R's PnP), and the chunk's points are its depth back-projected with it and the poses
    (``consistent_points``), so depth, K, pose and points agree (random weights predict no usable camera). ``checkpoint``, ``heads`` and the placement are recorded in
    every saved chunk.
    """

    is_network = True
    name = "pointmap"
    own_intrinsics = "fit"  # how the family gets K when none is given (summary.json's intrinsics_source)

    def __init__(self, model, *, input_size: int = 512, checkpoint: str | None = None, heads: bool = False,
                 placement=None, intrinsics=None):
        from maskattn.recon.device import Placement

        self.model, self.input_size, self.checkpoint, self.heads = model, input_size, checkpoint, heads
        self.geometry((4 * input_size, 4 * input_size))  # refuses a bad size now
        self.intrinsics, self.intrinsics_source = chosen_intrinsics(intrinsics, self.own_intrinsics)
        self.placement = placement or Placement("cpu", "fp32")

    def provenance(self) -> dict:
        return _model_name(self.model)

    def geometry(self, size_hw) -> InputGeometry:
        return dust3r_geometry(size_hw, self.input_size)

    def predict(self, x, masks, known=None) -> Prediction:  # pragma: no cover - each family's
        raise NotImplementedError

    def __call__(self, frames, images, masks, suppression="none") -> ChunkOutput:
        from maskattn.recon.protocol import check_inputs, suppress

        check_inputs(images, masks, suppression)
        geo = self.geometry(images.shape[1:3])
        x = geo.images(suppress(images, masks, suppression))
        S = len(images)
        given = None if self.intrinsics is None else frames_intrinsics(self.intrinsics, S, images.shape[1:3])
        p = self.predict(x, geo.masks(masks) if suppression == "gating" else None,
                         None if given is None else geo.intrinsics_to_network(given))
        for name, value in (("points", p.points), ("depth", p.depth), ("conf", p.conf)):
            if not np.all(np.isfinite(value)):
                raise MaskAttnError(f"finite {self.name} {name}", got=f"non-finite values in chunk {int(frames[0])}…",
                                    fix="check the weights (--checkpoint) and the input size")
        depth = geo.to_frames(p.depth.astype(np.float32), 0.0)
        conf = geo.to_frames(p.conf.astype(np.float32), 0.0)
        cam2world = np.asarray(p.cam2world, np.float64)
        if given is None:
            K, pts = geo.intrinsics_to_frames(p.intrinsics), geo.to_frames(p.points.astype(np.float32), 0.0)
        else:  # the chunk's points are what its depth, the given K and the poses give (fitted with that K, or the network's)
            K, pts = given, consistent_points(depth, given, cam2world)
        return ChunkOutput(frames, depth, K, cam2world, pts, conf, images)


def consistent_points(depth: np.ndarray, K: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """(S, H, W, 3) float32: each valid pixel's depth (> 0) back-projected with its frame's K and pose; 0 elsewhere.

    >>> d = np.array([[[2.0, 0.0]]]); K = np.array([[[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]])
    >>> consistent_points(d, K, np.eye(4)[None]).tolist()
    [[[[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]]]
    """
    from maskattn.geometry import backproject

    pts = np.stack([backproject(d.astype(np.float64), k, c) for d, k, c in zip(depth, K, cam2world)])
    return np.where((depth > 0)[..., None], pts, 0.0).astype(np.float32)


def reconstructor(name: str, *, checkpoint: str | None = None, seed: int = 0, **options) -> PointmapReconstructor:
    """The chunk reconstructor of pointmap family ``name`` (``FAMILIES``): its small random-weight build
    (``maskattn.models.upstream.build``; ``checkpoint=None``, recorded as ``"random-init"``), or the released
    weights ``checkpoint`` names, in the release formats ``maskattn.models.releases`` reads. ``options``: the
    reconstructor's (``input_size``, ``heads``, ``placement``, ``intrinsics``). Raises ``MaskAttnError`` naming
    the variable to set when the family's code is not importable.

    >>> reconstructor("nope")
    Traceback (most recent call last):
    ...
    maskattn.errors.MaskAttnError: a pointmap family (dust3r, mast3r, monst3r, fast3r, cut3r, streamvggt, spann3r); got 'nope'
    """
    if name not in _MODULES:
        raise MaskAttnError(f"a pointmap family ({', '.join(FAMILIES)})", got=repr(name))
    from maskattn.models.upstream import build

    module = importlib.import_module(f"maskattn.models.{_MODULES[name]}")
    family = build(name, seed=seed)
    if checkpoint is not None:  # the release's architecture and weights (maskattn.models.releases: checked, nothing runs)
        from maskattn.models.releases import load_family

        family, _ = load_family(name, checkpoint, family)
        return module.reconstructor(name, family, checkpoint=str(checkpoint), **options)
    return module.reconstructor(name, family, checkpoint="random-init", **options)
