"""The self-tuning figure: a run's residuals with each re-tune, and the spectra before and after the switch.

Drawn as :mod:`ttlqg.plots` draws (a new figure, no pyplot).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ..plots import axis_label, subplots
from ..spectra import welch_psd

__all__ = ["plot_self_tuning"]


def plot_self_tuning(
    residuals: np.ndarray,
    fs: float,
    events: list,
    *,
    settle: int = 0,
    title: str = "self-tuning from closed loop",
    units: str = "units",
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
    units : str, optional
        The residuals' units (the model's ``units``), for the PSD's axis label.

    Returns
    -------
    matplotlib.figure.Figure
    """
    n_axes = residuals.shape[1]
    figure, axes = subplots(n_axes + 1, 1, figsize=(9, 2.4 * n_axes + 3.2), squeeze=False)
    time = np.arange(residuals.shape[0]) / fs
    switches = [e.frame for e in events if e.accepted]
    for index in range(n_axes):
        panel = axes[index, 0]
        panel.plot(time, residuals[:, index], lw=0.5, color="0.2")
        for event in events:
            style = dict(color="tab:green", ls="-") if event.accepted else dict(color="tab:red", ls="--")
            panel.axvline(event.frame / fs, lw=1.2, **style)
        panel.set_ylabel(f"{axis_label(index, n_axes)} residual")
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
            spectra.loglog(freqs, psd[:, index], lw=0.9, label=f"{axis_label(index, n_axes)}, {label}")
    spectra.set_xlabel("frequency (Hz)")
    spectra.set_ylabel(f"residual PSD ({units}$^2$/Hz)")
    spectra.legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    return figure
