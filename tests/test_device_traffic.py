"""No host syncs or uploads per forward on an accelerator (issue 35, defect 7), probed on the CPU.

The ``meta`` device stands in for the GPU (``tests/device_probe.py``): a read-back there is recorded (and raises),
a copy between devices and a host tensor mixed into a device op are recorded. Each case has its twin showing the
probe sees the traffic the fix removed.
"""

from __future__ import annotations

import types

import pytest
import torch

from maskattn.masking import backends, heads, keymask, provenance
from maskattn.testing import TinyReconstructor
from tests.device_probe import DeviceTraffic


def test_the_standins_position_encodings_are_built_on_the_device():
    model = TinyReconstructor().eval().to("meta")
    with torch.no_grad(), DeviceTraffic() as probe:
        out = model(torch.empty(1, 3, 3, 56, 56, device="meta"))
    assert out["depth"].device.type == "meta"
    assert probe.total() == 0, (probe.syncs, probe.copies, probe.mixed)


def test_twin_the_probe_sees_a_host_tensor_uploaded():
    with DeviceTraffic() as probe:
        torch.empty(3, device="meta") + torch.arange(3.0).to("meta")
        torch.empty(3, 3, device="meta")[torch.arange(2)]
    assert probe.copies == ["_to_copy"] and probe.mixed == ["index"]


def _host_mask(rows=3, n=20):
    km = torch.zeros(rows, n, dtype=torch.bool)
    km[0, :3] = True
    km[rows - 1, 5:7] = True
    return km


@pytest.mark.parametrize("rows", [1, 3])
def test_the_compact_plan_is_made_on_the_host_and_uploaded_once(rows):
    entry = keymask.build("frame", _host_mask(rows), "meta", where="attn", policy="unmask", seen_warnings=[])
    with DeviceTraffic() as probe:
        plan = entry.compact()
    assert probe.syncs == [] and probe.mixed == []
    assert all(t.device.type == "meta" for t in plan[1:] if t is not None)
    assert len(probe.copies) == (1 if rows == 1 else 2)  # the indices (and the padding mask), once per key mask
    assert entry.compact() is plan  # made once, then reused


def test_twin_a_device_mask_needs_its_counts_read_back():
    with DeviceTraffic() as probe, pytest.raises((NotImplementedError, RuntimeError)):
        backends.compact_plan(_host_mask().to("meta"))  # meta has nothing to read back: the read raises
    assert probe.copies  # the one read-back of the counts


def test_compact_plan_on_the_host_is_what_it_was():
    """The plan made on the host equals the one made on the mask's own device (here both the CPU)."""
    km = _host_mask()
    a, b = backends.compact_plan(km), backends.compact_plan(km, "cpu")
    assert a[0] == b[0] == "rows" and torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])


def test_a_heads_frame_indices_are_made_on_the_masks_device():
    B, S, h, w, C = 1, 2, 2, 2, 4
    tokens = torch.zeros(B, S, h * w, dtype=torch.bool, device="meta")
    session = types.SimpleNamespace(tokens=tokens, tokens_on=lambda device, input_order=False: tokens)
    span = provenance.Span(1, 0, 0, 1, h, w, "current", ("bs", "c"), None, None)
    t = torch.empty(B * S, h * w, C, device="meta")
    with DeviceTraffic() as probe:
        out = heads._replace(session, "head", "input 0", t, span)
    assert out.shape == t.shape and probe.total() == 0, (probe.syncs, probe.copies, probe.mixed)
