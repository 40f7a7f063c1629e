"""The paper's experiment on the learned model (``maskattn.models.experiment``): every number comes from the runs.

Tiny settings (a 12-frame kitchen clip at 24×32, an untrained small network saved like a trained one).
The static depth error is 0 for a noise-free chunk simulator and grows with its noise (twin); the table
changes when the weights do (twin), and the masked rows differ from the unmasked one.
"""

from __future__ import annotations

import numpy as np
import pytest

from maskattn.errors import MaskAttnError
from maskattn.models.checkpoint import save_learned
from maskattn.models.experiment import RUNS, format_table, main, run_experiment, run_name, static_depth_error
from maskattn.models.learned import LearnedConfig, LearnedReconstructor
from maskattn.recon.pipeline import run_pipeline
from maskattn.testing import SimulatedReconstructor, synthetic_sequence

TINY = LearnedConfig(dim=32, depth=2, num_heads=2, head_dim=16, head_layers=(0, 1))
SIZE = (24, 32)


def _weights(path, seed=0):
    model = LearnedReconstructor(TINY, seed=seed)
    save_learned(model, path, {"frames": 4, "size": list(SIZE), "seed": seed, "steps": 0})
    return path


@pytest.fixture(scope="module")
def seq():
    return synthetic_sequence(12, SIZE, seed=0, motion="walk")


@pytest.mark.parametrize("noise", [0.0, 0.5])
def test_static_depth_error_is_zero_for_true_depth_and_grows_with_noise(tmp_path, seq, noise):
    run_pipeline(SimulatedReconstructor(seq, noise=noise, seed=1), seq.rgb, chunk=6, overlap=3, variant="none",
                 out_dir=tmp_path / "r", progress=False, plots=False)
    err = static_depth_error(tmp_path / "r", seq.depth, seq.static)
    if noise == 0:
        assert err < 1e-5
    else:
        assert err > 1e-3  # twin: the simulator's depth noise shows


def test_static_depth_error_refuses_a_run_without_static_pixels(tmp_path, seq):
    run_pipeline(SimulatedReconstructor(seq, noise=0.0, seed=1), seq.rgb, chunk=6, overlap=3, variant="none",
                 out_dir=tmp_path / "r", progress=False, plots=False)
    with pytest.raises(MaskAttnError, match="static pixels"):
        static_depth_error(tmp_path / "r", seq.depth, np.zeros_like(seq.static))


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    a = run_experiment(d / "a", weights=_weights(d / "a.safetensors", 0), seeds=(0,), num_frames=12, progress=None)
    b = run_experiment(d / "b", weights=_weights(d / "b.safetensors", 1), seeds=(0,), num_frames=12,
                       methods=("dense",), runs=(("none", False),), progress=None)
    return d, a, b


def test_every_run_and_stitcher_is_a_row_with_its_run_folder(two_runs):
    d, a, _ = two_runs
    assert list(a) == [run_name(v, h, m) for v, h in RUNS for m in ("dense", "centers")]
    for name, row in a.items():
        assert (d / "a" / "runs" / f"{name}-seed0" / "metrics.json").is_file()
        assert row["clips"] == 1 and 0 <= row["ghost_rate"] <= 1 and row["abs_rel_static"] > 0
        assert 0 <= row["flagged"] <= 1
    table = format_table(a)
    assert len(table.splitlines()) == 2 + len(a) and "nan" not in table.lower()


def test_masking_changes_the_network_rows(two_runs):
    _, a, _ = two_runs
    none = a["none-dense"]["abs_rel_static"]
    assert a["blackout-dense"]["abs_rel_static"] != none
    assert a["dynamic-dense"]["abs_rel_static"] != none
    assert a["cumulative+heads-dense"]["abs_rel_static"] != a["cumulative-dense"]["abs_rel_static"]  # heads matter


def test_the_numbers_come_from_the_weights(two_runs):
    _, a, b = two_runs
    assert list(b) == ["none-dense"]
    # twin: other weights, other numbers (the table is not a constant of the code)
    assert a["none-dense"]["abs_rel_static"] != b["none-dense"]["abs_rel_static"]
    assert a["none-dense"]["ate_sim3"] != b["none-dense"]["ate_sim3"]


def test_unknown_runs_or_stitchers_are_refused_before_any_work(tmp_path):
    with pytest.raises(MaskAttnError, match="methods from"):
        run_experiment(tmp_path, seeds=(0,), methods=("icp",), progress=None)
    with pytest.raises(MaskAttnError, match="runs from"):
        run_experiment(tmp_path, seeds=(0,), runs=(("none", True),), progress=None)
    assert not (tmp_path / "runs").exists()


def test_command_writes_the_table_and_refuses_bad_weights(tmp_path, capsys):
    w = _weights(tmp_path / "w.safetensors")
    assert main(["--out", str(tmp_path / "o"), "--weights", str(w), "--seeds", "0", "--num-frames", "12",
                 "--stitch", "dense"]) == 0
    printed = capsys.readouterr().out
    table = (tmp_path / "o" / "table.md").read_text().strip()
    assert table.startswith("| variant |") and printed.strip().endswith(table)  # one progress line per run first
    assert len(printed.strip().splitlines()) == len(table.splitlines()) + 6
    (tmp_path / "bad.safetensors").write_bytes(b"not weights")
    assert main(["--out", str(tmp_path / "o2"), "--weights", str(tmp_path / "bad.safetensors"), "--seeds", "0"]) == 2
    assert "error:" in capsys.readouterr().err and not (tmp_path / "o2" / "table.md").exists()
