"""The CroCo line — DUSt3R, MASt3R, MonST3R — as chunk reconstructors: every pair of the chunk's frames through
the network in one batch, then upstream's own global alignment (``dust3r.cloud_opt.global_aligner``).

What ``predict`` does, upstream's demo step by step on the chunk's network images:

- pairs: ``dust3r.image_pairs.make_pairs(imgs, scene_graph, prefilter=None, symmetrize=True)`` (default
  ``"complete"``: every ordered pair, S·(S − 1) of them);
- the network on all pairs as ONE batch (B = the number of pairs, views (B, 2, 3, h, w), ``Family.run``), through
  ``maskattn.recon.device.forward`` at the placement, masked with each pair's two views' masks (B, 2, h, w) for
  the gating variants (``heads=True`` keeps the dynamic tokens out of the DPT heads too);
- the dict ``global_aligner`` reads (``view1``/``view2`` with ``idx`` and ``img``, ``pred1`` ``pts3d``/``conf``,
  ``pred2`` ``pts3d_in_other_view``/``conf``; MASt3R's ``desc``/``desc_conf`` ride along, unread), then
  ``global_aligner(out, device="cpu", mode=PointCloudOptimizer)`` and ``compute_global_alignment(init="mst",
  niter=niter, schedule="cosine", lr=0.01)`` — DUSt3R's aligner for DUSt3R and MASt3R (MASt3R's own
  ``demo_dust3r_ga.py`` does so), MonST3R's own for MonST3R with its demo's options and the optical-flow loss
  off (``flow_loss_weight=0``: no RAFT, no SAM2). A chunk of two frames goes through ``PairViewer``, one frame
  is duplicated first (both as upstream's demos do); its Prediction is the first view's.
- a given K (``intrinsics=K`` or ``"nominal"``): the aligner fits with it (``aligned``: ``preset_focal`` and
  ``preset_principal_point`` before the alignment, a pair through the optimizer too), so its depth and poses are
  those of that camera, and the chunk's points are that depth back-projected with it (``pointmaps.consistent_points``).

The alignment always runs on the CPU in float32, whatever the network's placement, seeded (torch and OpenCV's
RANSAC, the global torch RNG put back afterwards) and on one torch thread (with several, the CPU's parallel
reductions change the last bits from run to run; one is also faster on these small problems): a chunk is a
deterministic function of the network's outputs, so a rerun of a chunk gives the same bits.

Outputs (``Prediction``): ``get_pts3d`` (the aligner's world is the chunk's frame), ``get_depthmaps``,
``get_conf(mode="none")`` (the network's raw confidence ≥ 1, the max over the pairs an image is in — what the
demos threshold — not the aligner's default ``log``), ``get_intrinsics`` (fx = fy; upstream's pixel grid puts pixel
centres at integers, the principal point at (W/2, H/2): moved by +0.5 to maskattn's convention, so both unproject
the same depth to the same points), ``get_im_poses`` (OpenCV cam2world).

Example::

    >>> from maskattn.models.croco_recon import FAMILIES, SCENE_GRAPHS
    >>> FAMILIES, SCENE_GRAPHS[0]
    (('dust3r', 'mast3r', 'monst3r'), 'complete')
"""

from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.models.pointmaps import PointmapReconstructor, Prediction

__all__ = ["FAMILIES", "SCENE_GRAPHS", "CroCoReconstructor", "reconstructor", "aligned"]

FAMILIES = ("dust3r", "mast3r", "monst3r")
SCENE_GRAPHS = ("complete", "swin", "logwin", "oneref")  # make_pairs' graphs ("swin-3", "oneref-0", ... with a number)
SEED = 0
# MonST3R's demo (demo.py) options for its global aligner, the flow loss off (no RAFT / SAM2 weights)
MONST3R_OPTIONS = dict(shared_focal=True, temporal_smoothing_weight=0.01, translation_weight=1.0, flow_loss_weight=0.0,
                       use_self_mask=False)


@contextlib.contextmanager
def upstream(name: str):
    """The family's own ``dust3r`` importable inside the block (``croco._own_modules``; MASt3R's nested copy through its
    ``path_to_dust3r``), upstream's prints and warnings silenced."""
    from maskattn.models.croco import _own_modules, checkout

    with _own_modules(checkout(name)), warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        if name == "mast3r":
            import mast3r.utils.path_to_dust3r  # noqa: F401  (puts mast3r/dust3r on sys.path)
        yield


def _check_scene_graph(scene_graph: str) -> str:
    if not isinstance(scene_graph, str) or scene_graph.split("-")[0] not in SCENE_GRAPHS:
        raise MaskAttnError(f"a make_pairs scene graph ({', '.join(SCENE_GRAPHS)}, e.g. swin-3, oneref-0)",
                            got=repr(scene_graph), fix="use 'complete' (upstream's default)")
    return scene_graph


def _check_niter(niter) -> int:
    if not isinstance(niter, int) or isinstance(niter, bool) or niter < 1:
        raise MaskAttnError("a number of global-alignment iterations >= 1", got=repr(niter),
                            fix="use 300 (upstream's demos)")
    return niter


def aligned(name: str, out: dict, n_images: int, niter: int = 300, seed: int = SEED, known=None):
    """Upstream's global alignment of ``out`` (the pairwise dict ``inference`` returns) as the demos run it, on the CPU,
    seeded inside ``torch.random.fork_rng``; returns ``(points, depth, conf, K, cam2world)`` as numpy (S, ...) in
    upstream's own conventions (principal point on integer pixel centres). Call inside ``upstream(name)``.

    ``known``: (n_images, 3, 3) K of the network images in those conventions, or None. Given, the aligner fits with
    that camera, as upstream's known-intrinsics recipe: ``preset_focal`` (the mean of fx and fy: the aligner has one
    focal per image) and ``preset_principal_point`` (``optimize_pp=True`` only so that the preset takes), before
    ``compute_global_alignment``; a pair goes through the ``PointCloudOptimizer`` too (``PairViewer`` fits its own
    focal), and MonST3R's focal is per image (all preset: ``shared_focal`` has nothing left to share)."""
    import cv2
    from dust3r.cloud_opt import GlobalAlignerMode, global_aligner

    _check_niter(niter)
    focals, pps = _known_camera(known, n_images)
    pair = n_images <= 2 and focals is None
    mode = GlobalAlignerMode.PairViewer if pair else GlobalAlignerMode.PointCloudOptimizer
    kw = dict(MONST3R_OPTIONS, num_total_iter=niter) if name == "monst3r" and not pair else {}
    if focals is not None:
        kw.update(optimize_pp=True, **({"shared_focal": False} if name == "monst3r" else {}))
    threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]), torch.enable_grad():
        torch.manual_seed(seed)
        cv2.setRNGSeed(seed)  # PairViewer's and the MST init's solvePnPRansac
        torch.set_num_threads(1)  # several threads: the CPU's reductions change the last bits from run to run
        try:
            scene = global_aligner(out, device="cpu", mode=mode, verbose=False, **kw)
            if focals is not None:
                scene.preset_focal(focals)
                scene.preset_principal_point(pps)
            if not pair:
                scene.compute_global_alignment(init="mst", niter=niter, schedule="cosine", lr=0.01)
            with torch.no_grad():
                points, depth, conf, K, cam = (_numpy(v) for v in (
                    scene.get_pts3d(), scene.get_depthmaps(), scene.get_conf(mode="none"), scene.get_intrinsics(),
                    scene.get_im_poses()))
        finally:
            torch.set_num_threads(threads)
    return points, depth, conf, K, cam


def _known_camera(known, n_images: int):
    """(focals, principal points) for the aligner's presets from ``known`` (n_images, 3, 3), or (None, None)."""
    if known is None:
        return None, None
    K = np.asarray(known, np.float64)
    if K.shape != (n_images, 3, 3):
        raise MaskAttnError(f"one K per image of the alignment ({n_images}, 3, 3)", got=f"shape {K.shape}")
    fx, fy = K[:, 0, 0], K[:, 1, 1]
    if not (np.all(np.isfinite(K)) and np.all(fx > 0) and np.all(fy > 0)):
        raise MaskAttnError("a given K with finite positive focal lengths", got=f"fx={fx.tolist()}, fy={fy.tolist()}")
    if np.any(np.abs(fx - fy) > 0.01 * (fx + fy) / 2):
        raise MaskAttnError("a K with fx = fy (to 1 %) for the CroCo line: its global aligner has one focal per image",
                            got=f"fx={fx[0]:.4g}, fy={fy[0]:.4g}", fix="pass square-pixel intrinsics, or none (fitted)")
    return [float(f) for f in (fx + fy) / 2], [torch.tensor(k[:2, 2], dtype=torch.float32) for k in K]


def _numpy(values) -> np.ndarray:
    """A getter's result (a tensor, or a list of per-image tensors) as one float32 array (S, ...)."""
    if isinstance(values, (list, tuple)):
        values = torch.stack([torch.as_tensor(v) for v in values])
    return values.detach().float().cpu().numpy()


class CroCoReconstructor(PointmapReconstructor):
    """DUSt3R / MASt3R / MonST3R on one chunk: all pairs in one batch, upstream's global alignment (module notes).

    ``family``: the built ``Family`` (``maskattn.models.upstream.build(name)``); ``scene_graph``: make_pairs' graph;
    ``niter``: the alignment's iterations (upstream's 300). The alignment runs on the CPU in float32 whatever the
    placement (the network runs at the placement)."""

    own_intrinsics = "fit"

    def __init__(self, name: str, family, *, scene_graph: str = "complete", niter: int = 300, **options):
        if name not in FAMILIES:
            raise MaskAttnError(f"a CroCo-line family ({', '.join(FAMILIES)})", got=repr(name))
        self.name = name
        self._family = family
        self.scene_graph = _check_scene_graph(scene_graph)
        self.niter = _check_niter(niter)
        self.alignment = "cpu-fp32"  # recorded: whatever the placement, the aligner runs there
        self._pairs = {}  # number of images -> make_pairs' index pairs
        super().__init__(family.model, **options)

    def pairs(self, n_images: int):
        """``make_pairs``' (i, j) index pairs for ``n_images`` images (computed once per number of images)."""
        if n_images not in self._pairs:
            with upstream(self.name):
                from dust3r.image_pairs import make_pairs

                imgs = [dict(idx=i, instance=str(i)) for i in range(n_images)]
                self._pairs[n_images] = [(a["idx"], b["idx"]) for a, b in make_pairs(
                    imgs, scene_graph=self.scene_graph, prefilter=None, symmetrize=True)]
        return list(self._pairs[n_images])

    def predict(self, x, masks, known=None) -> Prediction:
        from maskattn.recon.device import forward

        x = torch.as_tensor(x, dtype=torch.float32)
        S = len(x)
        if S < 1:
            raise MaskAttnError("a chunk of at least one frame", got="0 frames")
        if masks is not None:
            masks = torch.as_tensor(np.asarray(masks, bool))
        if S == 1:  # the demos: a single image is paired with a copy of itself
            x = torch.cat([x, x])
            masks = None if masks is None else torch.cat([masks, masks])
            known = None if known is None else np.concatenate([known, known])
        n = len(x)
        pairs = self.pairs(n)
        i, j = (torch.tensor(v) for v in zip(*pairs))
        views = torch.stack([x[i], x[j]], 1)  # (B, 2, 3, h, w)
        pair_masks = None if masks is None else torch.stack([masks[i], masks[j]], 1)
        fam, model = self._family, self.model
        res1, res2 = forward(self.placement, model, views, masks=pair_masks, heads=self.heads,
                             call=lambda v: fam.run(model, v))
        out = self.pairwise(views, i.tolist(), j.tolist(), res1, res2)
        if known is not None:  # maskattn's pixel centres (+0.5) → upstream's (integers)
            known = np.array(known, np.float64)
            known[:, :2, 2] -= 0.5
        with upstream(self.name):
            points, depth, conf, K, cam = aligned(self.name, out, n, self.niter, known=known)
        K = K.astype(np.float64)
        K[:, 0, 2] += 0.5  # upstream's pixel centres are integers; maskattn's at +0.5
        K[:, 1, 2] += 0.5
        return Prediction(points[:S], depth[:S], conf[:S], K[:S], cam[:S].astype(np.float64))

    @staticmethod
    def pairwise(views, i, j, res1, res2) -> dict:
        """The dict ``inference`` returns and ``global_aligner`` reads, from one batch of pairs."""
        from maskattn.models.croco import _views

        v1, v2 = _views(views)
        v1["idx"], v2["idx"] = list(i), list(j)
        v1["instance"], v2["instance"] = [str(k) for k in i], [str(k) for k in j]
        return dict(view1=v1, view2=v2, pred1={k: v.float() for k, v in res1.items()},
                    pred2={k: v.float() for k, v in res2.items()})


def reconstructor(name: str, family, *, checkpoint=None, input_size: int = 512, heads: bool = False, placement=None,
                  intrinsics=None, scene_graph: str = "complete", niter: int = 300) -> CroCoReconstructor:
    """The CroCo-line chunk reconstructor of ``family`` (``maskattn.models.pointmaps.reconstructor`` calls it)."""
    return CroCoReconstructor(name, family, scene_graph=scene_graph, niter=niter, checkpoint=checkpoint,
                              input_size=input_size, heads=heads, placement=placement, intrinsics=intrinsics)
