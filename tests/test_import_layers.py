"""The packages' layers: no import cycle among the modules of agplace and datasets_tools, and the arrow
between the two packages points one way (datasets_tools imports agplace, never the reverse).

Read from the sources (every import statement, those inside functions and ``if TYPE_CHECKING:`` blocks
too), so that a cycle cannot hide behind a function-local import, and nothing is executed. ``from pkg
import name`` counts as an import of ``pkg.name`` where that is a module, else of ``pkg``."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agplace", "datasets_tools")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            rel = p.relative_to(ROOT).with_suffix("")
            out[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = p
    return out


MODULES = _modules()


def _imported(module: str, path: Path) -> set[str]:
    """The modules of MODULES that ``module``'s source imports anywhere in it."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    targets: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[:len(parts) - (node.level - 1)]
                base = ".".join([*parts, base] if base else parts)
            targets += [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
    out = set()
    for t in targets:
        while t and t not in MODULES:  # a name inside a module: the module
            t = t.rpartition(".")[0]
        if t and t != module:
            out.add(t)
    return out


GRAPH = {m: _imported(m, p) for m, p in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_walk_sees_every_kind_of_import():
    """The graph holds top-level, relative, function-local and package-attribute imports."""
    assert "agplace.retrieval" in GRAPH["agplace.split_recall"]  # from .retrieval import recall_at_k: the package
    assert "agplace.retrieval.index" in GRAPH["agplace.retrieval.metrics"]  # relative
    assert "agplace.commands.train" in GRAPH["agplace.commands.launch"]  # inside a function
    assert "agplace.data.verify" in GRAPH["datasets_tools.verify"]


def test_the_cycle_finder_finds_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a", "e"}, "e": {"d"}, "f": set()}
    assert sorted(_cycles(graph)) == [["a", "b", "c"], ["d", "e"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    assert _cycles(GRAPH) == []


def test_agplace_never_imports_the_dataset_tools():
    upward = {m: sorted(t for t in ts if t.split(".")[0] == "datasets_tools")
              for m, ts in GRAPH.items() if m.split(".")[0] == "agplace"}
    assert {m: ts for m, ts in upward.items() if ts} == {}
    assert any(t.startswith("agplace") for t in GRAPH["datasets_tools.build"])  # the arrow that is allowed


def test_no_import_is_hidden_behind_type_checking():
    """Type-only imports were how loops were held apart; with the layers as they are none is needed."""
    hidden = [str(p.relative_to(ROOT)) for p in MODULES.values() if "TYPE_CHECKING" in p.read_text()]
    assert hidden == []
