"""A probe for what a forward costs the host on an accelerator, run on the CPU (issue 35, defect 7).

Put the tensors of interest on the ``meta`` device (it stands in for the GPU: no values, so nothing can be read
back) and run under ``DeviceTraffic``: it records every op that would be a host sync (``_local_scalar_dense`` — what
``int()``, ``bool()`` and ``.item()`` call —, ``nonzero``) on a non-CPU tensor, every copy between devices, and every
op that mixes a host tensor of one element or more with a device tensor (an implicit upload: a CPU index tensor into
a device mask).
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

SYNCS = {"_local_scalar_dense", "item", "nonzero", "is_nonzero", "equal"}


class DeviceTraffic(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.syncs, self.copies, self.mixed = [], [], []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        tensors = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)]
        devices = {t.device.type for t in tensors}
        if name in SYNCS and devices - {"cpu"}:
            self.syncs.append(name)  # before the call: on ``meta`` it raises, as it is a value read back
        out = func(*args, **kwargs)
        if name in ("_to_copy", "copy_", "to"):
            outs = [o for o in tree_flatten(out)[0] if isinstance(o, torch.Tensor)]
            if any(o.device.type not in devices for o in outs) or len(devices) > 1:
                self.copies.append(name)
        elif len(devices) > 1 and any(t.device.type == "cpu" and t.dim() > 0 for t in tensors):
            self.mixed.append(name)
        return out

    def total(self) -> int:
        return len(self.syncs) + len(self.copies) + len(self.mixed)
