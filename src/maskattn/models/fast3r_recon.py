"""Fast3R as a chunk reconstructor: all of a chunk's views in one pass, cameras from its two pointmap heads as
upstream's README and viewer do (``fast3r/viz/viser_visualizer.py:279``, ``README.md`` "Estimate Camera Poses").

Per view Fast3R returns ``pts3d_in_other_view`` / ``conf`` (global head: view 0's camera frame, the chunk's frame)
and ``pts3d_local`` / ``conf_local`` (local head: the view's own camera). Upstream's post-processing lives in
``fast3r/models/multiview_dust3r_module.py`` (a Lightning module: not importable here), replicated in ``cameras``:

- focal (``estimate_camera_poses(..., focal_length_estimation_method='first_view_from_global_head')``, :808, via
  ``estimate_focal``, :1081): upstream's ``estimate_focal_knowing_depth_and_confidence_mask(pts3d_0, pp=(W/2, H/2),
  conf_0 >= q10(conf_0), focal_mode="weiszfeld")``, one focal for every view;
- pose per view (``estimate_cam_pose_one_sample``, :1038): upstream's ``fast_pnp(pts3d_in_other_view, focal,
  conf > 1, "cpu", pp=None, niter_PnP=100)`` (RANSAC SQPnP; cam2world); a view PnP cannot solve is refused
  (upstream puts the identity there with a log warning);
- points: the local points aligned to the global ones (``align_local_pts3d_to_global``, :427, with the viewer's
  ``min_conf_thr_percentile=85``, ``demo.py:457``): ``roma.rigid_points_registration(local, global,
  compute_scaling=True)`` on pixels with global conf ≥ q85, then ``s·(local @ Rᵀ) + t`` — what the viewer shows by
  default ("Local" on, "Global" off);
- depth: z of those points in the PnP camera (``world2cam @ point``), so depth, intrinsics and pose reproduce the
  points up to the PnP's reprojection error; the local head's own z is the same up to the Sim3's scale ``s``;
- confidence: ``conf_local`` (the viewer ranks the local points by it).

Principal point: upstream's pixel grids are integer indices with pp (W/2, H/2); maskattn puts pixel centres at +0.5,
so K's principal point is (W/2 + 0.5, H/2 + 0.5). Given intrinsics (``intrinsics=K`` or ``"nominal"``, as
``--random-init`` runs pass) replace the estimated focal: the PnP runs with that camera (at the network's
resolution), and they are what the chunk records, its points the depth back-projected with them and the
poses (``pointmaps.consistent_points``: the PnP's reprojection error leaves none between them). With ``masks`` (gating) every fit above — the quantiles, the Sim3,
the focal, the PnP — runs on static pixels only, so static outputs and the cameras do not depend on dynamic pixels;
without masks it is upstream's exactly.
"""

from __future__ import annotations

import importlib

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.models.pointmaps import PointmapReconstructor, Prediction

__all__ = ["Fast3RReconstructor", "reconstructor", "NITER_PNP", "ALIGN_PERCENTILE", "FOCAL_PERCENTILE"]

NITER_PNP = 100  # README / viewer (estimate_camera_poses' default is 10)
ALIGN_PERCENTILE = 85  # demo.py:457
FOCAL_PERCENTILE = 10  # estimate_focal's
IMAGE_IDX_SEED = 0  # torch's seed before each forward (random_image_idx_embedding draws from it)


def _upstream():
    """(fast_pnp, estimate_focal_knowing_depth_and_confidence_mask) from the checkout, imported as the build does."""
    from maskattn.models.croco import _own_modules
    from maskattn.models.fast3r import _import, checkout

    path = checkout()
    with _own_modules(path, extra=("fast3r",)):
        _import(path)  # registers the bare fast3r.utils
        try:
            pnp = importlib.import_module("fast3r.dust3r.cloud_opt.init_im_poses").fast_pnp
            focal = importlib.import_module("fast3r.dust3r.post_process").estimate_focal_knowing_depth_and_confidence_mask
        except ImportError as err:
            raise MaskAttnError("fast3r's dust3r post-processing importable", got=f"{type(err).__name__}: {err}",
                                fix="pip install --no-deps roma; opencv-python, scipy") from err
    return pnp, focal


def align_local(local, glob, conf, static, percentile=ALIGN_PERCENTILE):
    """``align_local_pts3d_to_global`` (multiview_dust3r_module.py:427) for one view: (H, W, 3) local points → the
    global frame, the Sim3 fitted on ``static`` pixels with global conf ≥ their ``percentile``; also (s, R, t)."""
    import roma

    local, glob, conf = (torch.as_tensor(a, dtype=torch.float32) for a in (local, glob, conf))
    static = torch.as_tensor(static, dtype=torch.bool)
    thr = torch.quantile(conf[static].reshape(-1), percentile / 100.0)
    sel = (conf >= thr) & static
    if sel.sum() < 3:
        sel = static
    if sel.sum() < 3:
        raise MaskAttnError("at least 3 static pixels to align Fast3R's local points to its global ones",
                            got=f"{int(sel.sum())}", fix="use masks that leave static pixels in every view")
    R, t, s = roma.rigid_points_registration(local[sel], glob[sel], compute_scaling=True)
    flat = local.reshape(-1, 3)
    return (s * (flat @ R.T) + t).reshape(local.shape), (float(s), R.double().numpy(), t.double().numpy())


def cameras(preds, static=None, niter_pnp=NITER_PNP, known=None):
    """Fast3R's per-view outputs (S dicts of (h, w, …) arrays) → (cam2world (S, 4, 4), K (S, 3, 3) of the network
    image, pixel centres at +0.5), as ``estimate_camera_poses(..., 'first_view_from_global_head')``; ``static``
    (S, h, w) bool restricts every fit to those pixels (all when None). ``known``: (S, 3, 3) K of the network image
    (pixel centres at +0.5): the PnP takes each view's focal (mean of fx, fy) and principal point from it instead
    of estimating one (``fast_pnp``'s known-focal path)."""
    pnp, estimate = _upstream()
    S = len(preds)
    h, w = np.shape(preds[0]["conf"])
    static = np.ones((S, h, w), bool) if static is None else np.asarray(static, bool)
    if known is not None:
        return _pnp_all(pnp, preds, static, niter_pnp, [(float(k[0, 0] + k[1, 1]) / 2, (k[0, 2] - 0.5, k[1, 2] - 0.5))
                                                        for k in np.asarray(known, np.float64)]), np.asarray(known)
    pts0 = torch.as_tensor(preds[0]["pts3d_in_other_view"], dtype=torch.float32)[None]
    conf0 = torch.as_tensor(preds[0]["conf"], dtype=torch.float32)
    st0 = torch.from_numpy(static[0])
    thr = torch.quantile(conf0[st0].reshape(-1), FOCAL_PERCENTILE / 100.0)
    pp = torch.tensor((w / 2, h / 2)).view(1, 2)
    focal = float(estimate(pts0, pp.unsqueeze(0), ((conf0 >= thr) & st0)[None], focal_mode="weiszfeld").ravel())
    if not np.isfinite(focal) or focal <= 0:
        raise MaskAttnError("a finite positive focal from Fast3R's first view (estimate_focal)", got=f"{focal}",
                            fix="check the weights (--checkpoint); random weights may need intrinsics")
    K = np.tile(np.array([[focal, 0, w / 2 + 0.5], [0, focal, h / 2 + 0.5], [0, 0, 1.0]]), (S, 1, 1))
    return _pnp_all(pnp, preds, static, niter_pnp, [(focal, None)] * S), K


def _pnp_all(pnp, preds, static, niter_pnp, cams):
    """``estimate_cam_pose_one_sample`` (:1038): each view's cam2world by ``fast_pnp`` on its global points with
    conf > 1 (and ``static``), ``cams`` the (focal, pp) per view (pp None: (W/2, H/2)); no solution is refused."""
    cam = np.empty((len(preds), 4, 4))
    for i, (p, (focal, pp)) in enumerate(zip(preds, cams)):
        msk = (np.asarray(p["conf"]) > 1.0) & static[i]
        f, c2w = pnp(torch.as_tensor(p["pts3d_in_other_view"], dtype=torch.float32), focal, torch.from_numpy(msk),
                     "cpu", pp=None if pp is None else np.asarray(pp, np.float32), niter_PnP=niter_pnp)
        if c2w is None:
            raise MaskAttnError(f"a PnP pose for Fast3R's view {i} (fast_pnp)", got="no solution",
                                fix="check the weights (--checkpoint); upstream would put the identity there")
        cam[i] = c2w.double().numpy()
    return cam


class Fast3RReconstructor(PointmapReconstructor):
    """Fast3R on one chunk: ``family`` is ``upstream.build("fast3r")``; the chunk's views in one forward
    (``Family.run``), masked by ``mask_dynamic`` for gating (``heads=True`` also masks its DPT heads' convolutions).

    >>> Fast3RReconstructor.name, Fast3RReconstructor.own_intrinsics
    ('fast3r', 'fit')
    """

    name = "fast3r"

    def __init__(self, family, **options):
        super().__init__(family.model, **options)
        self.family = family

    def predict(self, x, masks, known=None) -> Prediction:
        from maskattn.recon.device import forward

        # random_image_idx_embedding (the release's True): each forward draws its views' image-index embeddings from
        # torch's global CPU RNG (a torch.randint seeds the decoder's generator): seeded here, so a chunk is a function
        # of its frames and a resumed run recomputes the same bits; the global RNG is put back afterwards
        with np.errstate(all="ignore"), torch.random.fork_rng(devices=[]):
            torch.manual_seed(IMAGE_IDX_SEED)
            out = forward(self.placement, self.model, x[None], masks=None if masks is None else masks[None],
                          heads=self.heads, call=lambda inp: self.family.run(self.model, inp))
        preds = [{k: v[0].numpy() for k, v in o.items() if k in self.family.outputs} for o in out]
        static = None if masks is None else ~np.asarray(masks, bool)
        cam, K = cameras(preds, static, known=known)
        st = np.ones(np.shape(preds[0]["conf"]), bool)
        pts = np.stack([align_local(p["pts3d_local"], p["pts3d_in_other_view"], p["conf"],
                                    st if static is None else static[i])[0].numpy() for i, p in enumerate(preds)])
        w2c = np.linalg.inv(cam)
        depth = np.einsum("sj,shwj->shw", w2c[:, 2, :3], pts.astype(np.float64)) + w2c[:, 2, 3][:, None, None]
        conf = np.stack([p["conf_local"] for p in preds])  # the viewer ranks the local points by conf_local
        return Prediction(pts, depth, conf, K, cam)


def reconstructor(name, family, **options) -> Fast3RReconstructor:
    """``maskattn.models.pointmaps.reconstructor``'s Fast3R (``options``: the reconstructor's); its loader is DUSt3R's
    ``load_images(size=512)``."""
    return Fast3RReconstructor(family, **options)
