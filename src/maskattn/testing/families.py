"""``maskattn.families`` under its earlier name: every name of that module, re-exported.

The small random-weight builds of the real families and the upstream-checkout helpers moved out of
``testing`` because ``maskattn.recon`` (``--random-init`` reconstructors) uses them and ``recon`` never
imports ``testing`` (issue 15). Patch ``maskattn.families`` itself, not this alias.
"""

from maskattn import families as _families
from maskattn.families import FAMILIES, Family, availability, build

globals().update({k: v for k, v in vars(_families).items() if not k.startswith("__")})  # the private helpers too
__all__ = ["FAMILIES", "Family", "availability", "build"]
