"""backend="auto" chooses per device from the package's calibration table; the CPU's rule is today's,
flex is never its choice on the CPU, a malformed table is refused, and bench_gpu.py rewrites only CUDA's entry."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.masking import backends, calibration

BENCH = Path(__file__).parents[1] / "benchmarks" / "bench_gpu.py"


@given(st.integers(1, 200_000), st.floats(0, 1))
def test_the_cpu_rule_is_unchanged_and_never_flex(n, f):
    want = "compact" if (n >= 2048 and f >= 0.10) else "bias"  # the rule benchmarks/README.md measured
    assert backends.choose("auto", n, f, model_mask=False, device_type="cpu") == want
    assert backends.choose("auto", n, f, model_mask=False) == want  # the default device is the CPU
    assert backends.choose("auto", n, f, model_mask=True, device_type="cuda") == "bias"


def test_a_table_that_names_flex_is_followed(monkeypatch):
    """Twin of the one above: the choice comes from the table, so a table with a flex rule gives flex."""
    table = json.loads(calibration.PATH.read_text())
    table["cpu"]["rules"] = [{"backend": "flex", "min_keys": 100, "min_fraction": 0.0}]
    monkeypatch.setattr(calibration, "table", lambda: calibration.check(table))
    assert backends.choose("auto", 4096, 0.2, model_mask=False) == "flex"
    assert backends.choose("auto", 4096, 0.2, model_mask=False, device_type="mps") == "flex"  # no entry: the CPU's


def test_the_cuda_entry_says_whether_it_was_measured():
    e = calibration.entry("cuda")
    assert e["calibrated"] or "not measured" in e["source"]


@pytest.mark.parametrize("bad", [
    [],
    {"cuda": {}},
    {"cpu": {"calibrated": True, "rules": [{"backend": "fast", "min_keys": 1, "min_fraction": 0}], "otherwise": "bias"}},
    {"cpu": {"calibrated": "yes", "rules": [], "otherwise": "bias"}},
    {"cpu": {"calibrated": True, "rules": [], "otherwise": "compacted"}},
])
def test_a_malformed_table_is_refused(bad):
    with pytest.raises(MaskAttnError, match="calibration.json"):
        calibration.check(bad)
    calibration.check(json.loads(calibration.PATH.read_text()))  # twin: the package's own passes


def test_bench_gpu_rewrites_only_the_cuda_entry(tmp_path):
    sys.path.insert(0, str(BENCH.parent))
    spec = importlib.util.spec_from_file_location("bench_gpu_cal", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    path = tmp_path / "calibration.json"
    path.write_text(calibration.PATH.read_text())
    calls = [{"n_keys": n, "f": f, "backend": b, "ms": ms} for n, f, b, ms in [
        (1036, 0.15, "bias", 1.0), (1036, 0.15, "compact", 1.4), (1036, 0.15, "flex", 1.2),
        (8288, 0.15, "bias", 5.0), (8288, 0.15, "compact", 4.0), (8288, 0.15, "flex", 3.0),
        (33152, 0.15, "bias", 40.0), (33152, 0.15, "compact", 30.0), (33152, 0.15, "flex", 20.0)]]
    entry = bench.write_calibration(calls, {"gpu": "Test GPU", "torch": "x", "date": "today"}, path)
    table = json.loads(path.read_text())
    assert table["cpu"] == json.loads(calibration.PATH.read_text())["cpu"]
    assert table["cuda"] == entry and entry["calibrated"] is True and "Test GPU" in entry["source"]
    assert entry["rules"] == [{"backend": "flex", "min_keys": 8288, "min_fraction": 0.15}]
