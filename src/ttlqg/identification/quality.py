"""What an identified axis is flagged for, and the goodness of its fit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from ..disturbance import AxisModel, FitQuality
from ..spectra import ar_psd
from .fitting import _whittle
from .refine import MAX_DAMPING, MIN_DAMPING
from .spectrum import WelchSpectrum, _axis_psd, expected_welch_vibration

__all__ = ["ADEQUACY_LIMIT", "LINE_DAMPING_FLOOR", "LINE_POWER_TOLERANCE"]

ADEQUACY_LIMIT = 1.05
"""Adequacy ratio above which a model is said to leave performance on the table."""

LINE_DAMPING_FLOOR = 1e-9
"""Least damping a sharp line is given to carry its measured variance (pole radius 1 - 1e-9 omega)."""

LINE_POWER_TOLERANCE = 0.1
"""Relative error of a sharp line's variance beyond which it is set from the data's power."""


def _line_powers(axis: AxisModel, spectrum: WelchSpectrum, psd: NDArray) -> tuple[AxisModel, tuple[str, ...]]:
    """Sharp lines with the variance the data show: a line with no measurable width keeps its power.

    A vibration whose damping ended on its floor (:data:`ttlqg.identification.refine.MIN_DAMPING`) is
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
