"""The fused static map: voxel fusion (``voxel``) and its sorted runs spilled to disk (``runs``)."""

from maskattn.recon.fusion.voxel import VoxelFusion, default_voxel

__all__ = ["VoxelFusion", "default_voxel"]
