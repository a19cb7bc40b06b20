"""Exceptions raised by ttlqg.

Bad input raises a subclass of :class:`ValueError` whose message names the argument
and the expected value; numerical failure raises a subclass of :class:`RuntimeError`.
Every class also derives from :class:`TtlqgError`, so callers can catch ours alone.
"""

from __future__ import annotations

__all__ = [
    "NonFiniteError",
    "MissingFileError",
    "NotCausalError",
    "OutputError",
    "ParameterError",
    "RiccatiError",
    "ShapeError",
    "TelemetryFormatError",
    "TtlqgError",
    "UnstableClosedLoopError",
]


class TtlqgError(Exception):
    """Base class of every exception raised deliberately by ttlqg."""


class ShapeError(TtlqgError, ValueError):
    """An array has the wrong number of dimensions or the wrong shape."""


class NonFiniteError(TtlqgError, ValueError):
    """An array holds NaN or infinite values where finite numbers are required."""


class ParameterError(TtlqgError, ValueError):
    """A scalar or matrix parameter is outside its admissible range."""


class NotCausalError(TtlqgError, ValueError):
    """A loop was closed on a plant with direct feedthrough (``D != 0``).

    The command computed from ``y_k`` cannot act on ``y_k`` itself; the plant needs a
    delay of at least one frame (:meth:`ttlqg.StateSpace.with_delay`).
    """


class UnstableClosedLoopError(TtlqgError, ValueError):
    """The closed loop of a plant and a controller is not asymptotically stable."""


class RiccatiError(TtlqgError, RuntimeError):
    """Every method tried for a discrete algebraic Riccati equation failed.

    Attributes
    ----------
    attempts : list of tuple of str
        ``(method, reason)`` for every method that was tried, in order.
    """

    def __init__(self, message: str, attempts: list[tuple[str, str]]):
        details = "; ".join(f"{method}: {reason}" for method, reason in attempts)
        super().__init__(f"{message} ({details})" if attempts else message)
        self.attempts = list(attempts)


class TelemetryFormatError(TtlqgError, ValueError):
    """A telemetry file cannot be read as a numeric time series (format, content, dataset)."""


class OutputError(TtlqgError, OSError):
    """A file could not be written (a full disk, a file-size limit, permissions); the message names it.

    The destination is left as it was (:func:`ttlqg.outputs.atomic_path`).
    """


class MissingFileError(TtlqgError, FileNotFoundError):
    """An input file does not exist; the message names it (and what it should have been)."""
