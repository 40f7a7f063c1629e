"""The pose stack of a run (safetensors: frame indices and cam2world), written atomically."""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path

__all__ = ["write_poses", "read_poses"]


def write_poses(path, cam2world: np.ndarray, frames) -> None:
    """The trajectory as a safetensors stack: ``cam2world`` (N, 4, 4) float64 and ``frames`` (N,) int64."""
    from safetensors.numpy import save_file

    with atomic_path(path) as tmp:
        save_file({"cam2world": np.ascontiguousarray(cam2world, np.float64),
                   "frames": np.ascontiguousarray(frames, np.int64)}, str(tmp))


def read_poses(path):
    from safetensors.numpy import load_file

    d = load_file(str(path))
    return d["frames"], d["cam2world"]
