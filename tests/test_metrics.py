"""The paper's metrics on hand-built cases with known answers, monotonicity checks, and an evo cross-check."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from maskattn.geometry import backproject, look_at
from maskattn.metrics import (ate, centre_residuals, contamination, depth_coverage, evaluate, format_tables,
                              geometry_consistency, multi_surface_ratio, rpe, scale_stability)
from maskattn.recon import ChunkOutput, plan_chunks, stitch
from maskattn.recon.sim3 import identity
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
