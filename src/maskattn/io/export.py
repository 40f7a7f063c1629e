"""Writing a run: PLY point cloud, TUM trajectory, safetensors pose stack, per-chunk raw outputs, summary JSON.

All writers are atomic (temporary name, then rename), so an interrupted run never leaves a half file;
per-chunk raw outputs let a long run resume where it stopped.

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

import json
from pathlib import Path

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError
from maskattn.geometry import check_poses, matrix_from_quat, quat_from_matrix
from maskattn.recon.types import ChunkOutput

__all__ = ["write_ply", "write_ply_blocks", "read_ply", "write_tum", "read_tum", "write_poses", "read_poses", "save_chunk", "load_chunk",
           "read_chunk_provenance", "write_json"]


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


_PROVENANCE = "maskattn.provenance"


def save_chunk(path, out: ChunkOutput, provenance: dict | None = None, images=None) -> None:
    """One chunk's raw outputs, compactly (``maskattn.io.chunkfile``: depth, camera, confidence; points
    rebuilt on load where they are depth's backprojection), so a long run can resume.

    ``provenance`` (``maskattn.recon.provenance.chunk_provenance``) is stored as JSON under the
    ``maskattn.provenance`` metadata key; ``read_chunk_provenance`` gives it back. ``images``: the chunk's
    input frames when they are files the loader can read again (colours equal to them are then not stored).
    """
    from maskattn.io.chunkfile import write_chunk

    write_chunk(path, out.load(), provenance, images)


def load_chunk(path, frames=None) -> ChunkOutput:
    """A chunk file (this format or the earlier one, which stored points) as a ``ChunkOutput``; ``frames``: the
    run's ``FrameSource``, for colours that were not stored (without it those chunks have none)."""
    from maskattn.io.chunkfile import ChunkHandle

    return ChunkHandle(path, frames).load()


def read_chunk_provenance(path) -> dict | None:
    """The provenance saved with a chunk file, or None when it has none (an older file)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
        return json.loads(meta[_PROVENANCE]) if _PROVENANCE in meta else None
    except Exception as err:
        raise MaskAttnError("a readable chunk file", got=f"{path}: {err}", fix="delete it to recompute that chunk") from err


def write_json(path, payload) -> None:
    """Strict JSON (``allow_nan=False``: readers that follow RFC 8259 accept it), written atomically.

    A NaN or ±inf anywhere becomes ``null``, and its path and what it was are recorded under the top-level
    ``"undefined"`` (kept beside reasons the payload already gives there), so no value vanishes silently.

    >>> import tempfile, pathlib, json
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.json"
    >>> write_json(p, {"a": float("nan"), "b": [1.0, float("inf")]})
    >>> json.loads(p.read_text())
    {'a': None, 'b': [1.0, None], 'undefined': {'a': 'not a number (nan)', 'b.1': 'not finite (inf)'}}
    """
    found: dict = {}
    clean = _strict(payload, "", found)
    if found:
        if not isinstance(clean, dict):
            clean = {"value": clean}
        given = clean.get("undefined") if isinstance(clean.get("undefined"), dict) else {}
        clean["undefined"] = {**found, **given}
    text = json.dumps(clean, indent=2, allow_nan=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _strict(x, path: str, found: dict):
    """A copy of ``x`` with only JSON types, non-finite floats replaced by None (recorded in ``found``)."""
    if isinstance(x, dict):
        return {str(k): _strict(v, f"{path}{k}.", found) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v, f"{path}{i}.", found) for i, v in enumerate(x)]
    if isinstance(x, np.ndarray):
        return _strict(x.tolist(), path, found)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        if not np.isfinite(v):
            found[path.rstrip(".")] = "not a number (nan)" if np.isnan(v) else f"not finite ({v})"
            return None
        return v
    if isinstance(x, Path):
        return str(x)
    if x is None or isinstance(x, (str, int)):
        return x
    raise TypeError(f"not JSON-serialisable: {type(x).__name__} at {path.rstrip('.') or 'top level'}")
