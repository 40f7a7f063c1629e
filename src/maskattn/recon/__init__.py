"""Module B: chunks, reconstructors, Sim(3) stitching (centres, dense, pose graph), the fused static map.

Example::

    >>> from maskattn.recon import plan_chunks
    >>> len(plan_chunks(713, 180, 90))
    7
"""

from maskattn.extras import require

require("recon", "maskattn.recon")  # before any import that needs the extra: one message naming it

from maskattn.recon.plan.chunks import overlap_frames, plan_chunks
from maskattn.recon.stitching.sim3 import apply_sim3, apply_to_poses, umeyama
from maskattn.recon.stitching.sequential import METHODS, StitchResult, Transition
from maskattn.recon.stitching.dispatch import stitch
from maskattn.recon.types import ChunkOutput

__all__ = ["ChunkOutput", "plan_chunks", "overlap_frames", "umeyama", "apply_sim3", "apply_to_poses", "stitch",
           "StitchResult", "Transition", "METHODS"]
