"""benchmarks/bench_gpu.py: refuses to measure without CUDA (status 2, README untouched); its table says so."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

PATH = Path(__file__).parents[1] / "benchmarks" / "bench_gpu.py"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(PATH.parent))
    spec = importlib.util.spec_from_file_location("bench_gpu", PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_without_cuda_it_says_so_and_measures_nothing(bench, capsys, monkeypatch, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("x\n")
    monkeypatch.setattr(bench, "README", readme)
    assert bench.main([]) == 2
    assert "needs a CUDA GPU" in capsys.readouterr().err and readme.read_text() == "x\n"
    assert bench.main(["--no-gpu"]) == 0  # twin: asked to, it writes the not-measured table
    assert "not measured: no GPU lent" in readme.read_text()


def test_the_readme_table_is_the_benchmarks_own(bench):
    text = (PATH.parent / "README.md").read_text()
    block = text.split(bench.START, 1)[1].split(bench.END, 1)[0].strip()
    assert block == bench.NOT_MEASURED or block.startswith(("NVIDIA", "Tesla")) or "| model | precision |" in block


# ---- issue 35 (defect 3, point 4): one failure-isolated script that never rewrites the package from a partial run
@pytest.fixture
def package_files(bench, monkeypatch, tmp_path):
    """The README and calibration.json the script may rewrite, as copies in tmp_path."""
    readme, calib = tmp_path / "README.md", tmp_path / "calibration.json"
    readme.write_text((PATH.parent / "README.md").read_text())
    calib.write_text(bench.CALIBRATION.read_text())
    monkeypatch.setattr(bench, "README", readme)
    monkeypatch.setattr(bench, "CALIBRATION", calib)
    monkeypatch.setattr(bench.write_calibration, "__defaults__", (calib,))
    return readme, calib, readme.read_text(), calib.read_text()


def _fake_gpu(bench, monkeypatch, fail=None):
    """A 'GPU' run whose steps return made-up rows at once (``fail``: the step that raises)."""
    monkeypatch.setattr(bench.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(bench.torch.cuda, "get_device_name", lambda *a: "NVIDIA Fake")
    row = {"model": "standin", "precision": "fp32", "S": 8, "f": 0.15, "backend": "bias", "unmasked_ms": 1.0,
           "ratio": 1.0, "peak_gb": 1.0, "extra_mem": 0.0, "ok": True}
    calls = [{"n_keys": n, "rows": 1, "f": 0.15, "backend": b, "ms": ms, "ok": True}
             for n, b, ms in [(100, "bias", 1), (100, "compact", 2), (9000, "bias", 9), (9000, "compact", 5)]]
    made = {"exactness": [], "syncs": [], "forward": [row], "chunk": [], "calls": calls, "flex": []}

    def steps(args, device):
        return [(n, (lambda: 1 / 0) if n == fail else (lambda rows=rows: rows)) for n, rows in made.items()]

    monkeypatch.setattr(bench, "steps", steps)


def test_quick_never_rewrites_calibration_or_readme(bench, package_files, monkeypatch, tmp_path):
    readme, calib, readme0, calib0 = package_files
    _fake_gpu(bench, monkeypatch)
    assert bench.main(["--quick", "--write-calibration", "--out", str(tmp_path / "r.json")]) == 0
    assert calib.read_text() == calib0 and readme.read_text() == readme0
    assert json.loads((tmp_path / "r.json").read_text())["complete"]  # the results are in the results file


def test_a_failing_step_is_isolated_and_blocks_the_rewrite(bench, package_files, monkeypatch, tmp_path):
    readme, calib, readme0, calib0 = package_files
    _fake_gpu(bench, monkeypatch, fail="forward")
    assert bench.main(["--write-calibration", "--out", str(tmp_path / "r.json")]) == 1
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["steps"]["forward"]["status"] == "error" and "ZeroDivisionError" in r["steps"]["forward"]["error"]
    assert all(r["steps"][n]["status"] == "ok" for n in ("exactness", "syncs", "chunk", "calls", "flex"))
    assert not r["complete"] and calib.read_text() == calib0 and readme.read_text() == readme0


def test_twin_a_complete_full_run_rewrites_both(bench, package_files, monkeypatch, tmp_path):
    readme, calib, readme0, calib0 = package_files
    _fake_gpu(bench, monkeypatch)
    assert bench.main(["--write-calibration", "--out", str(tmp_path / "r.json")]) == 0
    assert json.loads(calib.read_text())["cuda"]["calibrated"] is True
    assert "NVIDIA Fake" in readme.read_text()


def test_a_failing_backend_leaves_the_others_measured(bench):
    rows = []
    bench.isolated(rows, {"backend": "flex"}, lambda: 1 / 0)
    bench.isolated(rows, {"backend": "bias"}, lambda: {"ratio": 1.0})
    assert [r["ok"] for r in rows] == [False, True] and "ZeroDivisionError" in rows[0]["error"]


def test_the_dry_run_runs_every_step_on_the_cpu_and_writes_only_its_results(bench, package_files, monkeypatch, tmp_path):
    """The script's own check, where no GPU is: every step at toy sizes (forward timing cut to one backend, the
    stand-in's chunk left out, to keep this test short); nothing but the results file is written."""
    readme, calib, readme0, calib0 = package_files
    monkeypatch.setattr(bench, "BACKENDS", ("bias",))
    monkeypatch.setattr(bench, "chunk_rows", lambda *a, **k: [])
    out = tmp_path / "r.json"
    assert bench.main(["--dry-run", "--write-calibration", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["complete"] and r["machine"]["mode"].startswith("dry run")
    exact = r["steps"]["exactness"]["rows"]
    assert {(x["backend"], x["precision"]) for x in exact} >= {(b, p) for b in ("bias", "compact", "flex")
                                                              for p in ("fp32", "bf16")}
    assert all(x["static_bit_identical"] and x["max_masked_weight"] == 0.0 for x in exact if "static_bit_identical" in x)
    assert all(x["unmasked_static_changes"] for x in exact if x["backend"] == "none (twin)")  # the check can fail
    assert r["steps"]["flex"]["rows"][0]["policy"] == "dynamic=False"
    assert calib.read_text() == calib0 and readme.read_text() == readme0


def test_the_readme_says_not_measured_no_gpu(bench):
    text = (PATH.parent / "README.md").read_text()
    block = text.split(bench.START, 1)[1].split(bench.END, 1)[0]
    assert "not measured: no GPU" in block


def test_rows_past_the_budget_are_skipped_and_the_run_is_partial(bench, tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "_DEADLINE", [0.0])
    rows = []
    bench.isolated(rows, {"backend": "bias"}, lambda: pytest.fail("started past the deadline"))
    assert rows == [{"backend": "bias", "ok": False, "error": "skipped: the time budget was spent"}]
    r = bench.run_steps([("a", lambda: [{"ok": True}]), ("b", lambda: [])], tmp_path / "r.json", {}, budget_s=-1)
    assert r["steps"]["a"]["status"] == r["steps"]["b"]["status"] == "skipped" and not r["complete"]
