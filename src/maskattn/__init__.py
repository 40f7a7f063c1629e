"""maskattn — mask dynamic image tokens out of every attention call of a multi-view reconstructor.

Hands and manipulated objects leak into a static 3D map because every frame's tokens attend to
them. ``mask_dynamic`` gives the keys of dynamic patch tokens a −inf logit in every self- and
cross-attention call of an unmodified model, so their attention weight is exactly zero, and
restores the model when the block ends.

Example::

    >>> import torch
    >>> from maskattn import mask_dynamic
    >>> from maskattn.testing import TinyReconstructor
    >>> model = TinyReconstructor()
    >>> images = torch.rand(1, 4, 3, 56, 56)
    >>> masks = torch.zeros(1, 4, 56, 56, dtype=torch.bool); masks[:, :, :14, :14] = True
    >>> with mask_dynamic(model, masks, audit=True) as session:
    ...     out = model(images)
    >>> session.max_masked_weight()                     # the largest attention weight on a masked key
    0.0

The other doors: ``maskattn.tokens`` (pixels → token grid), ``maskattn.prior`` (the dynamic
prior D_t), ``maskattn.recon`` (chunks, Sim(3) stitching, fusion), ``maskattn.metrics`` and
``maskattn.testing`` (the stand-in model and the synthetic sequence).
"""

from typing import TYPE_CHECKING

from maskattn.errors import MaskAttnError

if TYPE_CHECKING:  # what a type checker reads for the lazy names below (a module __getattr__ would make them Any)
    from maskattn.masking import MaskSession, TokenLayout, mask_dynamic
    from maskattn.verification import VerifyReport, verify

__all__ = ["mask_dynamic", "verify", "MaskAttnError", "MaskSession", "TokenLayout", "VerifyReport"]
__version__ = "0.2.0"  # the one source of the version: pyproject.toml reads it (tool.setuptools.dynamic)

_LAZY = {"mask_dynamic": "masking", "MaskSession": "masking", "TokenLayout": "masking",
         "verify": "verification", "VerifyReport": "verification"}


def __getattr__(name):
    # torch is imported on first use, not with the package: `maskattn --help` and the I/O helpers stay fast
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f"maskattn.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'maskattn' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
