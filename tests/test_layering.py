"""Data flows one way through the package (issue 15): ``recon/`` never imports ``maskattn.testing``, and the
sequential stitcher and the pose graph never import each other (what they share is in ``correspond.py``).

Imports are read from the source with ``ast`` (module-level, inside functions, ``from . import`` alike);
docstring examples are not imports. Each rule has a twin: the same checker finds the forbidden import in a
module that has one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import maskattn

ROOT = Path(maskattn.__file__).parent


def imported_modules(source: str, module: str) -> set[str]:
    """Every module an ``import`` / ``from … import`` statement anywhere in ``source`` names (relative ones resolved
    against ``module``), and for ``from X import y`` also ``X.y`` (y may be a submodule)."""
    found = set()
    package = module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    return found


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    return ".".join(rel.parts)


def _imports_of(path: Path) -> set[str]:
    return imported_modules(path.read_text(), _module(path))


def _hits(names: set[str], forbidden: str) -> set[str]:
    return {n for n in names if n == forbidden or n.startswith(forbidden + ".")}


def test_recon_never_imports_testing():
    files = sorted((ROOT / "recon").glob("*.py"))
    assert len(files) > 10
    bad = {p.name: sorted(_hits(_imports_of(p), "maskattn.testing")) for p in files}
    assert {k: v for k, v in bad.items() if v} == {}


def test_stitch_and_graph_do_not_import_each_other():
    stitch, graph = ROOT / "recon" / "stitch.py", ROOT / "recon" / "graph.py"
    assert not _hits(_imports_of(stitch), "maskattn.recon.stitching.graph")
    assert not _hits(_imports_of(graph), "maskattn.recon.stitching.sequential")
    # both take what they share from one place
    assert _hits(_imports_of(stitch), "maskattn.recon.stitching.correspond")
    assert _hits(_imports_of(graph), "maskattn.recon.stitching.correspond")


def test_twin_the_checker_sees_lazy_relative_and_aliased_imports():
    lazy = "def f():\n    from maskattn.testing import simulate_chunk_outputs\n"
    assert _hits(imported_modules(lazy, "maskattn.recon.x"), "maskattn.testing")
    rel = "from ..testing import synthetic\n"
    assert _hits(imported_modules(rel, "maskattn.recon.x"), "maskattn.testing")
    plain = "import maskattn.testing.simulate as sim\n"
    assert _hits(imported_modules(plain, "maskattn.recon.x"), "maskattn.testing")
    sibling = "from . import graph\n"
    assert _hits(imported_modules(sibling, "maskattn.recon.stitching.sequential"), "maskattn.recon.stitching.graph")
    # the layout before issue 15 broke both rules: the stitcher imported the pose graph inside stitch()
    before = "def stitch():\n    if True:\n        from maskattn.recon.stitching.graph import refine_pose_graph\n"
    assert _hits(imported_modules(before, "maskattn.recon.stitching.sequential"), "maskattn.recon.stitching.graph")
    doc = '"""\n>>> from maskattn.testing import synthetic_sequence\n"""\n'
    assert not _hits(imported_modules(doc, "maskattn.recon.x"), "maskattn.testing")  # an example is no import


def _loads_testing(code: str) -> bool:
    import subprocess
    import sys

    probe = code + "\nimport sys\nprint('maskattn.testing' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1] == "True"


def test_the_learned_reconstructor_loads_no_testing_module():
    # models/learned_reconstructor.py imports maskattn.models (whose training data does come from maskattn.testing): building
    # the reconstructor with its shipped weights must not pull that in, even indirectly
    assert not _loads_testing("from maskattn.models.learned_reconstructor import learned_reconstructor\nlearned_reconstructor()")
    assert _loads_testing("import maskattn.models.data")  # twin: the probe sees an indirect import


def test_the_moved_reconstructors_are_importable_from_testing():
    from maskattn.testing import SimulatedReconstructor, StandinReconstructor

    assert SimulatedReconstructor.name == "simulated" and StandinReconstructor.name == "standin"
