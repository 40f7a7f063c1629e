"""``verify`` compares like with like (issue 26): its perturbed copies keep every property of the inputs but the
masked pixels — strides, alignment — and a model that is not bit-reproducible with itself is
reported as not deterministic, never as "moved".

The models here depend on layout or on a call counter by construction (not by the luck of a CPU's kernels), so
each twin fails on every machine: the old contiguous perturbation is reported moved; the counter is caught.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from maskattn import verify
from maskattn.errors import MaskAttnError
from maskattn.testing import TinyReconstructor
from maskattn import verification

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

P = 4


class LayoutSensitive(nn.Module):
    """The stand-in, with a pose that moves by 1e-3 when its images are not contiguous — what a kernel whose
    rounding depends on the memory layout does, made deterministic."""

    def __init__(self):
        super().__init__()
        self.inner = TinyReconstructor(patch_size=P, dim=16, heads=2, seed=0)

    def forward(self, images):
        out = self.inner(images)
        return {**out, "pose": out["pose"] + (0.0 if images.is_contiguous() else 1e-3)}


class Jitter(nn.Module):
    def __init__(self, on=True):
        super().__init__()
        self.calls, self.on = 0, on

    def forward(self, x):
        self.calls += 1
        return x + (1e-6 * self.calls if self.on else 0.0)


class Unrepeatable(nn.Module):
    """The stand-in whose pose passes through a module that adds a little more on every call."""

    def __init__(self, on=True):
        super().__init__()
        self.inner = TinyReconstructor(patch_size=P, dim=16, heads=2, seed=0)
        self.jitter = Jitter(on)

    def forward(self, images):
        out = self.inner(images)
        return {**out, "pose": self.jitter(out["pose"])}


def _masks(S, H, W):
    m = torch.zeros(1, S, H, W, dtype=torch.bool)
    m[:, 0, :P, :P] = True
    return m


def _channels_last(images):
    """(B, S, 3, H, W) with channels-last strides per frame, as a permuted HWC decode gives."""
    return images.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


def test_a_channels_last_input_is_certified_exact():
    images = _channels_last(torch.rand(1, 2, 3, 4 * P, 4 * P))
    assert not images.is_contiguous()
    report = verify(LayoutSensitive(), images, _masks(2, 4 * P, 4 * P), seeds=1)
    assert report.exact and report.deterministic, str(report)


def test_twin_the_old_contiguous_perturbation_reports_it_moved(monkeypatch):
    monkeypatch.setattr(verification, "laid_out_like", lambda x, values: values.contiguous())
    images = _channels_last(torch.rand(1, 2, 3, 4 * P, 4 * P))
    report = verify(LayoutSensitive(), images, _masks(2, 4 * P, 4 * P), seeds=1)
    assert not report.exact and "pose" in report.not_exact()


@given(st.sampled_from(["contiguous", "channels_last", "sliced", "offset"]), st.integers(0, 2**31 - 1))
def test_laid_out_like_keeps_layout_and_takes_the_values(kind, seed):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(2, 3, 9, 10, generator=g)
    x = {"contiguous": base, "channels_last": base.contiguous(memory_format=torch.channels_last),
         "sliced": base[:, :, ::2, 1:], "offset": torch.rand(1000, generator=g)[7:7 + 540].view(2, 3, 9, 10)}[kind]
    values = torch.rand(x.shape, generator=g)
    y = verification.laid_out_like(x, values)
    assert y.stride() == x.stride() and y.data_ptr() % 64 == x.data_ptr() % 64 and y.dtype == x.dtype
    assert torch.equal(y, values)


def test_laid_out_like_refuses_frames_that_share_memory():
    x = torch.rand(1, 1, 3, 8, 8).expand(1, 4, 3, 8, 8)
    with pytest.raises(MaskAttnError, match="share memory"):
        verification.laid_out_like(x, torch.rand(1, 4, 3, 8, 8))


def test_a_model_not_reproducible_with_itself_is_reported_so_not_as_moved():
    images = torch.rand(1, 2, 3, 4 * P, 4 * P)
    report = verify(Unrepeatable(), images, _masks(2, 4 * P, 4 * P), seeds=1)
    assert not report.deterministic and not report.exact
    assert report.nondeterministic_at == "jitter (call 1)"
    assert str(report).startswith("NOT DETERMINISTIC on this machine") and "jitter" in str(report)


def test_twin_the_same_model_without_its_counter_is_deterministic_and_exact():
    images = torch.rand(1, 2, 3, 4 * P, 4 * P)
    report = verify(Unrepeatable(on=False), images, _masks(2, 4 * P, 4 * P), seeds=1)
    assert report.deterministic and report.nondeterministic_at is None and report.exact, str(report)


def test_the_ci_layout_reaches_the_models_and_survives_perturbation():
    """What `make test`'s second pass relies on: with MASKATTN_TEST_LAYOUT=channels_last, as_test_layout makes
    images channels-last per frame and perturb keeps them so (in the default pass both stay contiguous)."""
    from tests.conftest import LAYOUT, as_test_layout, perturb

    images = as_test_layout(torch.rand(1, 2, 3, 8, 8))
    masks = _masks(2, 8, 8)
    other = perturb(images, masks, 0)
    assert images.is_contiguous() == (LAYOUT == "contiguous") and other.stride() == images.stride()
    assert not torch.equal(other, images) and torch.equal(other[~masks.unsqueeze(2).expand_as(other)],
                                                          images[~masks.unsqueeze(2).expand_as(images)])


def test_a_function_instead_of_a_module_is_a_maskattn_error():
    """Issue 39, point 5: ``verify`` given a function (not a module) says so, never an AttributeError; the twin
    is every test above, which pass the module and run it through ``call=``."""
    import torch

    from maskattn import verify
    from maskattn.errors import MaskAttnError
    from maskattn.testing import TinyReconstructor

    model = TinyReconstructor(seed=0)
    images = torch.rand(1, 2, 3, 28, 28)
    masks = torch.zeros(1, 2, 28, 28, dtype=torch.bool)
    with pytest.raises(MaskAttnError, match="torch.nn.Module.*function") as err:
        verify(lambda x: model(x), images, masks)
    assert "call=" in err.value.fix
