"""The table ``backend="auto"`` chooses from, per device type: ``calibration.json`` beside this file.

Each device type has ordered rules ``{"backend", "min_keys", "min_fraction"}`` and an ``otherwise``;
a call takes the first rule whose thresholds it reaches. ``calibrated`` says whether the entry was
measured on that device (the CPU's by ``benchmarks/bench_attention.py``) or is a documented default
(CUDA until ``benchmarks/bench_gpu.py`` runs on a GPU and rewrites it). A device type without an
entry (``mps``, ``xpu``) uses the CPU's.

Example::

    >>> pick("cpu", n_keys=4096, masked_fraction=0.2), pick("cpu", n_keys=261, masked_fraction=0.5)
    ('compact', 'bias')
    >>> entry("cuda")["calibrated"] in (True, False)
    True
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from maskattn.errors import MaskAttnError

PATH = Path(__file__).with_name("calibration.json")
CHOICES = ("bias", "compact", "flex")


def check(table: dict) -> dict:
    """``table`` if every entry is well formed, else ``MaskAttnError`` naming the entry."""
    if not isinstance(table, dict) or not isinstance(table.get("cpu"), dict):
        raise MaskAttnError(f"{PATH.name}: a JSON object with a 'cpu' entry", got=type(table).__name__,
                            fix="restore the file from the package (or rerun benchmarks/bench_gpu.py)")
    for device, e in table.items():
        if device == "about":
            continue
        rules = e.get("rules") if isinstance(e, dict) else None
        ok = (isinstance(rules, list) and e.get("otherwise") in CHOICES and isinstance(e.get("calibrated"), bool)
              and all(isinstance(r, dict) and r.get("backend") in CHOICES and isinstance(r.get("min_keys"), int)
                      and isinstance(r.get("min_fraction"), (int, float)) for r in rules))
        if not ok:
            raise MaskAttnError(f"{PATH.name}: entry {device!r} with calibrated (bool), rules "
                                f"[{{backend in {CHOICES}, min_keys (int), min_fraction}}] and otherwise",
                                got=json.dumps(e)[:200], fix="restore the file from the package (or rerun benchmarks/bench_gpu.py)")
    return table


@lru_cache(maxsize=1)
def table() -> dict:
    """The package's table, read and checked once."""
    return check(json.loads(PATH.read_text()))


def entry(device_type: str) -> dict:
    """The entry for ``device_type`` (``"cpu"``, ``"cuda"``, …), the CPU's where it has none."""
    t = table()
    return t.get(device_type, t["cpu"])


def pick(device_type: str, n_keys: int, masked_fraction: float) -> str:
    """The backend the table names for a call of ``n_keys`` keys with ``masked_fraction`` of them masked."""
    e = entry(device_type)
    for rule in e["rules"]:
        if n_keys >= rule["min_keys"] and masked_fraction >= rule["min_fraction"]:
            return rule["backend"]
    return e["otherwise"]
