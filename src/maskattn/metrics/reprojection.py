"""A picture of the fused map reprojected into chosen frames, next to the frame itself.

Numbers can miss what a picture shows: ghost trails of hands and moved objects in the fused map. For each
chosen frame this renders the fused cloud from that frame's stitched pose (nearest point per pixel,
z-buffered, in the points' own colours) beside the input frame; where the distance of every fused point
to the ground-truth static surface is known (``ghost``), a third column paints the points farther than τ
in red over the grey rendering.

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> from maskattn.geometry import look_at
    >>> K = np.array([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]])
    >>> pts = np.random.default_rng(0).uniform([-1, -1, 2], [1, 1, 3], size=(500, 3))
    >>> img = render_points(pts, np.full((500, 3), 200, np.uint8), K, look_at([0, 0, 0], [0, 0, 1]), (24, 32))
    >>> img.shape, bool(img.any())
    ((24, 32, 3), True)
"""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.geometry import project

__all__ = ["render_points", "plot_reprojection", "pick_frames", "chunk_of"]


def render_points(points, colors, K, cam2world, size, background=(0, 0, 0)):
    """(H, W, 3) uint8: the nearest point per pixel in its colour; pixels no point reaches keep ``background``."""
    H, W = size
    img = np.empty((H, W, 3), np.uint8)
    img[:] = background
    uv, z = project(np.asarray(points, float), K, cam2world)
    x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    ok = (z > 0) & np.isfinite(uv).all(1) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
    order = np.argsort(-z[ok])  # far first: the nearest point is written last and wins
    idx = (y[ok].astype(np.int64) * W + x[ok].astype(np.int64))[order]
    img.reshape(-1, 3)[idx] = np.asarray(colors)[ok][order]
    return img


def chunk_of(outputs, frame):
    """``(chunk output, index in it)`` of the first chunk holding ``frame`` (chunks in order, frames sorted)."""
    from maskattn.errors import MaskAttnError

    for o in outputs:
        k = int(np.searchsorted(o.frames, frame))
        if k < len(o.frames) and o.frames[k] == frame:
            return o, k
    raise MaskAttnError(f"frame {frame} in a chunk", got="none")  # pragma: no cover (frames come from the chunks)


def pick_frames(frames, n: int = 3):
    """``n`` stitched frames spread evenly over the sequence (first, …, last)."""
    frames = np.asarray(frames)
    return frames[np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))].tolist()


def plot_reprojection(path, points, colors, frames, cam2world_of, K_of, rgb_of, *, ghost=None, tau=None,
                      title: str = "", progress=None) -> None:
    """Write the picture: one row per frame in ``frames``; ``cam2world_of`` / ``K_of`` / ``rgb_of``: frame → its
    stitched pose, intrinsics and RGB (or None); ``ghost``: optional bool per point (farther than ``tau`` from
    the static ground truth); ``progress``: an optional wrapper (e.g. tqdm) around the rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = np.asarray(points, float)
    colors = np.full((len(points), 3), 180, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    cols = 3 if ghost is not None else 2
    fig, axes = plt.subplots(len(frames), cols, figsize=(3.2 * cols, 2.5 * len(frames)), squeeze=False)
    rows = list(zip(axes, frames))
    for row, f in (rows if progress is None else progress(rows)):
        K, pose, rgb = K_of(f), cam2world_of(f), rgb_of(f)
        size = rgb.shape[:2] if rgb is not None else (int(round(2 * K[1, 2])), int(round(2 * K[0, 2])))
        row[0].imshow(rgb if rgb is not None else np.zeros(size + (3,), np.uint8))
        row[0].set_title(f"frame {f}" + ("" if rgb is not None else " (no RGB stored)"), fontsize=8)
        row[1].imshow(render_points(points, colors, K, pose, size))
        row[1].set_title("fused map from this pose", fontsize=8)
        if ghost is not None:
            grey = np.full((len(points), 3), 150, np.uint8)
            grey[np.asarray(ghost, bool)] = (230, 30, 30)
            row[2].imshow(render_points(points, grey, K, pose, size, background=(255, 255, 255)))
            row[2].set_title(f"red: > {tau:g} from static truth ({100 * np.mean(ghost):.1f}% of points)", fontsize=8)
        for ax in row:
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
