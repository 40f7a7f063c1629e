"""StreamVGGT as a chunk reconstructor: the chunk's frames streamed through its own ``inference`` loop (a KV cache,
one frame per step), as upstream's demo does (``demo_gradio.py:102``).

Frames are loaded as VGGT's ``load_and_preprocess_images`` (StreamVGGT's copy, ``src/streamvggt/utils/load_fn.py``,
is the same function): ``maskattn.models.vggt.vggt_geometry`` at width ``input_size`` (518 upstream, patch 14).
Per frame the loop returns ``camera_pose`` (1, 9: absT_quaR_FoV), ``depth`` (own camera), ``depth_conf``, and
``pts3d_in_other_view`` / ``conf`` (frame 0's camera frame). As the demo: cameras by upstream's
``streamvggt.utils.pose_enc.pose_encoding_to_extri_intri`` (world-to-camera, inverted to cam2world as
``vggt_cameras``, principal point moved by +0.5 to maskattn's pixel centres); points ``pts3d_in_other_view`` — the
demo's ``world_points_from_depth`` is that pointmap (``demo_gradio.py:148``; the depth unprojection is commented
out) — with ``depth_conf`` as their confidence (the demo's default "Depthmap and Camera Branch"); depth the depth
head's. With a given K (``intrinsics=K`` or ``"nominal"``) the chunk's points are the depth back-projected with
that K and the camera head's poses (``pointmaps.consistent_points``), not the point head's.

Each chunk is a fresh stream (``state_across_chunks = False``): the cache starts empty at the chunk's first frame, so
chunks are independent as for every other family, and frame 0 of each chunk is its reference. One ``mask_dynamic``
block spans the whole loop, ``images=`` the frames (the model's forward is not what is called).
"""

from __future__ import annotations

import importlib

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.models.inputs import _PATCH
from maskattn.models.pointmaps import PointmapReconstructor, Prediction

__all__ = ["StreamVGGTReconstructor", "reconstructor", "streamvggt_cameras"]


def streamvggt_cameras(pose_enc, size_hw):
    """StreamVGGT's pose encodings (S, 9) → OpenCV cam2world (S, 4, 4) and K (S, 3, 3) of its (h, w) input, by its own
    ``pose_encoding_to_extri_intri`` (imported from the checkout) and ``vggt_cameras``' inversion."""
    from maskattn.models.croco import _own_modules
    from maskattn.models.streamvggt import checkout
    from maskattn.models.vggt import vggt_cameras

    root = checkout()
    with _own_modules(root, extra=("streamvggt",)):
        pe = importlib.import_module("streamvggt.utils.pose_enc")
    return vggt_cameras(pose_enc, size_hw, decode=pe.pose_encoding_to_extri_intri)


class StreamVGGTReconstructor(PointmapReconstructor):
    """StreamVGGT on one chunk, each chunk a fresh stream: ``family`` is ``upstream.build("streamvggt")``.

    >>> StreamVGGTReconstructor.state_across_chunks, StreamVGGTReconstructor.own_intrinsics
    (False, 'network')
    """

    name = "streamvggt"
    own_intrinsics = "network"
    state_across_chunks = False  # summary.json: the KV cache is not carried from one chunk to the next

    def __init__(self, family, **options):
        super().__init__(family.model, **options)
        self.family = family

    def geometry(self, size_hw):
        from maskattn.models.vggt import vggt_geometry

        if not isinstance(self.input_size, int) or self.input_size % _PATCH:
            raise MaskAttnError("--input-size a multiple of 14 (StreamVGGT's load_and_preprocess_images width)",
                                got=repr(self.input_size), fix="use 518 (upstream's)")
        return vggt_geometry(size_hw, "crop", self.input_size)

    def predict(self, x, masks, known=None) -> Prediction:
        from maskattn.recon.device import forward

        images = x[None]
        ress = forward(self.placement, self.model, images, masks=None if masks is None else masks[None],
                       heads=self.heads, call=lambda inp: self.family.run(self.model, inp),
                       images=None if masks is None else images)
        h, w = x.shape[-2:]
        cam, K = streamvggt_cameras(torch.cat([r["camera_pose"] for r in ress]), (h, w))
        pts = torch.cat([r["pts3d_in_other_view"] for r in ress]).numpy()
        depth = torch.cat([r["depth"][..., 0] for r in ress]).numpy()
        conf = torch.cat([r["depth_conf"] for r in ress]).numpy()
        if known is None and not (np.all(np.isfinite(K[:, :2, :2])) and np.all(K[:, [0, 1], [0, 1]] > 0)):
            raise MaskAttnError("StreamVGGT fields of view that decode to finite positive focal lengths",
                                got="non-finite or non-positive focal", fix="pass intrinsics=K (the frames' camera)")
        return Prediction(pts, depth, conf, K, cam)


def reconstructor(name, family, **options) -> StreamVGGTReconstructor:
    """``maskattn.models.pointmaps.reconstructor``'s StreamVGGT (``options``: the reconstructor's); VGGT's loader at
    width ``input_size`` (518, upstream's)."""
    return StreamVGGTReconstructor(family, **{"input_size": 518, **options})
