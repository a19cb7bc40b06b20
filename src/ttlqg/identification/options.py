"""The identification's options as one value, passed whole through every workflow that identifies.

``ttlqg identify`` and :func:`ttlqg.identify` take sixteen keywords; a replay, a tune, a
sweep's cells, the demo and a self-tuning loop each identify too. Each takes one
:class:`IdentifyOptions`, so that every option reaches every workflow and a result can
record exactly what it was identified with (``to_dict``, ``from_dict``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

from .. import _validation as check
from ..errors import ParameterError

__all__ = ["IdentifyOptions"]


def _count_or_auto(value: Any, name: str) -> int | str:
    if isinstance(value, str):
        if value != "auto":
            raise ParameterError(f"{name} must be a non-negative integer or 'auto', got {value!r:.40}")
        return value
    return check.count(value, name)


@dataclass(frozen=True)
class IdentifyOptions:
    """Every option of :func:`ttlqg.identify` but the data and the rate (its docstring says what each does).

    Attributes
    ----------
    n_vibrations : int or "auto"
        Vibrations per axis. Default 10.
    ar_order : int or "auto"
        Order of the atmospheric AR model. Default 2.
    band : (float, float) or None
        Peak-search band in Hz; None: ``(fs/120, 0.49 fs)``.
    noise_edge : float or None
        Left edge (Hz) of the noise band; None: ``fs/3``.
    max_vibrations : int
        Cap for ``n_vibrations="auto"``. Default 10.
    units : str
        Measurement units, recorded in the model.
    axis_names : tuple of str or None
        Axis names; None: ``("tip", "tilt")`` for two axes.
    refine : bool
        Time-domain refinement. Default True.
    refine_delay : int
        1: maximum likelihood; ``d > 1``: the ``d``-step error.
    adequacy_delays : tuple of int
        Delays (frames) of the adequacy verdict. Default (1, 2).
    holdout : float
        Share held back for the verdict. Default 0.2.
    max_ar_order : int
        Largest order ``ar_order="auto"`` tries.
    decouple : bool
        Rotate two coupled axes. Default True.
    escalate : bool
        Re-identify an inadequate axis with ``ar_order="auto"``, then give an axis still
        inadequate a residual (:class:`~ttlqg.Residual`) where the held-back tail prefers
        it. Default True.

    Examples
    --------
    >>> from ttlqg.identification import IdentifyOptions
    >>> options = IdentifyOptions(n_vibrations="auto", refine=False)
    >>> options.replace(ar_order=4).kwargs()["ar_order"]
    4
    >>> IdentifyOptions.from_dict(options.to_dict()) == options
    True
    """

    n_vibrations: int | str = 10
    ar_order: int | str = 2
    band: tuple[float, float] | None = None
    noise_edge: float | None = None
    max_vibrations: int = 10
    units: str = "units"
    axis_names: tuple[str, ...] | None = None
    refine: bool = True
    refine_delay: int = 1
    adequacy_delays: tuple[int, ...] = (1, 2)
    holdout: float = 0.2
    max_ar_order: int = 6
    decouple: bool = True
    escalate: bool = True

    def __post_init__(self) -> None:
        # Cheap checks here, so a workflow refuses a bad option before it reads or fits anything;
        # identify checks the rest against the data (a band against the rate, the names' count).
        set_ = object.__setattr__
        set_(self, "n_vibrations", _count_or_auto(self.n_vibrations, "n_vibrations"))
        set_(self, "ar_order", _count_or_auto(self.ar_order, "ar_order"))
        set_(self, "max_vibrations", check.count(self.max_vibrations, "max_vibrations"))
        set_(self, "max_ar_order", check.count(self.max_ar_order, "max_ar_order", minimum=1))
        set_(self, "refine_delay", check.frame_count(self.refine_delay, "refine_delay", minimum=1))
        delays = tuple(check.frame_count(d, "adequacy_delays", minimum=1) for d in self.adequacy_delays)
        set_(self, "adequacy_delays", delays)
        holdout = check.real_scalar(self.holdout, "holdout")
        if not 0.0 <= holdout <= 0.5:
            raise ParameterError(f"holdout must be in [0, 0.5], got {holdout:g}")
        set_(self, "holdout", holdout)
        if self.band is not None:
            band = tuple(check.positive(edge, "band") for edge in self.band)
            if len(band) != 2 or not band[0] < band[1]:
                raise ParameterError(f"band must be (low, high) in Hz with low < high, got {self.band!r:.60}")
            set_(self, "band", band)
        if self.noise_edge is not None:
            set_(self, "noise_edge", check.positive(self.noise_edge, "noise_edge"))
        if self.axis_names is not None:
            set_(self, "axis_names", tuple(str(name) for name in self.axis_names))
        for name in ("refine", "decouple", "escalate"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"{name} must be True or False, got {getattr(self, name)!r:.40}")
        if not isinstance(self.units, str):
            raise ParameterError(f"units must be a string, got {type(self.units).__name__}")

    def kwargs(self) -> dict[str, Any]:
        """The keywords of :func:`ttlqg.identify`: ``identify(data, fs, **options.kwargs())``."""
        return {field.name: getattr(self, field.name) for field in fields(self)}

    def replace(self, **changes: Any) -> IdentifyOptions:
        """A copy with ``changes`` (checked like the constructor's arguments)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: tuples as lists."""
        return {
            name: list(value) if isinstance(value, tuple) else value for name, value in self.kwargs().items()
        }

    @classmethod
    def from_dict(cls, data: Any) -> IdentifyOptions:
        """Build from :meth:`to_dict` output; an unknown option is refused by name."""
        if not isinstance(data, dict):
            raise ParameterError(f"identification options must be an object, got {type(data).__name__}")
        known = {field.name for field in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ParameterError(f"unknown identification option(s) {unknown}")
        return cls(**data)  # the constructor makes JSON's lists the tuples the options hold
