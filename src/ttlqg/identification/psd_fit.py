"""The PSD fit of one axis: power law, noise level, peaks, then atmosphere and vibrations."""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable

import numpy as np
import scipy.ndimage
import scipy.signal
from numpy.typing import NDArray

from ..disturbance import AxisModel
from ..errors import ShapeError
from .components import (
    _fit_atmosphere,
    _fit_vibration,
    _FittedVibration,
    _Peak,
    _total,
    _vibration_model,
    _vibrations_psd,
)
from .fitting import _whittle
from .spectrum import HANN_BANDWIDTH_BINS, WelchSpectrum

logger = logging.getLogger(__name__)

__all__ = ["BACKFIT_ROUNDS"]  # and the one-axis PSD fit the pipeline calls (_identify_axis)

BACKFIT_ROUNDS = 2
"""Most rounds of backfitting after the first pass (stops when the model moves < 1%)."""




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
        n_bins = usable.size / HANN_BANDWIDTH_BINS
        n_base = ar_order + 1
        bic = [d / HANN_BANDWIDTH_BINS + (n_base + 3 * j) * np.log(n_bins) for j, d in enumerate(deviances)]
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
        # A flat excess (no strict maximum near the peak after smoothing: prominence 0) has
        # width 0, floored below; scipy warns of either with a RuntimeWarning subclass.
        warnings.filterwarnings("ignore", message="some peaks have a width of 0", category=RuntimeWarning)
        warnings.filterwarnings("ignore", message="some peaks have a prominence of 0", category=RuntimeWarning)
        width = float(scipy.signal.peak_widths(smoothed, [top], rel_height=0.5)[0][0])
    return _Peak(index, float(excess[index]), max(width, 1.0))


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
    stderr = float(kept.std(ddof=1) / np.sqrt(kept.size / HANN_BANDWIDTH_BINS)) if kept.size > 1 else level
    return level, stderr
