"""The floors of the package (issue 25, docs/ARCHITECTURE.md), read from the imports with ``ast``.

- floor 0, ``errors`` and ``tokens``: import nothing of the package above them;
- floor 1, ``masking`` (with ``verification`` and the package root, which re-exports them): imports floor 0 only —
  nothing of ``recon``, ``models``, ``testing``, ``io`` or ``cli``;
- floor 2, everything else of the library (``models``, ``recon``, ``io``, ``prior``, ``metrics``, ``segment``,
  ``testing``, the helpers): never ``cli``; ``recon`` never ``testing``;
- floor 3, ``cli``: on top, imported by nothing of the library;
- no circle anywhere, module by module (the package's modules and the benchmarks alike).

Imports are every ``import`` / ``from … import`` statement of a module (module level, inside functions, relative
ones resolved); ``from pkg import name`` is an import of ``pkg.name`` where that is a module, else of ``pkg``.
Docstring examples are not imports. Each rule has a twin: the same checker finds the upward arrow or the circle in a
small import graph that has one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import maskattn

ROOT = Path(maskattn.__file__).parent
BENCH = ROOT.parents[1] / "benchmarks"


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module an import statement anywhere in ``source`` names (relative ones resolved against ``module``), and
    for ``from X import y`` also ``X.y`` (y may be a submodule)."""
    found = set()
    package = module if is_package else module.rsplit(".", 1)[0]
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


def _module(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def package_graph() -> dict[str, set[str]]:
    """module -> the package's modules it imports (``from pkg import sub`` counted as ``pkg.sub`` only)."""
    files = {_module(p, ROOT.parent): p for p in ROOT.rglob("*.py")}
    return _graph({m: (p.read_text(), p.name == "__init__.py") for m, p in files.items()})


def bench_graph() -> dict[str, set[str]]:
    files = {p.stem: p for p in BENCH.glob("*.py")}
    return _graph({m: (p.read_text(), False) for m, p in files.items()})


def _graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    graph = {}
    for m, (text, is_pkg) in sources.items():
        named = imported_modules(text, m, is_pkg)
        edges = set()
        for n in named:
            if n in sources:
                edges.add(n)
        # `from pkg import sub` names both pkg and pkg.sub: where sub is a module, the import is of sub only
        for n in list(edges):
            if any(s.startswith(n + ".") and s in edges and _only_module_names(text, n, sources) for s in edges):
                edges.discard(n)
        edges.discard(m)
        graph[m] = edges
    return graph


def _only_module_names(text: str, package: str, sources) -> bool:
    """Whether every ``from package import a, b`` of ``text`` imports submodules only (then it is no import of the
    package's own names), and no ``import package`` names the package itself."""
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom) and node.module == package and not node.level:
            if any(f"{package}.{a.name}" not in sources for a in node.names):
                return False
        if isinstance(node, ast.Import) and any(a.name == package for a in node.names):
            return False
    return True


def floor(module: str) -> int:
    if module in ("maskattn.errors", "maskattn.tokens"):
        return 0
    if module in ("maskattn", "maskattn.verification") or module.startswith("maskattn.masking"):
        return 1
    if module == "maskattn.cli" or module.startswith("maskattn.cli."):
        return 3
    return 2


def upward(graph: dict[str, set[str]]) -> list[str]:
    """Every arrow from a module to one on a higher floor, and the two rules within floor 2."""
    bad = []
    for m, edges in graph.items():
        for n in edges:
            if floor(n) > floor(m):
                bad.append(f"{m} (floor {floor(m)}) imports {n} (floor {floor(n)})")
            elif m.startswith("maskattn.recon") and n.startswith("maskattn.testing"):
                bad.append(f"{m} (recon) imports {n} (testing)")
    return sorted(bad)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of imports as [a, b, …, a], or None."""
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_the_graph_sees_the_whole_package():
    graph = package_graph()
    assert len(graph) > 100
    assert "maskattn.masking.session" in graph["maskattn.verification"]
    assert "maskattn.recon.stitching.sim3" in graph["maskattn.recon.stitching.sequential"]


def test_no_arrow_points_up():
    assert upward(package_graph()) == []


def test_twin_an_upward_arrow_is_caught():
    graph = package_graph()
    for m, n in [("maskattn.masking.adapters.standin", "maskattn.models.standin"),  # the circle before issue 25
                 ("maskattn.masking.session", "maskattn.recon.pipeline"),
                 ("maskattn.tokens", "maskattn.masking.session"),
                 ("maskattn.recon.pipeline", "maskattn.cli.main"),
                 ("maskattn.recon.pipeline", "maskattn.testing.synthetic")]:
        bad = upward({**graph, m: graph[m] | {n}})
        assert any(b.startswith(m + " ") and n in b for b in bad), (m, n)


def test_masking_imports_only_tokens_and_errors_from_outside_itself():
    graph = package_graph()
    outside = {n for m, e in graph.items() if m.startswith("maskattn.masking") for n in e
               if not n.startswith("maskattn.masking")}
    assert outside <= {"maskattn.errors", "maskattn.tokens"}, outside


def test_no_circle_in_the_package():
    assert find_cycle(package_graph()) is None


def test_no_circle_in_the_benchmarks():
    graph = bench_graph()
    assert {"run_all", "bench_fusion", "results_table"} <= set(graph)
    assert find_cycle(graph) is None


def test_twin_a_circle_is_caught_and_named():
    graph = package_graph()
    a, b = "maskattn.recon.stitching.sequential", "maskattn.recon.stitching.sim3"
    cycle = find_cycle({**graph, b: graph[b] | {a}})
    assert cycle and cycle[0] == cycle[-1] and {a, b} <= set(cycle)
    # the benchmarks' circle before issue 25: bench_fusion.write imported run_all for its table
    bench = bench_graph()
    cycle = find_cycle({**bench, "bench_fusion": bench["bench_fusion"] | {"run_all"}})
    assert cycle and {"run_all", "bench_fusion"} <= set(cycle)


def test_twin_the_checker_sees_lazy_relative_and_aliased_imports():
    lazy = "def f():\n    from maskattn.testing import simulate_chunk_outputs\n"
    assert "maskattn.testing" in imported_modules(lazy, "maskattn.recon.x")
    rel = "from ..testing import synthetic\n"
    assert "maskattn.testing.synthetic" in imported_modules(rel, "maskattn.recon.x")
    plain = "import maskattn.testing.simulate as sim\n"
    assert "maskattn.testing.simulate" in imported_modules(plain, "maskattn.recon.x")
    sibling = "from . import graph\n"
    assert "maskattn.recon.stitching.graph" in imported_modules(sibling, "maskattn.recon.stitching.sequential")
    doc = '"""\n>>> from maskattn.testing import synthetic_sequence\n"""\n'
    assert not imported_modules(doc, "maskattn.recon.x")  # an example is no import


def test_stitch_and_graph_do_not_import_each_other():
    graph = package_graph()
    seq, pg, corr = ("maskattn.recon.stitching." + n for n in ("sequential", "graph", "correspond"))
    assert pg not in graph[seq] and seq not in graph[pg]
    assert corr in graph[seq] and corr in graph[pg]  # both take what they share from one place


LIMIT = 400  # lines (the issue's ~400)


def unexplained_long_file(source: str) -> bool:
    """True for a module over ``LIMIT`` lines whose docstring gives no reason: a paragraph "Why one file: …"."""
    if len(source.splitlines()) <= LIMIT:
        return False
    doc = ast.get_docstring(ast.parse(source)) or ""
    return not any(par.lstrip().startswith("Why one file:") for par in doc.split("\n\n"))


def test_no_file_over_the_limit_without_a_reason():
    """No file grows past ~400 lines unnoticed: a longer one says in its docstring why it is one file."""
    long = [p.relative_to(ROOT).as_posix() for p in sorted(ROOT.rglob("*.py")) if unexplained_long_file(p.read_text())]
    assert long == [], f"over {LIMIT} lines with no 'Why one file:' paragraph in the docstring: {long}"


def test_twin_a_long_file_without_its_reason_is_caught():
    body = "\n".join(f"x{i} = {i}" for i in range(LIMIT))
    assert unexplained_long_file(f'"""A module."""\n{body}\n')
    assert not unexplained_long_file(f'"""A module.\n\nWhy one file: one algorithm."""\n{body}\n')
    assert not unexplained_long_file('"""A module."""\nx = 1\n')


def test_recon_never_imports_testing():
    files = sorted((ROOT / "recon").rglob("*.py"))
    assert len(files) > 10
    graph = package_graph()
    bad = {m: sorted(n for n in e if n.startswith("maskattn.testing")) for m, e in graph.items()
           if m.startswith("maskattn.recon")}
    assert {k: v for k, v in bad.items() if v} == {}


def _loads(code: str, module: str) -> bool:
    import subprocess
    import sys

    probe = code + f"\nimport sys\nprint({module!r} in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1] == "True"


def test_the_learned_reconstructor_loads_no_testing_module():
    # models/learned_reconstructor.py imports maskattn.models (whose training data does come from maskattn.testing):
    # building the reconstructor with its shipped weights must not pull that in, even indirectly
    assert not _loads("from maskattn.models.learned_reconstructor import learned_reconstructor\nlearned_reconstructor()",
                      "maskattn.testing")
    assert _loads("import maskattn.models.data", "maskattn.testing")  # twin: the probe sees an indirect import


def test_the_masking_core_loads_no_model_and_no_recon():
    # what other recon repos ship: mask_dynamic on a model, with nothing of models/, recon/ or testing/ loaded
    code = ("import torch\nfrom maskattn import mask_dynamic\nm = torch.nn.MultiheadAttention(8, 2, batch_first=True)\n"
            "import maskattn.masking.session\n")
    for module in ("maskattn.recon", "maskattn.models", "maskattn.testing", "maskattn.cli"):
        assert not _loads(code, module), module
    assert _loads(code + "import maskattn.testing\n", "maskattn.models.standin")  # twin: the probe sees it


def test_the_moved_reconstructors_are_importable_from_testing():
    from maskattn.testing import SimulatedReconstructor, StandinReconstructor

    assert SimulatedReconstructor.name == "simulated" and StandinReconstructor.name == "standin"
