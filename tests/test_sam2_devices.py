"""SAM2's frames and restored memory on the right device (issue 35, defects 4 and 5), checked without a GPU.

A predictor whose parameters say ``cuda:1`` records what ``run_sam2`` asks of it; the restored memory is placed
on the ``meta`` device standing in for the rerun's accelerator.
"""

from __future__ import annotations

import types

import pytest
import torch

from maskattn.errors import MaskAttnError
from maskattn.segment import sam2


class Recorder:
    """Stops at init_state (its frame count disagrees) after recording how it was called."""

    def __init__(self, device):
        self.device, self.calls = torch.device(device), []

    def parameters(self):
        yield types.SimpleNamespace(device=self.device)

    def init_state(self, path, **kw):
        self.calls.append(kw)
        return {"num_frames": -1}


@pytest.mark.parametrize("device", ["cuda:1", "cpu"])
def test_the_video_stays_in_host_memory_on_every_device(device):
    predictor = Recorder(device)
    spec = types.SimpleNamespace(named=[], prompted=[object()])
    with pytest.raises(MaskAttnError, match="staged frames"):
        sam2.run_sam2(predictor, "frames", spec, 3, where=sam2.placement("cpu", "fp32"))
    assert predictor.calls == [{"offload_video_to_cpu": True}]


def _state(device):
    return {"obj_ids": [7], "device": torch.device(device), "output_dict_per_obj": {0: {"non_cond_frame_outputs": {}}}}


def test_restored_memory_goes_to_this_runs_device_not_the_saved_index():
    meta = {"obj_ids": [7], "nones": [],
            "devices": {"0/3/maskmem_features": "cuda:0", "0/3/obj_ptr": "cpu", "0/3/maskmem_pos_enc/0": "cuda:0"}}
    tensors = {k: torch.zeros(2) for k in meta["devices"]}
    state = _state("meta")  # SAM2's compute device of the rerun: meta stands in for its GPU
    sam2._restore_memory(state, meta, tensors)
    entry = state["output_dict_per_obj"][0]["non_cond_frame_outputs"][3]
    assert entry["maskmem_features"].device.type == "meta"
    assert entry["maskmem_pos_enc"][0].device.type == "meta"
    assert entry["obj_ptr"].device.type == "cpu"  # twin: what SAM2 kept on the host stays there
