r"""Identification of a disturbance model from open-loop telemetry (paper, section 2.2).

Per axis, on the one-sided Welch PSD with the paper's window (``METHOD_NOTES.md``):

1. **Power law**: a line in log-log space over ``band`` (default ``[fs/120, 0.49 fs]``;
   the paper's ends at ``fs/3``, which hides lines in the noise band); points more than
   three standard deviations above it are masked and the fit repeated until the mask
   settles. The masked points are the candidate vibration peaks.
2. **Measurement noise** from the PSD above ``noise_edge`` (default ``fs/3``):
   :math:`\sigma_v^2 = \langle P \rangle f_s / 2` (one-sided), with peaks in that band
   excluded by a chi-square threshold.
3. **Atmosphere**: AR(p) fitted to the log PSD with the peaks masked, plus the noise
   floor; stationarity is enforced by fitting reflection coefficients in (-1, 1), so
   :math:`a_1` of an AR(2) ranges over (-2, 2).
4. **Vibrations**, largest first (height above the power law), each fitted with lmfit
   (bounded least squares on the log PSD) in a window around its peak, over the
   background of everything fitted so far and with the other peaks masked: frequency
   bounded to one PSD bin around the detected peak, damping fitted as ``log k``,
   ``log sigma``. A peak a few bins wide is fitted through the *expected Welch
   estimate* of the oscillator (its autocovariance times the Hann window's lag
   weights), so the window's own broadening is not mistaken for damping. A peak
   narrower than one bin does not determine its damping; the model says so
   (``Vibration.damping_determined = False``): then only its variance is known.
5. A second pass refits the atmosphere with the vibrations in place and every
   vibration over the others (backfitting).
6. **Time-domain refinement** (:mod:`ttlqg.refine`, ``refine=True``): the series'
   Gaussian likelihood under the model is maximised, its standard errors reported;
   what the fit could not settle becomes a flag, and a verdict on a held-back tail
   (``FitQuality.adequacy``) says how the model predicts against a data-driven AR
   predictor.

Before any of this, two axes coupled by the disturbance are turned into the pair of
axes it is independent in (``decouple=True``, :func:`ttlqg.prediction.decoupling_rotation`),
when that predicts the series more than :data:`DECOUPLING_GAIN` better; the steps
above then run in those axes and the model records the rotation
(``DisturbanceModel.mixing``).

The log of a Welch estimate averaging ``K`` segments is biased by
:math:`\psi(K) - \ln K` (about ``-1/(2K)``); the fits include that offset so sigmas come
out unbiased. ``n_vibrations="auto"`` chooses the count per axis by BIC on the Whittle
likelihood of the whole-axis model.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import lmfit
import numpy as np
import scipy.ndimage
import scipy.signal
import scipy.special
import scipy.stats
from numpy.typing import ArrayLike, NDArray
from scipy.signal._peak_finding_utils import PeakPropertyWarning

from . import _validation as check
from .disturbance import AXIS_NAMES, Atmosphere, AxisModel, DisturbanceModel, FitQuality, Vibration
from .errors import ParameterError, ShapeError
from .models import _reflection_to_ar, vibration_coefficients
from .prediction import decoupling_rotation, fit_ar_predictors, rotation_matrix
from .refine import MAX_DAMPING, MIN_DAMPING, RefinedAxis, axis_innovation_filter, refine_atmosphere, refine_axis
from .series_checks import check_resolvable, check_sampling_frequency
from .spectra import ar_psd, vibration_psd, welch_psd, welch_window_length

__all__ = [
    "identify",
    "MIN_SAMPLES",
    "MAX_AUTO_AR_ORDER",
    "ADEQUACY_LIMIT",
    "WelchSpectrum",
    "welch_spectrum",
    "expected_welch_vibration",
    "expected_welch_psd",
]

logger = logging.getLogger(__name__)

MIN_SAMPLES = 256
"""Shortest series :func:`identify` accepts."""

_HANN_OVERLAP_CORRELATION = 0.1667  # Welch (1967): correlation of 50%-overlapped Hann segments
_HANN_BANDWIDTH_BINS = 1.5  # equivalent noise bandwidth of the Hann window, in bins
_MIN_DAMPING = 1e-5
_MAX_DAMPING = 0.5
_BROAD_PEAK_BINS = 12.0  # wider than this, the window's broadening is negligible
BACKFIT_ROUNDS = 2
"""Most rounds of backfitting after the first pass (stops when the model moves < 1%)."""


@dataclass(frozen=True)
class WelchSpectrum:
    """A Welch PSD with what the fits need to know about its statistics.

    Attributes
    ----------
    freqs : ndarray, shape (n_freqs,)
        Frequencies in Hz (DC removed).
    psd : ndarray, shape (n_freqs, n_axes)
        One-sided density, units squared per Hz.
    fs : float
        Sampling frequency in Hz.
    nperseg : int
        Window length in samples.
    averages : float
        Effective number of independent averages ``K`` (Welch's formula for 50% Hann).
    lag_weights : ndarray, shape (nperseg,)
        Normalised window autocorrelation, for expected Welch estimates.
    """

    freqs: NDArray
    psd: NDArray
    fs: float
    nperseg: int
    averages: float
    lag_weights: NDArray

    @property
    def bin_width(self) -> float:
        """Frequency resolution ``fs / nperseg`` in Hz."""
        return self.fs / self.nperseg

    @property
    def log_bias(self) -> float:
        """Mean of ``ln(estimate / expectation)``: :math:`\\psi(K) - \\ln K`."""
        return float(scipy.special.digamma(self.averages) - np.log(self.averages))


def welch_spectrum(data: ArrayLike, fs: float) -> WelchSpectrum:
    """The paper's Welch PSD of every axis, with its statistics.

    Parameters
    ----------
    data : array_like, shape (n_samples, n_axes)
        Open-loop series.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    WelchSpectrum
    """
    series = check.as_series(data, "data", min_length=MIN_SAMPLES)
    fs = check.positive(fs, "fs")
    nperseg = welch_window_length(series.shape[0])
    freqs, psd = welch_psd(series, fs, nperseg=nperseg)
    step = nperseg // 2
    segments = (series.shape[0] - nperseg) // step + 1
    averages = segments / (1.0 + 2.0 * _HANN_OVERLAP_CORRELATION**2 * (1.0 - 1.0 / segments))
    window = scipy.signal.get_window("hann", nperseg)
    padded = np.fft.rfft(window, 2 * nperseg)
    autocorrelation = np.fft.irfft(np.abs(padded) ** 2)[:nperseg]
    return WelchSpectrum(freqs, psd, fs, nperseg, float(averages), autocorrelation / autocorrelation[0])


def expected_welch_vibration(
    frequency: float, damping: float, sigma: float, spectrum: WelchSpectrum, bins: NDArray | None = None
) -> NDArray:
    r"""Expected Welch estimate of a vibration's PSD at ``spectrum.freqs`` (or its ``bins``).

    .. math::

        E[\hat P(f)] = \frac{2}{f_s}\Big[r(0) + 2\,\mathrm{Re}\sum_{\tau=1}^{M-1} \rho_w(\tau)\, r(\tau)
        e^{-i 2\pi f \tau / f_s}\Big],

    with :math:`r(\tau) = \mathrm{Re}(c\,p^\tau)` the oscillator's autocovariance
    (pole :math:`p`) and :math:`\rho_w` the normalised autocorrelation of the periodic
    Hann window of length :math:`M`, which is exactly

    .. math::

        \rho_w(\tau) = \frac{(M-\tau)(1 + \tfrac12\cos\alpha\tau)
        + \sin(\alpha\tau)(\cot\tfrac{\alpha}{2} - \tfrac12\cot\alpha)}{3M/2},
        \qquad \alpha = 2\pi/M.

    Every term of the sum is then a geometric series (or its derivative) in
    :math:`\tau`, summed in closed form: the cost is a few operations per frequency,
    not an FFT of the window length. For many frequencies at once an FFT of the lag
    sum is cheaper and is used instead; the two agree to 1e-12.

    Parameters
    ----------
    frequency, damping, sigma : float
        Vibration parameters (Hz, dimensionless, units).
    spectrum : WelchSpectrum
        Supplies ``fs``, the window length and the frequency grid.
    bins : ndarray of int, optional
        Evaluate only at these indices of ``spectrum.freqs``.

    Returns
    -------
    ndarray
        Units squared per Hz, one value per frequency (or bin).
    """
    fs, M = spectrum.fs, spectrum.nperseg
    if bins is None or len(bins) > M // 64:
        values = _expected_welch_vibration_fft(frequency, damping, sigma, spectrum)
        return values if bins is None else values[bins]
    freqs = spectrum.freqs[bins]
    r0, log_radius, angle, amplitude = _oscillator_autocovariance(frequency, damping, sigma, fs)
    alpha = 2 * np.pi / M
    omega = 2 * np.pi * freqs / fs
    sine_weight = (1 / np.tan(alpha / 2) - 0.5 / np.tan(alpha)) / 2j
    total = np.zeros(freqs.shape, dtype=complex)
    for gamma, pole_angle in ((amplitude, angle), (amplitude.conjugate(), -angle)):
        direct = _lag_sums(log_radius, pole_angle - omega, M)
        up = _lag_sums(log_radius, pole_angle + alpha - omega, M)
        down = _lag_sums(log_radius, pole_angle - alpha - omega, M)
        total += gamma * (direct[1] + 0.25 * (up[1] + down[1]) + sine_weight * (up[0] - down[0]))
    # sum_tau rho r e^{-i w tau} = total / (2 * 1.5 M) (r is half of c p^tau + conj).
    window_sum = total / (3.0 * M)
    return (2.0 / fs) * (r0 + 2.0 * window_sum.real)


def _oscillator_autocovariance(
    frequency: float, damping: float, sigma: float, fs: float
) -> tuple[float, float, float, complex]:
    """Autocovariance of a vibration as ``r(t) = Re(c p^t)``: returns ``r(0)``, ``ln|p|``, ``arg p``, ``c``."""
    a1, a2 = vibration_coefficients(frequency, damping, fs)
    log_radius = -2 * np.pi * damping * frequency / fs
    angle = 2 * np.pi * np.sqrt(1 - damping**2) * frequency / fs
    radius = np.exp(log_radius)
    r0 = sigma**2 * (1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1**2))
    r1 = a1 * r0 / (1 - a2)  # Yule-Walker: r(1) = a1 r(0) + a2 r(1)
    # r(0) = Re c and r(1) = Re(c p) fix c.
    amplitude = complex(r0, (r0 * radius * np.cos(angle) - r1) / (radius * np.sin(angle)))
    return float(r0), float(log_radius), float(angle), amplitude


def _lag_sums(log_radius: float, phase: NDArray, M: int) -> tuple[NDArray, NDArray]:
    """``sum_{t=1}^{M-1} q^t`` and ``sum_{t=1}^{M-1} (M - t) q^t`` for ``q = exp(log_radius + i phase)``."""
    n = M - 1
    exponent = log_radius + 1j * phase
    q = np.exp(exponent)
    q_n = np.exp(n * exponent)
    one_minus = -np.expm1(exponent)
    plain = q * (1 - q_n) / one_minus
    weighted_by_t = q * (1 - (n + 1) * q_n + n * q_n * q) / one_minus**2
    return plain, M * plain - weighted_by_t


def _expected_welch_vibration_fft(frequency: float, damping: float, sigma: float, spectrum: WelchSpectrum) -> NDArray:
    """:func:`expected_welch_vibration` at every bin, the lag sum done by one FFT."""
    _, log_radius, angle, coefficient = _oscillator_autocovariance(frequency, damping, sigma, spectrum.fs)
    lags = np.arange(spectrum.nperseg)
    phase = angle * lags
    envelope = np.exp(lags * log_radius) * spectrum.lag_weights
    autocovariance = envelope * (coefficient.real * np.cos(phase) - coefficient.imag * np.sin(phase))
    autocovariance[1:] *= 2.0
    values = np.fft.rfft(autocovariance).real * (2.0 / spectrum.fs)
    return values[1 : spectrum.freqs.size + 1]


def expected_welch_psd(model: DisturbanceModel, spectrum: WelchSpectrum) -> NDArray:
    """Expected Welch estimate of a model's PSD on the grid of ``spectrum``, per axis of the model.

    With a mixing (``model.mixing``) compare it with the data seen in the model's
    axes, ``welch_spectrum(model.to_model_axes(data), fs)``.

    Vibrations are smeared by the window as the estimate smears them (their expected
    Welch estimate); the atmosphere and the noise are smooth and enter as they are.

    Parameters
    ----------
    model : DisturbanceModel
        The model (same ``fs`` as the spectrum).
    spectrum : WelchSpectrum
        The estimate's grid and window (:func:`welch_spectrum`).

    Returns
    -------
    ndarray, shape (n_freqs, n_axes)
        Units squared per Hz.
    """
    if not np.isclose(model.fs, spectrum.fs):
        raise ParameterError(f"model.fs={model.fs:g} Hz must equal the spectrum's fs={spectrum.fs:g} Hz")
    return np.stack([_axis_psd(axis, spectrum) for axis in model.axes], axis=1)


MAX_AUTO_AR_ORDER = 6
"""Largest atmosphere order ``ar_order="auto"`` tries."""

ADEQUACY_LIMIT = 1.05
"""Adequacy ratio above which a model is said to leave performance on the table."""

DECOUPLING_GAIN = 0.01
"""Least relative decrease of the one-step error for which the axes are rotated.

Below 1% a controller's variance changes by less than the verdict resolves, and the
model keeps the sensor's own axes (easier to read against the data)."""


def identify(
    data: ArrayLike,
    fs: float,
    n_vibrations: int | str = 10,
    ar_order: int | str = 2,
    *,
    band: tuple[float, float] | None = None,
    noise_edge: float | None = None,
    max_vibrations: int = 10,
    units: str = "units",
    axis_names: tuple[str, ...] | None = None,
    refine: bool = True,
    refine_delay: int = 1,
    adequacy_delays: tuple[int, ...] = (1, 2),
    holdout: float = 0.2,
    max_ar_order: int = MAX_AUTO_AR_ORDER,
    decouple: bool = True,
    escalate: bool = True,
) -> DisturbanceModel:
    """Identify a disturbance model from open-loop telemetry.

    The PSD fit of the module docstring gives a first model; the time-domain
    refinement (:mod:`ttlqg.refine`) then maximises the series' Gaussian likelihood
    under it. The adequacy verdict (``model.axes[i].fit.adequacy``) is computed
    with a model identified without the last ``holdout`` of the series, scored on that
    tail against a data-driven AR predictor trained on the rest; the returned model
    is then refined once more on the whole series.

    Parameters
    ----------
    data : array_like, shape (n_samples,) or (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) measurements, in units; at least
        :data:`MIN_SAMPLES` samples, all finite.
    fs : float
        Sampling frequency in Hz.
    n_vibrations : int or "auto", optional
        Vibrations per axis (the paper's fixed count, default 10; fewer if fewer
        peaks stand out), or ``"auto"`` to choose by BIC up to ``max_vibrations``.
    ar_order : int or "auto", optional
        Order of the atmospheric AR model (0 for none), or ``"auto"``: the order up
        to ``max_ar_order`` with the lowest BIC of the time-domain likelihood.
        Default 2.
    band : (float, float), optional
        Frequency range (Hz) searched for peaks and used for the power law; default
        ``(fs/120, 0.49 fs)``: the paper stops at ``fs/3``, but lines inside the noise
        band are real too (left out, the noise level absorbs them and the model
        predicts several times worse than the data allow).
    noise_edge : float, optional
        Left edge (Hz) of the band the measurement noise is measured in; default ``fs/3``.
    max_vibrations : int, optional
        Cap for ``n_vibrations="auto"``. Default 10.
    units : str, optional
        Measurement units, recorded in the model.
    axis_names : tuple of str, optional
        Axis names; default ``("tip", "tilt")`` for two axes.
    refine : bool, optional
        Refine the PSD fit in the time domain (default True).
    refine_delay : int, optional
        1 (default): maximum likelihood; ``d > 1``: minimise the ``d``-step
        prediction error instead (for a loop with that delay).
    adequacy_delays : tuple of int, optional
        Delays (frames) the adequacy verdict is computed for; empty to skip it.
    holdout : float, optional
        Share of the series, at its end, held back for the verdict. Default 0.2.
    max_ar_order : int, optional
        Largest order ``ar_order="auto"`` considers. Default :data:`MAX_AUTO_AR_ORDER`.
    decouple : bool, optional
        For two axes: model them in the rotated pair the disturbance is independent in,
        when that gains more than :data:`DECOUPLING_GAIN` (module docstring; the
        rotation is chosen on the training part). Default True.
    escalate : bool, optional
        With a fixed ``ar_order`` and refinement: an axis whose verdict exceeds
        :data:`ADEQUACY_LIMIT` is identified again with ``ar_order="auto"``, and the
        model that predicts the held-back tail better is kept (:func:`_escalate`).
        Default True; it costs time only where the verdict finds the model wanting.

    Returns
    -------
    DisturbanceModel
        Fitted values, standard errors, flags, adequacy and goodness of fit.
    """
    fs = check_sampling_frequency(fs)
    series = check.as_series(data, "data", min_length=MIN_SAMPLES)
    n_axes = series.shape[1]
    names = axis_names or (AXIS_NAMES if n_axes == 2 else tuple(f"axis{i}" for i in range(n_axes)))
    if len(names) != n_axes:
        raise ShapeError(f"axis_names must have {n_axes} entries, got {len(names)}")
    check_resolvable(series, names)
    automatic_order = isinstance(ar_order, str)
    if automatic_order:
        if ar_order != "auto":
            raise ParameterError(f"ar_order must be a non-negative integer or 'auto', got {ar_order!r}")
        max_ar_order = check.count(max_ar_order, "max_ar_order", minimum=1)
        order = 2
    else:
        order = check.count(ar_order, "ar_order")
    max_vibrations = check.count(max_vibrations, "max_vibrations")
    if isinstance(n_vibrations, str):
        if n_vibrations != "auto":
            raise ParameterError(f"n_vibrations must be a non-negative integer or 'auto', got {n_vibrations!r}")
        automatic, count = True, max_vibrations
    else:
        automatic, count = False, check.count(n_vibrations, "n_vibrations")
    low, high = (fs / 120, 0.49 * fs) if band is None else (float(band[0]), float(band[1]))
    if not 0 < low < high <= fs / 2:
        raise ParameterError(f"band must satisfy 0 < low < high <= fs/2 = {fs / 2:g} Hz, got {(low, high)}")
    edge = fs / 3 if noise_edge is None else check.positive(noise_edge, "noise_edge")
    if edge >= fs / 2:
        raise ParameterError(f"noise_edge must be below fs/2 = {fs / 2:g} Hz, got {edge:g}")
    refine_delay = check.frame_count(refine_delay, "refine_delay", minimum=1)
    delays = tuple(check.frame_count(d, "adequacy_delays", minimum=1) for d in adequacy_delays)
    holdout = check.real_scalar(holdout, "holdout")
    if not 0.0 <= holdout <= 0.5:
        raise ParameterError(f"holdout must be in [0, 0.5], got {holdout:g}")
    n_samples = series.shape[0]
    split = n_samples - round(holdout * n_samples)
    if delays and (split < MIN_SAMPLES or n_samples - split < 64):
        logger.info("series too short for a held-back tail (%d samples): no adequacy verdict", n_samples)
        delays, split = (), n_samples
    if not delays:
        split = n_samples
    mixing, angle, gain, measured_names = None, 0.0, 0.0, names
    if decouple and n_axes == 2 and split >= 64:
        angle, gain = decoupling_rotation(series[:split])
        if gain > DECOUPLING_GAIN:
            rotation = rotation_matrix(angle)
            series = series @ rotation  # the model's axes, z = M^T y
            mixing = tuple(tuple(row) for row in rotation)
            measured_names, names = names, tuple(f"{name}'" for name in names)
            logger.info("axes rotated by %.1f deg: each predicted alone, %.1f%% better", np.rad2deg(angle), 100 * gain)
        else:
            angle = 0.0

    def psd_fit(part: NDArray) -> tuple[WelchSpectrum, list[AxisModel]]:
        spectrum = welch_spectrum(part, fs)
        axes = [
            _identify_axis(spectrum, spectrum.psd[:, i], (low, high), edge, order, count, automatic, names[i])
            for i in range(n_axes)
        ]
        return spectrum, axes

    head = series[:split]
    _, axes = psd_fit(head)
    at_bounds: list[tuple[str, ...]] = [() for _ in range(n_axes)]
    likelihoods: list[float | None] = [None] * n_axes
    if refine:
        if automatic_order:
            axes = [_choose_ar_order(axis, head[:, i], fs, max_ar_order) for i, axis in enumerate(axes)]
        refined = _refine_axes(axes, head, fs, refine_delay, multi_start=True)
        axes = [r.axis for r in refined]
    adequacy: list[dict[int, float]] = [{} for _ in range(n_axes)]
    tried_auto = [automatic_order] * n_axes
    if delays:
        adequacy = _adequacy(axes, series, split, fs, delays)
        if refine and escalate and not automatic_order:
            axes, adequacy, tried_auto = _escalate(
                axes, adequacy, series, split, fs, refine_delay, delays, max_ar_order
            )
        if refine:  # the same model, now refined on everything (a few steps from the head's optimum)
            refined = _refine_axes(axes, series, fs, refine_delay, multi_start=False, max_iterations=2)
            axes = [r.axis for r in refined]
        else:
            _, axes = psd_fit(series)
    if refine:
        at_bounds = [r.at_bounds for r in refined]
        likelihoods = [r.log_likelihood for r in refined]
    spectrum = welch_spectrum(series, fs)
    final = []
    for i, axis in enumerate(axes):
        axis, line_flags = _line_powers(axis, spectrum, spectrum.psd[:, i])
        total = _axis_psd(axis, spectrum)
        flags = line_flags + _flags(axis, spectrum, spectrum.psd[:, i], total, at_bounds[i], adequacy[i], tried_auto[i])
        for flag in flags:
            logger.warning("axis %s: %s", axis.name, flag)
        quality = _quality(spectrum, spectrum.psd[:, i], total, flags, refine, likelihoods[i], adequacy[i])
        final.append(replace(axis, fit=quality))
    config = {
        "n_vibrations": n_vibrations,
        "max_vibrations": max_vibrations,
        "ar_order": ar_order,
        "ar_orders": [0 if a.atmosphere is None else len(a.atmosphere.coefficients) for a in final],
        "band": [low, high],
        "noise_edge": edge,
        "n_samples": int(n_samples),
        "nperseg": spectrum.nperseg,
        "welch_averages": spectrum.averages,
        "refine": bool(refine),
        "escalate": bool(escalate),
        "escalated_axes": [
            name for name, tried in zip(names, tried_auto, strict=True) if tried and not automatic_order
        ],
        "refine_delay": refine_delay,
        "adequacy_delays": list(delays),
        "holdout": holdout if delays else 0.0,
        "decouple": bool(decouple),
        "decoupling_angle_degrees": float(np.rad2deg(angle)),
        "decoupling_gain": gain,
        "measured_axis_names": list(measured_names),
    }
    return DisturbanceModel(axes=tuple(final), fs=fs, units=units, config=config, mixing=mixing)


def _refine_axes(
    axes: list[AxisModel], series: NDArray, fs: float, delay: int, *, multi_start: bool, max_iterations: int = 30
) -> list[RefinedAxis]:
    """:func:`ttlqg.refine.refine_axis` on every axis, the axes in parallel threads.

    The filter passes (scipy's ``sosfilt``, LAPACK) release the GIL, so two axes take
    about the time of one on two cores.
    """

    def one(index: int) -> RefinedAxis:
        return refine_axis(
            axes[index], series[:, index], fs, delay=delay, multi_start=multi_start, max_iterations=max_iterations
        )

    workers = min(len(axes), os.cpu_count() or 1)
    if workers <= 1:
        return [one(i) for i in range(len(axes))]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(one, range(len(axes))))


def _choose_ar_order(axis: AxisModel, series: NDArray, fs: float, max_order: int) -> AxisModel:
    """The atmosphere order with the lowest BIC of the time-domain likelihood, vibrations held.

    Every order from 0 to ``max_order`` starts from the PSD fit's noise and from a
    Yule-Walker fit of the order to the series itself, and is refined over the
    atmosphere and the noise alone (:func:`ttlqg.refine.refine_atmosphere`).
    """
    y = series - series.mean()
    results = []
    for order in range(0, max_order + 1):
        candidate = replace(axis, atmosphere=None if order == 0 else _yule_walker_atmosphere(y, order))
        fitted = refine_atmosphere(candidate, y, fs)
        # Per-sample likelihoods on a common count: each fit leaves out its own burn-in.
        results.append((_bic(fitted, order, axis, y.size), order, fitted.axis))
    _, order, chosen = min(results, key=lambda item: item[0])
    logger.info("axis %s: BIC chose an AR(%d) atmosphere", axis.name, order)
    return chosen


def _extend_ar_order(axis: AxisModel, series: NDArray, fs: float, max_order: int) -> AxisModel:
    """A refined axis with a higher atmosphere order, if BIC prefers one; else the axis itself.

    Each order above the axis's own starts twice, from its atmosphere with zero
    coefficients appended (the same model, so no worse) and from a Yule-Walker fit of
    the series (a different optimum, often the better one for a coloured floor), and is
    refined over the atmosphere and the noise: two starts instead of the pole grid of
    :func:`_choose_ar_order`, a fraction of its cost.
    """
    y = series - series.mean()
    current = 0 if axis.atmosphere is None else len(axis.atmosphere.coefficients)
    if current == 0 or current >= max_order:
        return axis
    base = replace(axis, fit=None)
    start = refine_axis(base, y, fs, multi_start=False, free="atmosphere", max_iterations=1)
    results = [(_bic(start, current, axis, y.size), current, axis)]
    for order in range(current + 1, max_order + 1):
        assert axis.atmosphere is not None
        padded = (*axis.atmosphere.coefficients, *([0.0] * (order - current)))
        starts = (
            replace(axis.atmosphere, coefficients=padded),  # the axis's own model: never worse
            _yule_walker_atmosphere(y, order),  # the series' own AR, its own sigma
        )
        for atmosphere in starts:
            fitted = refine_axis(
                replace(axis, atmosphere=atmosphere), y, fs, multi_start=False, free="atmosphere", max_iterations=20
            )
            results.append((_bic(fitted, order, axis, y.size), order, fitted.axis))
    _, order, chosen = min(results, key=lambda item: item[0])
    logger.info("axis %s: BIC chose an AR(%d) atmosphere", axis.name, order)
    return chosen


def _bic(fitted: RefinedAxis, order: int, axis: AxisModel, n: int) -> float:
    """BIC of a refined axis with an AR(order) atmosphere (per-sample likelihood on ``n`` samples)."""
    parameters = (order + 1 if order else 0) + 3 * len(axis.vibrations) + 1
    return float(n * np.log(fitted.prediction_error_variance) + parameters * np.log(n))


def _yule_walker_atmosphere(y: NDArray, order: int) -> Atmosphere:
    """AR(order) of the series itself by Yule-Walker (Levinson-Durbin), as a starting point."""
    n = y.size
    spectrum = np.fft.rfft(y, 2 * n)
    autocovariance = np.fft.irfft(np.abs(spectrum) ** 2)[: order + 1] / n
    reflection = _levinson_reflection(autocovariance, order)
    coefficients = _reflection_to_ar(reflection)
    variance = autocovariance[0] * np.prod(1 - reflection**2)
    return Atmosphere(tuple(float(c) for c in coefficients), float(np.sqrt(max(variance, 1e-300))))


def _escalate(
    axes: list[AxisModel],
    adequacy: list[dict[int, float]],
    series: NDArray,
    split: int,
    fs: float,
    delay: int,
    delays: tuple[int, ...],
    max_order: int,
) -> tuple[list[AxisModel], list[dict[int, float]], list[bool]]:
    """Axes the verdict finds wanting, identified again with the BIC-chosen atmosphere order.

    The paper's AR(2) atmosphere cannot follow every smooth spectrum (a coloured noise
    floor, a bend the power law misses). Where an axis's verdict exceeds
    :data:`ADEQUACY_LIMIT`, its atmosphere order is chosen by BIC on the training part
    (:func:`_choose_ar_order`, from the refined vibrations), the axis refined again, and
    the new model kept only if it predicts the held-back tail better: the tail decides,
    not the training fit. Returns the axes, their verdicts and which axes were tried.
    """
    poor = [i for i, verdict in enumerate(adequacy) if max(verdict.values(), default=0.0) > ADEQUACY_LIMIT]
    tried = [i in poor for i in range(len(axes))]
    if not poor:
        return axes, adequacy, tried
    head = series[:split]
    extended = {i: _extend_ar_order(axes[i], head[:, i], fs, max_order) for i in poor}
    changed = [i for i in poor if extended[i] is not axes[i]]
    if not changed:  # BIC kept every order: nothing new to score
        return axes, adequacy, tried
    # From the extended atmosphere, every parameter again (a few steps: the rest is refined already).
    refined = _refine_axes([extended[i] for i in changed], head[:, changed], fs, delay, multi_start=False)
    candidates = list(axes)
    for i, result in zip(changed, refined, strict=True):
        candidates[i] = result.axis
    # The verdict's predictor is coupled across all axes: score every axis, keep per axis.
    verdicts = _adequacy(candidates, series, split, fs, delays)
    kept, kept_verdicts = list(axes), list(adequacy)
    for i in changed:
        if max(verdicts[i].values()) < max(adequacy[i].values()):
            kept[i], kept_verdicts[i] = candidates[i], verdicts[i]
            order = 0 if candidates[i].atmosphere is None else len(candidates[i].atmosphere.coefficients)
            logger.info(
                "axis %s: an AR(%d) atmosphere predicts the held-back tail better (%.3g against %.3g)",
                axes[i].name,
                order,
                max(verdicts[i].values()),
                max(adequacy[i].values()),
            )
    return kept, kept_verdicts, tried


def _adequacy(
    axes: list[AxisModel], series: NDArray, split: int, fs: float, delays: tuple[int, ...]
) -> list[dict[int, float]]:
    """Per axis and delay: the model's d-step error on the tail over the AR predictor's (trained on the head)."""
    head = series[:split]
    centred = series - head.mean(axis=0)
    verdict: list[dict[int, float]] = [{} for _ in axes]
    horizon = max(delays)
    filters = [axis_innovation_filter(axis, fs, max_delay=horizon) for axis in axes]
    for d, predictor in zip(delays, fit_ar_predictors(head, delays), strict=True):
        context = split - predictor.order - d + 1
        reference = predictor.error_variance(series[context:])
        for i, innovation in enumerate(filters):
            model_error = np.mean(innovation.errors(centred[:, i], d)[split:] ** 2)
            verdict[i][d] = float(model_error / reference[i]) if reference[i] > 0 else float("inf")
    return verdict


LINE_DAMPING_FLOOR = 1e-9
"""Least damping a sharp line is given to carry its measured variance (pole radius 1 - 1e-9 omega)."""

LINE_POWER_TOLERANCE = 0.1
"""Relative error of a sharp line's variance beyond which it is set from the data's power."""


def _line_powers(axis: AxisModel, spectrum: WelchSpectrum, psd: NDArray) -> tuple[AxisModel, tuple[str, ...]]:
    """Sharp lines with the variance the data show: a line with no measurable width keeps its power.

    A vibration whose damping ended on its floor (:data:`ttlqg.refine.MIN_DAMPING`) is
    narrower than anything the record resolves: a deterministic line, or nearly. Its
    likelihood then fixes the driving noise (how fast the phase wanders) but not the
    stationary variance (the amplitude is an initial condition), and a fit can leave it
    far below the data's. Its power is measured instead: the data's Welch PSD in excess
    of the rest of the model, summed over the line's bins (within four bins of it, where
    the Hann window puts all but ~1e-4 of it), and shared among the lines in those bins
    in proportion to their model variances. Lines off by more than
    :data:`LINE_POWER_TOLERANCE` get their sigma scaled, and a flag says so.
    """
    sharp = [i for i, v in enumerate(axis.vibrations) if not v.damping_determined or v.damping <= 1.01 * MIN_DAMPING]
    if not sharp:
        return axis, ()
    fs, freqs = spectrum.fs, spectrum.freqs
    df = freqs[1] - freqs[0]
    own = {i: expected_welch_vibration(axis.vibrations[i].frequency, axis.vibrations[i].damping,
                                       axis.vibrations[i].sigma, spectrum) for i in sharp}  # fmt: skip
    rest = _axis_psd(axis, spectrum) - sum(own.values())
    excess = np.clip(psd - rest, 0.0, None)
    near = {i: np.abs(freqs - axis.vibrations[i].frequency) <= 4 * df for i in sharp}
    vibrations, flags, done = list(axis.vibrations), [], set()
    for i in sharp:
        if i in done:
            continue
        group, window = [i], near[i].copy()
        grown = True
        while grown:  # lines whose bins overlap share one measurement
            grown = False
            for j in sharp:
                if j not in group and np.any(window & near[j]):
                    group.append(j)
                    window |= near[j]
                    grown = True
        done.update(group)
        measured = float(excess[window].sum() * df)
        modelled = sum(vibrations[j].variance(fs) for j in group)
        if modelled <= 0 or measured <= 0 or abs(measured / modelled - 1.0) <= LINE_POWER_TOLERANCE:
            continue
        # The stationary variance goes as sigma^2 / damping: the damping moves, so the driving
        # noise the likelihood chose (what sets the Kalman filter's tracking) stays.
        ratio = modelled / measured
        for j in group:
            v = vibrations[j]
            damping = float(np.clip(v.damping * ratio, LINE_DAMPING_FLOOR, MAX_DAMPING))
            vibrations[j] = replace(v, damping=damping, damping_stderr=None, damping_determined=False)
            if damping in (LINE_DAMPING_FLOOR, MAX_DAMPING):  # out of reach by damping: the sigma makes up the rest
                wanted = measured * vibrations[j].variance(fs) / sum(vibrations[k].variance(fs) for k in group)
                vibrations[j] = replace(vibrations[j], sigma=v.sigma * np.sqrt(wanted / vibrations[j].variance(fs)))
        where = ", ".join(f"{vibrations[j].frequency:.4g}" for j in group)
        floor = any(axis.vibrations[j].damping <= 1.01 * MIN_DAMPING for j in group)
        width = "no measurable width: damping at its floor" if floor else "narrower than a PSD bin"
        flags.append(
            f"sharp line at {where} Hz ({width}): its variance was set from "
            f"the data's power ({measured:.3g} units^2; the fit had {modelled:.3g})"
        )
    return replace(axis, vibrations=tuple(vibrations)), tuple(flags)


def _flags(
    axis: AxisModel,
    spectrum: WelchSpectrum,
    psd: NDArray,
    total: NDArray,
    at_bounds: tuple[str, ...],
    adequacy: dict[int, float],
    tried_auto: bool = False,
) -> tuple[str, ...]:
    """What the final model of an axis (expected Welch PSD ``total``) could not settle, in words."""
    flags = []
    if axis.atmosphere is not None:
        own = ar_psd(axis.atmosphere.coefficients, axis.atmosphere.sigma, spectrum.freqs, spectrum.fs)
        if np.max(own / total) < 1e-3:
            flags.append(
                f"the atmosphere explains nothing (sigma {axis.atmosphere.sigma:.3g} at the optimiser's floor): "
                "its low frequencies are carried by the other components"
            )
    for name in at_bounds:
        if name.endswith("damping") and "vibration" in name:
            continue  # reported below with the vibration's own words
        if name == "noise sigma":
            flags.append("noise sigma at its lower bound: the series looks noiseless to the model")
        else:
            flags.append(f"{name} ended on its bound")
    for v in axis.vibrations:
        if v.damping >= 0.99 * MAX_DAMPING:
            flags.append(
                f"vibration at {v.frequency:.4g} Hz has damping at its upper bound {MAX_DAMPING:g}: "
                "a broad hump stands in for something the model has no component for"
            )
    worst = max(adequacy.items(), key=lambda item: item[1], default=None)
    if worst is not None and worst[1] > ADEQUACY_LIMIT:
        advice = (
            "a higher-order atmosphere (ar_order='auto') was tried and did not close the gap; try n_vibrations='auto'"
            if tried_auto
            else "try ar_order='auto' or n_vibrations='auto'"
        )
        flags.append(
            f"the model predicts {worst[1]:.3g}x worse than a data-driven AR predictor at delay {worst[0]} "
            f"(on held-back data): it leaves performance on the table; {advice}"
        )
    # The lowest eight bins, where an atmosphere holds its power and a collapsed one shows.
    ratio = float(np.median(psd[:8] / total[:8]))
    if ratio > 2.0 or ratio < 0.5:
        flags.append(
            f"the model's PSD at the lowest frequencies (below {spectrum.freqs[min(7, psd.size - 1)]:.3g} Hz) is "
            f"{1 / ratio:.3g}x the data's Welch estimate"
        )
    return tuple(flags)


def _axis_psd(axis: AxisModel, spectrum: WelchSpectrum) -> NDArray:
    """Expected Welch estimate of one axis model on the spectrum's grid."""
    total = np.full_like(spectrum.freqs, 2.0 * axis.noise_sigma**2 / spectrum.fs)
    if axis.atmosphere is not None:
        total += ar_psd(axis.atmosphere.coefficients, axis.atmosphere.sigma, spectrum.freqs, spectrum.fs)
    for v in axis.vibrations:
        total += expected_welch_vibration(v.frequency, v.damping, v.sigma, spectrum)
    return total


def _quality(
    spectrum: WelchSpectrum,
    psd: NDArray,
    total: NDArray,
    flags: tuple[str, ...],
    refined: bool,
    log_likelihood: float | None,
    adequacy: dict[int, float],
) -> FitQuality:
    """Goodness of fit of an axis whose expected Welch PSD is ``total``."""
    usable = np.arange(spectrum.freqs.size - 1)
    residual = np.log(psd[usable]) - np.log(total[usable]) - spectrum.log_bias
    return FitQuality(
        log_psd_rms=float(np.sqrt(np.mean(residual**2))),
        whittle_deviance=float(_whittle(spectrum, psd, total, usable)),
        n_bins=int(usable.size),
        flags=flags,
        refined=refined,
        log_likelihood=log_likelihood,
        adequacy=adequacy,
    )


# --------------------------------------------------------------------------- per axis


@dataclass
class _Peak:
    index: int  # bin index into spectrum.freqs
    height: float  # ln(P / power law)
    width_bins: float  # full width at half excess, in bins


def _identify_axis(
    spectrum: WelchSpectrum,
    psd: NDArray,
    band: tuple[float, float],
    noise_edge: float,
    ar_order: int,
    count: int,
    automatic: bool,
    name: str,
) -> AxisModel:
    freqs = spectrum.freqs
    usable = np.arange(freqs.size - 1)  # the Nyquist bin of a one-sided estimate is not doubled: left out
    log_psd = np.log(psd)
    _, outliers = _power_law(freqs, psd, band)
    noise_level, noise_stderr = _noise_level(spectrum, psd, noise_edge)
    raw_noise = noise_level
    in_band = (freqs >= band[0]) & (freqs <= band[1])
    # A bin stands out when its estimate exceeds the model by more than chance allows for
    # any of the band's bins (chi-square with 2K degrees of freedom, 5% family-wise).
    dof = 2 * spectrum.averages
    threshold = np.log(scipy.stats.chi2.ppf(1 - 0.05 / max(in_band.sum(), 1), dof) / dof)

    # Pass 1: atmosphere with the power law's outliers masked (generously: their
    # neighbours too), then peaks one at a time, largest excess over the model first.
    masked = np.zeros(freqs.size, dtype=bool)
    for index in outliers:
        masked[max(index - 3, 0) : index + 4] = True
    atmosphere = _fit_atmosphere(
        spectrum, log_psd, noise_level, ar_order, np.zeros_like(freqs), usable[~masked[usable]]
    )
    vibrations: list[_FittedVibration] = []
    peaks: list[_Peak] = []
    deviances = [_whittle(spectrum, psd, _total(spectrum, atmosphere, vibrations, noise_level), usable)]
    while len(vibrations) < count:
        known = _total(spectrum, atmosphere, vibrations, noise_level)
        peak = _largest_peak(spectrum, psd, known, in_band, threshold, peaks)
        if peak is None:
            break
        peaks.append(peak)
        vibrations.append(_fit_vibration(spectrum, log_psd, known, peak, psd))
        deviances.append(_whittle(spectrum, psd, _total(spectrum, atmosphere, vibrations, noise_level), usable))

    if automatic:
        n_bins = usable.size / _HANN_BANDWIDTH_BINS
        n_base = ar_order + 1
        bic = [d / _HANN_BANDWIDTH_BINS + (n_base + 3 * j) * np.log(n_bins) for j, d in enumerate(deviances)]
        chosen = int(np.argmin(bic))
        logger.info("axis %s: BIC chose %d vibration(s) of %d candidates", name, chosen, len(peaks))
        peaks, vibrations = peaks[:chosen], vibrations[:chosen]

    # Backfitting: atmosphere over the vibrations on every bin, noise over both, then each
    # vibration over all the rest; repeated while the model still moves.
    for _ in range(BACKFIT_ROUNDS):
        before = _total(spectrum, atmosphere, vibrations, noise_level)
        atmosphere = _fit_atmosphere(
            spectrum, log_psd, noise_level, ar_order, _vibrations_psd(spectrum, vibrations), usable, atmosphere
        )
        # The noise band may hold vibration tails: take them out (not the atmosphere's
        # tail, the least constrained part of its fit), never below a quarter of the raw level.
        cleaned, cleaned_stderr = _noise_level(spectrum, psd - _vibrations_psd(spectrum, vibrations), noise_edge)
        if cleaned >= 0.25 * raw_noise:
            noise_level, noise_stderr = cleaned, cleaned_stderr
        for position, peak in enumerate(peaks):
            rest = vibrations[:position] + vibrations[position + 1 :]
            known = _total(spectrum, atmosphere, rest, noise_level)
            vibrations[position] = _fit_vibration(spectrum, log_psd, known, peak, psd, vibrations[position])
        change = np.max(np.abs(np.log(_total(spectrum, atmosphere, vibrations, noise_level) / before)))
        if change < 0.01:
            break

    # A vibration that nowhere reaches a tenth of the rest of the model explains nothing.
    kept = []
    for position, vibration in enumerate(vibrations):
        rest = _total(spectrum, atmosphere, vibrations[:position] + vibrations[position + 1 :], noise_level)
        own = _vibration_model(vibration.frequency, vibration.damping, vibration.sigma, spectrum, vibration.expected)
        if np.max(own / rest) >= 0.1:
            kept.append(vibration)
        else:
            logger.info("axis %s: dropped a vibration at %.4g Hz that explains nothing", name, vibration.frequency)
    vibrations = kept
    noise_sigma = float(np.sqrt(noise_level * spectrum.fs / 2))
    return AxisModel(
        atmosphere=None if atmosphere is None else atmosphere.result,
        vibrations=tuple(v.result for v in vibrations),
        noise_sigma=noise_sigma,
        noise_sigma_stderr=float(noise_sigma / 2 * noise_stderr / noise_level),
        name=name,
    )


def _largest_peak(
    spectrum: WelchSpectrum, psd: NDArray, known: NDArray, in_band: NDArray, threshold: float, taken: list[_Peak]
) -> _Peak | None:
    """The band's local maximum of ``ln(P / model)`` that stands out most, if any does."""
    excess = np.log(psd) - np.log(known) - spectrum.log_bias
    candidates, _ = scipy.signal.find_peaks(excess)
    candidates = candidates[in_band[candidates] & (excess[candidates] > threshold)]
    for peak in taken:  # a fitted peak's own bins never seed a second vibration
        candidates = candidates[np.abs(candidates - peak.index) > 1]
    if candidates.size == 0:
        return None
    index = int(candidates[np.argmax(excess[candidates])])
    # Width at half the excess, on a 5-bin running mean: single noisy bins would make it too narrow.
    smoothed = scipy.ndimage.uniform_filter1d(np.clip(psd - known, 0.0, None), 5)
    near = np.arange(max(index - 3, 1), min(index + 4, smoothed.size - 1))
    top = int(near[np.argmax(smoothed[near])])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PeakPropertyWarning)  # flat excess: width 0, floored below
        width = float(scipy.signal.peak_widths(smoothed, [top], rel_height=0.5)[0][0])
    return _Peak(index, float(excess[index]), max(width, 1.0))


# --------------------------------------------------------------------------- steps


def _power_law(freqs: NDArray, psd: NDArray, band: tuple[float, float]) -> tuple[Callable[[NDArray], NDArray], NDArray]:
    """Log-log line over the band with 3-sigma high outliers masked; returns it and the outlier bins."""
    inside = np.flatnonzero((freqs >= band[0]) & (freqs <= band[1]))
    if inside.size < 8:
        raise ShapeError(
            f"the band {band} Hz holds only {inside.size} PSD bins: the series is too short for this fs "
            "(need at least 8)"
        )
    x, y = np.log(freqs[inside]), np.log(psd[inside])
    keep = np.ones(inside.size, dtype=bool)
    for _ in range(50):
        slope, intercept = np.polyfit(x[keep], y[keep], 1)
        residual = y - (intercept + slope * x)
        spread = residual[keep].std()
        updated = residual <= 3 * spread
        if np.array_equal(updated, keep):
            break
        keep = updated

    def line(f: NDArray) -> NDArray:
        return np.exp(intercept + slope * np.log(f))

    return line, inside[~keep]


def _noise_level(spectrum: WelchSpectrum, psd: NDArray, edge: float) -> tuple[float, float]:
    """Mean one-sided PSD level above ``edge`` with chi-square outliers (peaks) excluded, and its stderr."""
    region = np.flatnonzero((spectrum.freqs >= edge) & (spectrum.freqs < spectrum.fs / 2))
    if region.size < 4:
        raise ShapeError(f"only {region.size} PSD bins lie above noise_edge={edge:g} Hz: need at least 4")
    values = psd[region]
    dof = 2 * spectrum.averages
    robust = np.median(values) / (scipy.stats.chi2.ppf(0.5, dof) / dof)
    kept = values[values <= robust * scipy.stats.chi2.ppf(0.999, dof) / dof]
    level = float(kept.mean())
    stderr = float(kept.std(ddof=1) / np.sqrt(kept.size / _HANN_BANDWIDTH_BINS)) if kept.size > 1 else level
    return level, stderr


@dataclass
class _FittedAtmosphere:
    coefficients: NDArray
    sigma: float
    reflection: NDArray
    result: Atmosphere


def _initial_reflection(spectrum: WelchSpectrum, psd: NDArray, noise: float, order: int, bins: NDArray) -> NDArray:
    """Yule-Walker (Levinson-Durbin) on the autocovariance of the noise-free masked PSD."""
    f = spectrum.freqs[bins]
    excess = np.clip(psd[bins] - noise, 0.0, None)
    df = spectrum.bin_width
    lags = np.arange(order + 1)
    autocovariance = (excess[:, None] * np.cos(2 * np.pi * np.outer(f, lags) / spectrum.fs)).sum(axis=0) * df
    return _levinson_reflection(autocovariance, order)


def _levinson_reflection(autocovariance: NDArray, order: int) -> NDArray:
    """Reflection coefficients of the Yule-Walker AR(order) of an autocovariance (Levinson-Durbin).

    Kept inside ``[-0.999, 0.999]``; zeros for a non-positive ``autocovariance[0]``.
    """
    reflection = np.zeros(order)
    if autocovariance[0] <= 0:
        return reflection
    a = np.zeros(0)
    error = autocovariance[0]
    for m in range(1, order + 1):
        kappa = (autocovariance[m] - np.dot(a, autocovariance[1:m][::-1])) / error
        kappa = float(np.clip(kappa, -0.999, 0.999))
        reflection[m - 1] = kappa
        a = np.concatenate([a - kappa * a[::-1], [kappa]])
        error *= 1 - kappa**2
    return reflection


def _initial_sigma(excess: NDArray, psd: NDArray, level: NDArray) -> float:
    """Starting sigma of the atmosphere from the bins it dominates.

    A median over every bin of the excess over the noise fails where the noise band's
    level exceeds the PSD over most of the band (a mid-band minimum, a steep spectrum
    on a linear grid): the median is zero and a fit started there never leaves the
    floor. So the start is the median ratio over the bins where the excess holds at
    least half the PSD; failing those, over the lowest tenth of the bins; failing
    that (no excess anywhere), a thousandth of the PSD's lowest-bin level, small but
    far enough from zero for the fit to move.
    """
    ratio = excess / level
    dominant = ratio[excess >= 0.5 * psd]
    if dominant.size >= 3:
        return float(np.sqrt(np.median(dominant)))
    lowest = ratio[: max(3, ratio.size // 10)]
    if np.median(lowest) > 0:
        return float(np.sqrt(np.median(lowest)))
    return float(np.sqrt(1e-3 * psd[0] / level[0]))


def _fit_atmosphere(
    spectrum: WelchSpectrum,
    log_psd: NDArray,
    noise: float,
    order: int,
    fixed: NDArray,
    bins: NDArray,
    previous: _FittedAtmosphere | None = None,
) -> _FittedAtmosphere | None:
    """AR(order) + noise + fixed components, on the log PSD at ``bins``."""
    if order == 0:
        return None
    psd = np.exp(log_psd)
    f = spectrum.freqs[bins]
    if previous is None:
        reflection = _initial_reflection(spectrum, psd, noise, order, bins)
        a = _reflection_to_ar(reflection)
        level = ar_psd(a, 1.0, f, spectrum.fs)
        sigma0 = _initial_sigma(psd[bins] - noise - fixed[bins], psd[bins], level)
    else:
        reflection, sigma0 = previous.reflection, previous.sigma
    params = lmfit.Parameters()
    for i, kappa in enumerate(reflection):
        params.add(f"kappa{i + 1}", value=float(np.clip(kappa, -0.995, 0.995)), min=-0.99999, max=0.99999)
    params.add("log_sigma", value=np.log(max(sigma0, 1e-30)))
    target = log_psd[bins] - spectrum.log_bias
    floor = noise + fixed[bins]
    # Each bin weighted by the log-frequency interval it covers, so that every decade
    # counts alike: on the linear Welch grid the few low-frequency bins, where the
    # atmosphere holds most of the variance, would otherwise be outvoted by thousands
    # of noise-dominated ones.
    weight = np.sqrt(spectrum.bin_width / f)

    def residual(p: lmfit.Parameters) -> NDArray:
        kappas = np.array([p[f"kappa{i + 1}"].value for i in range(order)])
        model = ar_psd(_reflection_to_ar(kappas), float(np.exp(p["log_sigma"].value)), f, spectrum.fs) + floor
        return weight * (target - np.log(model))

    result = _minimize(residual, params, weight)
    kappas = np.array([result.params[f"kappa{i + 1}"].value for i in range(order)])
    coefficients = _reflection_to_ar(kappas)
    sigma = float(np.exp(result.params["log_sigma"].value))
    coefficient_stderr = _propagate(
        lambda k: _reflection_to_ar(k), kappas, result, [f"kappa{i + 1}" for i in range(order)]
    )
    log_sigma_stderr = result.params["log_sigma"].stderr
    atmosphere = Atmosphere(
        coefficients=tuple(float(c) for c in coefficients),
        sigma=sigma,
        coefficients_stderr=None if coefficient_stderr is None else tuple(float(s) for s in coefficient_stderr),
        sigma_stderr=None if log_sigma_stderr is None else float(sigma * log_sigma_stderr),
    )
    return _FittedAtmosphere(coefficients, sigma, kappas, atmosphere)


@dataclass
class _FittedVibration:
    frequency: float
    damping: float
    sigma: float
    expected: bool  # fitted through the expected Welch estimate
    result: Vibration


def _vibration_model(
    frequency: float, damping: float, sigma: float, spectrum: WelchSpectrum, expected: bool, bins: NDArray | None = None
) -> NDArray:
    """The vibration's PSD as the estimate sees it, at ``bins`` (all bins when None)."""
    if expected:
        return expected_welch_vibration(frequency, damping, sigma, spectrum, bins)
    freqs = spectrum.freqs if bins is None else spectrum.freqs[bins]
    return vibration_psd(frequency, damping, sigma, freqs, spectrum.fs)


def _fit_vibration(
    spectrum: WelchSpectrum,
    log_psd: NDArray,
    known: NDArray,
    peak: _Peak,
    psd: NDArray,
    previous: _FittedVibration | None = None,
) -> _FittedVibration:
    """Fit one damped oscillator around ``peak`` over the ``known`` background.

    The fit window spans at least three fitted half-power widths on each side: when the
    fit comes out broader than its window allowed for, the window grows and the fit is
    repeated.
    """
    freqs, df, fs = spectrum.freqs, spectrum.bin_width, spectrum.fs
    f0 = float(freqs[peak.index])
    if previous is None:
        damping = float(np.clip(peak.width_bins * df / (2 * f0), 2 * _MIN_DAMPING, 0.3))
        start = _window(peak.index, max(10, int(np.ceil(4 * peak.width_bins))), freqs.size)
        excess_variance = float(np.clip(psd[start] - known[start], 0.0, None).sum() * df)
        a1, a2 = vibration_coefficients(f0, damping, fs)
        sigma = float(np.sqrt(max(excess_variance, 1e-30) * (1 + a2) * ((1 - a2) ** 2 - a1**2) / (1 - a2)))
    else:
        damping, sigma = previous.damping, previous.sigma
    frequency = f0
    half = max(10, int(np.ceil(4 * peak.width_bins)))
    for attempt in range(4):
        window = _window(peak.index, half, freqs.size)
        width_bins = 2 * damping * frequency / df
        expected = width_bins < _BROAD_PEAK_BINS
        # First fit: around the detected bin. Once the window grows the peak is broad and
        # the fit, not the noisiest bin, is the better centre.
        center = f0 if attempt == 0 else frequency
        result = _fit_oscillator(spectrum, log_psd, known, window, center, (frequency, damping, sigma), expected)
        frequency = float(result.params["frequency"].value)
        damping = float(np.exp(result.params["log_damping"].value))
        sigma = float(np.exp(result.params["log_sigma"].value))
        needed = int(np.ceil(3 * 2 * damping * frequency / df))
        if needed <= half or half >= freqs.size // 8:
            break
        half = min(needed, freqs.size // 8)
    log_damping_stderr = result.params["log_damping"].stderr
    log_sigma_stderr = result.params["log_sigma"].stderr
    # Narrower than a bin, or a damping the fit cannot pin down within a factor e: undetermined.
    determined = 2 * damping * frequency >= df and log_damping_stderr is not None and log_damping_stderr < 1.0
    vibration = Vibration(
        frequency=frequency,
        damping=damping,
        sigma=sigma,
        frequency_stderr=result.params["frequency"].stderr,
        damping_stderr=None if log_damping_stderr is None else damping * log_damping_stderr,
        sigma_stderr=None if log_sigma_stderr is None else sigma * log_sigma_stderr,
        damping_determined=bool(determined),
    )
    if not determined:
        logger.info(
            "vibration at %.4g Hz is narrower than the PSD resolution (%.3g Hz): its damping (and sigma) are "
            "not determined, only its variance",
            frequency,
            df,
        )
    return _FittedVibration(frequency, damping, sigma, expected, vibration)


def _window(center: int, half: int, n_bins: int) -> NDArray:
    """Bins within ``half`` of ``center``, the Nyquist bin excluded."""
    return np.arange(max(center - half, 0), min(center + half + 1, n_bins - 1))


def _fit_oscillator(
    spectrum: WelchSpectrum,
    log_psd: NDArray,
    known: NDArray,
    window: NDArray,
    detected: float,
    start: tuple[float, float, float],
    expected: bool,
) -> lmfit.minimizer.MinimizerResult:
    """Bounded least squares of the log PSD in ``window``: frequency within one bin of ``detected``."""
    df, fs = spectrum.bin_width, spectrum.fs
    frequency, damping, sigma = start
    params = lmfit.Parameters()
    # One bin around the detected peak (the paper's bound); for a peak broader than a
    # few bins the highest bin of a noisy estimate strays by up to its half-power width.
    reach = max(df, 2 * damping * frequency)
    low, high = max(detected - reach, df / 4), min(detected + reach, fs / 2 - df / 4)
    params.add("frequency", value=float(np.clip(frequency, low, high)), min=low, max=high)
    params.add(
        "log_damping",
        value=float(np.log(np.clip(damping, 2 * _MIN_DAMPING, 0.9 * _MAX_DAMPING))),
        min=np.log(_MIN_DAMPING),
        max=np.log(_MAX_DAMPING),
    )
    log_sigma = float(np.log(max(sigma, 1e-30)))
    params.add("log_sigma", value=log_sigma, min=log_sigma - 12.0, max=log_sigma + 12.0)
    target = log_psd[window] - spectrum.log_bias
    background = known[window]

    def residual(p: lmfit.Parameters) -> NDArray:
        with np.errstate(all="ignore"):
            model = _vibration_model(
                p["frequency"].value,
                float(np.exp(p["log_damping"].value)),
                float(np.exp(p["log_sigma"].value)),
                spectrum,
                expected,
                window,
            )
            values = target - np.log(background + np.clip(model, 0.0, None))
        # A trial step at extreme parameters can overflow: make it a bad step, not a crash.
        return np.nan_to_num(values, nan=1e3, posinf=1e3, neginf=-1e3)

    return _minimize(residual, params)


# --------------------------------------------------------------------------- helpers


def _atmosphere_psd(spectrum: WelchSpectrum, atmosphere: _FittedAtmosphere | None) -> NDArray:
    if atmosphere is None:
        return np.zeros_like(spectrum.freqs)
    return ar_psd(atmosphere.coefficients, atmosphere.sigma, spectrum.freqs, spectrum.fs)


def _vibrations_psd(spectrum: WelchSpectrum, vibrations: list[_FittedVibration]) -> NDArray:
    total = np.zeros_like(spectrum.freqs)
    for v in vibrations:
        total += _vibration_model(v.frequency, v.damping, v.sigma, spectrum, v.expected)
    return total


def _total(
    spectrum: WelchSpectrum, atmosphere: _FittedAtmosphere | None, vibrations: list[_FittedVibration], noise: float
) -> NDArray:
    """Expected Welch estimate of the whole axis model."""
    return _atmosphere_psd(spectrum, atmosphere) + _vibrations_psd(spectrum, vibrations) + noise


def _whittle(spectrum: WelchSpectrum, psd: NDArray, model: NDArray, bins: NDArray) -> float:
    """Whittle deviance ``2 K sum(ln S + P / S)`` of a model at ``bins``."""
    ratio = psd[bins] / model[bins]
    return float(2 * spectrum.averages * np.sum(np.log(model[bins]) + ratio))


def _minimize(
    residual: Callable[[lmfit.Parameters], NDArray],
    params: lmfit.Parameters,
    weights: NDArray | float = 1.0,
) -> lmfit.minimizer.MinimizerResult:
    """Bounded least squares, then standard errors that allow for correlated bins.

    ``residual`` returns ``weights * (ln P - ln model)`` on contiguous bins. lmfit's own
    errors assume independent residuals; neighbouring bins of a Hann-windowed Welch
    estimate are correlated (0.44 at one bin, 0.03 at two), so the covariance is
    recomputed with the sandwich formula
    :math:`s^2 (J^T J)^{-1} J^T D T D J (J^T J)^{-1}`, ``T`` that bin correlation,
    ``D`` the weights and :math:`s^2` the variance of the unweighted residuals. A
    parameter left on a bound gets no standard error. These are statistical errors
    only: the interplay between components adds systematic ones.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # trial steps at extreme parameters
        result = lmfit.minimize(residual, params, method="least_squares")
    _sandwich_errors(residual, result, weights)
    return result


_BIN_CORRELATION = (1.0, 4.0 / 9.0, 1.0 / 36.0)  # Hann: |sum w^2 e^{-2 pi i j t / M}|^2 / (sum w^2)^2


def _sandwich_errors(
    residual: Callable[[lmfit.Parameters], NDArray], result: lmfit.minimizer.MinimizerResult, weights: NDArray | float
) -> None:
    names = list(result.var_names)
    trial = result.params.copy()
    base = residual(trial)
    free = []
    columns = []
    for name in names:
        parameter = result.params[name]
        value = parameter.value
        step = 1e-6 * max(abs(value), 1e-3)
        room_up, room_down = parameter.max - value, value - parameter.min
        if min(room_up, room_down) <= 2 * step:
            parameter.stderr = None  # on (or at) a bound: not estimable from a local fit
            continue
        trial[name].value = value + step
        up = residual(trial)
        trial[name].value = value - step
        down = residual(trial)
        trial[name].value = value
        columns.append((up - down) / (2 * step))
        free.append(name)
    result.covar = None
    if not free or base.size <= len(free):
        for name in free:
            result.params[name].stderr = None
        return
    jacobian = np.column_stack(columns)
    weight = np.broadcast_to(np.asarray(weights, dtype=float), base.shape)
    unweighted = base / weight
    scale = float(np.sum(unweighted**2) / (base.size - len(free)))
    correlated = weight[:, None] * _apply_bin_correlation(weight[:, None] * jacobian)
    information = jacobian.T @ jacobian
    try:
        inverse = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        for name in free:
            result.params[name].stderr = None
        return
    covariance = scale * inverse @ (jacobian.T @ correlated) @ inverse
    full = np.zeros((len(names), len(names)))
    index = [names.index(name) for name in free]
    full[np.ix_(index, index)] = covariance
    result.covar = full
    for name, variance in zip(free, np.diag(covariance), strict=True):
        result.params[name].stderr = float(np.sqrt(variance)) if variance > 0 else None


def _apply_bin_correlation(matrix: NDArray) -> NDArray:
    """``T @ matrix`` for the banded Toeplitz bin correlation ``T``."""
    out = _BIN_CORRELATION[0] * matrix.copy()
    for lag, rho in enumerate(_BIN_CORRELATION[1:], start=1):
        out[lag:] += rho * matrix[:-lag]
        out[:-lag] += rho * matrix[lag:]
    return out


def _propagate(
    function: Callable[[NDArray], NDArray], values: NDArray, result: lmfit.minimizer.MinimizerResult, names: list[str]
) -> NDArray | None:
    """Standard errors of ``function(values)`` from the fit's covariance (delta method)."""
    if result.covar is None:
        return None
    index = [result.var_names.index(name) for name in names]
    covariance = result.covar[np.ix_(index, index)]
    step = 1e-7
    jacobian = np.empty((values.size, values.size))
    for j in range(values.size):
        shifted = values.copy()
        shifted[j] += step
        jacobian[:, j] = (function(shifted) - function(values)) / step
    return np.sqrt(np.clip(np.diag(jacobian @ covariance @ jacobian.T), 0.0, None))
