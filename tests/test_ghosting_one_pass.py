"""Table 3 for several evaluation masks in one pass (issue 27: the demo's metrics were four passes over every
chunk): each mask's numbers are those of a pass for that mask alone, whatever else shares the pass."""

from __future__ import annotations

import importlib

from maskattn.prior import evaluation_masks
from maskattn.testing import simulate_chunk_outputs, synthetic_sequence

C = importlib.import_module("maskattn.metrics.contamination")


def _case():
    seq = synthetic_sequence(16, (24, 32), motion="walk", seed=2)
    outs, _ = simulate_chunk_outputs(seq, [range(0, 10), range(6, 16)])
    ev = evaluation_masks(seq.instances, seq.hands, seq.windows, num_frames=16)
    return outs, ev


def test_one_pass_gives_each_masks_own_numbers():
    outs, ev = _case()
    together = C.ghosting(outs, ev, max_points=3000)
    for name, m in ev.items():
        alone = C.ghosting(outs, {name: m}, max_points=3000)[name]
        assert together[name] == alone
        assert alone == (C.contamination(outs, m, max_points=3000), C.multi_surface_ratio(outs, m, max_points=3000))


def test_twin_the_masks_do_change_the_numbers():
    outs, ev = _case()
    got = C.ghosting(outs, ev, max_points=3000)
    assert got["instantaneous"] != got["footprint"]
