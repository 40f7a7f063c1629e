"""The twin of public_face.py: a wrong use mypy must report from maskattn's own annotations (an [arg-type] and an
[assignment] error, not an import-untyped one, which is what a missing py.typed gives)."""

from __future__ import annotations

import torch

from maskattn import mask_dynamic, verify


def misuse(model: torch.nn.Module, masks: torch.Tensor) -> None:
    mask_dynamic(model, masks, patch_size="14")  # patch_size is an int
    count: int = verify  # a function, not an int
    print(count)
