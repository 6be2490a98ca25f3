"""No import circle anywhere in ``owdl_mesh``: not at load time, not through an import
deferred into a function, and not through an import made for type annotations only.

Each graph has one node per module of the package and an edge ``a → b`` where ``a``
imports ``b``. Three graphs, each a superset of the one before:

- *load time*: imports at module level (also inside a top-level ``try``, ``if``, ``with``
  or class body), not under ``if TYPE_CHECKING:``;
- *runtime*: those and the imports inside functions, which run later but still run (a
  circle broken only by deferring an import is still a circle of ideas);
- *annotations*: those and the imports under ``if TYPE_CHECKING:``.

``from p import name`` is an edge to the submodule ``p.name`` when there is one, else to
``p`` itself. The parent packages that Python loads on the way to a module are not edges:
a package's ``__init__`` importing its own submodules is how a package is made, not a
circle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import owdl_mesh

ROOT = Path(owdl_mesh.__file__).resolve().parent

#: Import edges (importer, imported) the graphs may contain although they close a circle:
#: none. One added here needs its reason beside it and a plan to remove it.
ALLOWED_EDGES: frozenset[tuple[str, str]] = frozenset()
LOAD_TIME, RUNTIME, ANNOTATIONS = "load time", "runtime", "annotations"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(body: list[ast.stmt], graph: str) -> list[ast.Import | ast.ImportFrom]:
    """The import statements of ``body`` that belong to ``graph``."""
    out: list[ast.Import | ast.ImportFrom] = []
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif isinstance(node, ast.If):
            if graph == ANNOTATIONS or not _is_type_checking(node.test):
                out += _imports(node.body, graph)
            out += _imports(node.orelse, graph)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody, *(h.body for h in node.handlers)):
                out += _imports(block, graph)
        elif isinstance(node, (ast.With, ast.ClassDef)):
            out += _imports(node.body, graph)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and graph != LOAD_TIME:
            out += [n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
    return out


def import_graph(graph: str = LOAD_TIME) -> dict[str, set[str]]:
    """Module → the package modules it imports, in ``graph`` (the module docstring)."""
    paths = {module_name(p): p for p in ROOT.rglob("*.py")}
    edges: dict[str, set[str]] = {name: set() for name in paths}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in _imports(ast.parse(path.read_text(), str(path)).body, graph):
            if isinstance(node, ast.Import):
                edges[name] |= {a.name for a in node.names if a.name in paths}
                continue
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            if base not in paths:
                continue
            subs = {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in paths}
            edges[name] |= subs
            if len(subs) < len(node.names):  # a name of the package itself
                edges[name].add(base)
    for name, deps in edges.items():
        deps.discard(name)
    return edges


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as ``[a, b, …, a]``, or None (depth-first, colours)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_graphs_see_the_package():
    load, runtime, annotations = (import_graph(g) for g in (LOAD_TIME, RUNTIME, ANNOTATIONS))
    assert "owdl_mesh.sandbox.process" in load and "owdl_mesh.qkit" in load
    assert "owdl_mesh.errors" in load["owdl_mesh.learning.config"]
    # the experiment's results read the localizers' atomic writer only when they write
    assert "owdl_mesh.localizers.model_file" not in load["owdl_mesh.experiment.results"]
    assert "owdl_mesh.localizers.model_file" in runtime["owdl_mesh.experiment.results"]
    # an annotation-only import is in the last graph alone
    assert "owdl_mesh.transfer.budget" not in runtime["owdl_mesh.qkit.teacher"]
    assert "owdl_mesh.transfer.budget" in annotations["owdl_mesh.qkit.teacher"]


def test_the_cycle_finder_finds_a_circle_and_names_it():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("graph", [LOAD_TIME, RUNTIME, ANNOTATIONS])
def test_no_module_of_owdl_mesh_imports_itself_in_a_circle(graph):
    edges = import_graph(graph)
    for importer, imported in ALLOWED_EDGES:
        edges.get(importer, set()).discard(imported)
    cycle = find_cycle(edges)
    assert cycle is None, f"import circle ({graph}): " + " → ".join(cycle or ())


def test_every_allowed_edge_still_exists():
    # an entry whose import is gone must leave the allow-list with it
    edges = import_graph(ANNOTATIONS)
    assert {(a, b) for a, b in ALLOWED_EDGES if b not in edges.get(a, set())} == set()
