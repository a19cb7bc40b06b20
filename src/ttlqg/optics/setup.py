"""Bench bring-up: alignment, calibration and linearity, in that order, as one step.

:func:`bring_up` is what ``ttlqg bench``, the demo and :class:`ttlqg.realtime.Experiment`
run before a closed loop; :class:`BenchSetup` holds what it found and saves it to one
file (:mod:`ttlqg.persistence`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from ..errors import ParameterError
from ..persistence import Document
from .align import AlignmentResult, align
from .calibration import Calibration, calibrate
from .config import BenchConfig
from .fast import FastSensor, sidelobe_geometry
from .linearity import LinearityResult, measure_linearity
from .protocol import Optics

__all__ = ["BenchSetup", "bring_up", "STAGES"]

STAGES = ("align", "calibrate", "linearity")
"""The bring-up stages, in order; each needs the ones before it."""


@dataclass(frozen=True)
class BenchSetup(Document):
    """What a bench bring-up found.

    Attributes
    ----------
    config : BenchConfig
        The bench's configuration (its geometry defines the sensor's lobes).
    alignment : AlignmentResult
        Best flat and the searches that found it.
    calibration : Calibration or None
        The calibrated sensor (None when the bring-up stopped after alignment).
    linearity : LinearityResult or None
        The linearity sweep (None when not run).
    """

    SCHEMA = "ttlqg.bench_setup"
    WHAT = "bench set-up"

    config: BenchConfig
    alignment: AlignmentResult
    calibration: Calibration | None = None
    linearity: LinearityResult | None = None

    @property
    def n_modes(self) -> int:
        """Modes the calibration measures (the corrected modes of a loop)."""
        if self.calibration is None:
            raise ParameterError("this set-up has no calibration: bring_up(..., through='calibrate')")
        return len(self.calibration.modes)

    def to_dict(self) -> dict[str, Any]:
        """Header and each part's own document (``save`` to ``.h5`` for the arrays)."""
        return {
            **self.header(),
            "config": self.config.to_dict(),
            "alignment": self.alignment.to_dict(),
            "calibration": None if self.calibration is None else self.calibration.to_dict(),
            "linearity": None if self.linearity is None else self.linearity.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BenchSetup:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)
        calibration, linearity = data.get("calibration"), data.get("linearity")
        return cls(
            BenchConfig.from_dict(data["config"]),
            AlignmentResult.from_dict(data["alignment"]),
            None if calibration is None else Calibration.from_dict(calibration),
            None if linearity is None else LinearityResult.from_dict(linearity),
        )


def bring_up(
    optics: Optics,
    config: BenchConfig,
    *,
    through: Literal["align", "calibrate", "linearity"] = "calibrate",
    linearity_amplitude: float = 0.5,
) -> BenchSetup:
    """Align, calibrate and (optionally) sweep the linearity of a bench.

    A simulated quadratic bench is aligned on its Fourier twin
    (:meth:`~ttlqg.optics.SimulatedBench.fourier_twin`: the search goes far from the
    flat, where the expansion is wrong) and calibrated on itself near the flat.

    Parameters
    ----------
    optics : Optics
        The bench (simulated or a lab's).
    config : BenchConfig
        Its configuration: the detector geometry the lobes are found from.
    through : {"align", "calibrate", "linearity"}, optional
        The last stage to run (:data:`STAGES`). Default ``"calibrate"``.
    linearity_amplitude : float, optional
        Largest amplitude of the linearity sweep, command units (below ``max_command``).

    Returns
    -------
    BenchSetup

    Raises
    ------
    ParameterError
        An unknown stage, or a sweep amplitude outside ``(0, max_command)`` (checked
        before anything moves).
    AlignmentError, CalibrationError
        A stage failed.
    """
    if through not in STAGES:
        raise ParameterError(f"through must be one of {list(STAGES)}, got {through!r}")
    last = STAGES.index(through)
    if last >= 2 and not 0 < linearity_amplitude < config.max_command:
        raise ParameterError(
            f"linearity_amplitude must be in (0, max_command = {config.max_command:g}), got {linearity_amplitude:g}"
        )
    geometry = sidelobe_geometry(config)
    searched = optics.fourier_twin() if hasattr(optics, "fourier_twin") else optics
    alignment = align(searched, geometry)
    calibration = calibrate(optics, FastSensor(geometry), alignment.best_flat) if last >= 1 else None
    linearity = None
    if calibration is not None and last >= 2:
        linearity = measure_linearity(optics, calibration, amplitude=linearity_amplitude)
    return BenchSetup(config, alignment, calibration, linearity)
