"""A metrics.json is read only as the metrics of the run it was computed from (issue 24 point 4): it records the
digests of summary.json, trajectory, fused map, chunks and evaluation masks; `compare` and `view` refuse a stale
one with the fix (rerun `maskattn eval`); `reconstruct` into an evaluated folder removes the old one."""

from __future__ import annotations

import importlib.util
import json
import shutil

import pytest

from maskattn.cli.main import main


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("stale")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "24", "--size", "24", "32", "--motion", "walk"]) == 0
    return d


def _reconstruct(synth, out, *extra):
    return main(["reconstruct", "--frames", str(synth / "s/frames"), "--variant", "none", "--model", "simulated",
                 "--chunk", "12", "--overlap", "6", "--out", str(out), *extra])


@pytest.fixture()
def evaluated(synth, tmp_path, capsys):
    run = tmp_path / "run"
    assert _reconstruct(synth, run) == 0
    assert main(["eval", str(run), "--max-chunk-points", "2000"]) == 0
    capsys.readouterr()
    return run


def _compare(run, tmp_path):
    return main(["compare", str(run), "--out", str(tmp_path / "cmp")])


def test_metrics_record_the_digests_of_what_they_were_computed_from(evaluated, tmp_path):
    m = json.loads((evaluated / "metrics.json").read_text())
    files, chunks = m["inputs"]["files"], m["inputs"]["chunks"]
    assert set(files) == {"summary.json", "trajectory.safetensors", "fused.ply"} and all(files.values())
    summary = json.loads((evaluated / "summary.json").read_text())
    assert len(chunks) == summary["num_chunks"] and all(len(v) == 64 for v in chunks.values())
    assert m["inputs"]["masks"] == {"instantaneous": None, "footprint": None}
    assert _compare(evaluated, tmp_path) == 0  # twin of every refusal below: a current metrics.json is read


def test_rerunning_reconstruct_into_an_evaluated_folder_removes_its_old_metrics(synth, evaluated, tmp_path, capsys):
    # issue 24: rerunning reconstruct kept the old metrics.json, and compare reported it (and the old stitcher)
    old = (evaluated / "metrics.json").read_text()
    # issue 38 point 5: other options are refused naming the option; with --overwrite the new run replaces the old
    # one (built beside it), and the old run's metrics go with it
    assert _reconstruct(synth, evaluated, "--stitch", "centers") == 2
    assert "--stitch 'dense' → 'centers'" in capsys.readouterr().err
    assert (evaluated / "metrics.json").read_text() == old  # refused: nothing touched
    assert _reconstruct(synth, evaluated, "--stitch", "centers", "--overwrite") == 0
    assert "replaced the run" in capsys.readouterr().out
    assert not (evaluated / "metrics.json").exists() and not (evaluated / "reprojection.png").exists()
    assert _compare(evaluated, tmp_path) == 2
    assert "maskattn eval" in capsys.readouterr().err
    # the old file put back (as an older maskattn left it): its digests no longer match, compare and view refuse it
    (evaluated / "metrics.json").write_text(old)
    assert _compare(evaluated, tmp_path) == 2
    err = capsys.readouterr().err
    assert "stale" in err and "summary.json" in err and f"rerun `maskattn eval {evaluated}`" in err
    if importlib.util.find_spec("rerun") is not None:
        assert main(["view", str(evaluated), "--rrd", str(tmp_path / "r.rrd")]) == 2
        assert "stale" in capsys.readouterr().err and not (tmp_path / "r.rrd").exists()
    # the fix it names works
    assert main(["eval", str(evaluated), "--max-chunk-points", "2000"]) == 0
    assert _compare(evaluated, tmp_path) == 0
    assert json.loads((tmp_path / "cmp" / "compare.json").read_text())["runs"]["run"]["provenance"]["stitcher"] == "centers"


def test_a_chunk_swapped_after_eval_makes_the_metrics_stale(synth, evaluated, tmp_path, capsys):
    other = tmp_path / "other"
    assert _reconstruct(synth, other, "--noise", "0.9") == 0
    shutil.copy(other / "chunks/chunk_001.safetensors", evaluated / "chunks/chunk_001.safetensors")
    capsys.readouterr()
    assert _compare(evaluated, tmp_path) == 2
    assert "chunks/chunk_001.safetensors" in capsys.readouterr().err


def test_a_fused_map_replaced_after_eval_makes_the_metrics_stale(evaluated, tmp_path, capsys):
    data = bytearray((evaluated / "fused.ply").read_bytes())
    data[-1] ^= 1
    (evaluated / "fused.ply").write_bytes(bytes(data))
    assert _compare(evaluated, tmp_path) == 2
    assert "fused.ply" in capsys.readouterr().err


def test_metrics_without_digests_are_refused(evaluated, tmp_path, capsys):
    m = json.loads((evaluated / "metrics.json").read_text())
    del m["inputs"]
    (evaluated / "metrics.json").write_text(json.dumps(m))
    assert _compare(evaluated, tmp_path) == 2
    assert "older maskattn" in capsys.readouterr().err


def test_the_evaluation_masks_digest_tells_masks_apart(synth, evaluated):
    from maskattn.metrics.inputs import mask_digest
    from maskattn.prior.io import read_prior_pngs

    assert main(["prior", "--instances", str(synth / "s/instances"), "--hands", "hand", "--onsets",
                 str(synth / "s/onsets.json"), "--out", str(synth / "p")]) == 0 or (synth / "p").exists()
    inst = read_prior_pngs(synth / "p/instantaneous")
    assert main(["eval", str(evaluated), "--max-chunk-points", "2000", "--masks-instant", str(synth / "p/instantaneous")]) == 0
    m = json.loads((evaluated / "metrics.json").read_text())
    assert m["inputs"]["masks"]["instantaneous"] == mask_digest(inst)
    flipped = inst.copy()
    flipped[0, 0, 0] ^= True
    assert mask_digest(flipped) != mask_digest(inst)  # twin: one pixel changes it
