"""benchmarks/bench_gpu.py: refuses to measure without CUDA (status 2, README untouched); its table says so."""

from __future__ import annotations

import importlib.util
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
