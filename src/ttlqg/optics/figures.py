"""The bench's figures: linearity (the paper's) and the alignment's fringe-power maps.

Drawn as :mod:`ttlqg.plots` draws (a new figure, no pyplot).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from ..plots import subplots
from .align import AlignmentResult
from .linearity import LinearityResult

__all__ = ["plot_linearity", "plot_alignment", "grid_extent"]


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
    figure, axes = subplots(rows, columns, figsize=(4.2 * columns, 3.6 * rows), squeeze=False)
    linear = result.linear_range()
    for i, mode in enumerate(result.modes):
        panel = axes[i // columns, i % columns]
        for j, other in enumerate(result.modes):
            panel.plot(result.amplitudes, result.response[i, :, j], lw=2.0 if i == j else 0.8, label=other)
        panel.plot(result.amplitudes, result.amplitudes, "k--", lw=0.8)
        if linear[i] > 0:
            panel.axvspan(-linear[i], linear[i], color="0.9", zorder=0)
        panel.set_title(f"applied {mode} (linear to ±{linear[i]:.2g})")
        panel.set_xlabel("applied (rad rms)")
        panel.set_ylabel("measured (rad rms)")
    axes[0, 0].legend(fontsize=7)
    for k in range(n, rows * columns):
        axes[k // columns, k % columns].axis("off")
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def grid_extent(tips: ArrayLike, tilts: ArrayLike) -> tuple[float, float, float, float]:
    """``imshow``'s extent for a grid at ``tips`` (rows) by ``tilts`` (columns), each pixel centred on its point.

    The pixels' edges lie half a step beyond the first and last points; with the points
    themselves as edges (as before) every pixel sat up to half a step off, and the best
    flat's mark off the brightest pixel.

    Parameters
    ----------
    tips, tilts : array_like
        The grid's points, evenly spaced (rad rms).

    Returns
    -------
    tuple of float
        (left, right, bottom, top) for ``imshow`` with its default ``origin="upper"``.
    """
    tips, tilts = np.asarray(tips, dtype=float), np.asarray(tilts, dtype=float)

    def half(points: np.ndarray) -> float:
        return 0.5 * float(points[1] - points[0]) if points.size > 1 else 0.5

    return (tilts[0] - half(tilts), tilts[-1] + half(tilts), tips[-1] + half(tips), tips[0] - half(tips))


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
    figure, axes = subplots(1, 2, figsize=(10, 4.2))
    for panel, (name, (tips, tilts, grid)) in zip(
        axes, (("coarse", result.coarse), ("fine", result.fine)), strict=True
    ):
        image = panel.imshow(grid, extent=grid_extent(tips, tilts), aspect="auto", cmap="viridis")
        panel.plot(result.best_flat[1], result.best_flat[0], "r+", ms=14, mew=2)
        panel.set_xlabel("tilt (rad rms)")
        panel.set_ylabel("tip (rad rms)")
        panel.set_title(f"{name} grid")
        figure.colorbar(image, ax=panel, label="fringe power")
    figure.suptitle(title)
    figure.tight_layout()
    return figure
