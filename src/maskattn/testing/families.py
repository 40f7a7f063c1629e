"""``maskattn.families`` under its earlier name (``maskattn.testing.families``): the same names.

The small upstream builds live in ``maskattn.models`` (``upstream.build``, one file per family);
patch the module that defines a name, not this alias.
"""

from maskattn import families as _families
from maskattn.families import FAMILIES, Family, availability, build

globals().update({k: v for k, v in vars(_families).items() if not k.startswith("__")})
__all__ = ["FAMILIES", "Family", "availability", "build"]
