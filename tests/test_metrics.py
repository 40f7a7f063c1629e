"""The paper's metrics on hand-built cases with known answers, monotonicity checks, and an evo cross-check."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from maskattn.geometry import backproject, look_at
from maskattn.metrics import (ate, centre_residuals, contamination, depth_coverage, evaluate, format_tables,
                              geometry_consistency, multi_surface_ratio, rpe, scale_stability)
from maskattn.recon import ChunkOutput, plan_chunks, stitch
from maskattn.recon.stitching.sim3 import identity
from maskattn.testing import simulate_chunk_outputs, synthetic_sequence

K = np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])


def _wall_chunk(frames, depth=2.0, shape=(24, 32)):
    """A camera sliding sideways in front of a flat wall at z = depth (cam2world = identity rotation)."""
    S = len(frames)
    cams = np.stack([look_at([0.05 * f, 0, 0], [0.05 * f, 0, 1]) for f in frames])
    d = np.full((S,) + shape, depth, np.float32)
    pts = np.stack([backproject(d[k], K, cams[k]) for k in range(S)]).astype(np.float32)
    return ChunkOutput(frames, d, np.repeat(K[None], S, 0), cams, pts, np.ones_like(d))


def test_identical_chunks_give_zero_B_and_zero_e_cen():
    a, b = _wall_chunk(range(0, 6)), _wall_chunk(range(3, 9))
    sims = [identity(), identity()]
    assert centre_residuals([a, b], sims)["mean"] == 0.0
    assert geometry_consistency([a, b], sims)["B_all"] == 0.0


def test_a_known_offset_gives_that_offset():
    a, b = _wall_chunk(range(0, 6)), _wall_chunk(range(3, 9))
    sims = [identity(), (1.0, np.eye(3), np.array([0.0, 0.0, 0.1]))]  # chunk 1 pushed 0.1 back along z
    assert np.isclose(centre_residuals([a, b], sims)["mean"], 0.1)
    # the lateral pixel spacing on the wall (2 / 40 = 0.05) is below the offset only for neighbours; the
    # nearest point of a fronto-parallel grid shifted along its normal is the one straight behind it
    assert np.isclose(geometry_consistency([a, b], sims)["B_all"], 0.1, atol=1e-6)
    assert scale_stability([identity(), (2.0, np.eye(3), np.zeros(3)), (4.0, np.eye(3), np.zeros(3))]) == 3.0


def test_a_known_fraction_of_invalid_depth_gives_that_D():
    out = _wall_chunk(range(0, 4))
    out.depth[:, :6, :] = np.inf  # 6 of 24 rows invalid
    out.depth[:, 6:12, :4] = 0.0  # and 24 more pixels per frame
    masks = np.zeros((4, 24, 32), bool)
    masks[:, :12, :] = True  # the dynamic region holds every invalid pixel
    d = depth_coverage([out], masks)
    assert d["D_all"] == pytest.approx(1 - (6 * 32 + 24) / (24 * 32))
    assert d["D_dyn"] == pytest.approx(1 - (6 * 32 + 24) / (12 * 32)) and d["D_static"] == 1.0


def test_B_static_ignores_the_dynamic_region():
    a, b = _wall_chunk(range(0, 6)), _wall_chunk(range(3, 9))
    b.depth[:, :, :8] = 1.0  # a "hand" close to the camera in chunk b only, in columns < 8
    b.points[:] = np.stack([backproject(b.depth[k], K, b.cam2world[k]) for k in range(6)])
    masks = np.zeros((9, 24, 32), bool)
    masks[:, :, :8] = True
    sims = [identity(), identity()]
    g = geometry_consistency([a, b], sims, masks)
    assert g["B_all"] > 0.01 and g["B_static"] == 0.0


@pytest.fixture(scope="module")
def seq():
    return synthetic_sequence(24, (32, 40), seed=4, motion="walk")


def test_more_ghost_points_in_dynamic_regions_raise_C_den(seq):
    outs, _ = simulate_chunk_outputs(seq, [range(24)], seed=1)
    out = outs[0]
    dyn = seq.dynamic()
    clean = ChunkOutput(out.frames, np.where(dyn, np.inf, out.depth).astype(np.float32), out.intrinsics, out.cam2world,
                        out.points, out.conf)
    c_with, c_clean = contamination([out], dyn), contamination([clean], dyn)
    assert c_with["C_den"] > c_clean["C_den"]
    assert c_with["naive_fraction"] > c_clean["naive_fraction"]
    rho = multi_surface_ratio([out], dyn)
    assert 0 <= rho["rho_dyn"] <= 1 and 0 <= rho["rho_static"] <= 1


def test_contamination_on_a_hand_built_frame():
    out = _wall_chunk([0])
    masks = np.zeros((1, 24, 32), bool)
    masks[0, :, :16] = True  # left half dynamic
    c = contamination([out], masks)
    # one point per pixel everywhere: equal densities and hit rates on both halves
    assert c["C_den"] == pytest.approx(1.0) and c["C_occ"] == pytest.approx(1.0) and c["naive_fraction"] == 0.5


def test_evaluate_and_tables(seq):
    outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6), seed=2, noise=0.5)
    res = stitch(outs, method="dense")
    m = evaluate(outs, res.sims, instantaneous=seq.dynamic(), footprint=seq.dynamic(), gt=seq.cam2world,
                 frames=res.frames, cam2world=res.cam2world, max_points=20000)
    md = format_tables({"run": m})
    assert "Table 2" in md and "C_den (inst)" in md and m["trajectory"]["ate_sim3"]["rmse"] < 0.05


def test_mismatched_mask_resolution_is_refused(seq):
    from maskattn import MaskAttnError

    outs, _ = simulate_chunk_outputs(seq, [range(10)], seed=1)
    with pytest.raises(MaskAttnError, match="resolution"):
        depth_coverage(outs, np.zeros((24, 16, 16), bool))


# ------------------------------------------------------------------ ATE / RPE against evo
evo = pytest.importorskip("evo", reason="evo is not installed")


def _evo_traj(poses):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(poses), timestamps=np.arange(len(poses), dtype=float))


@pytest.mark.parametrize("noise", [0.3, 1.5])
def test_ate_and_rpe_match_evo(seq, noise):
    import copy

    from evo.core import metrics as evo_metrics

    outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6), seed=3, noise=noise)
    res = stitch(outs, method="centers")
    gt = seq.cam2world[res.frames]
    for align, correct_scale in (("sim3", True), ("se3", False)):
        est = _evo_traj(res.cam2world)
        est.align(_evo_traj(gt), correct_scale=correct_scale)
        ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        ape.process_data((_evo_traj(gt), est))
        ours = ate(res.cam2world, gt, align=align)
        assert ours["rmse"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-6, abs=1e-9)
        assert ours["max"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.max), rel=1e-6, abs=1e-9)
    est = _evo_traj(res.cam2world)
    est.align(_evo_traj(gt), correct_scale=True)
    for (relation, key), all_pairs in itertools.product(
            ((evo_metrics.PoseRelation.translation_part, "trans"), (evo_metrics.PoseRelation.rotation_angle_deg, "rot_deg")),
            (False, True)):
        r = evo_metrics.RPE(relation, delta=2, delta_unit=evo_metrics.Unit.frames, all_pairs=all_pairs)
        r.process_data((_evo_traj(gt), copy.deepcopy(est)))
        ours = rpe(res.cam2world, gt, delta=2, align="sim3", all_pairs=all_pairs)[key]
        assert ours["rmse"] == pytest.approx(r.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-5, abs=1e-7)


# ------------------------------------------------------------------ issue 14: paper-exact readings, no floor
def _dense_wall(frames, shape=(60, 80), depth=2.0):
    K2 = np.array([[80.0, 0, 40], [0, 80.0, 30], [0, 0, 1]])
    S = len(frames)
    cams = np.stack([look_at([0.05 * f, 0, 0], [0.05 * f, 0, 1]) for f in frames])
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    d = np.repeat((depth + 0.3 * np.sin(xx / 7.0) * np.cos(yy / 5.0))[None], S, 0).astype(np.float32)
    pts = np.stack([backproject(d[k], K2, cams[k]) for k in range(S)]).astype(np.float32)
    return ChunkOutput(frames, d, np.repeat(K2[None], S, 0), cams, pts, np.ones_like(d))


def test_B_has_no_subsampling_floor_on_exact_chunks():
    """Two chunks that agree exactly give B = 0 even when only 200 of 4800 pixels are used."""
    a, b = _dense_wall(range(0, 6)), _dense_wall(range(3, 9))
    sims = [identity(), identity()]
    masks = np.zeros((9, 60, 80), bool)
    masks[:, :, :20] = True
    g = geometry_consistency([a, b], sims, masks, max_points=200)
    assert g["B_all"] == 0.0 and g["B_static"] == 0.0
    # the twin: separate random subsets for the two chunks (the old way) leave a floor of about the spacing
    from maskattn.metrics._common import global_points, subsample
    from maskattn.metrics.overlap import symmetric_nn_distance

    P = subsample(global_points(a, 3, sims[0]), 200, 1)
    Q = subsample(global_points(b, 0, sims[1]), 200, 2)
    assert symmetric_nn_distance(P, Q) > 0.01


def test_B_with_a_subset_estimates_the_full_B():
    a, b = _dense_wall(range(0, 6)), _dense_wall(range(3, 9))
    sims = [identity(), (1.0, np.eye(3), np.array([0.0, 0.0, 0.02]))]
    full = geometry_consistency([a, b], sims, max_points=None)["B_all"]
    sub = geometry_consistency([a, b], sims, max_points=500)["B_all"]
    assert full > 0 and abs(sub - full) < 0.1 * full


def test_e_cen_and_B_are_in_chunk_c_units_by_default():
    """The paper maps chunk c+1 into chunk c's frame: scaling chunk c's global Sim(3) by k (and the next
    with it) leaves the chunk-unit values alone, and multiplies the global-unit ones by k."""
    a, b = _wall_chunk(range(0, 6)), _wall_chunk(range(3, 9))
    off = np.array([0.0, 0.0, 0.1])
    for k in (1.0, 3.0):
        sims = [(k, np.eye(3), np.zeros(3)), (k, np.eye(3), k * off)]  # both chunks into a frame k times bigger
        assert np.isclose(centre_residuals([a, b], sims)["mean"], 0.1)
        assert np.isclose(centre_residuals([a, b], sims, units="global")["mean"], 0.1 * k)
        assert np.isclose(geometry_consistency([a, b], sims)["B_all"], 0.1, atol=1e-6)
        assert np.isclose(geometry_consistency([a, b], sims, units="global")["B_all"], 0.1 * k, atol=1e-6)


def test_rho_eps_is_absolute_by_default_and_A_all_pools_every_pixel():
    """Two surfaces 0.08 apart seen by every pixel: ε = 0.05 absolute tells them apart (ρ = 1); relative to a
    median depth of 4, ε = 0.2 merges them (ρ = 0)."""
    a = _wall_chunk([0], depth=4.0)
    b = _wall_chunk([0], depth=4.08)
    both = ChunkOutput([0, 1], np.concatenate([a.depth, b.depth]), np.concatenate([a.intrinsics, b.intrinsics]),
                       np.concatenate([a.cam2world, a.cam2world]), np.concatenate([a.points, b.points]),
                       np.ones((2, 24, 32), np.float32))
    masks = np.zeros((2, 24, 32), bool)
    masks[:, :, :10] = True
    absolute = multi_surface_ratio([both], masks)
    relative = multi_surface_ratio([both], masks, eps_mode="relative")
    assert absolute["A_all"] == 1.0 and relative["A_all"] == 0.0
    assert absolute["rho_eps_mode"] == "absolute"


def test_undefined_metrics_are_none_with_a_reason():
    out = _wall_chunk(range(4))
    c = contamination([out], np.zeros((4, 24, 32), bool))  # no dynamic pixel anywhere
    assert c["C_den"] is None and "dynamic region" in c["undefined"]["C_den"]
    m = evaluate([out], [identity()], footprint=np.zeros((4, 24, 32), bool))
    assert m["table2"]["e_cen_mean"] is None and "single chunk" in m["undefined"]["table2.e_cen_mean"]
    assert "table3.footprint.C_den" in m["undefined"]


def test_max_points_must_be_positive():
    from maskattn import MaskAttnError

    out = _wall_chunk(range(4))
    for bad in (0, -5):
        with pytest.raises(MaskAttnError, match="max_points >= 1"):
            contamination([out], np.zeros((4, 24, 32), bool), max_points=bad)


def test_write_json_is_strict_and_says_what_was_not_finite(tmp_path):
    import json

    from maskattn.io.jsonfile import write_json

    write_json(tmp_path / "m.json", {"x": np.float32("nan"), "y": {"z": np.inf}, "ok": np.int64(3),
                                     "undefined": {"w": "given reason"}})
    text = (tmp_path / "m.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard constant {c}"))
    assert data["x"] is None and data["y"]["z"] is None and data["ok"] == 3
    assert data["undefined"] == {"x": "not a number (nan)", "y.z": "not finite (inf)", "w": "given reason"}


# ------------------------------------------------------------------ fused map against ground truth
def test_fused_map_scores_on_a_hand_built_cloud():
    from maskattn.metrics.fused_map import fused_map_scores

    g = np.stack(np.meshgrid(np.arange(0, 1, 0.01), np.arange(0, 1, 0.01), [0.0]), -1).reshape(-1, 3)  # a plane
    fused = np.vstack([g[::2] + [0, 0, 0.01], np.full((250, 3), [0.5, 0.5, 1.0])])  # half the plane + a ghost blob
    s = fused_map_scores(fused, g, tau=0.05)
    assert s["ghost_rate"] == pytest.approx(250 / len(fused)) and s["precision"] == pytest.approx(1 - 250 / len(fused))
    assert s["recall"] == 1.0  # every plane point lies within 0.01–0.02 of a kept one
    assert s["accuracy"] == pytest.approx((5000 * 0.01 + 250 * 1.0) / len(fused))
    P, R = s["precision"], s["recall"]
    assert s["f_score"] == pytest.approx(2 * P * R / (P + R))


def test_the_fused_map_of_the_baseline_has_more_ghosts(seq):
    """Fusing hand pixels (variant none) leaves points off every static surface; the prior removes them."""
    from maskattn.metrics.fused_map import evaluate_fused_map
    from maskattn.recon.fusion.voxel import fuse_chunks

    outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6), seed=2)
    res = stitch(outs, method="dense")
    scores = {}
    for name, dyn in (("none", None), ("masked", seq.dynamic())):
        pts = fuse_chunks(outs, res.sims, dynamic=dyn).points()
        scores[name] = evaluate_fused_map(pts, res.frames, res.cam2world, seq, tau=0.02)
    assert scores["masked"]["ghost_rate"] < 1e-3 < scores["none"]["ghost_rate"]  # noise-free: no static point is off


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_leaves = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10), st.none(), st.text(max_size=3))
_trees = st.recursive(_leaves, lambda kids: st.one_of(st.lists(kids, max_size=3),
                                                      st.dictionaries(st.text("abc", min_size=1, max_size=2), kids,
                                                                      max_size=3)), max_leaves=12)


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.text("xyz", min_size=1, max_size=2), _trees, max_size=4))
def test_write_json_output_is_always_strict_and_keeps_every_finite_value(tmp_path_factory, payload):
    import json
    import math

    from maskattn.io.jsonfile import write_json

    path = tmp_path_factory.mktemp("j") / "m.json"
    write_json(path, payload)
    data = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard constant {c}"))

    def same(a, b, where):
        if isinstance(a, float) and not math.isfinite(a):
            assert b is None and where.rstrip(".") in data["undefined"]
        elif isinstance(a, dict):
            for k in a:
                same(a[k], b[k], f"{where}{k}.")
        elif isinstance(a, list):
            for i, (x, y) in enumerate(zip(a, b)):
                same(x, y, f"{where}{i}.")
        else:
            assert a == b

    same({k: v for k, v in payload.items() if k != "undefined"}, data, "")


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 5000), st.floats(0.01, 100))
def test_B_is_zero_on_identical_chunks_at_any_subset_and_scale(max_points, k):
    a, b = _dense_wall(range(0, 6)), _dense_wall(range(3, 9))
    sims = [(k, np.eye(3), np.zeros(3)), (k, np.eye(3), np.zeros(3))]
    assert geometry_consistency([a, b], sims, max_points=max_points)["B_all"] == 0.0
