"""Module B: chunks, reconstructors, Sim(3) stitching (centres, dense, pose graph), the fused static map."""

from maskattn.recon.types import ChunkOutput

__all__ = ["ChunkOutput"]
