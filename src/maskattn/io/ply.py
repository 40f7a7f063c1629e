"""PLY point clouds (binary little-endian, float32 xyz + optional uint8 rgb), written atomically, also in blocks."""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError

__all__ = ["write_ply", "write_ply_blocks", "read_ply"]


def write_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with float32 x y z and uint8 red green blue (readable by plyfile / Open3D)."""
    from plyfile import PlyData, PlyElement

    vertex = _vertices(points, colors)
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp))


def write_ply_blocks(path, blocks, colors: bool = True) -> int:
    """``write_ply`` of a cloud given piece by piece — ``blocks`` yields (points (m, 3), colours (m, 3) uint8
    or None) — holding one piece in memory: the very bytes ``write_ply`` writes for them concatenated.
    Returns how many points were written.

        >>> import numpy as np, tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.ply"
        >>> write_ply_blocks(p, [(np.zeros((2, 3)), np.zeros((2, 3), np.uint8)), (np.ones((1, 3)), np.ones((1, 3), np.uint8))])
        3
        >>> read_ply(p)[0].tolist()
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]
    """
    import shutil

    from plyfile import PlyData, PlyElement

    n = 0
    with atomic_path(path) as tmp:
        body = tmp.with_name(tmp.name + ".body")  # the header needs the count: the body waits beside it
        try:
            with open(body, "wb") as f:
                for pts, cols in blocks:
                    if (cols is not None) != colors:
                        raise MaskAttnError("colours in every block or in none, as colors= says",
                                            got=f"a block {'with' if cols is not None else 'without'} colours")
                    vertex = _vertices(pts, cols)
                    f.write(vertex.tobytes())
                    n += len(vertex)
            header = PlyData([PlyElement.describe(np.empty(n, _vertex_dtype(colors)), "vertex")]).header
            with open(tmp, "wb") as out, open(body, "rb") as f:
                out.write(header.encode("ascii") + b"\n")
                shutil.copyfileobj(f, out, 1 << 20)
        finally:
            body.unlink(missing_ok=True)
    return n


def _vertex_dtype(colored: bool):
    return [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if colored else [])


def _vertices(points, colors):
    """(N, 3) points and optional (N, 3) colours → the PLY's structured vertex array."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    vertex = np.empty(len(points), dtype=_vertex_dtype(colors is not None))
    vertex["x"], vertex["y"], vertex["z"] = points.T
    if colors is not None:
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        vertex["red"], vertex["green"], vertex["blue"] = colors.T
    return vertex


def read_ply(path):
    """(points (N, 3) float32, colours (N, 3) uint8 or None)."""
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    pts = np.stack([v["x"], v["y"], v["z"]], 1)
    cols = np.stack([v["red"], v["green"], v["blue"]], 1) if "red" in v.dtype.names else None
    return pts, cols
