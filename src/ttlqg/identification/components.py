"""Fits of the model's components to the log PSD: the AR atmosphere and each vibration."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..disturbance import Atmosphere, Vibration
from ..models import _reflection_to_ar, _vibration_ar2, vibration_coefficients
from ..spectra import _ar_psd_cosines, _ar_psd_on, ar_psd, vibration_psd
from .fitting import _BoundedFit, _minimize, _propagate
from .refine import MAX_DAMPING, MIN_DAMPING
from .spectrum import WelchSpectrum, _expected_welch_vibration

logger = logging.getLogger(__name__)

__all__: list[str] = []  # the pipeline's steps (private names): used by .psd_fit and .pipeline

_BROAD_PEAK_BINS = 12.0  # wider than this, the window's broadening is negligible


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
    names = (*(f"kappa{i + 1}" for i in range(order)), "log_sigma")
    start = np.array([*np.clip(reflection, -0.995, 0.995), np.log(max(sigma0, 1e-30))], dtype=float)
    lower = np.array([-0.99999] * order + [-np.inf])
    upper = np.array([0.99999] * order + [np.inf])
    target = log_psd[bins] - spectrum.log_bias
    floor = noise + fixed[bins]
    # Each bin weighted by the log-frequency interval it covers, so that every decade
    # counts alike: on the linear Welch grid the few low-frequency bins, where the
    # atmosphere holds most of the variance, would otherwise be outvoted by thousands
    # of noise-dominated ones.
    weight = np.sqrt(spectrum.bin_width / f)
    cosines = _ar_psd_cosines(f, spectrum.fs, order)  # the grid's, once: each evaluation is then a product

    def residual(theta: NDArray) -> NDArray:
        model = _ar_psd_on(cosines, _reflection_to_ar(theta[:order]), float(np.exp(theta[order])), spectrum.fs)
        model += floor
        return weight * (target - np.log(model))

    result = _minimize(residual, names, start, lower, upper, weight)
    kappas = result.values[:order].copy()
    coefficients = _reflection_to_ar(kappas)
    sigma = float(np.exp(result.value("log_sigma")))
    coefficient_stderr = _propagate(lambda k: _reflection_to_ar(k), kappas, result, list(names[:order]))
    log_sigma_stderr = result.error("log_sigma")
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
    frequency: float,
    damping: float,
    sigma: float,
    spectrum: WelchSpectrum,
    expected: bool,
    bins: NDArray | None = None,
    cosines: NDArray | None = None,
) -> NDArray:
    """The vibration's PSD as the estimate sees it, at ``bins`` (all bins when None).

    ``cosines``: the AR(2) cosine table of those bins (``spectra._ar_psd_cosines``), which
    a fit that evaluates the plain PSD many times on one window makes once.
    """
    if expected:
        return _expected_welch_vibration(frequency, damping, sigma, spectrum, bins)
    if cosines is None and bins is None:
        cosines = spectrum._ar2_cosines
    if cosines is not None:
        return _ar_psd_on(cosines, np.array(_vibration_ar2(frequency, damping, spectrum.fs)), sigma, spectrum.fs)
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
        damping = float(np.clip(peak.width_bins * df / (2 * f0), 2 * MIN_DAMPING, 0.3))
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
        frequency = result.value("frequency")
        damping = float(np.exp(result.value("log_damping")))
        sigma = float(np.exp(result.value("log_sigma")))
        needed = int(np.ceil(3 * 2 * damping * frequency / df))
        if needed <= half or half >= freqs.size // 8:
            break
        half = min(needed, freqs.size // 8)
    log_damping_stderr = result.error("log_damping")
    log_sigma_stderr = result.error("log_sigma")
    # Narrower than a bin, or a damping the fit cannot pin down within a factor e: undetermined.
    determined = 2 * damping * frequency >= df and log_damping_stderr is not None and log_damping_stderr < 1.0
    vibration = Vibration(
        frequency=frequency,
        damping=damping,
        sigma=sigma,
        frequency_stderr=result.error("frequency"),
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
) -> _BoundedFit:
    """Bounded least squares of the log PSD in ``window``: frequency within one bin of ``detected``."""
    df, fs = spectrum.bin_width, spectrum.fs
    frequency, damping, sigma = start
    # One bin around the detected peak (the paper's bound); for a peak broader than a
    # few bins the highest bin of a noisy estimate strays by up to its half-power width.
    reach = max(df, 2 * damping * frequency)
    low, high = max(detected - reach, df / 4), min(detected + reach, fs / 2 - df / 4)
    log_sigma = float(np.log(max(sigma, 1e-30)))
    names = ("frequency", "log_damping", "log_sigma")
    initial = np.array(
        [
            float(np.clip(frequency, low, high)),
            float(np.log(np.clip(damping, 2 * MIN_DAMPING, 0.9 * MAX_DAMPING))),
            log_sigma,
        ]
    )
    lower = np.array([low, np.log(MIN_DAMPING), log_sigma - 12.0])
    upper = np.array([high, np.log(MAX_DAMPING), log_sigma + 12.0])
    target = log_psd[window] - spectrum.log_bias
    background = known[window]
    cosines = None if expected else _ar_psd_cosines(spectrum.freqs[window], fs, 2)

    def residual(theta: NDArray) -> NDArray:
        with np.errstate(all="ignore"):
            model = _vibration_model(
                float(theta[0]),
                float(np.exp(theta[1])),
                float(np.exp(theta[2])),
                spectrum,
                expected,
                window,
                cosines,
            )
            values = target - np.log(background + np.clip(model, 0.0, None))
        # A trial step at extreme parameters can overflow: make it a bad step, not a crash.
        return np.nan_to_num(values, nan=1e3, posinf=1e3, neginf=-1e3)

    return _minimize(residual, names, initial, lower, upper)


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


@dataclass
class _Peak:
    index: int  # bin index into spectrum.freqs
    height: float  # ln(P / power law)
    width_bins: float  # full width at half excess, in bins
