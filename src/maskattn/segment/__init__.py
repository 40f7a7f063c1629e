"""In front of Module A: instance masks with persistent ids from SAM2 (points / boxes) or SAM3 (text).

``maskattn segment --frames DIR --prompts prompts.json --out masks/`` (or ``segment_video``) writes the
folder ``maskattn prior`` reads unchanged: ``instances/``, ``names.json``, ``onsets.json``, ``segment.json``.

Example::

    >>> from maskattn.segment import parse_prompts
    >>> parse_prompts({"objects": [{"text": "hand", "hand": True}]}).named[0].text
    'hand'
"""

from maskattn.extras import require

require("recon", "maskattn.segment")  # before any import that needs the extra: one message naming it

from maskattn.segment.output import write_segmentation
from maskattn.segment.prompts import PromptSpec, parse_prompts, read_prompts
from maskattn.segment.run import MODELS, segment_video

__all__ = ["segment_video", "parse_prompts", "read_prompts", "PromptSpec", "write_segmentation", "MODELS"]
