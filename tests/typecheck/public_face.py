"""The public face as a dependent's type checker sees it (``make test-core``: ``mypy --strict`` against the installed
wheel, whose ``py.typed`` makes mypy read maskattn's annotations). Nothing here runs at import."""

from __future__ import annotations

import torch

import maskattn
from maskattn import MaskAttnError, MaskSession, TokenLayout, VerifyReport, mask_dynamic, verify
from maskattn.errors import LayoutError, MissingExtraError, UnmaskableAttentionError, WriteError
from maskattn.testing import TinyReconstructor


def use(model: torch.nn.Module, images: torch.Tensor, masks: torch.Tensor) -> tuple[str, float | None, bool]:
    session: MaskSession = mask_dynamic(model, masks, patch_size=14, backend="auto", skip=["head"], audit=True)
    with session:
        model(images)
    session.assert_covered()
    report: VerifyReport = verify(model, images, masks, seeds=2)
    exact: bool = report.exact
    return session.summary(), session.max_masked_weight(), exact


def errors() -> list[type[MaskAttnError]]:
    return [LayoutError, UnmaskableAttentionError, WriteError, MissingExtraError]


def standin() -> tuple[torch.nn.Module, str, type[TokenLayout]]:
    return TinyReconstructor(patch_size=14, dim=64), maskattn.__version__, TokenLayout
