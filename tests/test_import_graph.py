"""No import cycle between the package's modules (issue 27): the graph of every ``import`` and
``from ... import`` statement, lazy ones inside functions included, read from the source."""

from __future__ import annotations

import ast
import os
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "auscultate"

KNOWN_CYCLES: list[set[str]] = []
"""Cycles still to remove (none now). Remove an entry once its cycle is gone (the test below then fails
until it is)."""


def _modules() -> dict[str, Path]:
    """Module name -> file, following the ``auscultate/<folder>`` symlinks."""
    out = {}
    for d, _, files in os.walk(PKG, followlinks=True):
        for f in files:
            if not f.endswith(".py"):
                continue
            p = Path(d) / f
            parts = ["auscultate", *p.relative_to(PKG).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from pkg import name`` counts as the submodule
    ``pkg.name`` when there is one, else as ``pkg``)."""
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        edges: set[str | None] = set()
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.Import):
                edges.update(resolve(a.name) for a in node.names if a.name.split(".")[0] == "auscultate")
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] == "auscultate":
                    edges.update(resolve(f"{target}.{a.name}") or resolve(target) for a in node.names)
        graph[m] = {e for e in edges if e is not None and e != m}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_lazy_and_relative_imports() -> None:
    g = import_graph()
    assert "auscultate.estimators.core" in g["auscultate.estimators.train"]  # from .core import ...
    assert "auscultate.estimators.card" in g["auscultate.estimators.train"]
    assert "auscultate.adapters.zenoh.secure" in g["auscultate.adapters.zenoh.config"]  # lazy, in a function
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_estimators_modules_import_no_cycle() -> None:
    """train, nested and card used to import each other; the spec, provenance, corpus and evaluate
    modules now hold what they shared."""
    g = import_graph()
    est = {m: {e for e in es if e.startswith("auscultate.estimators")} for m, es in g.items()}
    assert not [c for c in cycles(est) if any(m.startswith("auscultate.estimators") for m in c)]
    assert "auscultate.estimators.train" not in g["auscultate.estimators.card"]
    assert "auscultate.estimators.nested" not in g["auscultate.estimators.card"]


def test_no_import_cycle_in_the_package_but_the_known_ones() -> None:
    assert sorted(map(sorted, cycles(import_graph()))) == sorted(map(sorted, KNOWN_CYCLES))
