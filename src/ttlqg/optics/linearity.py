"""Linearity of the FAST measurement: sweep each mode, measure all of them.

Inside the linear range a mode's own response has unit slope and the other modes stay
near zero; beyond it the fringes fade as the core leaves the focal-plane mask and the
response saturates (the paper's linearity figure).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from ..errors import ParameterError
from ..persistence import Document, as_array
from .calibration import Calibration, average_frames
from .protocol import Optics

__all__ = ["LinearityResult", "measure_linearity"]


@dataclass(frozen=True)
class LinearityResult(Document):
    """Responses of a linearity sweep.

    Attributes
    ----------
    modes : tuple of str
        Mode names.
    amplitudes : ndarray, shape (n_amplitudes,)
        Applied amplitudes (command units), symmetric about 0.
    response : ndarray, shape (n_modes, n_amplitudes, n_modes)
        ``response[i, a, j]``: measured mode ``j`` when mode ``i`` is at ``amplitudes[a]``.
    tolerance : float
        Allowed slope error and cross-talk defining the linear range.
    """

    SCHEMA = "ttlqg.fast_linearity"
    WHAT = "linearity sweep"

    modes: tuple[str, ...]
    amplitudes: NDArray
    response: NDArray
    tolerance: float

    def to_dict(self) -> dict[str, Any]:
        """Header and every field (:mod:`ttlqg.persistence`)."""
        return {**self.header(), "modes": list(self.modes), "amplitudes": self.amplitudes,
                "response": self.response, "tolerance": self.tolerance}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LinearityResult:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)
        return cls(tuple(str(m) for m in data["modes"]), as_array(data["amplitudes"], "amplitudes", ndim=1),
                   as_array(data["response"], "response", ndim=3), float(data["tolerance"]))  # fmt: skip

    def gain(self) -> NDArray:
        """``measured / applied`` of each swept mode, shape (n_modes, n_amplitudes) (NaN at 0)."""
        own = np.stack([self.response[i, :, i] for i in range(len(self.modes))])
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.amplitudes != 0, own / self.amplitudes, np.nan)

    def slopes(self, reach: float) -> tuple[NDArray, NDArray]:
        """Least-squares slopes (through 0) over ``|amplitude| <= reach``.

        Returns
        -------
        own : ndarray, shape (n_modes,)
            Each swept mode's slope on itself (1 is perfect).
        cross : ndarray, shape (n_modes,)
            Largest absolute slope of another mode (0 is perfect).
        """
        inside = np.abs(self.amplitudes) <= reach + 1e-12
        x = self.amplitudes[inside]
        n = len(self.modes)
        own, cross = np.empty(n), np.empty(n)
        for i in range(n):
            fitted = (x @ self.response[i, inside]) / (x @ x)
            own[i] = fitted[i]
            cross[i] = np.abs(np.delete(fitted, i)).max() if n > 1 else 0.0
        return own, cross

    def linear_range(self) -> NDArray:
        """Per mode, the largest sweep amplitude ``A`` such that over ``|a| <= A`` the fitted
        slope is within ``tolerance`` of 1 and every other mode's slope is below
        ``tolerance`` (0 if none).

        Slopes fitted over the whole range average the frame noise, which at the smallest
        amplitudes would otherwise dominate a point-by-point ratio; for the same reason
        the smallest range judged holds four non-zero amplitudes, and a small range that
        fails on noise alone does not hide a larger one that passes (the sensor's
        compression only grows with amplitude, so the passing ranges end at one reach).
        """
        ranges = np.zeros(len(self.modes))
        reaches = np.unique(np.abs(self.amplitudes[self.amplitudes != 0]))[1:]
        for i in range(len(self.modes)):
            for reach in reaches:
                own, cross = self.slopes(reach)
                if abs(own[i] - 1) <= self.tolerance and cross[i] <= self.tolerance:
                    ranges[i] = reach
        return ranges


def measure_linearity(
    optics: Optics,
    calibration: Calibration,
    *,
    amplitude: float = 0.5,
    n_amplitudes: int = 21,
    n_average: int = 4,
    tolerance: float = 0.05,
) -> LinearityResult:
    """Sweep each mode over ``[-amplitude, amplitude]`` around the best flat and measure all modes.

    Parameters
    ----------
    optics : Optics
        The bench.
    calibration : Calibration
        Its calibration (best flat and command matrix).
    amplitude : float, optional
        Largest amplitude, command units.
    n_amplitudes : int, optional
        Points of the sweep (odd includes 0).
    n_average : int, optional
        Frames averaged per point.
    tolerance : float, optional
        Slope error and cross-talk allowed inside the linear range. Default 5%.

    Returns
    -------
    LinearityResult
    """
    amplitude = check.positive(amplitude, "amplitude")
    # The sweep adds to the best flat; past the actuator's range the mirror clips and the
    # curve would record commands that were never applied.
    flat = float(np.max(np.abs(calibration.best_flat), initial=0.0))
    reach = float(optics.max_command) - flat
    if amplitude > reach:
        raise ParameterError(
            f"amplitude must be <= {reach:.4g}: the sweep adds to the best flat (largest mode {flat:.4g}) and "
            f"max_command is {optics.max_command:g}, beyond which commands are clipped; got {amplitude:g}"
        )
    amplitudes = np.linspace(-amplitude, amplitude, check.count(n_amplitudes, "n_amplitudes", minimum=3))
    n_modes = len(optics.modes)
    response = np.empty((n_modes, amplitudes.size, n_modes))
    optics.set_dm("flat", calibration.best_flat)
    for i in range(n_modes):
        for a, value in enumerate(amplitudes):
            poke = np.zeros(n_modes)
            poke[i] = value
            optics.set_dm("calibration", poke)
            response[i, a] = calibration.measure(average_frames(optics, n_average))
    optics.set_dm("calibration", np.zeros(n_modes))
    return LinearityResult(tuple(optics.modes), amplitudes, response, check.positive(tolerance, "tolerance"))
