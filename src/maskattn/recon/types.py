"""What a reconstructor returns for one chunk, validated once so stitching and metrics can trust it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.geometry import check_poses

__all__ = ["ChunkOutput"]


@dataclass
class ChunkOutput:
    """One chunk's geometry, expressed in that chunk's own coordinate frame.

    ``frames`` (S,) original frame indices; ``depth`` (S, H, W) z-depth (inf / ≤ 0 = invalid);
    ``intrinsics`` (S, 3, 3); ``cam2world`` (S, 4, 4) OpenCV camera-to-chunk poses; ``points``
    (S, H, W, 3) per-pixel points in the chunk frame; ``conf`` (S, H, W) ≥ 0; ``rgb`` optional
    (S, H, W, 3) uint8 colours for the fused cloud.
    """

    frames: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    cam2world: np.ndarray
    points: np.ndarray
    conf: np.ndarray
    rgb: np.ndarray | None = None

    def __post_init__(self):
        self.frames = np.asarray(self.frames, dtype=np.int64)
        S = len(self.frames)
        if S == 0:
            raise MaskAttnError("a chunk with at least one frame", got="0 frames")
        if np.any(np.diff(self.frames) <= 0):
            raise MaskAttnError("chunk frame indices strictly increasing", got=str(self.frames[:8].tolist()))
        H, W = np.shape(self.depth)[-2:]
        expect = {"depth": (S, H, W), "intrinsics": (S, 3, 3), "cam2world": (S, 4, 4), "points": (S, H, W, 3),
                  "conf": (S, H, W)}
        if self.rgb is not None:
            expect["rgb"] = (S, H, W, 3)
        for name, shape in expect.items():
            value = getattr(self, name)
            if np.shape(value) != shape:
                raise MaskAttnError(f"{name} of shape {shape} for {S} frames of {H}×{W}", got=f"shape {np.shape(value)}",
                                    fix="give every per-frame output for every frame of the chunk")
        self.cam2world = check_poses(self.cam2world, "chunk cam2world poses")

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.depth.shape[-2:])

    def valid(self) -> np.ndarray:
        """(S, H, W) bool: finite positive depth."""
        return np.isfinite(self.depth) & (self.depth > 0)
