"""The fusion options of `maskattn reconstruct` (--voxel, --conf-quantile) and `maskattn export` on the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maskattn.cli.main import main
from maskattn.io.ply import read_ply
from maskattn.recon.pipeline import load_run


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("opts")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "16", "--size", "24", "32"]) == 0
    return d


def _reconstruct(d, name, *extra):
    run = d / name
    assert main(["reconstruct", "--model", "simulated", "--frames", str(d / "s" / "frames"), "--variant", "none", "--chunk", "8",
                 "--overlap", "4", "--out", str(run), *extra]) == 0
    return run, json.loads((run / "summary.json").read_text())


def test_voxel_option_sets_the_fusion_grid(synth):
    run, summary = _reconstruct(synth, "v", "--voxel", "0.05")
    assert summary["voxel"] == 0.05
    pts = read_ply(run / "fused.ply")[0].astype(float)
    # one averaged point per occupied 0.05 voxel: no two fused points share a voxel
    assert len(np.unique(np.floor(pts / 0.05), axis=0)) == len(pts)
    assert _reconstruct(synth, "v-default")[1]["voxel"] != 0.05  # twin: without it the default is derived


def test_conf_quantile_option_sets_how_many_points_are_dropped(synth):
    run, keep_all = _reconstruct(synth, "q0", "--conf-quantile", "0")
    outputs, _, _ = load_run(run)
    assert keep_all["conf_quantile"] == 0
    assert keep_all["points_in"] == sum(int(o.valid().sum()) for o in outputs)
    _, half = _reconstruct(synth, "q5", "--conf-quantile", "0.5")
    assert 0.4 < half["points_in"] / keep_all["points_in"] < 0.6


@pytest.mark.parametrize("flag,value,msg", [("--conf-quantile", "1.5", "conf_quantile in [0, 1)"),
                                            ("--voxel", "-1", "positive voxel size")])
def test_bad_fusion_options_exit_2_with_the_reason(synth, capsys, flag, value, msg):
    assert main(["reconstruct", "--model", "simulated", "--frames", str(synth / "s" / "frames"), "--variant", "none", "--chunk", "8",
                 "--overlap", "4", "--out", str(synth / f"bad{flag}"), flag, value]) == 2
    assert msg in capsys.readouterr().err


def test_export_command_writes_glb_and_colmap(synth, capsys):
    pytest.importorskip("trimesh", reason="the GLB export needs trimesh (the export extra)")
    import trimesh

    run, _ = _reconstruct(synth, "e")
    out = synth / "exp"
    assert main(["export", str(run), "--glb", str(out / "run.glb"), "--colmap", str(out / "colmap")]) == 0
    scene = trimesh.load(out / "run.glb")
    assert len(scene.geometry["cloud"].vertices) == len(read_ply(run / "fused.ply")[0])
    assert sum(name.startswith("camera_") for name in scene.geometry) == 16
    assert len(list((out / "colmap" / "images").iterdir())) == 16
    assert main(["export", str(run), "--colmap", str(out / "colmap")]) == 2  # not over an existing model
    assert "--overwrite" in capsys.readouterr().err
    assert main(["export", str(run)]) == 2
