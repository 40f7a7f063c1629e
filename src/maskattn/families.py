"""``maskattn.families`` under its earlier name: every name it had, from its new home in ``maskattn.models``
(``upstream``: ``build``, ``availability``, ``FAMILIES``; ``family``: ``Family`` and finding the code; one
file per family for each build). Patch the module that defines a name, not this alias."""

from maskattn.models.da3 import _build_da3  # noqa: F401
from maskattn.models.family import (  # noqa: F401
    Family,
    _ENV,
    _GITHUB,
    _IMAGENET_MEAN,
    _IMAGENET_STD,
    _PACKAGE,
    _checkout,
    _import,
    _not_importable,
    _on_path,
    _patched,
)
from maskattn.models.mapanything import (  # noqa: F401
    _DINOV2_ENV,
    _HUB_DIRS,
    _MAPANYTHING_OVERRIDES,
    _build_mapanything,
    _dinov2_checkout,
    _private_hub,
)
from maskattn.models.pi3 import _build_pi3  # noqa: F401
from maskattn.models.upstream import FAMILIES, _BUILDERS, _PROBE, availability, build  # noqa: F401
from maskattn.models.vggt import _build_vggt  # noqa: F401

__all__ = ["FAMILIES", "Family", "availability", "build"]
