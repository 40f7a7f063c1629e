"""Strict JSON (RFC 8259: no NaN), every non-finite value recorded under ``undefined``, written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from maskattn.atomic import atomic_path

__all__ = ["write_json"]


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
