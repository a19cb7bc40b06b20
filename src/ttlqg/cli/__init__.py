"""The ``ttlqg`` command: the demo, identify telemetry, replay controllers on it, pseudo-open-loop, the bench.

Each command parses its arguments, calls one library function, prints the result and
writes it. :mod:`.app` holds the group, its error boundary (one ``error:`` line and exit
2) and the shared options; :mod:`.telemetry` the commands on telemetry files;
:mod:`.bench` the commands on the FAST bench; :mod:`.tables` how results print.
"""

from __future__ import annotations

from . import bench, telemetry  # noqa: F401  (importing them registers their commands)
from .app import cli, main

__all__ = ["cli", "main"]
