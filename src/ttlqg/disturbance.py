"""The identified disturbance model: per axis an atmosphere, vibrations and noise.

A :class:`DisturbanceModel` is what :func:`ttlqg.identify` finds (``.model`` of its result) and what a user can
also write by hand. It turns into the state-space model of the paper
(:meth:`DisturbanceModel.to_statespace`) and round-trips through JSON.

JSON schema (``schema = "ttlqg.disturbance_model"``, ``version = 2``)::

    {
      "schema": "ttlqg.disturbance_model", "version": 2,
      "fs": 1000.0,                        # Hz: the rate the model is for (identified at, or resampled to)
      "sampling": "exposure",              # what a frame measured: "exposure" (its average) or "point"
      "units": "arcsec",                   # measurement units (free text)
      "axes": [
        {"name": "tip",
         "atmosphere": {"coefficients": [a1, a2], "sigma": s,
                        "coefficients_stderr": [..] | null, "sigma_stderr": .. | null},
         "vibrations": [{"frequency": Hz, "damping": k, "sigma": s,
                         "frequency_stderr": Hz | null, "damping_stderr": .. | null,
                         "sigma_stderr": .. | null, "damping_determined": true}],
         "noise_sigma": s, "noise_sigma_stderr": .. | null,
         "residual": {"coefficients": [b1, ...], "sigma": s},   # optional
         "fit": {"log_psd_rms": .., "whittle_deviance": .., "n_bins": ..} | null}
      ],
      "mixing": [[c, -s], [s, c]] | null,  # optional: measured = mixing @ model axes
      "config": {...},                     # options of the identification
      "software_version": "0.1.0"
    }

Version 1 files (no ``sampling``) still load, as ``"exposure"``: a camera integrating over
the frame, which is what every sensor ttlqg reads does. ``sampling`` is what the
continuous-time form (:meth:`DisturbanceModel.continuous`, :mod:`ttlqg.continuous`) needs
to take the model to another rate (:meth:`DisturbanceModel.at_rate`).

Sigmas are in measurement units, frequencies in Hz, damping and AR coefficients are
dimensionless. The AR recursion is ``x_k = a1 x_{k-1} + a2 x_{k-2} + e_k``.

An axis may carry a **residual** (:class:`Residual`): an AR model of the innovations its
components leave, ``eps_k = b1 eps_{k-1} + ... + e_k``, for a spectrum the lines and the
atmosphere cannot describe alone (:mod:`ttlqg.innovations_model`). The key is written
only when an axis has one, so a model without is the file earlier versions wrote.

The axes of the model are independent processes. When the disturbance is coupled
across the measured axes (a vibration along a direction between tip and tilt shows on
both), ``mixing`` is the orthogonal matrix ``M`` that turns the model's axes into the
measured ones, ``y_k = M z_k``: the state-space model's ``C`` and ``V`` become ``M C``
and ``M V M^T``, and the measured series seen in the model's axes is
:meth:`DisturbanceModel.to_model_axes` (``z = M^T y``). Absent or null: the model's axes
are the measured ones.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .errors import ParameterError
from .innovations_model import InnovationsForm, innovations_form

if TYPE_CHECKING:
    from .continuous import ContinuousModel
from .models import StateSpace, ar_component, disturbance_model, vibration_coefficients, vibration_component
from .persistence import Document, DuplicateKeyError, dumps, loads
from .sampling_laws import SAMPLING_LAWS
from .spectra import ar_psd, vibration_psd

__all__ = [
    "Vibration",
    "Atmosphere",
    "Residual",
    "FitQuality",
    "AxisModel",
    "DisturbanceModel",
    "default_axis_names",
    "AXIS_NAMES",
    "SCHEMA",
    "SCHEMA_VERSION",
]

SCHEMA = "ttlqg.disturbance_model"
SCHEMA_VERSION = 2
AXIS_NAMES = ("tip", "tilt")
"""The names of two axes, the tip/tilt case ttlqg is for."""

CONFIG_KEYS = frozenset({
    "n_vibrations", "max_vibrations", "ar_order", "ar_orders", "band", "noise_edge", "n_samples", "nperseg",
    "residual_orders", "welch_averages", "refine", "escalate", "escalated_axes", "refine_delay", "adequacy_delays",
    "holdout",
    "decouple", "decoupling_angle_degrees", "decoupling_gain", "measured_axis_names",
    "injected",  # the demo's injected model
    "resampled_from",  # DisturbanceModel.at_rate: the rate, sampling and noise law of the source
})  # fmt: skip
"""What a model's ``config`` may hold: the identification's record of how it was made (a file with
another key is refused at load, by name; ``tests`` keep :func:`ttlqg.identify`'s keys among these)."""

MAX_SIGMA = 1e150
"""Largest standard deviation (units) a model may hold: its square and PSDs stay normal float64 numbers."""


def default_axis_names(n_axes: int) -> tuple[str, ...]:
    """The names ttlqg gives ``n_axes`` axes that were not named: ``tip, tilt`` for two, else ``axis0, axis1, ...``.

    Parameters
    ----------
    n_axes : int
        Number of axes.
    """
    return AXIS_NAMES if n_axes == len(AXIS_NAMES) else tuple(f"axis{i}" for i in range(n_axes))


@dataclass(frozen=True)
class Vibration:
    """A damped-oscillator vibration (paper, section 2.2).

    Attributes
    ----------
    frequency : float
        Natural frequency in Hz.
    damping : float
        Damping ratio (dimensionless).
    sigma : float
        Driving-noise standard deviation, in measurement units.
    frequency_stderr, damping_stderr, sigma_stderr : float or None
        One-sigma uncertainties from the fit (None when not fitted or not estimable).
    damping_determined : bool
        False when the peak is narrower than the PSD resolution: then only the
        vibration's variance is determined, not ``damping`` and ``sigma`` separately.
    """

    frequency: float
    damping: float
    sigma: float
    frequency_stderr: float | None = None
    damping_stderr: float | None = None
    sigma_stderr: float | None = None
    damping_determined: bool = True

    _ERRORS = ("frequency_stderr", "damping_stderr", "sigma_stderr")

    def variance(self, fs: float) -> float:
        """Variance of the vibration component (units squared)."""
        return float(vibration_component(self.frequency, self.damping, self.sigma, fs).output_variance()[0])


@dataclass(frozen=True)
class Atmosphere:
    """An autoregressive atmosphere ``x_k = sum_j a_j x_{k-j} + e_k``.

    Attributes
    ----------
    coefficients : tuple of float
        ``a_1 ... a_p``.
    sigma : float
        Driving-noise standard deviation, in measurement units.
    coefficients_stderr : tuple of float or None
        Uncertainties of the coefficients.
    sigma_stderr : float or None
        Uncertainty of ``sigma``.
    """

    coefficients: tuple[float, ...]
    sigma: float
    coefficients_stderr: tuple[float, ...] | None = None
    sigma_stderr: float | None = None


@dataclass(frozen=True)
class Residual:
    r"""An AR model of what an axis's components leave in their Kalman innovations.

    .. math::

        \varepsilon_k = \sum_{j=1}^{p} b_j \varepsilon_{k-j} + e_k, \qquad e_k \sim \mathcal N(0, \sigma^2),

    where :math:`\varepsilon` are the innovations of the axis's atmosphere, vibrations and
    noise (:meth:`AxisModel.innovations`). Identification adds one only where it predicts a
    held-back part of the series better (:func:`ttlqg.identify`); the axis is then the
    cascade of :meth:`ttlqg.innovations_model.InnovationsForm.with_residual`.

    Attributes
    ----------
    coefficients : tuple of float
        ``b_1 ... b_p`` (dimensionless).
    sigma : float
        Standard deviation of ``e``, in measurement units.
    """

    coefficients: tuple[float, ...]
    sigma: float

    @property
    def order(self) -> int:
        """Number of lags ``p``."""
        return len(self.coefficients)


@dataclass(frozen=True)
class FitQuality:
    """Goodness of fit of one axis.

    Attributes
    ----------
    log_psd_rms : float
        RMS of ``ln(data PSD) - ln(expected model PSD)`` over the fitted bins (nepers;
        about ``1 / sqrt(K)`` for a perfect model and a Welch estimate of ``K`` averages).
    whittle_deviance : float
        ``2 K sum(ln S + P / S)`` over the fitted bins (for comparing models).
    n_bins : int
        Number of bins used.
    flags : tuple of str
        What the fit could not settle, in words: a parameter left on a bound or at the
        optimiser's floor, a component that explains nothing. Empty for a clean fit;
        each flag was also logged as a WARNING.
    refined : bool
        True when the time-domain refinement (:mod:`ttlqg.identification.refine`) set the parameters.
    log_likelihood : float or None
        Gaussian log-likelihood of the series under the axis model (nats), when refined.
    adequacy : dict of int to float
        Per loop delay ``d`` (frames): the model's ``d``-step Kalman prediction error
        variance on a held-back tail of the series divided by that of a data-driven AR
        predictor trained on the rest (:func:`ttlqg.fit_ar_predictor`). Near 1: the
        model predicts as well as any linear predictor; above 1.05 it leaves
        performance on the table. Empty when not computed.
    """

    log_psd_rms: float
    whittle_deviance: float
    n_bins: int
    flags: tuple[str, ...] = ()
    refined: bool = False
    log_likelihood: float | None = None
    adequacy: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "flags", tuple(str(flag) for flag in self.flags))
        object.__setattr__(self, "adequacy", {int(d): float(r) for d, r in dict(self.adequacy).items()})


@dataclass(frozen=True)
class AxisModel:
    """The model of one axis: atmosphere, vibrations, measurement noise.

    Attributes
    ----------
    atmosphere : Atmosphere or None
        None for an axis with no atmospheric component.
    vibrations : tuple of Vibration
        Largest first.
    noise_sigma : float
        Measurement noise standard deviation, in units.
    noise_sigma_stderr : float or None
        Its uncertainty.
    name : str
        Axis name.
    fit : FitQuality or None
        Goodness of fit, when identified.
    residual : Residual or None
        An AR model of what the components leave in their innovations (None: they are white).
    """

    atmosphere: Atmosphere | None
    vibrations: tuple[Vibration, ...]
    noise_sigma: float
    noise_sigma_stderr: float | None = None
    name: str = ""
    fit: FitQuality | None = None
    residual: Residual | None = None

    def ar_components(self, fs: float) -> list[tuple[NDArray, float]]:
        """``(coefficients, sigma)`` of the atmosphere and each vibration, as AR components at ``fs`` Hz."""
        components = []
        if self.atmosphere is not None:
            components.append((np.asarray(self.atmosphere.coefficients, dtype=float), self.atmosphere.sigma))
        for v in self.vibrations:
            components.append((np.array(vibration_coefficients(v.frequency, v.damping, fs)), v.sigma))
        return components

    def innovations(self, fs: float, *, residual: bool = True) -> InnovationsForm:
        """The axis in innovations form (:mod:`ttlqg.innovations_model`), with its residual unless ``residual=False``.

        Parameters
        ----------
        fs : float
            Sampling frequency in Hz.
        residual : bool, optional
            Cascade the residual, where the axis has one. Default True.
        """
        form = innovations_form(self.ar_components(fs), self.noise_sigma)
        if residual and self.residual is not None:
            form = form.with_residual(self.residual.coefficients, self.residual.sigma)
        return form

    def residual_colouring(self, freqs: NDArray, fs: float) -> NDArray:
        r"""What the residual multiplies the components' PSD by: :math:`\sigma^2 / (s |1 - \sum b_j z^{-j}|^2)`.

        ``s`` is the components' innovation variance; ones where the axis has no residual.

        Parameters
        ----------
        freqs : ndarray, shape (n_freqs,)
            Frequencies in Hz.
        fs : float
            Sampling frequency in Hz.
        """
        if self.residual is None:
            return np.ones_like(freqs, dtype=float)
        b = np.asarray(self.residual.coefficients, dtype=float)
        z = np.exp(-2j * np.pi * np.outer(freqs, np.arange(1, b.size + 1)) / fs)
        whitening = np.abs(1.0 - z @ b) ** 2
        s = self.innovations(fs, residual=False).variance
        return self.residual.sigma**2 / (s * whitening)


@dataclass(frozen=True)
class DisturbanceModel(Document):
    """A multi-axis disturbance model with its sampling frequency.

    Attributes
    ----------
    axes : tuple of AxisModel
        One per measured axis (tip, tilt).
    fs : float
        Sampling frequency in Hz.
    units : str
        Measurement units (free text, for files and figures).
    config : dict
        Options that produced the model.
    mixing : tuple of tuple of float, optional
        Orthogonal ``(n_axes, n_axes)`` matrix from the model's axes to the measured
        ones (module docstring); None (default) when they are the same.
    sampling : {"exposure", "point"}, optional
        What a frame measured of the continuous disturbance: its average over the frame
        (default) or its value at one instant. Used only to take the model to another
        rate (:meth:`at_rate`).
    """

    SCHEMA = SCHEMA
    VERSION = SCHEMA_VERSION
    READS = (1, SCHEMA_VERSION)
    WHAT = "disturbance model"

    axes: tuple[AxisModel, ...]
    fs: float
    units: str = "units"
    config: dict[str, Any] = field(default_factory=dict)
    mixing: tuple[tuple[float, ...], ...] | None = None
    sampling: str = "exposure"

    def __post_init__(self) -> None:
        object.__setattr__(self, "fs", check.positive(self.fs, "fs"))
        if self.sampling not in SAMPLING_LAWS:
            raise ParameterError(f"sampling must be 'exposure' or 'point', got {self.sampling!r:.40}")
        object.__setattr__(self, "axes", tuple(self.axes))
        if not self.axes:
            raise ParameterError("axes must hold at least one AxisModel, got none")
        if self.mixing is not None:
            n = len(self.axes)
            try:
                matrix = np.array(self.mixing, dtype=float)
            except (TypeError, ValueError) as error:
                raise ParameterError(f"mixing must be a ({n}, {n}) matrix of numbers ({error})") from error
            if matrix.shape != (n, n) or not np.all(np.isfinite(matrix)):
                raise ParameterError(f"mixing must be a finite ({n}, {n}) matrix, got shape {matrix.shape}")
            if not np.allclose(matrix @ matrix.T, np.eye(n), atol=1e-9):
                raise ParameterError("mixing must be orthogonal (M @ M.T = I within 1e-9)")
            object.__setattr__(self, "mixing", tuple(tuple(float(v) for v in row) for row in matrix))

    @property
    def mixing_matrix(self) -> NDArray:
        """The mixing matrix ``M`` (identity when the model's axes are the measured ones)."""
        return np.eye(self.n_axes) if self.mixing is None else np.array(self.mixing)

    @property
    def measured_axis_names(self) -> tuple[str, ...]:
        """Names of the measured axes: the model's own unless a mixing turned them (then from ``config``)."""
        names = self.config.get("measured_axis_names") if self.mixing is not None else None
        if isinstance(names, list | tuple) and len(names) == self.n_axes:
            return tuple(str(name) for name in names)
        return tuple(axis.name for axis in self.axes)

    def to_model_axes(self, data: ArrayLike) -> NDArray:
        """A measured series seen in the model's axes: rows ``z_k = M^T y_k``.

        Parameters
        ----------
        data : array_like, shape (n_samples, n_axes)
            Measured series, in units.

        Returns
        -------
        ndarray, shape (n_samples, n_axes)
        """
        series = check.as_series(data, "data", min_length=1)
        if series.shape[1] != self.n_axes:
            raise ParameterError(f"data must have {self.n_axes} column(s) to match the model, got {series.shape[1]}")
        return series if self.mixing is None else series @ self.mixing_matrix

    @property
    def n_axes(self) -> int:
        """Number of axes."""
        return len(self.axes)

    def to_statespace(self, delay: float = 0) -> StateSpace:
        """The paper's state-space model, with ``delay`` frames of loop delay.

        Parameters
        ----------
        delay : float, optional
            Loop delay in frames (0: the undelayed disturbance model; fractional delays
            as in :meth:`ttlqg.StateSpace.with_delay`).

        Returns
        -------
        StateSpace
        """
        if any(axis.residual is not None for axis in self.axes):
            # Every axis in innovations form (its noise in its innovation state): the model's
            # filter Riccati solution is then its W, which the LQG verifies instead of solving.
            axes = [[axis.innovations(self.fs).component()] for axis in self.axes]
            noise = [0.0] * self.n_axes
        else:
            axes, noise = self._component_axes(), [a.noise_sigma for a in self.axes]
        model = disturbance_model(axes, noise, fs=self.fs)
        if self.mixing is not None:
            M = self.mixing_matrix
            model = StateSpace(model.A, model.B, M @ model.C, model.D, model.W, M @ model.V @ M.T, fs=model.fs)
        return model.with_delay(delay)

    def continuous(self, sampling: str | None = None) -> ContinuousModel:
        """The model's continuous-time form (:func:`ttlqg.continuous.continuous_form`).

        Parameters
        ----------
        sampling : {"exposure", "point"}, optional
            What a frame measured; default :attr:`sampling`.

        Returns
        -------
        ContinuousModel
            Its ``discretise(dt)`` is the exact discrete model over any interval; at
            ``dt = 1 / fs`` it reproduces this model (``.exact``; else ``.mismatch`` says by
            how much it misses).
        """
        from .continuous import continuous_form

        return continuous_form(self, sampling)

    def at_rate(self, fs: float, *, noise: str = "constant") -> DisturbanceModel:
        """The model at another frame rate, through its continuous-time form (:mod:`ttlqg.continuous`).

        Vibrations keep their frequency and damping (aliased where they lie above the new
        Nyquist frequency), the atmosphere its continuous poles; each sigma is matched to
        what a sensor of the new frame (``sampling``) sees of the continuous process.

        Parameters
        ----------
        fs : float
            The new frame rate in Hz.
        noise : {"constant", "photon"}, optional
            The measurement noise's variance per frame: kept (default), or in proportion to
            the frame rate (a photon-limited sensor).

        Returns
        -------
        DisturbanceModel
            This model when ``fs`` is its own rate (and the noise kept).

        Raises
        ------
        ParameterError
            An axis with a residual (no continuous-time form), a rate that is not positive,
            an unknown noise law.

        Examples
        --------
        >>> import ttlqg as tt
        >>> axis = tt.AxisModel(tt.Atmosphere((1.6, -0.64), 0.01), (tt.Vibration(40.0, 0.01, 0.005),), 0.02)
        >>> model = tt.DisturbanceModel((axis,), fs=1000.0)
        >>> half = model.at_rate(500.0)
        >>> round(half.axes[0].vibrations[0].frequency, 6), half.fs
        (40.0, 500.0)
        """
        return self.continuous().at_rate(fs, noise=noise)

    def _component_axes(self) -> list[list[StateSpace]]:
        """Each axis's AR components (atmosphere first), a zero-variance placeholder for a pure-noise axis."""
        axes = []
        for axis in self.axes:
            components = [vibration_component(v.frequency, v.damping, v.sigma, self.fs) for v in axis.vibrations]
            if axis.atmosphere is not None:
                components.insert(0, ar_component(axis.atmosphere.coefficients, axis.atmosphere.sigma))
            if not components:  # pure noise: a zero-variance placeholder state keeps shapes valid
                components = [ar_component([0.0], 0.0)]
            axes.append(components)
        return axes

    def psd(self, freqs: ArrayLike) -> NDArray:
        """One-sided model PSD of each measured axis, noise included, in units squared per Hz.

        With a mixing ``M`` the measured axis ``i`` sums the model axes' PSDs weighted
        by ``M[i, j]**2`` (the model's axes are independent).

        Parameters
        ----------
        freqs : array_like, shape (n_freqs,)
            Frequencies in Hz.

        Returns
        -------
        ndarray, shape (n_freqs, n_axes)
        """
        f = check.as_finite(freqs, "freqs").reshape(-1)
        own = np.stack(
            [
                self.component_psds(f, index).sum(axis=1) * axis.residual_colouring(f, self.fs)
                for index, axis in enumerate(self.axes)
            ],
            axis=1,
        )
        return own if self.mixing is None else own @ (self.mixing_matrix**2).T

    def component_psds(self, freqs: ArrayLike, axis: int) -> NDArray:
        """PSD of every component of one of the model's axes: columns atmosphere, vibrations..., noise.

        An axis with a residual has the sum of these times its residual's colouring
        (:meth:`AxisModel.residual_colouring`) as its PSD (:meth:`psd`).

        With a mixing, compare it with the data seen in the model's axes
        (:meth:`to_model_axes`).

        Parameters
        ----------
        freqs : array_like, shape (n_freqs,)
            Frequencies in Hz.
        axis : int
            Axis index.

        Returns
        -------
        ndarray, shape (n_freqs, 2 + n_vibrations)
            The atmosphere column is zero when the axis has none.
        """
        f = check.as_finite(freqs, "freqs").reshape(-1)
        model = self.axes[axis]
        columns = [
            np.zeros_like(f)
            if model.atmosphere is None
            else ar_psd(model.atmosphere.coefficients, model.atmosphere.sigma, f, self.fs)
        ]
        columns += [vibration_psd(v.frequency, v.damping, v.sigma, f, self.fs) for v in model.vibrations]
        columns.append(np.full_like(f, 2.0 * model.noise_sigma**2 / self.fs))
        return np.stack(columns, axis=1)

    def to_dict(self) -> dict[str, Any]:
        """The model as a JSON-ready dictionary (module docstring)."""
        return {
            **self.header(),
            "fs": self.fs,
            "units": self.units,
            "axes": [_axis_to_dict(axis) for axis in self.axes],
            "mixing": None if self.mixing is None else [list(row) for row in self.mixing],
            "sampling": self.sampling,
            "config": self.config,
        }

    def to_json(self, *, indent: int | None = 2) -> str:
        """The model as JSON text (:meth:`save` writes it to a file).

        Parameters
        ----------
        indent : int or None, optional
            JSON indentation.

        Returns
        -------
        str
        """
        return dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DisturbanceModel:
        """Build a model from :meth:`to_dict` output, checking schema and version.

        Parameters
        ----------
        data : dict
            Parsed JSON.

        Returns
        -------
        DisturbanceModel
        """
        version = cls.check(data)
        optional = ("units", "config", "mixing", "software_version") + (("sampling",) if version >= 2 else ())
        _fields(data, "model", ("schema", "version", "fs", "axes"), optional)
        axes_data = data["axes"]
        if not isinstance(axes_data, list) or not axes_data:
            raise ParameterError(f"model field 'axes' must be a non-empty list of axis objects, got {axes_data!r:.80}")
        axes = tuple(_axis_from_dict(axis, f"axes[{i}]") for i, axis in enumerate(axes_data))
        config = data.get("config", {})
        if not isinstance(config, dict):
            raise ParameterError(f"model field 'config' must be an object, got {type(config).__name__}")
        unknown = sorted(set(config) - CONFIG_KEYS)
        if unknown:
            raise ParameterError(f"unknown field(s) {unknown} in the model's config")
        units = data.get("units", "units")
        if not isinstance(units, str):
            raise ParameterError(f"model field 'units' must be a string, got {units!r:.40}")
        sampling = data.get("sampling", "exposure")  # version 1 has none: the sensors it was written for average
        if sampling not in SAMPLING_LAWS:
            raise ParameterError(f"model field 'sampling' must be 'exposure' or 'point', got {sampling!r:.40}")
        model = cls(axes=axes, fs=_number(data["fs"], "fs"), units=units, config=config, mixing=data.get("mixing"),
                    sampling=sampling)  # fmt: skip
        model.check_physics()
        return model

    def check_physics(self) -> None:
        """Refuse a model no disturbance can have: what :meth:`load` checks, naming the field.

        Every variance non-negative and representable (a standard deviation within
        ``[0, 1e150]``), every vibration's frequency inside ``(0, fs/2)`` and its damping in
        ``(0, 1]``, every atmosphere stationary (the roots of its AR polynomial inside the
        unit circle), and everything finite. A model file edited by hand, or made by another
        tool, fails here by field instead of later in a Riccati solver.

        Raises
        ------
        ParameterError
            Naming the field (``axes[0].vibrations[1].frequency``), its value and the range.
        """
        nyquist = self.fs / 2

        def within(value: float, field: str, low: float, high: float, *, open_low: bool = False,
                   open_high: bool = False) -> None:  # fmt: skip
            above = value > low if open_low else value >= low
            below = value < high if open_high else value <= high
            if not (np.isfinite(value) and above and below):
                interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
                raise ParameterError(f"model field {field} = {value!r:.40} must be in {interval}")

        for i, axis in enumerate(self.axes):
            within(axis.noise_sigma, f"axes[{i}].noise_sigma", 0.0, MAX_SIGMA)
            for j, vibration in enumerate(axis.vibrations):
                where = f"axes[{i}].vibrations[{j}]"
                within(vibration.frequency, f"{where}.frequency", 0.0, nyquist, open_low=True, open_high=True)
                within(vibration.damping, f"{where}.damping", 0.0, 1.0, open_low=True)
                within(vibration.sigma, f"{where}.sigma", 0.0, MAX_SIGMA)
            for where, part in ((f"axes[{i}].atmosphere", axis.atmosphere), (f"axes[{i}].residual", axis.residual)):
                if part is None:
                    continue
                within(part.sigma, f"{where}.sigma", 0.0, MAX_SIGMA)
                coefficients = np.asarray(part.coefficients, dtype=float)
                if not np.all(np.isfinite(coefficients)):
                    raise ParameterError(f"model field {where}.coefficients must be finite, got {coefficients}")
                roots = np.roots(np.concatenate(([1.0], -coefficients))) if coefficients.size else np.zeros(0)
                if roots.size and np.max(np.abs(roots)) >= 1.0:
                    raise ParameterError(
                        f"model field {where}.coefficients = {coefficients.tolist()[:8]} are not stationary (a root "
                        f"of modulus {np.max(np.abs(roots)):.6g} >= 1): the {where.split('.')[-1]}'s variance would "
                        "be infinite"
                    )

    @classmethod
    def from_json(cls, text: str) -> DisturbanceModel:
        """Read a model from JSON text (:meth:`load` reads a file).

        Parameters
        ----------
        text : str
            JSON text, as :meth:`to_json` writes it.

        Returns
        -------
        DisturbanceModel
        """
        try:
            data = loads(text)
        except DuplicateKeyError as error:
            raise ParameterError(f"model JSON text: {error}") from error
        except (json.JSONDecodeError, TypeError) as error:
            raise ParameterError(f"model JSON text: not valid JSON ({error})") from error
        return cls.from_dict(data)


def _axis_to_dict(axis: AxisModel) -> dict[str, Any]:
    atmosphere = None
    if axis.atmosphere is not None:
        atmosphere = {
            "coefficients": list(axis.atmosphere.coefficients),
            "sigma": axis.atmosphere.sigma,
            "coefficients_stderr": None
            if axis.atmosphere.coefficients_stderr is None
            else list(axis.atmosphere.coefficients_stderr),
            "sigma_stderr": axis.atmosphere.sigma_stderr,
        }
    written = {
        "name": axis.name,
        "atmosphere": atmosphere,
        "vibrations": [vars(v).copy() for v in axis.vibrations],
        "noise_sigma": axis.noise_sigma,
        "noise_sigma_stderr": axis.noise_sigma_stderr,
        "fit": None if axis.fit is None else {**vars(axis.fit), "flags": list(axis.fit.flags)},
    }
    if axis.residual is not None:  # only then: a model without one is the file earlier versions wrote
        written["residual"] = {"coefficients": list(axis.residual.coefficients), "sigma": axis.residual.sigma}
    return written


def _fields(data: Any, where: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """``data`` as an object with exactly these fields, or a ParameterError naming ``where`` and the field."""
    if not isinstance(data, dict):
        raise ParameterError(f"model field {where!r} must be an object, got {type(data).__name__}")
    missing = [name for name in required if name not in data]
    if missing:
        raise ParameterError(f"model field {where!r} lacks {', '.join(repr(m) for m in missing)}")
    unknown = sorted(set(data) - set(required) - set(optional))
    if unknown:
        raise ParameterError(
            f"model field {where!r} has unknown field(s) {unknown}; expected {list(required + optional)}"
        )
    return data


def _number(value: Any, where: str, *, optional: bool = False) -> Any:
    """A finite real number from JSON (not a bool, not a string), naming the field otherwise."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(f"model field {where!r} must be a number, got {value!r:.40}")
    number = float(value)
    if not np.isfinite(number):
        raise ParameterError(f"model field {where!r} must be finite, got {number!r}")
    return number


def _numbers(value: Any, where: str, *, optional: bool = False) -> tuple[float, ...] | None:
    if value is None and optional:
        return None
    if not isinstance(value, list):
        raise ParameterError(f"model field {where!r} must be a list of numbers, got {value!r:.40}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))


def _axis_from_dict(data: Any, where: str = "axes[0]") -> AxisModel:
    _fields(
        data, where, ("noise_sigma",), ("name", "atmosphere", "vibrations", "noise_sigma_stderr", "fit", "residual")
    )
    residual = None
    if data.get("residual") is not None:
        here = f"{where}.residual"
        r = _fields(data["residual"], here, ("coefficients", "sigma"))
        coefficients = _numbers(r["coefficients"], f"{here}.coefficients")
        if not coefficients:
            raise ParameterError(f"model field '{here}.coefficients' must hold at least one number")
        residual = Residual(coefficients, _number(r["sigma"], f"{here}.sigma"))  # type: ignore[arg-type]
    atmosphere = None
    if data.get("atmosphere") is not None:
        here = f"{where}.atmosphere"
        a = _fields(data["atmosphere"], here, ("coefficients", "sigma"), ("coefficients_stderr", "sigma_stderr"))
        atmosphere = Atmosphere(
            _numbers(a["coefficients"], f"{here}.coefficients"),  # type: ignore[arg-type]
            _number(a["sigma"], f"{here}.sigma"),
            _numbers(a.get("coefficients_stderr"), f"{here}.coefficients_stderr", optional=True),
            _number(a.get("sigma_stderr"), f"{here}.sigma_stderr", optional=True),
        )
    listed = data.get("vibrations", [])
    if not isinstance(listed, list):
        raise ParameterError(f"model field '{where}.vibrations' must be a list, got {listed!r:.40}")
    vibrations = []
    for index, v in enumerate(listed):
        here = f"{where}.vibrations[{index}]"
        _fields(
            v,
            here,
            ("frequency", "damping", "sigma"),
            ("frequency_stderr", "damping_stderr", "sigma_stderr", "damping_determined"),
        )
        determined = v.get("damping_determined", True)
        if not isinstance(determined, bool):
            raise ParameterError(f"model field '{here}.damping_determined' must be true or false, got {determined!r}")
        vibrations.append(
            Vibration(
                _number(v["frequency"], f"{here}.frequency"),
                _number(v["damping"], f"{here}.damping"),
                _number(v["sigma"], f"{here}.sigma"),
                *(_number(v.get(name), f"{here}.{name}", optional=True) for name in Vibration._ERRORS),
                determined,
            )
        )
    fit = None
    if data.get("fit") is not None:
        here = f"{where}.fit"
        f = _fields(
            data["fit"], here, ("log_psd_rms", "whittle_deviance", "n_bins"),
            ("flags", "refined", "log_likelihood", "adequacy"),
        )  # fmt: skip
        try:
            fit = FitQuality(**f)
        except (TypeError, ValueError) as error:
            raise ParameterError(f"model field {here!r} is malformed ({error})") from error
    name = data.get("name", "")
    if not isinstance(name, str):
        raise ParameterError(f"model field '{where}.name' must be a string, got {name!r:.40}")
    return AxisModel(
        atmosphere,
        tuple(vibrations),
        _number(data["noise_sigma"], f"{where}.noise_sigma"),
        _number(data.get("noise_sigma_stderr"), f"{where}.noise_sigma_stderr", optional=True),
        name,
        fit,
        residual,
    )
