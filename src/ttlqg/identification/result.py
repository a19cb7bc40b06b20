"""What :func:`ttlqg.identify` returns: the model with the spectrum and fits it came from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..disturbance import DisturbanceModel
from ..persistence import Document, as_array
from .quality import ADEQUACY_LIMIT
from .spectrum import WelchSpectrum, expected_welch_psd

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["IdentificationResult", "AxisFit"]


@dataclass(frozen=True)
class AxisFit:
    """The time-domain fit of one axis (:mod:`ttlqg.identification.refine`).

    Attributes
    ----------
    name : str
        The axis (in the model's axes).
    parameter_names : tuple of str
        The fitted parameters, in the order of ``covariance`` (reflection coefficients,
        log sigmas, frequencies in Hz, log dampings).
    covariance : ndarray or None, shape (n_parameters, n_parameters)
        Their covariance from the curvature of the likelihood; None when the fit held
        some parameters or kept its start.
    log_likelihood : float
        Gaussian log-likelihood of the series under the axis's model.
    n_scored : int
        Samples the likelihood was computed on.
    at_bounds : tuple of str
        Parameters the fit left on a bound.
    """

    name: str
    parameter_names: tuple[str, ...]
    covariance: NDArray | None
    log_likelihood: float
    n_scored: int
    at_bounds: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Every field, arrays as arrays (:mod:`ttlqg.persistence` writes them)."""
        return {
            "name": self.name,
            "parameter_names": list(self.parameter_names),
            "covariance": self.covariance,
            "log_likelihood": self.log_likelihood,
            "n_scored": self.n_scored,
            "at_bounds": list(self.at_bounds),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AxisFit:
        """Build from :meth:`to_dict` output (or a file's)."""
        covariance = data.get("covariance")
        return cls(
            str(data["name"]),
            tuple(str(n) for n in data["parameter_names"]),
            None if covariance is None else as_array(covariance, "covariance", ndim=2),
            float(data["log_likelihood"]),
            int(data["n_scored"]),
            tuple(str(n) for n in data.get("at_bounds", ())),
        )


@dataclass(frozen=True)
class IdentificationResult(Document):
    """An identified model with the Welch spectrum and the fits it came from.

    Attributes
    ----------
    model : DisturbanceModel
        The model (what a controller is designed from).
    spectrum : WelchSpectrum
        The Welch estimate of the whole series, in the model's axes (rotated by the
        model's ``mixing`` when it has one).
    fits : tuple of AxisFit
        The time-domain fit of each axis on the whole series; empty without
        refinement.
    """

    SCHEMA = "ttlqg.identification"
    WHAT = "identification result"

    model: DisturbanceModel
    spectrum: WelchSpectrum
    fits: tuple[AxisFit, ...] = ()

    @property
    def model_psd(self) -> NDArray:
        """The model's expected Welch estimate on :attr:`spectrum`'s bins, shape (n_freqs, n_axes)."""
        return expected_welch_psd(self.model, self.spectrum)

    @property
    def adequacy(self) -> list[dict[int, float]]:
        """Per axis: held-back prediction error of the model over a data-driven AR predictor's, per delay."""
        return [dict(axis.fit.adequacy) if axis.fit is not None else {} for axis in self.model.axes]

    @property
    def adequate(self) -> bool:
        """Every axis's verdict within :data:`ADEQUACY_LIMIT` (True when none was computed)."""
        return all(max(verdict.values(), default=0.0) <= ADEQUACY_LIMIT for verdict in self.adequacy)

    @property
    def flags(self) -> list[tuple[str, ...]]:
        """Per axis: what the fit could not settle (:class:`~ttlqg.FitQuality` flags)."""
        return [tuple(axis.fit.flags) if axis.fit is not None else () for axis in self.model.axes]

    def report(self) -> str:
        """The model in words and tables: per axis its components with errors, fit, verdict and flags."""
        from .report import identification_report

        return identification_report(self)

    def plot(self, *, title: str = "") -> Figure:
        """Data PSD against the model's expected estimate and each component (:mod:`ttlqg.plots`)."""
        from .figures import plot_identification

        return plot_identification(self, title=title)

    def to_dict(self) -> dict[str, Any]:
        """Header, the model's document, the spectrum's arrays and the fits (``save`` to ``.h5`` for arrays)."""
        s = self.spectrum
        spectrum = {"freqs": s.freqs, "psd": s.psd, "fs": s.fs, "nperseg": s.nperseg,
                    "averages": s.averages, "lag_weights": s.lag_weights}  # fmt: skip
        return {**self.header(), "model": self.model.to_dict(), "spectrum": spectrum,
                "fits": [fit.to_dict() for fit in self.fits]}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IdentificationResult:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)
        s = data["spectrum"]
        spectrum = WelchSpectrum(
            freqs=as_array(s["freqs"], "spectrum.freqs", ndim=1),
            psd=as_array(s["psd"], "spectrum.psd", ndim=2),
            fs=float(s["fs"]),
            nperseg=int(s["nperseg"]),
            averages=float(s["averages"]),
            lag_weights=as_array(s["lag_weights"], "spectrum.lag_weights", ndim=1),
        )
        fits = tuple(AxisFit.from_dict(fit) for fit in data.get("fits", ()))
        return cls(DisturbanceModel.from_dict(data["model"]), spectrum, fits)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, IdentificationResult):
            return NotImplemented
        return _same(self.to_dict(), other.to_dict())

    # Equal by value with arrays inside: not hashable.
    __hash__ = None  # type: ignore[assignment]


def _same(a: Any, b: Any) -> bool:
    """Equal documents, arrays compared by value (NaN equal to NaN)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return a is not None and b is not None and np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    return a == b
