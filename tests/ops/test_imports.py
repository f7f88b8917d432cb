"""No import cycles among the project's modules.

The graph is read from the source (``ast``), not by importing: a node per module of ``server/disk`` and
``client/disk_client``, an edge per import executed when the module is loaded (module level, including
``try`` / ``if`` bodies, but not ``if TYPE_CHECKING:``), relative imports resolved. ``from pkg import name``
points at ``pkg.name`` when that is a module, else at ``pkg`` (its ``__init__``). A package's ``__init__``
importing its own submodules is an edge like any other; the parent packages Python initialises on the way
to a submodule are not (they are what every package does and cannot close a cycle by themselves)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = {"disk": ROOT / "server" / "disk", "disk_client": ROOT / "client" / "disk_client"}


def modules() -> dict[str, Path]:
    out = {}
    for base in PACKAGES.values():
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base.parent).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _module_level(body: list[ast.stmt]):
    """The import statements run when the module is loaded."""
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                yield from _module_level(node.body)
            yield from _module_level(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody, *[h.body for h in node.handlers]):
                yield from _module_level(block)
        elif isinstance(node, ast.With):
            yield from _module_level(node.body)


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in _module_level(ast.parse(path.read_text(), str(path)).body):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module or ""
                targets = []
                for alias in node.names:
                    sub = f"{prefix}.{alias.name}"
                    targets.append(sub if sub in mods else prefix)
            for target in targets:
                while target and target not in mods and "." in target:  # import a.b.c of a non-module c
                    target = target.rpartition(".")[0]
                if target in mods and target != mod:
                    graph[mod].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_the_packages_imports():
    graph = import_graph()
    assert "disk.world.scene" in graph["disk.world"]  # the package's own re-export
    assert "disk.world.road" in graph["disk.world.motion"]  # a relative import, resolved
    assert "disk.world" in graph["disk.viz"]  # from .world import names: the package
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    found = cycles(import_graph())
    if found:
        pytest.fail("import cycles among the project's modules:\n" + "\n".join(" <-> ".join(c) for c in found))


def test_no_test_module_imports_another():
    """Shared test helpers live in the tests' utility modules (``gateway_server``, ``prom``, ...), not in a
    test module that others import (which would run its fixtures' imports and hide where a helper lives)."""
    offenders = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            for name in names:
                if name.split(".")[-1].startswith("test_") or name.startswith("tests.test_"):
                    offenders.append(f"{path.name}:{node.lineno} imports {name}")
    assert not offenders, offenders
