"""CUT3R as a chunk reconstructor: a chunk's frames as one stream through its own ``model(views)`` loop (its recurrent
state starts fresh in every chunk), cameras and points as its ``demo.py`` ``prepare_output`` derives them.

Input: CUT3R's copy of DUSt3R's ``load_images`` (``dust3r_geometry``, size 512 unless ``input_size``). Per frame it
returns ``pts3d_in_self_view`` / ``conf_self`` (its own camera), ``pts3d_in_other_view`` / ``conf`` and
``camera_pose`` (1, 7). As ``prepare_output`` (``use_pose=True``): cam2world from upstream's
``dust3r.utils.camera.pose_encoding_to_camera(camera_pose)`` (``absT_quaR``), points ``geotrf(cam2world,
pts3d_in_self_view)``, confidence ``conf_self``, depth the z of ``pts3d_in_self_view``, a focal per frame from
``dust3r.post_process.estimate_focal_knowing_depth(pts3d_in_self_view, pp=(w//2, h//2), focal_mode="weiszfeld")``
(upstream's pixel grid has its centres at integers: the principal point is ``(w//2 + 0.5, h//2 + 0.5)`` here).
With a given K (``intrinsics=K`` or ``"nominal"``) no focal is fitted and the chunk's points are the depth
back-projected with that K and the pose head's cameras (``pointmaps.consistent_points``), not ``geotrf``'s.

Masking: the whole stream is exact under a block — every attention call masked from its keys' origins, and the
image-level mean that keys its local memory (``_get_img_level_feat``) taken over the frame's static patch tokens
(``maskattn.masking.adapters.cut3r``); ``heads=True`` names ``downstream_head`` (a per-token linear head, exact
without it). Under gating the focal fit leaves dynamic pixels out, so the chunk's static outputs and cameras do not
depend on them; without masks it is upstream's.

Example::

    >>> from maskattn.models.pointmaps import dust3r_geometry
    >>> dust3r_geometry((48, 64), size=64).network
    (48, 64)
"""

from __future__ import annotations

import importlib
import os

import numpy as np
import torch

from maskattn.models.inputs import check_focal
from maskattn.models.pointmaps import PointmapReconstructor, Prediction

__all__ = ["CUT3RReconstructor", "reconstructor"]

class CUT3RReconstructor(PointmapReconstructor):
    """CUT3R on one chunk, a fresh stream (module docstring): every variant."""

    name = "cut3r"
    own_intrinsics = "fit"
    state_across_chunks = False

    def __init__(self, model, *, run, post, **options):
        self._run, self._post = run, post
        super().__init__(model, **options)

    def predict(self, x, masks, known=None) -> Prediction:
        from maskattn.recon.device import forward

        S, _, h, w = x.shape
        res = forward(self.placement, self.model, x[None], masks=None if masks is None else masks[None],
                      heads=self.heads, call=lambda v: self._run(self.model, v))
        to_camera, focal_of, geotrf = self._post
        self_pts = torch.cat([r["pts3d_in_self_view"] for r in res])  # (S, h, w, 3)
        c2w = torch.cat([to_camera(r["camera_pose"].clone()) for r in res])  # (S, 4, 4)
        points = torch.cat([geotrf(c2w[s:s + 1], self_pts[s:s + 1]) for s in range(S)])
        conf = torch.cat([r["conf_self"] for r in res])
        pp = torch.tensor([w // 2, h // 2]).float().repeat(S, 1)
        fit = self_pts.clone()
        if masks is not None:  # dynamic pixels add nothing to the Weiszfeld fit's sums at (0, 0, 1)
            fit[torch.as_tensor(np.asarray(masks, bool))] = torch.tensor([0.0, 0.0, 1.0])
        focal = focal_of(fit, pp, focal_mode="weiszfeld").double().numpy()
        K = np.tile(np.eye(3), (S, 1, 1))
        K[:, 0, 0] = K[:, 1, 1] = focal
        K[:, 0, 2], K[:, 1, 2] = w // 2 + 0.5, h // 2 + 0.5  # upstream's integer pixel centres, moved to +0.5
        if known is None:  # its own K is used: refuse a focal that explains nothing
            check_focal(K, range(S), "CUT3R focal lengths > 0 (estimate_focal_knowing_depth on its self-view points)",
                        fix="pass intrinsics=K (the frames' camera)")
        return Prediction(points.numpy(), self_pts[..., 2].numpy(), conf.numpy(), K, c2w.double().numpy())


def reconstructor(name, family, *, checkpoint, input_size: int = 512, heads: bool = False, placement=None,
                  intrinsics=None) -> CUT3RReconstructor:
    """``CUT3RReconstructor`` of the built ``family`` (``maskattn.models.upstream.build("cut3r")``) with upstream's own
    ``pose_encoding_to_camera``, ``estimate_focal_knowing_depth`` and ``geotrf`` (its ``src/dust3r``)."""
    from maskattn.models.croco import _own_modules
    from maskattn.models.cut3r import _import

    with _own_modules(os.path.join(family.source, "src")):
        _import(family.source)  # dust3r.model first: dust3r.utils.camera alone is a circular import
        post = (importlib.import_module("dust3r.utils.camera").pose_encoding_to_camera,
                importlib.import_module("dust3r.post_process").estimate_focal_knowing_depth,
                importlib.import_module("dust3r.utils.geometry").geotrf)
    return CUT3RReconstructor(family.model, run=family.run, post=post, input_size=input_size, checkpoint=checkpoint,
                              heads=heads, placement=placement, intrinsics=intrinsics)
