"""Figures. matplotlib is imported here and nowhere else in ttlqg.

Each function draws on a new :class:`matplotlib.figure.Figure` and returns it; the caller
writes it (``figure.savefig``, or :func:`ttlqg.outputs.save_figure`) or shows it (a notebook
displays a returned figure). No function imports pyplot or sets a backend: a notebook's or
a GUI's own backend is left as it is.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from .analysis import closed_loop_psd, rejection_transfer
from .controllers import Controller
from .disturbance import AXIS_NAMES
from .models import StateSpace
from .optics.align import AlignmentResult
from .optics.linearity import LinearityResult
from .realtime.delay import DelayEstimate
from .realtime.telemetry import ExperimentResult
from .simulate import SimulationResult
from .spectra import empirical_rejection_transfer, welch_psd

if TYPE_CHECKING:
    from .identification import IdentificationResult

__all__ = ["plot_psds", "plot_rejection", "plot_time_series"]



def _subplots(*grid: int, figsize: tuple[float, float] | None = None, **options: object) -> tuple[Figure, object]:
    """A new figure and its axes, without pyplot: the user's backend (a notebook's) is left alone.

    The figure is drawn by whatever writes it (``figure.savefig`` picks a canvas by file type).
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
    figure, axes = _subplots(n_axes, 1, figsize=(9, 2.8 * n_axes), sharex=True, squeeze=False)
    for name, result in results.items():
        count = min(n_samples, result.residuals.shape[0])
        time = np.arange(count) / fs
        for index in range(n_axes):
            axes[index, 0].plot(
                time, result.residuals[:count, index], lw=0.8, label=f"{name} (rms {result.rms[index]:.3g})"
            )
    for index in range(n_axes):
        axes[index, 0].set_ylabel(f"{_axis_name(index, n_axes)} residual")
        axes[index, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_psds(results: Mapping[str, SimulationResult], fs: float, *, title: str = "") -> Figure:
    """Welch PSDs (the paper's window) of each controller's residuals, one panel per axis.

    Parameters
    ----------
    results : mapping of str to SimulationResult
        Runs to draw.
    fs : float
        Sampling frequency in Hz.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    return plot_closed_loop_psds({name: result.residuals for name, result in results.items()}, fs, title=title)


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
    figure, axes = _subplots(1, n_axes, figsize=(5.5 * n_axes, 4), squeeze=False)
    for name, result in results.items():
        if name == open_loop:
            continue
        freqs, ratio = empirical_rejection_transfer(result.residuals, reference, fs)
        analytic = None
        if plant is not None and controllers is not None and name in controllers:
            analytic = rejection_transfer(plant, controllers[name], freqs, fs)
        for index in range(n_axes):
            (line,) = axes[0, index].semilogx(freqs, 10 * np.log10(ratio[:, index]), lw=0.9, label=name)
            if analytic is not None:
                axes[0, index].semilogx(
                    freqs, 10 * np.log10(analytic[:, index]), ls="--", color=line.get_color(), lw=0.9
                )
    for index in range(n_axes):
        axes[0, index].axhline(0.0, color="0.5", lw=0.6)
        axes[0, index].set_title(_axis_name(index, n_axes) + " (dashed: analytic)")
        axes[0, index].set_xlabel("frequency (Hz)")
        axes[0, index].set_ylabel("rejection (dB)")
        axes[0, index].legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_identification(result: IdentificationResult, *, title: str = "") -> Figure:
    """Data PSD against the identified model, with each component, one panel per axis.

    Parameters
    ----------
    result : IdentificationResult
        What :func:`ttlqg.identify` returned: the model and the spectrum it was fitted
        to (in the model's axes, which a mixing rotates).
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
        Grey: data (Welch); black: the model's expected Welch estimate; coloured
        dashed: atmosphere, each vibration and noise (true PSDs).
    """
    model, spectrum = result.model, result.spectrum
    expected = result.model_psd
    freqs = spectrum.freqs
    n_axes = model.n_axes
    figure, axes = _subplots(1, n_axes, figsize=(6 * n_axes, 4.5), squeeze=False)
    for index, axis_model in enumerate(model.axes):
        panel = axes[0, index]
        panel.loglog(freqs, spectrum.psd[:, index], color="0.6", lw=0.7, label="data")
        components = model.component_psds(freqs, index)
        if axis_model.atmosphere is not None:
            panel.loglog(freqs, components[:, 0], ls="--", lw=1.0, label="atmosphere")
        for j, vibration in enumerate(axis_model.vibrations):
            panel.loglog(freqs, components[:, 1 + j], ls="--", lw=0.8, label=f"{vibration.frequency:.4g} Hz")
        panel.loglog(freqs, components[:, -1], ls=":", color="k", lw=1.0, label="noise")
        panel.loglog(freqs, expected[:, index], color="k", lw=1.0, label="model (expected estimate)")
        floor = max(spectrum.psd[:, index].min() / 10, np.finfo(float).tiny)
        panel.set_ylim(floor, spectrum.psd[:, index].max() * 10)
        panel.set_title(
            f"{axis_model.name or f'axis {index}'} (log-PSD rms {axis_model.fit.log_psd_rms:.3f})"
            if axis_model.fit
            else axis_model.name
        )
        panel.set_xlabel("frequency (Hz)")
        panel.set_ylabel(f"PSD ({model.units}$^2$/Hz)")
        panel.legend(fontsize=7, ncol=2)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def _axis_name(index: int, n_axes: int) -> str:
    return AXIS_NAMES[index] if n_axes == len(AXIS_NAMES) else f"axis {index}"


def plot_linearity(result: LinearityResult, *, title: str = "FAST linearity") -> Figure:
    """The paper's linearity figure: every mode's measurement against each applied mode.

    Parameters
    ----------
    result : LinearityResult
        From :func:`ttlqg.optics.measure_linearity`.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
        One panel per swept mode: the swept mode's response (thick), the others (thin),
        the unit line (dashed) and the linear range (shaded).
    """
    n = len(result.modes)
    columns = min(n, 3)
    rows = int(np.ceil(n / columns))
    figure, axes = _subplots(rows, columns, figsize=(4.2 * columns, 3.6 * rows), squeeze=False)
    linear = result.linear_range()
    for i, mode in enumerate(result.modes):
        panel = axes[i // columns, i % columns]
        for j, other in enumerate(result.modes):
            panel.plot(result.amplitudes, result.response[i, :, j], lw=2.0 if i == j else 0.8, label=other)
        panel.plot(result.amplitudes, result.amplitudes, "k--", lw=0.8)
        if linear[i] > 0:
            panel.axvspan(-linear[i], linear[i], color="0.9", zorder=0)
        panel.set_title(f"applied {mode} (linear to +-{linear[i]:.2g})")
        panel.set_xlabel("applied (rad rms)")
        panel.set_ylabel("measured (rad rms)")
    axes[0, 0].legend(fontsize=7)
    for k in range(n, rows * columns):
        axes[k // columns, k % columns].axis("off")
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_alignment(result: AlignmentResult, *, title: str = "FAST alignment") -> Figure:
    """Fringe-power maps of the coarse and the last fine grid search, best flat marked.

    Parameters
    ----------
    result : AlignmentResult
        From :func:`ttlqg.optics.align`.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    figure, axes = _subplots(1, 2, figsize=(10, 4.2))
    for panel, (name, (tips, tilts, grid)) in zip(
        axes, (("coarse", result.coarse), ("fine", result.fine)), strict=True
    ):
        extent = (tilts[0], tilts[-1], tips[-1], tips[0])
        image = panel.imshow(grid, extent=extent, aspect="auto", cmap="viridis")
        panel.plot(result.best_flat[1], result.best_flat[0], "r+", ms=14, mew=2)
        panel.set_xlabel("tilt (rad rms)")
        panel.set_ylabel("tip (rad rms)")
        panel.set_title(f"{name} grid")
        figure.colorbar(image, ax=panel, label="fringe power")
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_schedule(result: ExperimentResult, *, first: int = 0, n_frames: int = 20) -> Figure:
    """The paper's schedule figure: exposure, measurement and command per frame against frame boundaries.

    Parameters
    ----------
    result : ExperimentResult
        A run's telemetry.
    first, n_frames : int, optional
        Frames shown.

    Returns
    -------
    matplotlib.figure.Figure
        For the loop to be in sync every frame's three dots lie before the next vertical line.
    """
    arrays = result.arrays
    period = 1e9 / result.fs
    rows = slice(first, first + n_frames)
    kept = result.kept[rows]
    origin = arrays["exposure_start_ns"][rows][kept].min() if kept.any() else 0
    figure, axis = _subplots(figsize=(10, 3.2))
    frames = arrays["frame"][rows][kept]
    for boundary in range(n_frames + 2):
        axis.axvline(boundary, color="0.8", lw=0.8)
    for name, color, label in (
        ("exposure_start_ns", "tab:blue", "exposure"),
        ("measured_ns", "tab:orange", "measurement"),
        ("command_ns", "tab:green", "DM command"),
    ):
        times = (arrays[name][rows][kept] - origin) / period
        axis.plot(times, frames - frames.min() if frames.size else frames, "o", color=color, ms=4, label=label)
    axis.set_xlabel("time (frames)")
    axis.set_ylabel("frame")
    axis.legend(fontsize=8, loc="upper left")
    axis.set_title(f"schedule, frames {first}-{first + n_frames - 1} ({result.n_dropped} dropped in the run)")
    figure.tight_layout()
    return figure


def plot_delays(result: ExperimentResult) -> Figure:
    """The paper's three delay histograms, in frames: exposure to command, to measurement, measurement to command.

    Parameters
    ----------
    result : ExperimentResult
        A run's telemetry.

    Returns
    -------
    matplotlib.figure.Figure
    """
    arrays = result.arrays
    period = 1e9 / result.fs
    kept = result.kept & (arrays["command_ns"] > 0)
    start, measured, command = (arrays[n][kept] for n in ("exposure_start_ns", "measured_ns", "command_ns"))
    pairs = (
        ("exposure to DM command", command - start),
        ("exposure to measurement", measured - start),
        ("measurement to DM command", command - measured),
    )
    figure, axes = _subplots(1, 3, figsize=(12, 3.4))
    for axis, (title, delays) in zip(axes, pairs, strict=True):
        axis.hist(delays / period, bins=50, color="tab:blue")
        axis.set_title(title)
        axis.set_xlabel("delay (frames)")
    axes[0].set_ylabel("count")
    figure.tight_layout()
    return figure


def plot_closed_loop_psds(
    residuals: Mapping[str, np.ndarray],
    fs: float,
    *,
    plant: StateSpace | None = None,
    controllers: Mapping[str, Controller] | None = None,
    marks: Mapping[int, list[float]] | None = None,
    title: str = "",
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

    Returns
    -------
    matplotlib.figure.Figure
    """
    n_axes = next(iter(residuals.values())).shape[1]
    figure, axes = _subplots(1, n_axes, figsize=(5.5 * n_axes, 4), squeeze=False)
    for name, series in residuals.items():
        freqs, psd = welch_psd(series, fs)
        predicted = None
        if plant is not None and controllers is not None and name in controllers:
            predicted = closed_loop_psd(plant, controllers[name], freqs, fs)
        for index in range(n_axes):
            (line,) = axes[0, index].loglog(freqs, psd[:, index], lw=0.9, label=name)
            if predicted is not None:
                axes[0, index].loglog(freqs, predicted[:, index], ls="--", lw=0.9, color=line.get_color())
    for index in range(n_axes):
        for frequency in (marks or {}).get(index, []):
            axes[0, index].axvline(frequency, color="0.6", ls=":", lw=0.9)
        suffix = " (dashed: predicted)" if plant is not None and controllers is not None else ""
        axes[0, index].set_title(_axis_name(index, n_axes) + suffix)
        axes[0, index].set_xlabel("frequency (Hz)")
        axes[0, index].set_ylabel("PSD (units$^2$/Hz)")
        axes[0, index].legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_delay_response(estimate: DelayEstimate) -> Figure:
    """The measured command-to-measurement response ``h_j`` per lag, with its centre (the delay).

    Parameters
    ----------
    estimate : DelayEstimate
        From :func:`ttlqg.realtime.estimate_delay`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    lags = np.arange(estimate.response.shape[0])
    figure, axis = _subplots(figsize=(6, 3.4))
    for index, offset in ((0, -0.15), (1, 0.15)):
        axis.bar(
            lags + offset,
            estimate.response[:, index],
            width=0.3,
            yerr=2 * estimate.response_stderr[:, index],
            label=f"{AXIS_NAMES[index]} (centre {estimate.per_axis[index]:.3f})",
        )
    axis.axvline(estimate.frames, color="k", ls="--", lw=0.9, label=f"delay {estimate.frames:.3f} frames")
    axis.set_xlabel("lag j (frames)")
    axis.set_ylabel("response $h_j$")
    axis.set_xticks(lags)
    axis.legend(fontsize=8)
    axis.set_title("measured response to a command, per lag (error bars: 2 sigma)")
    figure.tight_layout()
    return figure


def plot_self_tuning(
    residuals: np.ndarray,
    fs: float,
    events: list,
    *,
    settle: int = 0,
    title: str = "self-tuning from closed loop",
) -> Figure:
    """A self-tuning run: residuals with each re-tune marked, and the residual PSD before and after its first switch.

    Parameters
    ----------
    residuals : ndarray, shape (n_frames, 2)
        The run's measured residuals (NaN on dropped frames).
    fs : float
        Frame rate in Hz.
    events : list of TuningEvent
        The loop's re-tunes (:attr:`ttlqg.SelfTuning.events`): switches drawn solid, refusals dashed.
    settle : int, optional
        Frames left out after the start and after the switch in the PSDs.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    n_axes = residuals.shape[1]
    figure, axes = _subplots(n_axes + 1, 1, figsize=(9, 2.4 * n_axes + 3.2), squeeze=False)
    time = np.arange(residuals.shape[0]) / fs
    switches = [e.frame for e in events if e.accepted]
    for index in range(n_axes):
        panel = axes[index, 0]
        panel.plot(time, residuals[:, index], lw=0.5, color="0.2")
        for event in events:
            style = dict(color="tab:green", ls="-") if event.accepted else dict(color="tab:red", ls="--")
            panel.axvline(event.frame / fs, lw=1.2, **style)
        panel.set_ylabel(f"{_axis_name(index, n_axes)} residual")
        panel.set_xlabel("time (s); switches solid, refused re-tunes dashed")
    spectra = axes[n_axes, 0]
    if switches:
        parts = {"before the first switch": slice(settle, switches[0]), "after it": slice(switches[0] + settle, None)}
    else:
        parts = {"the whole run (no switch)": slice(settle, None)}
    for label, part in parts.items():
        series = residuals[part]
        series = series[np.all(np.isfinite(series), axis=1)]
        if series.shape[0] < 16:
            continue
        freqs, psd = welch_psd(series - series.mean(axis=0), fs)
        for index in range(n_axes):
            spectra.loglog(freqs, psd[:, index], lw=0.9, label=f"{_axis_name(index, n_axes)}, {label}")
    spectra.set_xlabel("frequency (Hz)")
    spectra.set_ylabel("residual PSD (units$^2$/Hz)")
    spectra.legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    return figure
