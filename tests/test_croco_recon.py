"""DUSt3R, MASt3R, MonST3R as chunk reconstructors (``maskattn.models.croco_recon``): the Prediction against upstream's
own ``inference`` + global aligner on the same images, the pinhole convention by hand, determinism, gating
exactness through the alignment (and its twin), one frame as the demos do it, and the CLI path with resume and
eval. Small random builds on the CPU, few alignment iterations; skipped unless MASKATTN_DUST3R_PATH /
MASKATTN_MAST3R_PATH / MASKATTN_MONST3R_PATH name checkouts."""

from __future__ import annotations

import contextlib
import json
import warnings

import numpy as np
import pytest
import torch

from maskattn.geometry import backproject
from maskattn.testing.families import availability
from tests.conftest import synth_clip

FAMILIES = ("dust3r", "mast3r", "monst3r")
AVAILABLE = availability(FAMILIES)
S, H, W = 3, 48, 64  # input size 64: a 48×64 frame stays 48×64 (3×4 patches)


def needs(family):
    return pytest.mark.skipif(AVAILABLE[family] is not None, reason=str(AVAILABLE[family]))


def _families(*names):
    return [pytest.param(f, marks=needs(f)) for f in names]


def _recon(family, **kw):
    from maskattn.models.pointmaps import reconstructor

    return reconstructor(family, input_size=64, **kw)


def _images(n=S, seed=0):
    return torch.rand(n, 3, H, W, generator=torch.Generator().manual_seed(seed))


def _upstream(family, model, x, niter):
    """Upstream's own path on network images x (S, 3, h, w) in [0, 1]: load_images' dicts, make_pairs, inference
    (all pairs in one batch), the demo's global aligner — seeded and on one thread as the reconstructor runs it."""
    from maskattn.models.croco_recon import upstream

    with upstream(family):
        from dust3r.cloud_opt import GlobalAlignerMode, global_aligner
        from dust3r.image_pairs import make_pairs
        from dust3r.inference import inference

        imgs = [dict(img=(x[k:k + 1] - 0.5) / 0.5, true_shape=torch.tensor([[H, W]]), idx=k, instance=str(k))
                for k in range(len(x))]
        pairs = make_pairs(imgs, scene_graph="complete", prefilter=None, symmetrize=True)
        out = inference(pairs, model, "cpu", batch_size=len(pairs), verbose=False)
        kw = dict(shared_focal=True, temporal_smoothing_weight=0.01, translation_weight=1.0, flow_loss_weight=0.0,
                  use_self_mask=False, num_total_iter=niter) if family == "monst3r" else {}
        threads = torch.get_num_threads()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            torch.set_num_threads(1)
            try:
                scene = global_aligner(out, device="cpu", mode=GlobalAlignerMode.PointCloudOptimizer, verbose=False, **kw)
                scene.compute_global_alignment(init="mst", niter=niter, schedule="cosine", lr=0.01)
            finally:
                torch.set_num_threads(threads)
        with torch.no_grad():
            return dict(points=torch.stack(list(scene.get_pts3d())).numpy(),
                        depth=torch.stack(list(scene.get_depthmaps())).numpy(),
                        conf=torch.stack(list(scene.get_conf(mode="none"))).numpy(),
                        intrinsics=scene.get_intrinsics().numpy(), cam2world=scene.get_im_poses().numpy())


@pytest.mark.parametrize("family", _families(*FAMILIES))
def test_prediction_is_upstreams_inference_and_global_alignment(family):
    # the same images through upstream's own functions: bit-identical (the same float32 ops in the same order: one
    # batch of all pairs, the same seed and one thread), the principal point moved by +0.5
    niter = 10
    recon = _recon(family, niter=niter)
    x = _images()
    p = recon.predict(x, None)
    ref = _upstream(family, recon.model, x, niter)
    for name in ("points", "depth", "conf", "cam2world"):
        assert np.array_equal(getattr(p, name), ref[name]), name
    K = ref["intrinsics"].astype(np.float64)
    assert np.array_equal(p.intrinsics[:, :2, :2], K[:, :2, :2]) and p.intrinsics[0, 0, 0] == p.intrinsics[0, 1, 1]
    assert np.array_equal(p.intrinsics[:, :2, 2], K[:, :2, 2] + 0.5)
    assert p.conf.min() >= 1.0  # the raw confidence (1 + exp), not the aligner's log
    assert not np.array_equal(p.points, _upstream(family, recon.model, _images(seed=1), niter)["points"])  # twin


@pytest.mark.parametrize("family", _families("dust3r"))
def test_points_are_the_depth_unprojected_with_pixel_centres_at_half(family):
    # hand check of the convention: maskattn's backproject (pixel centres at +0.5) of depth with K and cam2world
    # gives the aligner's points; upstream's own K (centres at integers) in the same function is half a pixel off
    p = _recon(family, niter=10).predict(_images(), None)
    err = [np.abs(backproject(d.astype(np.float64), k, c) - pts).max()
           for d, k, c, pts in zip(p.depth, p.intrinsics, p.cam2world, p.points)]
    scale = np.abs(p.points).max()
    assert max(err) < 1e-5 * scale
    K0 = p.intrinsics.copy()
    K0[:, :2, 2] -= 0.5
    off = [np.abs(backproject(d.astype(np.float64), k, c) - pts).max()
           for d, k, c, pts in zip(p.depth, K0, p.cam2world, p.points)]
    assert min(off) > 100 * max(err)


@pytest.mark.exactness
@pytest.mark.parametrize("family", _families("dust3r"))
def test_gating_keeps_the_aligned_chunk_bit_identical_when_only_dynamic_pixels_change(family):
    from maskattn.models import croco_recon as C
    from maskattn.recon.device import forward

    recon = _recon(family, niter=10, heads=True)
    g = torch.Generator().manual_seed(3)
    x = _images(3)
    m = torch.zeros(3, H, W, dtype=torch.bool)
    m[:, 16:32, 16:48] = True
    m[2] = False
    m[2, :16, :16] = True  # another frame, another dynamic patch
    sel = m[:, None].expand_as(x)
    y = x.clone()
    y[sel] = torch.rand(x.shape, generator=g)[sel]
    with C.upstream(family):
        i, j = (torch.tensor(v) for v in zip(*recon.pairs(3)))

    def net(z, masks):
        pm = None if masks is None else torch.stack([masks[i], masks[j]], 1)
        return forward(None, recon.model, torch.stack([z[i], z[j]], 1), masks=pm, heads=True,
                       call=lambda v: recon._family.run(recon.model, v))

    st = (~m[i], ~m[j])
    keys = (("pts3d", "conf"), ("pts3d_in_other_view", "conf"))
    for masks, same in ((m, True), (None, False)):  # gated, then its twin without masks
        a, b = net(x, masks), net(y, masks)
        for v in range(2):  # every pair's static pixels, both views
            for k in keys[v]:
                assert torch.equal(a[v][k][st[v]], b[v][k][st[v]]) is same, (masks is None, v, k)
        p, q = recon.predict(x, None if masks is None else m.numpy()), recon.predict(y, None if masks is None else m.numpy())
        static = ~m.numpy()
        for name in ("points", "depth", "conf"):
            assert np.array_equal(getattr(p, name)[static], getattr(q, name)[static]) is same, (masks is None, name)
        assert np.array_equal(p.cam2world, q.cam2world) is same and np.array_equal(p.intrinsics, q.intrinsics) is same


@pytest.mark.parametrize("family", _families("dust3r"))
def test_one_frame_is_paired_with_its_copy_as_the_demo_does(family):
    from maskattn.models.croco_recon import upstream

    recon = _recon(family, niter=10)
    x = _images(1)
    p = recon.predict(x, None)
    assert p.points.shape == (1, H, W, 3) and np.all(np.isfinite(p.points))  # PairViewer: the pair's z, any sign
    # the demo: imgs = [img, deepcopy(img)] with idx 1, two images -> PairViewer
    with upstream(family):
        from dust3r.cloud_opt import GlobalAlignerMode, global_aligner
        from dust3r.image_pairs import make_pairs
        from dust3r.inference import inference

        import cv2

        img = dict(img=(x - 0.5) / 0.5, true_shape=torch.tensor([[H, W]]), idx=0, instance="0")
        pairs = make_pairs([img, dict(img, idx=1, instance="1")], scene_graph="complete", prefilter=None, symmetrize=True)
        out = inference(pairs, recon.model, "cpu", batch_size=2, verbose=False)
        cv2.setRNGSeed(0)
        scene = global_aligner(out, device="cpu", mode=GlobalAlignerMode.PairViewer, verbose=False)
        assert np.array_equal(p.depth[0], scene.get_depthmaps()[0].numpy())
        assert np.array_equal(p.cam2world[0], scene.get_im_poses()[0].numpy().astype(np.float64))


@contextlib.contextmanager
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@pytest.mark.parametrize("family", _families("dust3r"))
def test_reconstruct_resume_and_eval_through_the_cli(tmp_path, capsys, family):
    from maskattn.cli.main import main

    synth_clip(tmp_path)
    run = tmp_path / "run"
    argv = ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--masks", str(tmp_path / "p" / "cumulative"),
            "--model", family, "--random-init", "--input-size", "64", "--align-iters", "20", "--heads",
            "--variant", "cumulative", "--chunk", "6", "--overlap", "3", "--stitch", "dense", "--out", str(run)]
    with _quiet():
        assert main(argv) == 0
        first = json.loads((run / "summary.json").read_text())
        assert first["reconstructor"] == family and first["num_chunks"] >= 2
        capsys.readouterr()
        assert main(argv) == 0
    n = first["num_chunks"]
    assert f"reused {n} of {n} saved chunks, recomputed 0" in capsys.readouterr().out  # the alignment is deterministic
    assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                 "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
    assert json.loads((run / "metrics.json").read_text())


@pytest.mark.parametrize("model, code", [("standin", 2), pytest.param("dust3r", 0, marks=needs("dust3r"))])
def test_align_iters_only_for_the_pairwise_families(tmp_path, capsys, model, code):
    from maskattn.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "6", "--size", "48", "64"]) == 0
    with _quiet():
        rc = main(["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--model", model, "--random-init",
                   "--input-size", "64", "--align-iters", "5", "--variant", "none", "--chunk", "6", "--overlap", "3",
                   "--out", str(tmp_path / "run")] if model != "standin" else
                  ["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--model", model, "--align-iters", "5",
                   "--variant", "none", "--chunk", "6", "--overlap", "3", "--out", str(tmp_path / "run")])
    assert rc == code
    if code:
        assert "--align-iters" in capsys.readouterr().err
    else:
        assert json.loads((tmp_path / "run" / "summary.json").read_text())["num_chunks"] == 1
