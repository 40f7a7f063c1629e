"""The checked readers of a run folder's files, shared by every command that reads a run (``eval``, ``view``,
``export``, ``compare``): a file one of them refuses, every other refuses with the same ``MaskAttnError``.

Each first refuses a folder that ``maskattn reconstruct`` is writing (``maskattn.recon.runlock``), then
reads its file in full and checks its shape: a missing, truncated or foreign file is an error naming the
file and the fix, never a traceback from the parser underneath.

    >>> import tempfile, pathlib
    >>> run = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (run / "summary.json").write_text("[1, 2]")
    >>> try:
    ...     read_summary(run)
    ... except MaskAttnError as err:
    ...     print(err.expected)
    the run's summary.json as a JSON object
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.recon.runlock import check_not_written

__all__ = ["read_json_object", "read_summary", "read_trajectory", "read_fused", "read_metrics", "RERUN"]

RERUN = "rerun `maskattn reconstruct` into this folder (it resumes from its chunks)"


def read_json_object(path, what: str, fix: str | None = None) -> dict:
    """The JSON object in ``path``; a missing file, broken JSON or another JSON type is a ``MaskAttnError``."""
    path = Path(path)
    if not path.is_file():
        raise MaskAttnError(f"{what} at {path}", got="a folder" if path.is_dir() else "no such file", fix=fix)
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise MaskAttnError(f"{what} as complete JSON", got=f"{path}: {err} (truncated or not JSON)", fix=fix) from err
    except OSError as err:
        raise MaskAttnError(f"{what} readable", got=f"{path}: {err}", fix=fix) from err
    if not isinstance(data, dict):
        raise MaskAttnError(f"{what} as a JSON object", got=f"{type(data).__name__} in {path}", fix=fix)
    return data


def _run_folder(run) -> Path:
    run = Path(run)
    if not run.is_dir():
        raise MaskAttnError("a run folder written by `maskattn reconstruct`",
                            got=f"{run} (not a folder{': a file' if run.exists() else ''})")
    check_not_written(run)
    return run


def _count(value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{value!r} is not a positive integer")
    return value


def read_summary(run) -> dict:
    """``run/summary.json``, checked: an object with positive integer ``num_frames`` and ``num_chunks`` and one
    stitch Sim(3) (``s``, ``R``, ``t``) per chunk."""
    run = _run_folder(run)
    path = run / "summary.json"
    s = read_json_object(path, "the run's summary.json", RERUN)
    try:
        n, c = _count(s["num_frames"]), _count(s["num_chunks"])
        sims = s["stitch"]["sims"]
        if not isinstance(sims, list) or len(sims) != c:
            raise ValueError(f"{len(sims) if isinstance(sims, list) else type(sims).__name__} Sim(3)s for {c} chunks")
        for sim in sims:
            if not float(sim["s"]) > 0 or np.asarray(sim["R"], float).shape != (3, 3) or np.asarray(sim["t"], float).shape != (3,):
                raise ValueError(f"a Sim(3) {str(sim)[:80]}")
        del n
    except (KeyError, TypeError, ValueError) as err:
        raise MaskAttnError("summary.json with num_frames, num_chunks and one stitch Sim(3) per chunk",
                            got=f"{err!r} in {path}", fix=RERUN) from err
    return s


def read_trajectory(run):
    """``(frames (N,) int, cam2world (N, 4, 4) float)`` from ``run/trajectory.safetensors``, checked."""
    from maskattn.io.posefile import read_poses

    run = _run_folder(run)
    path = run / "trajectory.safetensors"
    try:
        frames, cam = read_poses(path)
        frames, cam = np.asarray(frames), np.asarray(cam, float)
        if frames.ndim != 1 or cam.shape != (len(frames), 4, 4) or len(frames) == 0:
            raise ValueError(f"cam2world {cam.shape} for frames {frames.shape}")
        if not np.issubdtype(frames.dtype, np.integer) or not np.isfinite(cam).all():
            raise ValueError(f"frames of {frames.dtype}, or poses that are not finite")
    except MaskAttnError:
        raise
    except Exception as err:  # safetensors raises its own error types on a truncated file
        raise MaskAttnError("a readable trajectory.safetensors (cam2world, frames)", got=f"{path}: {err}",
                            fix=RERUN) from err
    return frames, cam


def read_fused(run):
    """``(points (N, 3) float32, colours (N, 3) uint8 or None)`` from ``run/fused.ply``, checked."""
    from maskattn.io.ply import read_ply

    run = _run_folder(run)
    path = run / "fused.ply"
    try:
        pts, cols = read_ply(path)
        if not np.isfinite(pts).all():
            raise ValueError("points that are not finite")
    except Exception as err:  # plyfile raises many types on a truncated or foreign file
        raise MaskAttnError("a readable fused.ply", got=f"{path}: {type(err).__name__}: {err}", fix=RERUN) from err
    return pts, cols


_TABLES = ("table2", "table3")


def read_metrics(run) -> dict:
    """``run/metrics.json`` as ``maskattn eval`` writes it: an object with its tables (``table2``, ``table3``)."""
    run = _run_folder(run)
    fix = f"run `maskattn eval {run}` (again)"
    m = read_json_object(run / "metrics.json", f"the metrics of run {run} (metrics.json from `maskattn eval`)", fix)
    missing = [k for k in _TABLES if not isinstance(m.get(k), dict)]
    if not missing:
        missing = [f"table3.{k}" for k, v in m["table3"].items() if not isinstance(v, dict)]
        missing += [] if "static_from" in m["table2"] else ["table2.static_from"]
        missing += [] if isinstance(m.get("fused_map", {}), dict) and "tau" in m.get("fused_map", {"tau": 0}) else ["fused_map.tau"]
    if missing:
        raise MaskAttnError(f"metrics.json from `maskattn eval` with {', '.join(_TABLES)}",
                            got=f"{run / 'metrics.json'} without (a valid) {', '.join(missing)} (keys: {sorted(m)[:8]})",
                            fix=fix)
    return m
