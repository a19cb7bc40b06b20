"""The text report of an identification: what ``ttlqg identify`` prints and a notebook shows."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..disturbance import AxisModel
from .quality import ADEQUACY_LIMIT

if TYPE_CHECKING:
    from .result import IdentificationResult

__all__ = ["identification_report", "plus_minus", "undetermined"]

UNDETERMINED = " (?)"
"""Marks an estimate whose standard error is larger than its value (:func:`undetermined`)."""


def plus_minus(value: float, error: float | None, digits: int = 4) -> str:
    """``value ± error`` to ``digits`` and 2 significant digits (the value alone without a finite error).

    Parameters
    ----------
    value : float
        The estimate.
    error : float or None
        Its standard error.
    digits : int, optional
        Significant digits of the value. Default 4.
    """
    if error is None or not np.isfinite(error):
        return f"{value:.{digits}g}"
    return f"{value:.{digits}g} ± {error:.2g}" + (UNDETERMINED if undetermined(value, error) else "")


def undetermined(value: float, error: float | None) -> bool:
    """Whether a standard error larger than the value leaves the estimate undetermined (even its sign).

    Such an error (``a = [0.999 ± 49, -0.0057 ± 49]`` on a SEAL run) says the likelihood is
    nearly flat along that parameter: others trade off with it, and the data cannot tell
    their combinations apart. The model can still predict well (the adequacy says); the
    number alone means little.

    Parameters
    ----------
    value : float
        The estimate.
    error : float or None
        Its standard error (None or not finite: not known, not flagged).
    """
    return error is not None and bool(np.isfinite(error)) and error > abs(value)


def identification_report(result: IdentificationResult) -> str:
    """Per axis: noise, a table of vibrations, the atmosphere, the fit, the adequacy verdict, the flags.

    Parameters
    ----------
    result : IdentificationResult

    Returns
    -------
    str
        Plain text, one line per fact.
    """
    model = result.model
    lines: list[str] = []
    if model.mixing is not None:
        angle = model.config.get("decoupling_angle_degrees", float("nan"))
        gain = model.config.get("decoupling_gain", float("nan"))
        lines.append(
            f"the disturbance is coupled across {', '.join(model.measured_axis_names)}: modelled in axes rotated by "
            f"{angle:.1f} deg ({', '.join(a.name for a in model.axes)}), where each axis predicts itself "
            f"{100 * gain:.1f}% better"
        )
    for axis in model.axes:
        noise = plus_minus(axis.noise_sigma, axis.noise_sigma_stderr)
        lines.append(f"axis {axis.name}: noise sigma {noise} {model.units}")
        lines += _vibration_table(axis, model.units)
        if axis.atmosphere is not None:
            a = axis.atmosphere
            errors = a.coefficients_stderr or (None,) * len(a.coefficients)
            coefficients = ", ".join(plus_minus(c, e) for c, e in zip(a.coefficients, errors, strict=True))
            lines.append(
                f"  atmosphere AR({len(a.coefficients)}): a = [{coefficients}], "
                f"sigma {plus_minus(a.sigma, a.sigma_stderr)}"
            )
        if axis.residual is not None:
            of = (
                "the components' innovations (what the lines and the atmosphere leave)"
                if axis.vibrations or axis.atmosphere is not None
                else "the series itself (the components could not describe it; the residual alone predicts better)"
            )
            lines.append(
                f"  residual AR({axis.residual.order}) of {of}: sigma {axis.residual.sigma:.4g} {model.units}, "
                "kept because it predicts the held-back tail better"
            )
        if _any_undetermined(axis):
            lines.append(
                f"  {UNDETERMINED.strip()}: a standard error larger than its value: the data do not determine "
                "this estimate (the likelihood is nearly flat along it, others trade off with it); judge the model "
                "by its adequacy, not by that number"
            )
        if axis.fit is not None:
            how = "refined by the time-domain likelihood" if axis.fit.refined else "PSD fit only"
            lines.append(f"  fit: log-PSD rms {axis.fit.log_psd_rms:.3f} over {axis.fit.n_bins} bins ({how})")
            lines += _adequacy_lines(axis)
            lines += [f"  flag: {flag}" for flag in axis.fit.flags]
    return "\n".join(lines)


def _any_undetermined(axis: AxisModel) -> bool:
    """Whether any estimate of the axis that the report prints has a standard error larger than its value."""
    pairs = [(axis.noise_sigma, axis.noise_sigma_stderr)]
    for v in axis.vibrations:
        pairs += [(v.frequency, v.frequency_stderr), (v.damping, v.damping_stderr), (v.sigma, v.sigma_stderr)]
    if axis.atmosphere is not None:
        a = axis.atmosphere
        pairs += list(zip(a.coefficients, a.coefficients_stderr or (None,) * len(a.coefficients), strict=True))
        pairs.append((a.sigma, a.sigma_stderr))
    return any(undetermined(value, error) for value, error in pairs)


def _vibration_table(axis: AxisModel, units: str) -> list[str]:
    header = ("vibration", "frequency (Hz)", "damping", f"sigma ({units})", "note")
    rows = [
        (
            str(index),
            plus_minus(v.frequency, v.frequency_stderr),
            plus_minus(v.damping, v.damping_stderr),
            plus_minus(v.sigma, v.sigma_stderr),
            "" if v.damping_determined else "narrower than a PSD bin: damping, sigma not determined",
        )
        for index, v in enumerate(axis.vibrations, start=1)
    ]
    if not rows:
        return ["  no vibrations"]
    widths = [max(len(row[i]) for row in (header, *rows)) for i in range(4)]

    def line(row: tuple[str, ...]) -> str:
        return "  " + "  ".join(cell.rjust(width) for cell, width in zip(row, widths, strict=False)) + (
            f"  {row[4]}" if row[4] else ""
        )

    return [line(header), *(line(row) for row in rows)]


def _adequacy_lines(axis: AxisModel) -> list[str]:
    """The adequacy verdict in words: near 1 fine, above the limit what to try."""
    assert axis.fit is not None
    if not axis.fit.adequacy:
        return ["  adequacy: not computed (series too short for a held-back tail)"]
    ratios = ", ".join(f"d={d}: {ratio:.3f}" for d, ratio in sorted(axis.fit.adequacy.items()))
    lines = [f"  adequacy (model / AR predictor, prediction error on held-back data): {ratios}"]
    worst = max(axis.fit.adequacy.values())
    if worst > ADEQUACY_LIMIT:
        lines.append(
            f"  the model predicts {worst:.3g}x worse than a data-driven predictor: it leaves performance on the "
            "table. Try ar_order='auto' or n_vibrations='auto' (--ar-order auto, --n-vibrations auto), a longer "
            "series, or check the flags below "
            "(a predictor coupled across axes can exploit tip-tilt correlations this model does not have)."
        )
    else:
        lines.append(f"  the model predicts within {ADEQUACY_LIMIT:.2f}x of a data-driven predictor: adequate")
    return lines
