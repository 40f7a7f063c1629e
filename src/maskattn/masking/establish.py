"""The one word a site's role uses for attention over tokens that hold no image patch.

Where the image-patch tokens sit among a call's keys is no longer established here from the call's shape: every
call of a site without a declared layout reads its keys' own origins (``maskattn.masking.origins``), and passes
through only when they prove that no key derives from an image patch.
"""

from __future__ import annotations

PASS = "pass"  # a site's role (and an adapter's word) for attention over tokens that hold no patch (VGGT's camera trunk)
