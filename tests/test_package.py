"""The package's shape: no module imports, at import time, one that imports it back.

A cycle makes the import order matter and hides which module depends on which; the
layers (core, identification, evaluation, optics, real time, demo, CLI) each import only
those below them. Imports inside functions and under ``TYPE_CHECKING`` are not import
time and are left out.
"""

from __future__ import annotations

import ast
from pathlib import Path

import ttlqg

PACKAGE = Path(ttlqg.__file__).parent


def _module_name(path: Path) -> str:
    parts = ("ttlqg", *path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_time_imports(tree: ast.Module, *, every: bool = False) -> list[ast.ImportFrom]:
    if every:  # imports inside functions too
        return [node for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level]
    found = []
    for node in tree.body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for sub in ast.walk(node) if isinstance(node, ast.If | ast.Try) else [node]:
            if isinstance(sub, ast.ImportFrom) and sub.level:
                found.append(sub)
    return found


def import_graph(*, every: bool = False) -> dict[str, set[str]]:
    """Module -> the package modules it imports at import time (``every``: anywhere), by relative imports."""
    paths = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in paths}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in _import_time_imports(ast.parse(path.read_text(encoding="utf-8")), every=every):
            base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
            submodules = [f"{target}.{alias.name}" for alias in node.names if f"{target}.{alias.name}" in paths]
            graph[name] |= {module for module in (submodules or [target]) if module in paths and module != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in graph[node]:
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in graph:
        if node not in index:
            visit(node)
    return found


def test_no_module_imports_one_that_imports_it_back():
    graph = import_graph()
    assert len(graph) > 50 and "ttlqg.demo.report" in graph["ttlqg.demo.files"]
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_report_depends_on_the_demo_result_never_the_reverse():
    graph = import_graph(every=True)  # not even inside a function, as run_demo once did
    writers = {"ttlqg.demo.report", "ttlqg.demo.figures", "ttlqg.demo.files"}
    for computing in ("ttlqg.demo.settings", "ttlqg.demo.run", "ttlqg.demo.result"):
        assert not graph[computing] & writers, computing
    assert not any(module.startswith("ttlqg.cli") for name in graph if not name.startswith("ttlqg.cli")
                   for module in graph[name])  # fmt: skip
