"""The cameras of a run folder in the stitched frame: one per trajectory frame, with the intrinsics, image
size and colours of the chunk that first saw it (overlap frames keep the earlier chunk's pose, so they keep
its image too). Shared by the GLB, COLMAP and rerun exports.

Example::

    >>> import tempfile
    >>> from maskattn.testing import synthetic_sequence
    >>> from maskattn.recon.pipeline import run_pipeline
    >>> from maskattn.testing import SimulatedReconstructor
    >>> seq = synthetic_sequence(12, (16, 20), motion="walk")
    >>> d = tempfile.mkdtemp()
    >>> _ = run_pipeline(SimulatedReconstructor(seq, noise=0), seq.rgb, chunk=8, overlap=4, variant="none",
    ...                  out_dir=d, progress=False, plots=False)
    >>> cams = run_cameras(d)
    >>> len(cams.frames), cams.size, cams.K.shape
    (12, (16, 20), (12, 3, 3))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["RunCameras", "run_cameras", "frustum_corners"]


@dataclass
class RunCameras:
    """``frames`` (N,), ``cam2world`` (N, 4, 4) stitched OpenCV poses, ``K`` (N, 3, 3), ``size`` (H, W),
    ``chunk`` (N,) the chunk each camera's image comes from and ``row`` (N,) its row there, ``has_rgb``, and
    the run's ``outputs`` (lazy chunk handles) / ``sims`` / ``summary``.

    Per-pixel maps are read per camera — ``rgb(i)`` (H, W, 3) uint8 or None, ``depth(i)`` (H, W) the chunk's
    raw depth (chunk units), ``conf(i)`` — from one chunk held at a time (cameras in trajectory order read
    each chunk once), so a paper-length run never has every chunk in memory."""

    frames: np.ndarray
    cam2world: np.ndarray
    K: np.ndarray
    size: tuple
    chunk: np.ndarray
    row: np.ndarray
    has_rgb: bool
    outputs: list
    sims: list
    summary: dict

    def __post_init__(self):
        self._held: tuple[int, object] | None = None

    def _chunk(self, i: int):
        c = int(self.chunk[i])
        if self._held is None or self._held[0] != c:
            self._held = None  # the previous chunk goes before the next is read
            self._held = (c, self.outputs[c].load(colours=self.has_rgb))
        return self._held[1], int(self.row[i])

    def rgb(self, i: int):
        out, k = self._chunk(i)
        return None if out.rgb is None else out.rgb[k]

    def depth(self, i: int) -> np.ndarray:
        out, k = self._chunk(i)
        return out.depth[k]

    def conf(self, i: int) -> np.ndarray:
        out, k = self._chunk(i)
        return out.conf[k]


def run_cameras(run) -> RunCameras:
    """Read a run folder written by ``run_pipeline`` / ``maskattn reconstruct`` (chunk files stay on disk)."""
    from maskattn.recon.pipeline import load_run
    from maskattn.recon.runfiles import read_trajectory

    run = Path(run)
    outputs, sims, summary = load_run(run, lazy=True)
    frames, cam2world = read_trajectory(run, summary)  # the same run as the chunks: one summary for both
    from maskattn.recon.runfiles import check_trajectory

    check_trajectory(run, outputs, sims, frames, cam2world)  # the Sim(3)s are the trajectory's
    sizes = {tuple(o.size) for o in outputs}
    if len(sizes) != 1:
        raise MaskAttnError("every chunk at one image size", got=str(sorted(sizes)),
                            fix="reconstruct at one resolution")
    where = {}
    for c, o in enumerate(outputs):
        for i, f in enumerate(o.frames.tolist()):
            where.setdefault(f, (c, i))
    missing = [int(f) for f in frames if int(f) not in where]
    if missing:
        raise MaskAttnError("every trajectory frame in some chunk of the run", got=f"frames {missing[:5]} in none",
                            fix="reconstruct the run again; its chunks/ and trajectory do not match")
    src = [where[int(f)] for f in frames]
    has_rgb = all(_has_rgb(o) for o in outputs)
    return RunCameras(frames=np.asarray(frames), cam2world=np.asarray(cam2world),
                      K=np.stack([np.asarray(outputs[c].intrinsics[i]) for c, i in src]), size=next(iter(sizes)),
                      chunk=np.array([c for c, _ in src]), row=np.array([i for _, i in src]), has_rgb=has_rgb,
                      outputs=outputs, sims=sims, summary=summary)


def _has_rgb(handle) -> bool:
    """Whether a chunk's colours can be read: stored in its file, or its frames folder is at hand."""
    kind = handle.stored["rgb"]
    return kind == "stored" or (kind == "frames" and handle.frames_source is not None)


def frustum_corners(K: np.ndarray, cam2world: np.ndarray, size, depth: float) -> np.ndarray:
    """(5, 3): the camera centre and the four image corners (top-left, top-right, bottom-right, bottom-left)
    back-projected to z = ``depth`` in front of the camera, in world coordinates.

    >>> import numpy as np
    >>> c = frustum_corners(np.array([[10., 0, 10], [0, 10, 5], [0, 0, 1]]), np.eye(4), (10, 20), 2.0)
    >>> c[0].tolist(), c[1].tolist(), c[3].tolist()
    ([0.0, 0.0, 0.0], [-2.0, -1.0, 2.0], [2.0, 1.0, 2.0])
    """
    H, W = size
    uv = np.array([[0, 0, 1], [W, 0, 1], [W, H, 1], [0, H, 1]], float)
    rays = uv @ np.linalg.inv(K).T
    pts = rays / rays[:, 2:3] * depth
    world = pts @ cam2world[:3, :3].T + cam2world[:3, 3]
    return np.vstack([cam2world[:3, 3], world])
