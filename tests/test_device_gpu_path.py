"""``recon/device.py`` on a GPU, checked without one (issue 35, defect 7): the model moved once, bf16 asked of the
placement's own GPU, float64 outputs kept. ``torch.cuda`` is stood in for where a GPU would answer."""

from __future__ import annotations

import types

import pytest
import torch

from maskattn.errors import MaskAttnError
from maskattn.recon.device import Placement, to_host


class OnGpu0:
    """A model whose weights sit on cuda:0; records every move."""

    def __init__(self):
        self.moves = []

    def parameters(self):
        yield types.SimpleNamespace(device=torch.device("cuda", 0), dtype=torch.float32, is_floating_point=lambda: True)

    def to(self, device):
        self.moves.append(device)
        return self


@pytest.fixture
def gpus(monkeypatch):
    """Two GPUs: cuda:0 an Ampere (bf16), cuda:1 a Turing (no bf16); cuda:0 current."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)  # the current device's answer
    monkeypatch.setattr(torch.cuda, "get_device_capability",
                        lambda d=None: (7, 5) if torch.device(d if d is not None else "cuda").index == 1 else (8, 0))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i=None: f"gpu{i}")


@pytest.mark.parametrize("device", ["cuda", "cuda:0"])
def test_a_model_already_on_the_gpu_is_not_moved_again(gpus, device):
    model = OnGpu0()
    assert Placement(device, "fp32").prepare(model) is model
    assert model.moves == []


def test_twin_a_model_on_another_gpu_is_moved(gpus):
    model = OnGpu0()
    Placement("cuda:1", "fp32").prepare(model)
    assert model.moves == ["cuda:1"]


def test_bf16_is_asked_of_the_placements_gpu_not_the_current_one(gpus):
    with pytest.raises(MaskAttnError, match="--precision bf16 on cuda:1"):
        Placement("cuda:1", "bf16").check_here()
    Placement("cuda:0", "bf16").check_here()  # twin: the Ampere takes it
    Placement("cuda", "bf16").check_here()


def test_float64_outputs_stay_float64_narrow_ones_widen():
    x = torch.tensor([1 + 2 ** -40], dtype=torch.float64)
    out = to_host({"pose": x, "depth": torch.ones(2, dtype=torch.bfloat16), "conf": torch.ones(1, dtype=torch.float16)})
    assert out["pose"].dtype == torch.float64 and torch.equal(out["pose"], x)  # not cut to 1.0
    assert out["depth"].dtype == out["conf"].dtype == torch.float32
