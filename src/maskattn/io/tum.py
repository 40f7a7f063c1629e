"""TUM trajectories (``timestamp tx ty tz qx qy qz qw`` per line), written atomically, read back checked.

Each of a run's formats has its own file in ``maskattn.io``: ``ply`` (the fused map), ``tum`` (this),
``posefile`` (the safetensors pose stack), ``jsonfile`` (summary / metrics JSON without NaN),
``chunkstore`` + ``chunkfile`` (per-chunk raw outputs, so a long run resumes), ``glb``, ``colmap``, ``rerun``.
All writers are atomic (temporary name, then rename): an interrupted run never leaves a half file.

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> from maskattn.geometry import look_at
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "traj.txt"
    >>> poses = np.stack([look_at([i, 0, 0], [i, 0, 1]) for i in range(3)])
    >>> write_tum(p, poses, [0.0, 0.1, 0.2])
    >>> np.allclose(read_tum(p)[1], poses)
    True
"""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError
from maskattn.geometry import check_poses, matrix_from_quat, quat_from_matrix

__all__ = ["write_tum", "read_tum"]


def write_tum(path, cam2world: np.ndarray, timestamps) -> None:
    """TUM trajectory text: one line per pose, ``timestamp tx ty tz qx qy qz qw``."""
    cam2world = check_poses(cam2world, "poses")
    timestamps = np.asarray(timestamps, float)
    if len(timestamps) != len(cam2world):
        raise MaskAttnError("one timestamp per pose", got=f"{len(timestamps)} for {len(cam2world)}")
    q = quat_from_matrix(cam2world[:, :3, :3])
    lines = [f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in (*p[:3, 3], *qq)) for ts, p, qq in zip(timestamps, cam2world, q)]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(["# timestamp tx ty tz qx qy qz qw"] + lines) + "\n")


def read_tum(path):
    """(timestamps (N,), cam2world (N, 4, 4)) from a TUM trajectory file."""
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except Exception as err:
        raise MaskAttnError("a readable TUM trajectory (timestamp tx ty tz qx qy qz qw)", got=f"{path}: {err}") from err
    if data.shape[1] != 8:
        raise MaskAttnError("8 columns per TUM line", got=f"{data.shape[1]} in {path}")
    T = np.tile(np.eye(4), (len(data), 1, 1))
    T[:, :3, 3] = data[:, 1:4]
    T[:, :3, :3] = matrix_from_quat(data[:, 4:8])
    return data[:, 0], T
