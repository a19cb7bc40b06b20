"""The core's figures (simulated and replayed runs, rejection, closed-loop spectra) and the figure helper.

matplotlib is imported here and in the figure modules of the layers above
(:mod:`ttlqg.identification.figures`, :mod:`ttlqg.optics.figures`,
:mod:`ttlqg.tuning.figures`, :mod:`ttlqg.realtime.figures`), which draw with
:func:`subplots`, and nowhere else. Each function draws on a new
:class:`matplotlib.figure.Figure` and returns it; the caller writes it
(``figure.savefig``, or :func:`ttlqg.outputs.save_figure`) or shows it (a notebook
displays a returned figure). No function imports pyplot or sets a backend: a notebook's
or a GUI's own backend is left as it is.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from .analysis import closed_loop_psd, rejection_transfer
from .controllers import Controller
from .disturbance import default_axis_names
from .models import StateSpace
from .simulate import SimulationResult
from .spectra import empirical_rejection_transfer, welch_psd

__all__ = [
    "plot_time_series",
    "plot_psds",
    "plot_rejection",
    "plot_closed_loop_psds",
    "subplots",
    "axis_label",
    "controller_colour",
    "CONTROLLER_COLOURS",
]

CONTROLLER_COLOURS = {
    "open": "tab:gray",
    "integrator": "tab:blue",
    "lqg": "tab:green",
    "predictive": "tab:purple",
    "self-tuning": "tab:orange",
    "file": "tab:red",
}
"""Each controller family's one colour in every figure, by the first word of its name (lower case)."""

_OTHER_COLOURS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "black")
"""Colours for other names, chosen by a hash of the name: the same name, the same colour, in every figure."""


def controller_colour(name: str) -> str:
    """The colour a controller's curves have in every figure (:data:`CONTROLLER_COLOURS`).

    Parameters
    ----------
    name : str
        The run's name: ``"lqg"``, ``"LQG (timed)"``, ``"integrator g=0.4"``, ``"open loop"``,
        ``"openloop"``... Its first word (or the name itself) picks the family.

    Returns
    -------
    str
        A matplotlib colour.
    """
    key = name.strip().lower()
    first = key.replace("(", " ").replace(",", " ").split()[0] if key.split() else key
    for family, colour in CONTROLLER_COLOURS.items():
        if first.startswith(family) or key.startswith(family):
            return colour
    return _OTHER_COLOURS[zlib.crc32(key.encode()) % len(_OTHER_COLOURS)]


def subplots(*grid: int, figsize: tuple[float, float] | None = None, **options: object) -> tuple[Figure, object]:
    """A new figure and its axes, without pyplot: the user's backend (a notebook's) is left alone.

    The figure is drawn by whatever writes it (``figure.savefig`` picks a canvas by file type).

    Parameters
    ----------
    *grid : int
        Rows and columns, as ``Figure.subplots``.
    figsize : (float, float), optional
        Inches.
    **options
        Passed to ``Figure.subplots`` (``squeeze``, ``sharex``).
    """
    figure = Figure(figsize=figsize)
    return figure, figure.subplots(*grid, **options)


def plot_time_series(
    results: Mapping[str, SimulationResult], fs: float, *, n_samples: int = 1000, title: str = ""
) -> Figure:
    """Residual time series of each controller, one panel per axis.

    Parameters
    ----------
    results : mapping of str to SimulationResult
        Runs to draw (the first ``n_samples`` frames of each).
    fs : float
        Sampling frequency in Hz (time axis in seconds).
    n_samples : int, optional
        Frames drawn. Default 1000.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    n_axes = next(iter(results.values())).residuals.shape[1]
    figure, axes = subplots(n_axes, 1, figsize=(9, 2.8 * n_axes), sharex=True, squeeze=False)
    for name, result in results.items():
        count = min(n_samples, result.residuals.shape[0])
        time = np.arange(count) / fs
        for index in range(n_axes):
            axes[index, 0].plot(time, result.residuals[:count, index], lw=0.8, color=controller_colour(name),
                                label=f"{name} (rms {result.rms[index]:.3g})")  # fmt: skip
    for index in range(n_axes):
        axes[index, 0].set_ylabel(f"{axis_label(index, n_axes)} residual")
        axes[index, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_psds(results: Mapping[str, SimulationResult], fs: float, *, title: str = "", units: str = "units") -> Figure:
    """Welch PSDs (the paper's window) of each controller's residuals, one panel per axis.

    Parameters
    ----------
    results : mapping of str to SimulationResult
        Runs to draw.
    fs : float
        Sampling frequency in Hz.
    title : str, optional
        Figure title.
    units : str, optional
        The residuals' units, for the axis label.

    Returns
    -------
    matplotlib.figure.Figure
    """
    residuals = {name: result.residuals for name, result in results.items()}
    return plot_closed_loop_psds(residuals, fs, title=title, units=units)


def plot_rejection(
    results: Mapping[str, SimulationResult],
    open_loop: str,
    fs: float,
    *,
    plant: StateSpace | None = None,
    controllers: Mapping[str, Controller] | None = None,
    title: str = "",
) -> Figure:
    """Empirical rejection transfer functions (closed / open-loop PSD), with the analytic ones.

    Parameters
    ----------
    results : mapping of str to SimulationResult
        Runs, including the open-loop one.
    open_loop : str
        Key of the open-loop run in ``results``.
    fs : float
        Sampling frequency in Hz.
    plant : StateSpace, optional
        With ``controllers``, also draw :func:`ttlqg.rejection_transfer` (dashed).
    controllers : mapping of str to Controller, optional
        The controllers behind ``results``.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    reference = results[open_loop].residuals
    n_axes = reference.shape[1]
    figure, axes = subplots(1, n_axes, figsize=(5.5 * n_axes, 4), squeeze=False)
    for name, result in results.items():
        if name == open_loop:
            continue
        freqs, ratio = empirical_rejection_transfer(result.residuals, reference, fs)
        analytic = None
        if plant is not None and controllers is not None and name in controllers:
            analytic = rejection_transfer(plant, controllers[name], freqs, fs)
        for index in range(n_axes):
            (line,) = axes[0, index].semilogx(freqs, 10 * np.log10(ratio[:, index]), lw=0.9, label=name,
                                              color=controller_colour(name))  # fmt: skip
            if analytic is not None:
                axes[0, index].semilogx(
                    freqs, 10 * np.log10(analytic[:, index]), ls="--", color=line.get_color(), lw=0.9
                )
    for index in range(n_axes):
        axes[0, index].axhline(0.0, color="0.5", lw=0.6)
        axes[0, index].set_title(axis_label(index, n_axes) + " (dashed: analytic)")
        axes[0, index].set_xlabel("frequency (Hz)")
        axes[0, index].set_ylabel("rejection (dB)")
        axes[0, index].legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def axis_label(index: int, n_axes: int) -> str:
    """The name of axis ``index`` of ``n_axes`` (:func:`~ttlqg.disturbance.default_axis_names`).

    Parameters
    ----------
    index : int
        The axis.
    n_axes : int
        How many axes there are.
    """
    return default_axis_names(n_axes)[index]


def plot_closed_loop_psds(
    residuals: Mapping[str, np.ndarray],
    fs: float,
    *,
    plant: StateSpace | None = None,
    controllers: Mapping[str, Controller] | None = None,
    marks: Mapping[int, list[float]] | None = None,
    title: str = "",
    units: str = "units",
) -> Figure:
    """Measured residual PSDs (the paper's Welch) of several runs, with the predicted ones dashed.

    Parameters
    ----------
    residuals : mapping of str to ndarray, shape (n_samples, 2)
        Each run's residual series (uniform in time).
    fs : float
        Sampling frequency in Hz.
    plant : StateSpace, optional
        With ``controllers``: draw :func:`ttlqg.closed_loop_psd` for each run named in both.
    controllers : mapping of str to Controller, optional
        The controllers behind ``residuals``.
    marks : mapping of int to list of float, optional
        Frequencies (Hz) to mark with dotted lines, per axis index (injected vibrations).
    title : str, optional
        Figure title.
    units : str, optional
        The residuals' units (the model's ``units``: "rad" on the bench), for the axis label.

    Returns
    -------
    matplotlib.figure.Figure
    """
    n_axes = next(iter(residuals.values())).shape[1]
    figure, axes = subplots(1, n_axes, figsize=(5.5 * n_axes, 4), squeeze=False)
    for name, series in residuals.items():
        freqs, psd = welch_psd(series, fs)
        predicted = None
        if plant is not None and controllers is not None and name in controllers:
            predicted = closed_loop_psd(plant, controllers[name], freqs, fs)
        for index in range(n_axes):
            (line,) = axes[0, index].loglog(freqs, psd[:, index], lw=0.9, label=name, color=controller_colour(name))
            if predicted is not None:
                axes[0, index].loglog(freqs, predicted[:, index], ls="--", lw=0.9, color=line.get_color())
    for index in range(n_axes):
        for frequency in (marks or {}).get(index, []):
            axes[0, index].axvline(frequency, color="0.6", ls=":", lw=0.9)
        suffix = " (dashed: predicted)" if plant is not None and controllers is not None else ""
        axes[0, index].set_title(axis_label(index, n_axes) + suffix)
        axes[0, index].set_xlabel("frequency (Hz)")
        axes[0, index].set_ylabel(f"PSD ({units}$^2$/Hz)")
        axes[0, index].legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


