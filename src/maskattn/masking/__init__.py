"""How attention sees the mask: the context manager, token layouts, SDPA backends, model adapters."""

from maskattn.masking.adapters.mapanything import mapanything_masks
from maskattn.masking.layout import TokenLayout
from maskattn.masking.session import MaskSession, mask_dynamic

__all__ = ["mask_dynamic", "MaskSession", "TokenLayout", "mapanything_masks"]
