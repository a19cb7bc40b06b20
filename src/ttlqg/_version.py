"""The installed distribution's version, in the base layer so that any module may record it."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

__all__ = ["__version__"]

try:
    __version__ = version("ttlqg")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"
