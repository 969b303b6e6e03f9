"""The package's import graph: no cycles between modules or stages, and no private names across modules.

Every import counts, including the ones inside functions (which hide a cycle from Python but not from a
reader). The graph is read from the source with ``ast``, so the test needs nothing imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "npsr"


def module_name(path: Path, root: Path = ROOT) -> str:
    name = ".".join(("npsr",) + path.relative_to(root).with_suffix("").parts)
    return name.removesuffix(".__init__")


def import_graph(root: Path = ROOT) -> tuple[dict[str, set[str]], list[tuple[str, str, str]]]:
    """(module -> the npsr modules it imports, [(module, source, private name)])."""
    paths = {module_name(p, root): p for p in root.rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in paths}
    private = []
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                targets = [(source, a.name) for a in node.names]
            else:
                continue
            for source, imported in targets:
                if source != "npsr" and not source.startswith("npsr."):
                    continue
                full = f"{source}.{imported}" if imported else source
                target = full if full in paths else source
                if target in paths and target != name:
                    edges[name].add(target)
                if imported and full not in paths and imported.startswith("_") and not imported.startswith("__"):
                    private.append((name, source, imported))
    return edges, private


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each a cycle's members."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def stage_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


def test_cycles_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_imports_inside_functions(tmp_path):
    pkg = tmp_path / "npsr"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from npsr.b import f\n")
    (pkg / "b.py").write_text("def f():\n    from .a import _g\n")
    edges, private = import_graph(pkg)
    assert cycles(edges) == [["npsr.a", "npsr.b"]]
    assert private == [("npsr.b", "npsr.a", "_g")]


def test_no_module_cycles():
    edges, _ = import_graph()
    assert cycles(edges) == []


def test_no_stage_cycles():
    """The stages (npsr.io, npsr.field, ...; each top-level module its own) form a graph without cycles too."""
    edges, _ = import_graph()
    stages: dict[str, set[str]] = {}
    for m, targets in edges.items():
        for t in targets:
            if stage_of(t) != stage_of(m):
                stages.setdefault(stage_of(m), set()).add(stage_of(t))
    assert cycles(stages) == []


def test_no_private_names_across_modules():
    _, private = import_graph()
    assert private == []
