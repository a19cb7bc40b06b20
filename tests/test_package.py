"""The package's shape: layers in a stated order, no module reaching up, no cycle.

The folder tree is the dependency order: the base (errors, validation, files), the core
(models, Riccati, controllers, analysis, simulation, predictors, core figures), then
``telemetry/``, ``identification/``, ``optics/``, ``tuning/``, ``realtime/``, ``demo/``
and ``cli/``, each importing only from its own layer and those below it. Every import
counts, inside a function too: moving an import into a function defers it (to keep
``ttlqg --help`` fast), it does not remove the dependency. Imports under
``TYPE_CHECKING`` are for annotations only and are left out.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import ttlqg

PACKAGE = Path(ttlqg.__file__).parent

BASE = (
    "errors", "_validation", "_version", "_memory", "_lifetime", "_lazy", "_deadline", "_native", "_priority",
    "_threads", "outputs", "persistence", "sampling_laws",
)  # fmt: skip
CORE = (
    "models",
    "innovations_model",
    "riccati",
    "spectra",
    "disturbance",
    "continuous",
    "controllers",
    "analysis",
    "simulate",
    "timing",
    "markov_delay",
    "multirate",
    "prediction",
    "predictive",
    "controller_file",
    "plots",
    "paper",
)
LAYERS: tuple[tuple[str, ...], ...] = (
    tuple(f"ttlqg.{name}" for name in BASE),
    tuple(f"ttlqg.{name}" for name in CORE),
    ("ttlqg.telemetry",),
    ("ttlqg.identification",),
    ("ttlqg.optics",),
    ("ttlqg.tuning",),
    ("ttlqg.realtime",),
    ("ttlqg.integrations",),  # bridges to other RTCs (pyRTC): nothing below imports them
    ("ttlqg.demo",),
    ("ttlqg.cli",),
    ("ttlqg",),  # the package's lazy namespace (tt.*), above everything it re-exports
)
"""Lowest first: a module may import from its own layer and the layers before it."""


def _module_name(path: Path) -> str:
    parts = ("ttlqg", *path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(tree: ast.Module, *, import_time: bool) -> list[ast.ImportFrom | ast.Import]:
    """Every import of ``tree`` except under ``TYPE_CHECKING`` (``import_time``: not inside functions either)."""
    found: list[ast.ImportFrom | ast.Import] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if _is_type_checking(child):
                continue
            if import_time and isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                continue
            if isinstance(child, ast.ImportFrom | ast.Import):
                found.append(child)
            visit(child)

    visit(tree)
    return found


def import_graph(*, import_time: bool = False) -> dict[str, set[str]]:
    """Module -> the package modules it imports (``import_time``: only those at import time)."""
    paths = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in paths}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in _imports(ast.parse(path.read_text(encoding="utf-8")), import_time=import_time):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - (node.level - 1)] + ([node.module] if node.module else []))
                elif node.module and node.module.split(".")[0] == "ttlqg":
                    base = node.module
                else:
                    continue
                submodules = [f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in paths]
                targets = submodules or [base]
            graph[name] |= {target for target in targets if target in paths and target != name}
    return graph


def layer_of(module: str) -> int:
    """Index in :data:`LAYERS` of the layer ``module`` belongs to."""
    for index, members in enumerate(LAYERS):
        for member in members:
            if module == member or (member != "ttlqg" and module.startswith(member + ".")):
                return index
    raise LookupError(f"{module} is in no layer: add it to LAYERS in tests/test_package.py")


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


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every edge from a module to one in a later layer, as ``"a -> b"``."""
    return sorted(
        f"{module} -> {target}"
        for module, targets in graph.items()
        for target in targets
        if layer_of(target) > layer_of(module)
    )


def test_every_module_has_a_layer():
    graph = import_graph()
    assert len(graph) > 80
    for module in graph:
        layer_of(module)


def test_no_import_anywhere_makes_a_cycle():
    graph = import_graph()  # imports inside functions count
    assert "ttlqg.demo.report" in graph["ttlqg.demo.files"]
    assert "ttlqg.telemetry.aot" in graph["ttlqg.telemetry.readers"]  # an import inside a function
    assert cycles(graph) == []


def test_no_module_imports_one_in_a_layer_above_it():
    assert upward_imports(import_graph()) == []


def test_the_layer_check_finds_an_upward_import_and_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = {"ttlqg.plots": {"ttlqg.optics.align"}, "ttlqg.optics.align": {"ttlqg.errors"}, "ttlqg.errors": set()}
    assert upward_imports(graph) == ["ttlqg.plots -> ttlqg.optics.align"]
    with pytest.raises(LookupError, match="no layer"):
        layer_of("ttlqg.somewhere_new")


def test_imports_inside_functions_are_seen_and_type_checking_ones_are_not():
    tree = ast.parse(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from .hidden import X\n"
        "def f():\n    from .deferred import Y\n"
    )
    every = {node.module for node in _imports(tree, import_time=False) if isinstance(node, ast.ImportFrom)}
    at_import = {node.module for node in _imports(tree, import_time=True) if isinstance(node, ast.ImportFrom)}
    assert every == {"typing", "deferred"} and at_import == {"typing"}


def test_the_report_depends_on_the_demo_result_never_the_reverse():
    graph = import_graph()  # not even inside a function, as run_demo once did
    writers = {"ttlqg.demo.report", "ttlqg.demo.figures", "ttlqg.demo.files"}
    for computing in ("ttlqg.demo.settings", "ttlqg.demo.run", "ttlqg.demo.result"):
        assert not graph[computing] & writers, computing


def test_the_core_draws_no_bench_and_imports_no_process_machinery():
    # The core proper (layer 1: models, Riccati, controllers, ...); the base holds the process helpers
    # the layers above share (_lifetime: a helper process ends with its parent).
    core = [module for module in import_graph() if layer_of(module) == 1]
    assert "ttlqg.controllers" in core and "ttlqg.simulate" in core
    for module in core:
        source = (PACKAGE / Path(*module.split(".")[1:])).with_suffix(".py").read_text(encoding="utf-8")
        for forbidden in ("multiprocessing", "shared_memory"):
            assert forbidden not in source, (module, forbidden)


def _third_party_imports(path: Path) -> set[str]:
    """Top-level names of the modules ``path`` imports outside ttlqg (inside functions too)."""
    names = set()
    for node in _imports(ast.parse(path.read_text(encoding="utf-8")), import_time=False):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif not node.level and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_only_the_integrations_import_pyrtc():
    # pyRTC is an optional extra: ttlqg installs, runs and reads pyRTC sessions without it.
    importing = {_module_name(path) for path in PACKAGE.rglob("*.py") if "pyrtc" in _third_party_imports(path)}
    assert "ttlqg.integrations.pyrtc" in importing
    assert all(module.startswith("ttlqg.integrations.") for module in importing), importing
    assert "ttlqg.telemetry.pyrtc_session" not in importing
