"""Every public module says what it exports; every exported name is documented; the main workflows show where to go
next ("See Also") and how to call them ("Examples", which run here)."""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil

import pytest

import ttlqg as tt

MODULES = [
    info.name
    for info in pkgutil.walk_packages(tt.__path__, "ttlqg.")
    if not any(part.startswith("_") for part in info.name.split("."))  # _validation, cli.__main__: private
]


def _exported(module_name: str) -> list[tuple[str, object]]:
    module = importlib.import_module(module_name)
    return [(f"{module_name}.{name}", getattr(module, name)) for name in module.__all__]


def _callables() -> list[tuple[str, object]]:
    found = {}
    for module_name in MODULES:
        for qualified, obj in _exported(module_name):
            if inspect.isclass(obj) or inspect.isfunction(obj):
                found.setdefault(id(obj), (qualified, obj))  # a re-exported name is checked once
    return sorted(found.values(), key=lambda pair: pair[0])


CALLABLES = _callables()

WORKFLOWS = {
    "identify": tt.identify,
    "replay_experiment": tt.replay_experiment,
    "tune_controllers": tt.tune_controllers,
    "run_sweep": importlib.import_module("ttlqg.tuning.sweep").run_sweep,
    "Experiment": importlib.import_module("ttlqg.realtime").Experiment,
    "SelfTuning": tt.SelfTuning,
    "run_demo": importlib.import_module("ttlqg.demo").run_demo,
}
"""The workflows a user starts from: each says where to go next and shows a call that runs."""


def test_the_walk_sees_every_layer():
    assert len(MODULES) > 80
    for layer in ("telemetry", "identification", "optics", "tuning", "realtime", "demo", "cli"):
        assert f"ttlqg.{layer}" in MODULES
    assert "ttlqg.realtime.loop" in MODULES and "ttlqg._validation" not in MODULES


@pytest.mark.parametrize("module_name", MODULES)
def test_every_public_module_says_what_it_exports(module_name):
    module = importlib.import_module(module_name)
    assert inspect.getdoc(module), f"{module_name} has no docstring"
    assert hasattr(module, "__all__"), f"{module_name} has no __all__"
    for name in module.__all__:
        assert hasattr(module, name), f"{module_name}.__all__ names {name!r}, which it does not have"


@pytest.mark.parametrize(("qualified", "obj"), CALLABLES, ids=[qualified for qualified, _ in CALLABLES])
def test_every_exported_class_and_function_is_documented(qualified, obj):
    doc = inspect.getdoc(obj)
    assert doc, f"{qualified} has no docstring"
    if not inspect.isfunction(obj):
        return
    parameters = [
        name
        for name, parameter in inspect.signature(obj).parameters.items()
        if name not in ("self", "cls") and parameter.kind is not inspect.Parameter.VAR_POSITIONAL
    ]
    if parameters:
        assert "Parameters\n----------" in doc, f"{qualified} does not document its parameters"
        for name in parameters:
            assert name in doc, f"{qualified} does not document {name!r}"


@pytest.mark.parametrize("name", [name for name in tt.__all__ if name != "__version__"])
def test_every_name_of_the_package_is_documented(name):
    obj = getattr(tt, name)
    if isinstance(obj, tuple | float | int | str):  # constants are documented in their module
        return
    assert inspect.getdoc(obj), f"ttlqg.{name} has no docstring"


@pytest.mark.parametrize("name", sorted(WORKFLOWS))
def test_each_workflow_says_where_to_go_next_and_shows_a_call(name):
    doc = inspect.getdoc(WORKFLOWS[name])
    assert "See Also\n--------" in doc, f"{name} has no See Also section"
    assert "Examples\n--------" in doc and ">>> " in doc, f"{name} has no Examples section"


@pytest.mark.parametrize("name", sorted(WORKFLOWS))
def test_the_examples_run_and_print_what_they_say(name):
    finder = doctest.DocTestFinder(recurse=False)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tests = finder.find(WORKFLOWS[name], name, globs={})
    assert tests and tests[0].examples
    for test in tests:
        runner.run(test)
    failed, attempted = runner.summarize(verbose=False)
    assert attempted > 0 and failed == 0, f"{failed} of {attempted} examples of {name} failed (output above)"
