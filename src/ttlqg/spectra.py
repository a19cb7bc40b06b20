r"""Power spectral densities: the paper's Welch estimate and the PSDs of models.

All PSDs here are **one-sided** densities in units squared per Hz on ``[0, fs/2]``:
integrating one over frequency gives the variance (Parseval). For white noise of
variance :math:`s^2` the level is :math:`2 s^2 / f_s`. The paper's model formula
:math:`\sigma^2 / f_s / |\cdot|^2` is the two-sided level; the factor 2 is applied
here (one of the paper's normalisation slips, corrected).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .errors import ParameterError, ShapeError
from .models import StateSpace, covariance_factor, vibration_coefficients

__all__ = [
    "ar_psd",
    "empirical_rejection_transfer",
    "frequency_response",
    "noise_driven_psd",
    "statespace_psd",
    "vibration_psd",
    "welch_psd",
    "welch_window_length",
]

MIN_WELCH_SAMPLES = 16
"""Shortest series :func:`welch_psd` accepts (a window of 4 samples)."""


def welch_window_length(n_samples: int) -> int:
    r"""The paper's Welch window length :math:`2^{\lfloor \log_2 (N/4) \rfloor}`.

    Parameters
    ----------
    n_samples : int
        Length ``N`` of the series, at least :data:`MIN_WELCH_SAMPLES`.

    Returns
    -------
    int
        Window length in samples.
    """
    n = check.frame_count(n_samples, "n_samples", minimum=MIN_WELCH_SAMPLES)
    return 2 ** int(np.floor(np.log2(n / 4)))


def welch_psd(series: ArrayLike, fs: float, *, nperseg: int | None = None) -> tuple[NDArray, NDArray]:
    """One-sided Welch PSD with the paper's Hann window, DC bin removed.

    Parameters
    ----------
    series : array_like, shape (n_samples,) or (n_samples, n_axes)
        Time series, time along axis 0, in measurement units.
    fs : float
        Sampling frequency in Hz.
    nperseg : int, optional
        Window length; defaults to :func:`welch_window_length` of the series.

    Returns
    -------
    freqs : ndarray, shape (n_freqs,)
        Frequencies in Hz, from ``fs / nperseg`` to ``fs / 2``.
    psd : ndarray, shape (n_freqs, n_axes)
        Density in units squared per Hz; each segment's mean is removed.
    """
    data = check.as_series(series, "series", min_length=MIN_WELCH_SAMPLES)
    fs = check.positive(fs, "fs")
    window = welch_window_length(data.shape[0]) if nperseg is None else check.count(nperseg, "nperseg", minimum=4)
    if window > data.shape[0]:
        raise ShapeError(f"nperseg must be <= n_samples={data.shape[0]}, got {window}")
    freqs, psd = scipy.signal.welch(
        data, fs=fs, window="hann", nperseg=window, detrend="constant", scaling="density", axis=0
    )
    return freqs[1:], psd[1:]


def ar_psd(coefficients: ArrayLike, sigma: float, freqs: ArrayLike, fs: float) -> NDArray:
    r"""One-sided PSD of an AR process :math:`x_k = \sum_j a_j x_{k-j} + \epsilon_k`.

    .. math::

        P(f) = \frac{2 \sigma^2 / f_s}{\left|1 - \sum_{j=1}^{p} a_j e^{-i 2\pi j f / f_s}\right|^2}.

    Parameters
    ----------
    coefficients : array_like, shape (p,)
        ``a_1 ... a_p``.
    sigma : float
        Driving-noise standard deviation, in units.
    freqs : array_like
        Frequencies in Hz.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    ndarray
        PSD in units squared per Hz, shaped like ``freqs``.
    """
    a = check.as_finite(coefficients, "coefficients").reshape(-1)
    sigma = check.positive(sigma, "sigma", allow_zero=True)
    fs = check.positive(fs, "fs")
    f = check.as_finite(freqs, "freqs")
    return _ar_psd_on(_ar_psd_cosines(f, fs, a.size), a, sigma, fs)


def _ar_psd_cosines(freqs: NDArray, fs: float, order: int) -> NDArray:
    """``cos(m w)`` for ``m = 1 .. order`` at ``w = 2 pi freqs / fs``: :func:`ar_psd`'s only
    transcendental work, made once for a fit that evaluates many AR models on one grid."""
    omega = 2 * np.pi * np.asarray(freqs, dtype=float) / fs
    return np.cos(np.arange(1, order + 1)[:, None] * omega.reshape(1, -1)).reshape(order, *omega.shape)


def _ar_psd_on(cosines: NDArray, a: NDArray, sigma: float, fs: float) -> NDArray:
    """:func:`ar_psd` from its cosine table (:func:`_ar_psd_cosines` of ``a.size`` lags), unchecked."""
    # |1 - sum_j a_j e^{-i w j}|^2 = r(0) + 2 sum_m r(m) cos(m w), with r the
    # autocorrelation of the polynomial's coefficients [1, -a_1, ..., -a_p]: real cosines only.
    polynomial = np.concatenate([[1.0], -a])
    autocorrelation = np.correlate(polynomial, polynomial, mode="full")[a.size :]
    denominator = np.full(cosines.shape[1:], autocorrelation[0])
    for lag in range(1, a.size + 1):
        denominator += 2.0 * autocorrelation[lag] * cosines[lag - 1]
    # The cosine sum of a root on (or a rounding away from) the unit circle can reach zero or just
    # below it; |.|^2 is never below the sum's rounding, so the PSD there is large but finite.
    np.maximum(denominator, 4.0 * np.finfo(float).eps * float(np.sum(np.abs(autocorrelation))), out=denominator)
    return 2.0 * sigma**2 / fs / denominator


def vibration_psd(frequency: float, damping: float, sigma: float, freqs: ArrayLike, fs: float) -> NDArray:
    """One-sided PSD of a vibration component (:func:`ttlqg.vibration_component`).

    Parameters
    ----------
    frequency : float
        Natural frequency in Hz.
    damping : float
        Damping ratio.
    sigma : float
        Driving-noise standard deviation, in units.
    freqs : array_like
        Frequencies in Hz.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    ndarray
        PSD in units squared per Hz, shaped like ``freqs``.
    """
    return ar_psd(vibration_coefficients(frequency, damping, fs), sigma, freqs, fs)


def frequency_response(A: NDArray, B: NDArray, C: NDArray, D: NDArray, freqs: ArrayLike, fs: float) -> NDArray:
    r"""Frequency response :math:`C (zI - A)^{-1} B + D` at :math:`z = e^{i 2\pi f/f_s}`.

    Parameters
    ----------
    A, B, C, D : ndarray
        Discrete-time system matrices, shapes (n, n), (n, m), (p, n), (p, m).
    freqs : array_like, shape (n_freqs,)
        Frequencies in Hz.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    ndarray, shape (n_freqs, p, m)
        Complex response.
    """
    f = check.as_finite(freqs, "freqs").reshape(-1)
    z = np.exp(2j * np.pi * f / check.positive(fs, "fs"))
    n, m = B.shape
    response = np.empty((f.size, C.shape[0], m), dtype=complex)
    response[:] = D
    if n == 0 or m == 0:
        return response
    # Complex Schur form A = U T U^H (exists for any A, defective or not): then
    # (zI - A)^{-1} B = U (zI - T)^{-1} U^H B, and the triangular solve is a back
    # substitution vectorised over all frequencies at once.
    T, U = scipy.linalg.schur(A.astype(complex), output="complex")
    rotated_b = U.conj().T @ B
    rotated_c = C @ U
    chunk = max(1, 2_000_000 // (n * m))  # bound the (n, m, chunk) work array
    for start in range(0, f.size, chunk):
        zs = z[start : start + chunk]
        count = zs.size
        # Rows of the solution laid out as (m * count) so each step is one BLAS product.
        solution = np.empty((n, m, count), dtype=complex)
        flat = solution.reshape(n, m * count)
        for i in range(n - 1, -1, -1):
            rhs = np.repeat(rotated_b[i], count) + T[i, i + 1 :] @ flat[i + 1 :]
            flat[i] = rhs / np.tile(zs - T[i, i], m)
        block = (rotated_c @ flat).reshape(C.shape[0], m, count)
        response[start : start + chunk] += np.moveaxis(block, 2, 0)
    return response


def statespace_psd(model: StateSpace, freqs: ArrayLike, fs: float | None = None) -> NDArray:
    r"""One-sided PSD of each output of a model driven by its noises alone (``u = 0``).

    .. math::

        \Phi(f) = \frac{2}{f_s}\,\mathrm{diag}\left(H(z) W H(z)^H + V\right),
        \qquad H(z) = C (zI - A)^{-1}.

    Parameters
    ----------
    model : StateSpace
        The model (delay states, driven by commands only, contribute nothing).
    freqs : array_like, shape (n_freqs,)
        Frequencies in Hz.
    fs : float, optional
        Sampling frequency in Hz; defaults to ``model.fs``.

    Returns
    -------
    ndarray, shape (n_freqs, n_outputs)
        PSD in units squared per Hz.
    """
    fs = _sampling_frequency(model, fs)
    return noise_driven_psd(model.A, model.C, model.W, model.V, freqs, fs)


def noise_driven_psd(
    A: NDArray,
    C: NDArray,
    W: NDArray,
    V: NDArray,
    freqs: ArrayLike,
    fs: float,
    *,
    noise_feed: NDArray | None = None,
) -> NDArray:
    r"""One-sided output PSD of :math:`\xi_{k+1} = A \xi_k + w_k + G v_k`, :math:`y_k = C \xi_k + v_k`.

    Parameters
    ----------
    A, C : ndarray
        System matrices, shapes (n, n) and (p, n).
    W, V : ndarray
        Covariances of ``w`` (n, n) and ``v`` (p, p), independent.
    freqs : array_like
        Frequencies in Hz.
    fs : float
        Sampling frequency in Hz.
    noise_feed : ndarray, shape (n, p), optional
        ``G``, how the measurement noise also enters the state (closed loops). Zero if omitted.

    Returns
    -------
    ndarray, shape (n_freqs, p)
        PSD in units squared per Hz.
    """
    n, p = A.shape[0], C.shape[0]
    factor = covariance_factor(W)
    to_w = frequency_response(A, factor, C, np.zeros((p, factor.shape[1])), freqs, fs)
    power = np.sum(np.abs(to_w) ** 2, axis=2)
    feed = np.zeros((n, p)) if noise_feed is None else noise_feed
    noise_factor = covariance_factor(V)
    to_v = frequency_response(A, feed @ noise_factor, C, noise_factor, freqs, fs)
    power += np.sum(np.abs(to_v) ** 2, axis=2)
    return 2.0 / fs * power


def empirical_rejection_transfer(closed_loop: ArrayLike, open_loop: ArrayLike, fs: float) -> tuple[NDArray, NDArray]:
    """Empirical rejection transfer function: closed-loop PSD / open-loop PSD.

    Both PSDs use :func:`welch_psd` with the same window (the paper's length for the
    shorter series).

    Parameters
    ----------
    closed_loop : array_like, shape (n_samples, n_axes)
        Closed-loop residuals.
    open_loop : array_like, shape (n_samples', n_axes)
        Open-loop residuals with the same axes.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    freqs : ndarray, shape (n_freqs,)
        Frequencies in Hz.
    ratio : ndarray, shape (n_freqs, n_axes)
        Power ratio (dimensionless; ``10 log10`` gives dB).
    """
    closed = check.as_series(closed_loop, "closed_loop", min_length=MIN_WELCH_SAMPLES)
    opened = check.as_series(open_loop, "open_loop", min_length=MIN_WELCH_SAMPLES)
    if closed.shape[1] != opened.shape[1]:
        raise ShapeError(f"open_loop must have {closed.shape[1]} axes like closed_loop, got {opened.shape[1]}")
    window = welch_window_length(min(closed.shape[0], opened.shape[0]))
    freqs, closed_psd = welch_psd(closed, fs, nperseg=window)
    _, open_psd = welch_psd(opened, fs, nperseg=window)
    return freqs, closed_psd / open_psd


def _sampling_frequency(model: StateSpace, fs: float | None) -> float:
    if fs is None:
        if model.fs is None:
            raise ParameterError("fs must be given when the model has no fs attribute")
        return model.fs
    return check.positive(fs, "fs")
