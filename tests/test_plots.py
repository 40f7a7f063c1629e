"""Run pictures explain themselves: ATE matches the metric, a collapse in scale is flagged, overlaps form a grid."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("matplotlib", reason="the plots need matplotlib (the io extra)")
from PIL import Image  # noqa: E402

from maskattn.metrics import ate  # noqa: E402
from maskattn.recon.plan.chunks import plan_chunks  # noqa: E402
from maskattn.recon.plots import plot_overlaps, plot_trajectory, scale_collapse, scene_sizes  # noqa: E402
from maskattn.recon.stitching.sequential import StitchResult  # noqa: E402
from maskattn.recon.stitching.dispatch import stitch  # noqa: E402
from maskattn.testing import simulate_chunk_outputs, synthetic_sequence  # noqa: E402


@pytest.fixture(scope="module")
def run():
    seq = synthetic_sequence(60, (24, 32), motion="walk")
    outs, _ = simulate_chunk_outputs(seq, plan_chunks(60, 12, 6), seed=3)
    return seq, outs, stitch(outs, method="dense")


def _shrunk(res: StitchResult, outs, from_chunk: int, factor: float) -> StitchResult:
    """The same stitch with every chunk from ``from_chunk`` on scaled by ``factor`` about the origin."""
    sims = [(s * factor, R, t * factor) if c >= from_chunk else (s, R, t) for c, (s, R, t) in enumerate(res.sims)]
    return StitchResult(res.frames, res.cam2world, sims, res.transitions, res.method)


def test_trajectory_title_ate_is_the_metric_and_no_collapse_on_a_good_run(run, tmp_path):
    seq, outs, res = run
    info = plot_trajectory(tmp_path / "t.png", res, seq.cam2world, outputs=outs)
    assert info["ate_rmse"] == pytest.approx(ate(res.cam2world, seq.cam2world[res.frames])["rmse"], rel=1e-9)
    assert info["collapsed"] == []
    assert Image.open(tmp_path / "t.png").size[0] > 600


def test_a_scale_collapse_is_flagged_from_the_chunk_where_it_starts(run, tmp_path):
    seq, outs, res = run
    bad = _shrunk(res, outs, 3, 0.01)
    assert scale_collapse(scene_sizes(outs, bad.sims)) == list(range(3, len(outs)))
    assert plot_trajectory(tmp_path / "t.png", bad, outputs=outs)["collapsed"] == list(range(3, len(outs)))
    # twin: the same factor on every chunk is a change of units, not a collapse
    assert scale_collapse(scene_sizes(outs, _shrunk(res, outs, 0, 0.01).sims)) == []


@pytest.mark.parametrize("method", ["centers", "dense", "graph"])
def test_the_collapse_advice_never_names_the_stitcher_that_was_run(run, tmp_path, method):
    """Issue 24: the scale-collapse box advised "try --stitch dense" to a run that used dense."""
    seq, outs, res = run
    bad = _shrunk(StitchResult(res.frames, res.cam2world, res.sims, res.transitions, method), outs, 3, 0.01)
    advice = plot_trajectory(tmp_path / "t.png", bad, outputs=outs)["advice"]
    assert f"--stitch {method}" not in advice
    others = [m for m in ("centers", "dense", "graph") if m != method and f"--stitch {m}" in advice]
    assert others or method == "graph"  # something else to try; graph is the last stitcher, it names other knobs
    assert plot_trajectory(tmp_path / "t.png", res, outputs=outs)["advice"] is None  # twin: no collapse, no advice


def test_scene_size_is_scale_times_median_depth(run):
    _, outs, res = run
    expect = [s * np.median(o.depth[np.isfinite(o.depth) & (o.depth > 0)]) for o, (s, _, _) in zip(outs, res.sims)]
    assert np.allclose(scene_sizes(outs, res.sims), expect)


def test_overlaps_are_a_grid_of_every_transition(run, tmp_path):
    _, outs, res = run
    info = plot_overlaps(tmp_path / "o.png", outs, res)
    assert info == {"panels": len(res.transitions), "transitions": len(res.transitions),
                    "flagged": {t.chunk: t.status for t in res.transitions if t.flags}}
    w, h = Image.open(tmp_path / "o.png").size
    assert w / h < 3  # not one long strip
    few = plot_overlaps(tmp_path / "few.png", outs, res, max_panels=2)
    assert few["panels"] == 2 + sum(bool(t.flags) for t in res.transitions[2:])


def test_no_transitions_writes_no_overlap_picture(run, tmp_path):
    _, outs, res = run
    one = StitchResult(res.frames[:12], res.cam2world[:12], res.sims[:1], [], res.method)
    assert plot_overlaps(tmp_path / "o.png", outs[:1], one)["panels"] == 0
    assert not (tmp_path / "o.png").exists()


def test_prior_sheet_outlines_the_mask_in_magenta_with_frame_numbers(tmp_path):
    from maskattn.prior.sheet import MASK_COLOUR, contact_sheet

    T, H, W = 6, 20, 30
    frames = np.zeros((T, H, W, 3), np.uint8)
    frames[..., 0] = 255  # an all-red scene: a red overlay would vanish in it
    prior = np.zeros((T, H, W), bool)
    prior[:, 5:15, 10:20] = True
    shown = contact_sheet(tmp_path / "s.png", prior, frames, count=6, columns=3, min_width=30)
    assert shown == list(range(6))
    img = np.asarray(Image.open(tmp_path / "s.png").convert("RGB"))
    magenta = np.all(img == MASK_COLOUR, axis=-1)
    tile = img[14:14 + H, 0:W]  # first tile, below its label strip, k = 1
    assert np.all(tile[5, 10:20] == MASK_COLOUR) and np.all(tile[10, 10] == MASK_COLOUR)  # the outline
    assert not np.all(tile[10, 15] == MASK_COLOUR) and tile[10, 15, 2] > 0  # tinted inside, not filled
    assert not magenta[14:14 + H, 0:W][~prior[0]].any()  # nothing outside the mask turns magenta
    assert (img[:14, :W] < 128).any()  # the label strip holds dark text


@given(st.integers(1, 12), st.integers(1, 12), st.integers(0, 2**31 - 1), st.floats(0, 1))
def test_outline_is_the_mask_pixels_with_a_neighbour_outside(H, W, seed, density):
    from maskattn.prior.sheet import outline

    m = np.random.default_rng(seed).random((H, W)) < density
    edge = outline(m)
    for y in range(H):
        for x in range(W):
            nbrs = [(y + dy, x + dx) for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1))
                    if 0 <= y + dy < H and 0 <= x + dx < W]  # the image border is not "outside"
            assert edge[y, x] == (m[y, x] and any(not m[p] for p in nbrs))


def test_compare_picture_calls_an_uncomputed_metric_not_computed_never_identical(tmp_path):
    """Issue 24: compare.png's footer called F-score and ghost rate "identical in every run" for runs evaluated
    without --synthetic, where they were never computed. The twin: two runs with the same F-score are identical."""
    from maskattn.metrics.plots import not_computed, panels

    without_truth = [{"table2": {"B_static": 0.1}}, {"table2": {"B_static": 0.2}}]
    keep, same = panels(without_truth)
    assert "F-score" not in same and "ghost rate" not in same
    assert {"F-score", "ghost rate"} <= set(not_computed(without_truth))
    with_truth = [{"fused_map": {"f_score": 0.8}}, {"fused_map": {"f_score": 0.8}}]
    assert "F-score" in panels(with_truth)[1] and "F-score" not in not_computed(with_truth)


def test_compare_labels_runs_by_what_made_them():
    """Issue 24: runs were labelled by folder name alone; the label now says the variant and stitcher, unless the
    name already does (the twin: a name that says both stays as it is)."""
    from maskattn.metrics.plots import run_labels

    runs = {"runs/a": {"provenance": {"variant": "cumulative", "stitcher": "dense"}},
            "cumulative-dense": {"provenance": {"variant": "cumulative", "stitcher": "dense"}}}
    assert run_labels(runs) == ["runs/a · cumulative, dense", "cumulative-dense"]


def test_compare_picture_leads_with_the_metric_that_differs_most(tmp_path, monkeypatch):
    """The ghost rate (0.08 vs 0.01) leads, ATE (0.0090 vs 0.0093) follows: panels are ordered by relative
    difference (the twin: reversing the differences reverses the order)."""
    import matplotlib.axes
    from maskattn.metrics.plots import plot_comparison

    titles = []
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title", lambda self, t, **kw: titles.append(t.split()[0]))

    def run(ghost, ate):
        return {"fused_map": {"ghost_rate": ghost}, "trajectory": {"ate_sim3": {"rmse": ate}}}

    plot_comparison(tmp_path / "a.png", {"none": run(0.08, 0.0090), "cum": run(0.01, 0.0093)})
    assert titles[:2] == ["ghost", "ATE"]
    titles.clear()
    plot_comparison(tmp_path / "b.png", {"none": run(0.080, 0.009), "cum": run(0.081, 0.05)})
    assert titles[:2] == ["ATE", "ghost"]
