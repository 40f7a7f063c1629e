"""The README's and the docs' paths and dotted names point at what exists (issue 25: the layout moved files).

A path (``src/…``, ``tests/…``, ``docs/…``, ``benchmarks/…``, ``examples/…``) must be a file or folder of the
repository; a dotted name ``maskattn.x.y`` must import (a module, or a module's attribute). The twin feeds the
same checker a text with a path and a name of the layout before issue 25.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "README.md"]


def _apiref():
    """docs/apiref.py (what ``make docs`` runs), loaded from its file: its ``resolves`` is the one name checker."""
    spec = importlib.util.spec_from_file_location("maskattn_apiref_paths", ROOT / "docs" / "apiref.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_resolves = _apiref().resolves


def dangling(text: str, here: Path = ROOT) -> list[str]:
    bad = []
    for m in re.finditer(r"(?<![\w/.-])((?:src|tests|docs|benchmarks|examples)/[\w./-]*\w)", text):
        if not (ROOT / m.group(1)).exists() and not (here / m.group(1)).exists():
            bad.append(m.group(1))
    bad += [m.group(1) for m in re.finditer(r"(?<![\w.])(maskattn(?:\.\w+)+)", text) if not _resolves(m.group(1))]
    return sorted(set(bad))


def test_every_path_and_name_of_the_docs_exists():
    assert len(DOCS) > 5
    found = {d.relative_to(ROOT).as_posix(): dangling(d.read_text(), d.parent) for d in DOCS}
    assert {k: v for k, v in found.items() if v} == {}


def test_twin_an_old_home_is_caught():
    old = "see `src/maskattn/recon/sim3.py` and `maskattn.recon.networks.vggt_geometry`; `src/maskattn/cli.py`"
    assert dangling(old) == ["maskattn.recon.networks.vggt_geometry", "src/maskattn/cli.py", "src/maskattn/recon/sim3.py"]
    new = "see `src/maskattn/recon/stitching/sim3.py` and `maskattn.models.vggt.vggt_geometry`"
    assert dangling(new) == []
