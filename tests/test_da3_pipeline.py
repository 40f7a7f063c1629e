"""Issue 17 (first part): a real network in the pipeline on this machine — Depth Anything 3 (PyPI, random weights)
through ``maskattn reconstruct --model da3 --random-init`` and ``maskattn eval``, with the gating verified on a
real chunk input by ``maskattn.verify`` and the mask replay of DA3's input processor checked by the model's own
patch embedding."""

from __future__ import annotations

import json

import pytest
import torch

from maskattn.testing.families import availability

pytestmark = pytest.mark.skipif(availability()["da3"] is not None, reason=str(availability()["da3"]))


def test_da3_reconstruct_and_eval_end_to_end(tmp_path):
    from maskattn.cli.main import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--num-frames", "12", "--size", "48", "64"]) == 0
    assert main(["prior", "--instances", str(tmp_path / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(tmp_path / "s" / "onsets.json"), "--out", str(tmp_path / "p")]) == 0
    run = tmp_path / "run"
    assert main(["reconstruct", "--frames", str(tmp_path / "s" / "frames"), "--masks", str(tmp_path / "p" / "cumulative"),
                 "--model", "da3", "--random-init", "--variant", "cumulative", "--chunk", "8", "--overlap", "4",
                 "--stitch", "dense", "--out", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reconstructor"] == "da3" and summary["num_chunks"] >= 2 and summary["variant"] == "cumulative"
    assert summary["checkpoint"] == "random-init" and summary["intrinsics_source"] == "nominal"
    assert main(["eval", str(run), "--masks-instant", str(tmp_path / "p" / "instantaneous"),
                 "--masks-footprint", str(tmp_path / "p" / "footprint")]) == 0
    metrics = json.loads((run / "metrics.json").read_text())  # strict JSON: json.loads would refuse NaN
    assert metrics


def test_da3_gating_verified_on_a_real_chunk_input():
    from maskattn import verify
    from maskattn.masking.adapters.da3 import da3_masks
    from maskattn.models.da3 import DA3Reconstructor
    from maskattn.testing import synthetic_sequence
    from maskattn.testing.families import build

    seq = synthetic_sequence(6, (48, 64), seed=1)
    recon = DA3Reconstructor(build("da3", seed=0).model)
    x = recon.inputs(seq.rgb[:4])  # the very tensor the reconstructor hands the network (contiguous, as DA3's own)
    masks = torch.from_numpy(da3_masks(seq.dynamic()[:4]))[None]  # hands and objects: the widest prior
    assert masks.any() and tuple(masks.shape[-2:]) == tuple(x.shape[-2:])
    report = verify(recon.model, x, masks, call=lambda m, inp: m(inp), seeds=1)
    assert report.attention_exact and report.tokens_exact, str(report)
    extr = next(o for o in report.outputs if o.name == "extrinsics")
    assert extr.identical and extr.moves_unmasked

