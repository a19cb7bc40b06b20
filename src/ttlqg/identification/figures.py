"""The identification's figure: the data's spectrum against the identified model and its components.

Drawn as :mod:`ttlqg.plots` draws (a new figure, no pyplot), on an
:class:`~ttlqg.identification.IdentificationResult`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from ..disturbance import default_axis_names
from ..plots import subplots

if TYPE_CHECKING:
    from .result import IdentificationResult

__all__ = ["plot_identification"]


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
    figure, axes = subplots(1, n_axes, figsize=(6 * n_axes, 4.5), squeeze=False)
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
            f"{axis_model.name or default_axis_names(n_axes)[index]} (log-PSD rms {axis_model.fit.log_psd_rms:.3f})"
            if axis_model.fit
            else axis_model.name
        )
        panel.set_xlabel("frequency (Hz)")
        panel.set_ylabel(f"PSD ({model.units}$^2$/Hz)")
        panel.legend(fontsize=7, ncol=2)
    figure.suptitle(title)
    figure.tight_layout()
    return figure
