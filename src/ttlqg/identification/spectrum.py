"""Welch spectra of telemetry and of a model, as the identification sees them."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..disturbance import AxisModel, DisturbanceModel
from ..errors import ParameterError
from ..models import _check_vibration, _vibration_ar2
from ..spectra import _ar_psd_cosines, ar_psd, welch_psd, welch_window_length
from ..telemetry.checks import MIN_SAMPLES

__all__ = ["WelchSpectrum", "welch_spectrum", "expected_welch_vibration", "expected_welch_psd", "MIN_SAMPLES"]


_HANN_OVERLAP_CORRELATION = 0.1667  # Welch (1967): correlation of 50%-overlapped Hann segments
HANN_BANDWIDTH_BINS = 1.5
"""Equivalent noise bandwidth of the Hann window, in bins."""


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

    @functools.cached_property
    def _ar2_cosines(self) -> NDArray:
        """``cos(w)``, ``cos(2 w)`` at every bin: the AR(2) PSD's table, made once per spectrum."""
        return _ar_psd_cosines(self.freqs, self.fs, 2)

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
    frequency, damping, _ = _check_vibration(frequency, damping, spectrum.fs)
    return _expected_welch_vibration(frequency, damping, sigma, spectrum, bins)


def _expected_welch_vibration(
    frequency: float, damping: float, sigma: float, spectrum: WelchSpectrum, bins: NDArray | None = None
) -> NDArray:
    """:func:`expected_welch_vibration` without its checks: the PSD fit calls it thousands of times
    with parameters its bounds keep valid."""
    fs, M = spectrum.fs, spectrum.nperseg
    if bins is None or len(bins) > M // 64:
        values = _expected_welch_vibration_fft(frequency, damping, sigma, spectrum)
        return values if bins is None else values[bins]
    freqs = spectrum.freqs[bins]
    r0, log_radius, angle, amplitude = _oscillator_autocovariance(frequency, damping, sigma, fs)
    alpha = 2 * np.pi / M
    omega = 2 * np.pi * freqs / fs
    sine_weight = (1 / np.tan(alpha / 2) - 0.5 / np.tan(alpha)) / 2j
    # The six lag sums (the pole and its conjugate; the window's three cosine terms, at
    # shifts 0, +alpha and -alpha) in one call: each is a few operations on a few dozen
    # bins, so the calls, not the arithmetic, are the cost.
    phases = np.array([angle, -angle])[:, None, None] + np.array([0.0, alpha, -alpha])[None, :, None] - omega
    plain, weighted = _lag_sums(log_radius, phases, M)  # [pole, shift, bin]
    terms = weighted[:, 0] + 0.25 * (weighted[:, 1] + weighted[:, 2]) + sine_weight * (plain[:, 1] - plain[:, 2])
    total = amplitude * terms[0] + amplitude.conjugate() * terms[1]
    # sum_tau rho r e^{-i w tau} = total / (2 * 1.5 M) (r is half of c p^tau + conj).
    window_sum = total / (3.0 * M)
    return (2.0 / fs) * (r0 + 2.0 * window_sum.real)


def _oscillator_autocovariance(
    frequency: float, damping: float, sigma: float, fs: float
) -> tuple[float, float, float, complex]:
    """Autocovariance of a vibration as ``r(t) = Re(c p^t)``: returns ``r(0)``, ``ln|p|``, ``arg p``, ``c``.

    Unchecked (the callers check, or fit within bounds).
    """
    a1, a2 = _vibration_ar2(frequency, damping, fs)
    x = 2 * math.pi * frequency / fs
    log_radius = -damping * x
    angle = math.sqrt(1 - damping**2) * x
    radius = math.exp(log_radius)
    r0 = sigma**2 * (1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1**2))
    r1 = a1 * r0 / (1 - a2)  # Yule-Walker: r(1) = a1 r(0) + a2 r(1)
    # r(0) = Re c and r(1) = Re(c p) fix c.
    amplitude = complex(r0, (r0 * radius * math.cos(angle) - r1) / (radius * math.sin(angle)))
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


def _axis_psd(axis: AxisModel, spectrum: WelchSpectrum) -> NDArray:
    """Expected Welch estimate of one axis model on the spectrum's grid."""
    total = np.full_like(spectrum.freqs, 2.0 * axis.noise_sigma**2 / spectrum.fs)
    if axis.atmosphere is not None:
        total += ar_psd(axis.atmosphere.coefficients, axis.atmosphere.sigma, spectrum.freqs, spectrum.fs)
    for v in axis.vibrations:
        total += expected_welch_vibration(v.frequency, v.damping, v.sigma, spectrum)
    return total
