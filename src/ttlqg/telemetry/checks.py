"""Checks on a telemetry series that need no fit: run before any costly work.

A constant (dead) axis, an axis varying below float64's resolution of its own mean, one
whose power is not a normal float64 number, or a sampling frequency no telemetry has:
no model can be fitted to them, so they are refused here, naming the axis, before an
identification or a replay spends any time on them.

**Glitches** (:func:`check_outliers`, run by :func:`check_resolvable`): one sample far off
its neighbours (a read-out error, a dropped packet written as 1e4) takes the whole of a
least-squares fit's attention: one such sample in a minute of a unit sine wiped the
vibration out of the model (noise 43, no line) while the verdict still read "adequate".
They are found by the spike statistic :math:`r_k = x_k - (x_{k-1} + x_{k+1})/2`
against its robust scale (1.4826 times its median absolute deviation), and refused
where :math:`|r_k|` exceeds :data:`OUTLIER_SIGMAS` of that scale, with their sample
indices. The policy is refusal, never silent absorption: replace the samples by NaN and
read with ``drop_nonfinite=True`` (``--drop-nonfinite``) for sparse glitches, or repair
them at the source.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from ..errors import ParameterError

__all__ = [
    "check_resolvable",
    "check_outliers",
    "OUTLIER_SIGMAS",
    "check_sampling_frequency",
    "MIN_SAMPLES",
    "MIN_FS",
    "MAX_FS",
    "RESOLUTION",
    "MIN_SCALE",
    "MAX_SCALE",
]

MIN_SAMPLES = 256
"""Shortest series ttlqg identifies, and reads by default (a few Welch segments of the paper's window)."""

MIN_FS, MAX_FS = 1e-6, 1e9
"""Sampling frequencies (Hz) :func:`identify` accepts: far beyond any telemetry, inside float64's comfort."""

RESOLUTION = 1e-12
"""Least standard deviation of an axis, relative to its mean, that float64 resolves with room to spare."""

DETERMINISTIC = 1e-12
"""One-step prediction error (relative to the variance) below which a series is deterministic."""

MIN_SCALE, MAX_SCALE = 1e-150, 1e150
"""Standard deviations (units) whose squares and PSDs stay normal float64 numbers."""

OUTLIER_SIGMAS = 30.0
"""Spike size, in robust standard deviations of the spike statistic, above which a sample is a glitch.

On the shared telemetry (Keck at 1 kHz, three SEAL runs) and on Gaussian, AR(2) and
vibration series of 60 000 samples the largest spike is 4-5 of them (Gaussian extremes of
10^7 samples stay under 6); a heavy-tailed Student-t(3) series reaches about 50. 30 is
far from both real data and chance, and far below a glitch (thousands)."""


def check_sampling_frequency(fs: float) -> float:
    """``fs`` as a float in Hz, refused (naming ``fs``) outside [:data:`MIN_FS`, :data:`MAX_FS`].

    Parameters
    ----------
    fs : float
        Sampling frequency in Hz.
    """
    fs = check.positive(fs, "fs")
    if not MIN_FS <= fs <= MAX_FS:
        raise ParameterError(f"fs must be a sampling frequency between {MIN_FS:g} and {MAX_FS:g} Hz, got {fs:g}")
    return fs


def check_resolvable(series: NDArray, names: tuple[str, ...]) -> None:
    """Refuse axes no model can be fitted to: constant (dead), or varying below float64's resolution.

    Parameters
    ----------
    series : ndarray, shape (n_samples, n_axes)
        The series.
    names : tuple of str
        Its axes' names, for the messages.

    Raises
    ------
    ParameterError
        Naming the axis (and its column), what was found and what to do.
    """
    for index, name in enumerate(names):
        column = series[:, index]
        peak = float(np.max(np.abs(column)))
        # Scaled by the peak, so that a series of 1e-200 is not mistaken for zeros by its squares.
        spread = peak * float(np.std(column / peak)) if peak > 0 else 0.0
        level = float(np.abs(np.mean(column)))
        where = f"data axis {name!r} (column {index})"
        if spread == 0.0 or np.ptp(column) == 0.0:
            raise ParameterError(
                f"{where} is constant (every sample {column[0]:g}): a dead or unconnected sensor axis; "
                "remove that column or fix the telemetry"
            )
        if spread <= RESOLUTION * level:
            raise ParameterError(
                f"{where} varies by {spread:.3g} around {level:.3g}, at float64's rounding level: "
                "there is no signal to model; remove the offset at the source or that column"
            )
        if not MIN_SCALE <= spread <= MAX_SCALE:
            raise ParameterError(
                f"{where} has standard deviation {spread:.3g}, outside {MIN_SCALE:g}..{MAX_SCALE:g} where its "
                "power spectrum is representable: rescale it (e.g. to arcsec or mas)"
            )
        error = _one_step_error(column / spread)
        if error < DETERMINISTIC:
            raise ParameterError(
                f"{where} is predictable to float64 rounding (a linear predictor's one-step error is "
                f"{error:.1e} of its variance): a noiseless synthetic signal has no noise or disturbance "
                "statistics to identify; add the measurement noise a sensor would have"
            )
    check_outliers(series, names)


def check_outliers(series: NDArray, names: tuple[str, ...], *, sigmas: float = OUTLIER_SIGMAS) -> None:
    """Refuse isolated glitches, naming the axis and the samples (module docstring).

    Parameters
    ----------
    series : ndarray, shape (n_samples, n_axes)
        The series.
    names : tuple of str
        Its axes' names, for the messages.
    sigmas : float, optional
        The threshold, in robust standard deviations of the spike statistic
        (:data:`OUTLIER_SIGMAS`).

    Raises
    ------
    ParameterError
        An axis with samples beyond the threshold: the first indices, their count, the
        largest spike, and what to do.
    """
    if series.shape[0] < 3:
        return
    for index, name in enumerate(names):
        column = series[:, index]
        spikes = column[1:-1] - 0.5 * (column[:-2] + column[2:])
        centre = np.median(spikes)
        scale = 1.4826 * np.median(np.abs(spikes - centre))
        if not scale > 0:
            continue  # a series whose spikes mostly vanish (steps, a quantised signal): no robust scale
        size = np.abs(spikes - centre) / scale
        # A glitch's neighbours see half of it: the glitch is where the spike peaks.
        padded = np.concatenate(([0.0], size, [0.0]))
        peaks = (size > sigmas) & (size >= padded[:-2]) & (size >= padded[2:])
        flagged = np.flatnonzero(peaks) + 1  # sample indices (the statistic starts at sample 1)
        if flagged.size:
            shown = ", ".join(str(k) for k in flagged[:5]) + (", ..." if flagged.size > 5 else "")
            raise ParameterError(
                f"data axis {name!r} (column {index}) has {flagged.size} glitch sample(s) far off their "
                f"neighbours (at {shown}; the largest {float(size.max()):.3g} robust sigmas, over {sigmas:g}): "
                "a fit would model them instead of the disturbance; replace them by NaN and read with "
                "drop_nonfinite=True (--drop-nonfinite), or repair them at the source"
            )


def _one_step_error(column: NDArray, order: int = 16) -> float:
    """One-step error variance of a least-squares AR(``order``) predictor, relative to the variance.

    A sum of k sines (or a polynomial) is an exact AR(2k) process: its error is at the
    level of rounding, 1e-30 or so, where any real sensor's noise keeps it above 1e-6.
    """
    y = column[:20_000]  # a deterministic signal is so on any stretch of it
    y = y - y.mean()
    lags = max(1, min(order, (y.size - 1) // 20))
    rows = y.size - lags
    lagged = np.lib.stride_tricks.sliding_window_view(y[:-1], lags)[:rows]
    target = y[lags:]
    coefficients, *_ = np.linalg.lstsq(lagged, target, rcond=None)
    residual = target - lagged @ coefficients
    return float(np.mean(residual**2) / max(np.mean(y**2), np.finfo(float).tiny))
