"""Names of a package that load their module on first use (PEP 562), for packages whose imports are costly.

``ttlqg --help`` must not import scipy, and the real-time processes must not import the fitting code:
a package lists which module holds each of its names, and :func:`lazy_names` gives it the
module-level ``__getattr__`` and ``__dir__`` that import that module when a name is asked for.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from importlib import import_module
from typing import Any

__all__ = ["lazy_names"]


def lazy_names(package: str, names: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package`` for its lazily loaded ``names``.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    names : mapping of str to str
        Each name to the submodule (relative to ``package``) that defines it.

    Returns
    -------
    getattr, dir : callable
        To assign to the package's ``__getattr__`` and ``__dir__``; a name once loaded is
        kept in the package's namespace, so later lookups skip this.
    """

    def load(name: str) -> Any:
        if name not in names:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(f".{names[name]}", package), name)
        sys.modules[package].__dict__[name] = value
        return value

    def listing() -> list[str]:
        return sorted(set(sys.modules[package].__dict__) | set(names))

    return load, listing
