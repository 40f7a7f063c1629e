"""Which fused points are ghosts: the per-point flags ``maskattn eval --synthetic`` keeps beside metrics.json.

The ghost rate is a share of fused points; a picture of *which* points are ghosts needs the flag of each, and
recomputing them needs the ground truth again. ``eval --synthetic`` therefore writes ``ghosts.npy`` (bool,
one per point of fused.ply: farther than τ from the static truth) and records it in metrics.json under
``ghosts`` (file, SHA-256, point count, τ). ``read_ghosts`` gives them back only when they belong to that
metrics.json and that fused map; ``maskattn compare`` paints them red (``maskattn.metrics.side_by_side``).

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> run = pathlib.Path(tempfile.mkdtemp())
    >>> m = {"ghosts": write_ghosts(run, np.array([True, False, False]), tau=0.05)}
    >>> read_ghosts(run, m, num_points=3).tolist()
    [True, False, False]
    >>> read_ghosts(run, {}, num_points=3) is None   # not evaluated with --synthetic
    True
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError

__all__ = ["GHOSTS_FILE", "write_ghosts", "read_ghosts"]

GHOSTS_FILE = "ghosts.npy"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_ghosts(run, ghost, tau: float) -> dict:
    """Write ``run/ghosts.npy`` atomically; the record metrics.json keeps under ``ghosts``."""
    path = Path(run) / GHOSTS_FILE
    ghost = np.ascontiguousarray(np.asarray(ghost, bool))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, ghost, allow_pickle=False)
    return {"file": GHOSTS_FILE, "sha256": _sha256(path), "points": int(len(ghost)), "tau": float(tau)}


def read_ghosts(run, metrics: dict, num_points: int):
    """The ghost flags of ``run``'s fused map (bool (num_points,)), or None when its metrics have none (not
    evaluated with ``--synthetic``); flags that are not the ones its metrics.json recorded are refused."""
    rec = metrics.get("ghosts")
    if not rec:
        return None
    path = Path(run) / GHOSTS_FILE
    fix = f"rerun `maskattn eval {run} --synthetic <synth folder>`"
    if not path.is_file():
        raise MaskAttnError(f"the ghost flags metrics.json records ({path})", got="no such file", fix=fix)
    if _sha256(path) != rec.get("sha256"):
        raise MaskAttnError(f"{path} as `maskattn eval` wrote it beside metrics.json", got="a file with another digest "
                            "(written by another eval, or edited)", fix=fix)
    ghost = np.load(path, allow_pickle=False)
    if ghost.dtype != bool or ghost.shape != (num_points,) or rec.get("points") != num_points:
        raise MaskAttnError(f"one ghost flag per point of the fused map ({num_points})",
                            got=f"{ghost.dtype} {ghost.shape} in {path}", fix=fix)
    return ghost
