"""What masking bought, in one line (issue 38 point 4): crafted metrics dicts, each expectation worked out by hand
from the dict; each check has a twin that shows it can fail."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from maskattn.metrics.bought import masking_bought


def run(variant, *, raw="same", network=False, suppression=None, heads=False, checkpoint=None, stitcher="dense",
        **metrics):
    """A metrics.json as ``evaluate_run`` writes it, with only what the line reads."""
    p = {"variant": variant, "suppression": suppression or ("none" if variant == "none" else "gating"),
         "is_network": network, "heads": heads, "checkpoint": checkpoint, "stitcher": stitcher}
    m = {"provenance": p, **metrics}
    if raw is not None:
        m["raw_outputs_sha256"] = raw
    return m


def fused(ghost, f=0.9):
    return {"fused_map": {"ghost_rate": ghost, "f_score": f}}


def test_simulator_fusion_says_attention_played_no_part():
    line = masking_bought({"none": run("none", **fused(0.2)), "cum": run("cumulative", **fused(0.05))})
    # 0.2 → 0.05 is a 75 % move of the first tier's ghost rate (F-score 0.9 did not move)
    assert line.startswith("What masking bought: ghost rate 0.2 (none) → 0.05 (cum), lower is better, "
                           "through fusion dropping masked pixels; not attention gating: the raw outputs are identical "
                           "in both runs (the simulator, not a network)"), line
    # the twin: a network whose raw outputs differ is credited with attention gating, and not called a simulator
    net = masking_bought({"none": run("none", raw="a", network=True, **fused(0.2)),
                          "cum": run("cumulative", raw="b", network=True, **fused(0.05))})
    assert "through attention gating (the raw outputs differ) and fusion dropping masked pixels" in net, net
    assert "identical" not in net and "simulator" not in net


def test_raw_outputs_alone_name_the_gating_and_the_heads_inputs():
    t3 = lambda c: {"table3": {"instantaneous": {"C_den": c}}}  # noqa: E731
    heads = masking_bought({"none": run("none", raw="a", network=True, **t3(0.5)),
                            "dyn+heads": run("dynamic", raw="b", network=True, heads=True, **t3(0.4))})
    assert heads.startswith("What masking bought: C_den (inst) 0.5 (none) → 0.4 (dyn+heads), lower is better, "
                            "through attention gating and the heads' inputs (the raw outputs differ)"), heads
    plain = masking_bought({"none": run("none", raw="a", network=True, **t3(0.5)),
                            "dyn": run("dynamic", raw="b", network=True, **t3(0.4))})
    assert "attention gating (the raw outputs differ)" in plain and "heads" not in plain, plain


def test_blackout_is_the_blanked_pixels_not_attention():
    line = masking_bought({"none": run("none", raw="a", network=True, **fused(0.2)),
                           "black": run("blackout", raw="b", network=True, suppression="blackout", **fused(0.1))})
    assert "through the masked pixels blanked in the images (the raw outputs differ)" in line, line
    assert "attention" not in line


def test_random_weights_get_their_caveat():
    caveat = "(random weights: the numbers say nothing of the method)"
    rand = masking_bought({"none": run("none", raw="a", network=True, checkpoint="random-init", **fused(0.2)),
                           "cum": run("cumulative", raw="b", network=True, checkpoint="random-init", **fused(0.1))})
    assert rand.endswith(caveat + "."), rand
    real = masking_bought({"none": run("none", raw="a", network=True, checkpoint="da3.safetensors", **fused(0.2)),
                           "cum": run("cumulative", raw="b", network=True, checkpoint="da3.safetensors", **fused(0.1))})
    assert caveat not in real


def test_nothing_moved_within_one_percent():
    # ghost rate 0.2 → 0.201 (0.5 %), F-score 0.9 → 0.9: nothing moved
    still = masking_bought({"none": run("none", **fused(0.2)), "cum": run("cumulative", **fused(0.201))})
    assert still == ("What masking bought: nothing measurable — ghost rate, F-score within 1% of the baseline (none) "
                     "in every masked run."), still
    # the twin: 0.2 → 0.204 is a 2 % move
    moved = masking_bought({"none": run("none", **fused(0.2)), "cum": run("cumulative", **fused(0.204))})
    assert moved.startswith("What masking bought: ghost rate 0.2 (none) → 0.204 (cum), lower is better (worse in cum)")


def test_a_missing_digest_is_said_not_guessed():
    line = masking_bought({"none": run("none", raw=None, **fused(0.2)), "cum": run("cumulative", raw=None, **fused(0.1))})
    assert "through fusion dropping masked pixels and perhaps attention gating: whether the raw outputs differ is " \
           "not recorded" in line, line
    assert "identical" not in line


def test_a_dash_column_names_the_flag_that_fills_it():
    why = {"undefined": {"fused_map": "no ground-truth static geometry (pass --synthetic, the `maskattn synth` folder)"}}
    t2 = lambda e: {"table2": {"e_cen_mean": e}}  # noqa: E731
    line = masking_bought({"none": run("none", **t2(0.02), **why), "cum": run("cumulative", **t2(0.01), **why)})
    assert line.startswith("What masking bought: e_cen mean 0.02 (none) → 0.01 (cum), lower is better, through "
                           "stitching on static pixels; not attention gating"), line
    assert "ghost rate and F-score `–`: `maskattn eval` with --synthetic DIR fills them" in line
    # the twin: with the fused map scored, no flag is asked for
    filled = masking_bought({"none": run("none", **fused(0.2)), "cum": run("cumulative", **fused(0.1))})
    assert "--synthetic" not in filled and "`–`" not in filled


def test_no_baseline_and_other_stitchers_are_said():
    alone = masking_bought({"cum": run("cumulative", **fused(0.1))})
    assert alone.startswith("What masking bought: not measured — no unmasked baseline among these runs"), alone
    mixed = masking_bought({"none": run("none", **fused(0.2)), "cum-c": run("cumulative", stitcher="centers", **fused(0.1)),
                            "cum": run("cumulative", **fused(0.15))})
    assert "0.2 (none) → 0.15 (cum)," in mixed and "left out, stitched otherwise than none: cum-c" in mixed, mixed
    assert "0.1 (cum-c)" not in mixed


def test_several_masked_runs_say_where_the_raw_outputs_are_identical():
    three = {"none": run("none", **fused(0.2)), "dyn": run("dynamic", **fused(0.15)), "cum": run("cumulative", **fused(0.1))}
    line = masking_bought(three)  # cum moved most (50 %)
    assert "0.2 (none) → 0.15 (dyn), 0.1 (cum), lower is better, in cum through fusion dropping masked pixels; " \
           "not attention gating, the heads' inputs or the blanked pixels: the raw outputs are identical in every run" in line, line
    three["dyn"]["raw_outputs_sha256"] = "other"  # the twin: dyn's differ, so only none and cum are said identical
    line = masking_bought(three)
    assert "identical in none and cum" in line and "every run" not in line, line


def _chunk(depth, variant):
    return SimpleNamespace(frames=np.arange(2), depth=depth, conf=np.ones((2, 3, 4)), cam2world=np.tile(np.eye(4), (2, 1, 1)),
                           intrinsics=np.tile(np.eye(3), (2, 1, 1)), points=None,
                           meta={"maskattn.points": "depth", "maskattn.provenance": variant})


def test_the_raw_outputs_digest_ignores_the_chunk_metadata_but_not_a_depth():
    from maskattn.metrics.run import raw_outputs_digest

    d = np.ones((2, 3, 4))
    assert raw_outputs_digest([_chunk(d, "none")]) == raw_outputs_digest([_chunk(d.copy(), "cumulative")])
    e = d.copy()
    e[1, 2, 3] = 1.5  # one pixel of one frame
    assert raw_outputs_digest([_chunk(d, "none")]) != raw_outputs_digest([_chunk(e, "none")])


def test_a_raw_output_metric_that_moved_with_identical_raw_outputs_is_not_credited_to_masking():
    t3 = lambda c: {"table3": {"footprint": {"C_den": c}}}  # noqa: E731
    line = masking_bought({"none": run("none", raw="a", network=True, **t3(0.5)),
                           "cum": run("cumulative", raw="a", network=True, **t3(0.4))})
    assert "C_den (foot) 0.5 (none) → 0.4 (cum), lower is better, not through masking: the raw outputs are identical " \
           "in both runs, so the runs were scored against different evaluation masks" in line, line
    assert "attention" not in line  # its twin, raw outputs that differ, is test_raw_outputs_alone_name_…


def test_a_gain_is_named_before_a_bigger_loss():
    runs = {"none": run("none", **fused(0.2, f=0.5)), "black": run("blackout", **fused(0.2, f=0.1)),
            "cum": run("cumulative", **fused(0.2, f=0.6))}
    # F-score 0.5 → 0.1 in black is an 80 % loss, → 0.6 in cum a 20 % gain: the gain is the line's
    line = masking_bought(runs)
    assert line.startswith("What masking bought: F-score 0.5 (none) → 0.1 (black), 0.6 (cum), higher is better, in cum "
                           "through fusion dropping masked pixels"), line
    del runs["cum"]  # the twin: with no gain left, the loss is named, and said to be one
    assert "F-score 0.5 (none) → 0.1 (black), higher is better (worse in black), through" in masking_bought(runs)


def test_a_baseline_per_stitcher_gives_a_line_each():
    """``demo --full`` runs each variant with centres and dense stitching, so two baselines: each masked run is
    compared with the baseline stitched as it is, a line per stitcher (the twin: one baseline leaves the other's out)."""
    runs = {"none-dense": run("none", **fused(0.2)), "cum-dense": run("cumulative", **fused(0.05)),
            "none-centers": run("none", stitcher="centers", **fused(0.4)),
            "cum-centers": run("cumulative", stitcher="centers", **fused(0.3))}
    lines = masking_bought(runs).split("\n")
    assert len(lines) == 2, lines
    assert "0.2 (none-dense) → 0.05 (cum-dense)," in lines[0] and "centers" not in lines[0], lines
    assert "0.4 (none-centers) → 0.3 (cum-centers)," in lines[1] and "dense" not in lines[1], lines
    one = masking_bought({n: m for n, m in runs.items() if n != "none-centers"})
    assert "\n" not in one and "left out, stitched otherwise than none-dense: cum-centers" in one, one
