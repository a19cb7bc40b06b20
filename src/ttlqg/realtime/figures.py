"""A real-time run's figures: the paper's schedule and delay histograms, and the measured delay response.

Drawn as :mod:`ttlqg.plots` draws (a new figure, no pyplot).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ..disturbance import AXIS_NAMES
from ..plots import subplots
from .delay import DelayEstimate
from .telemetry import DROP_CAUSES, DROP_CRITERIA, ExperimentResult

__all__ = ["plot_schedule", "plot_delays", "plot_delay_response", "plot_drops"]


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
    figure, axis = subplots(figsize=(10, 3.2))
    frames = arrays["frame"][rows][kept]
    for boundary in range(n_frames + 2):
        axis.axvline(boundary, color="0.8", lw=0.8)
    # The command follows its measurement by microseconds: the same place at this scale. The
    # measurement is an open ring round the command's dot, so that neither hides the other.
    for name, color, label, style in (
        ("exposure_start_ns", "tab:blue", "exposure", {"marker": "o", "ms": 4}),
        ("measured_ns", "tab:orange", "measurement (ring)", {"marker": "o", "ms": 9, "mfc": "none", "mew": 1.4}),
        ("command_ns", "tab:green", "DM command (dot)", {"marker": "o", "ms": 3.5}),
    ):
        times = (arrays[name][rows][kept] - origin) / period
        axis.plot(times, frames - frames.min() if frames.size else frames, ls="none", color=color, label=label,
                  **style)  # fmt: skip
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
    figure, axes = subplots(1, 3, figsize=(12, 3.4))
    for axis, (title, delays) in zip(axes, pairs, strict=True):
        axis.hist(delays / period, bins=50, color="tab:blue")
        axis.set_title(title)
        axis.set_xlabel("delay (frames)")
    axes[0].set_ylabel("count")
    figure.tight_layout()
    return figure


def plot_drops(result: ExperimentResult) -> Figure:
    """Every frame's timing audit and every drop with the test that attributed it.

    Top: per frame, the loop's wake lateness, image pick-up lateness and compute time, and
    the bench's frame computation and noise draw (ms), with the host-stall thresholds the
    loop applied (dashed, from the run's metadata). Bottom: each dropped frame at its frame
    number, on the row of the test that attributed it (``drop_criterion``), coloured by
    cause, with the count per test.

    Parameters
    ----------
    result : ExperimentResult
        A real-time run's telemetry (an offline run has no host timing: its top panel
        shows the bench's simulated clock only).

    Returns
    -------
    matplotlib.figure.Figure
    """
    arrays = result.arrays
    kept = result.kept & (arrays["command_ns"] > 0)
    frames = np.flatnonzero(kept)
    figure, (top, bottom) = subplots(2, 1, figsize=(11.5, 5.6), sharex=True)
    series = (
        ("wake lateness", arrays.get("wake_late_ns")),
        ("image pick-up", arrays["received_ns"] - arrays["image_ready_ns"]),
        ("loop compute", arrays["command_ns"] - arrays["received_ns"]),
        ("bench frame", arrays.get("bench_compute_ns")),
        ("bench noise draw", arrays.get("bench_noise_ns")),
    )
    for label, values in series:
        if values is not None and np.any(values[kept]):
            top.plot(frames, values[kept] / 1e6, ".", ms=2, label=label)
    thresholds = result.metadata.get("realtime", {}).get("thresholds_ns", {})
    for name, style in (("stalled", "--"), ("computed_long", ":")):
        if name in thresholds:
            label = f"threshold: {name.replace('_', ' ')}"
            top.axhline(thresholds[name] / 1e6, color="0.3", ls=style, lw=0.8, label=label)
    top.set_yscale("symlog", linthresh=0.01)
    # Every timing is a duration; the top leaves room above the largest point and threshold
    # (the slowest wake-ups sat on the edge, cut in half).
    drawn = [float(np.max(v[kept])) / 1e6 for _, v in series if v is not None and np.any(v[kept])]
    lines = [thresholds[n] / 1e6 for n in ("stalled", "computed_long") if n in thresholds]
    highest = max([*drawn, *lines, 0.01])
    top.set_ylim(0, 2.0 * highest)
    top.set_ylabel("ms")
    # Beside the panels, not over them: a legend inside covered the frames it explains.
    top.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    top.set_title(f"timing per frame; {result.n_dropped} of {arrays['frame'].size} frames dropped")
    dropped = np.flatnonzero(~result.kept)
    criteria = arrays.get("drop_criterion", np.zeros(arrays["frame"].size, dtype=np.uint8))
    causes = arrays.get("drop_cause", np.zeros(arrays["frame"].size, dtype=np.uint8))
    counts = result.drops_by_criterion()
    names = ["unknown", *DROP_CRITERIA.values()]
    for code, cause in ((0, "unknown"), *DROP_CAUSES.items()):
        rows = dropped[causes[dropped] == code]
        if rows.size:
            bottom.plot(rows, criteria[rows], "o", ms=4, label=f"{cause} ({rows.size})")
    bottom.set_yticks(range(len(names)), [f"{name} ({counts.get(name, 0)})" for name in names], fontsize=7)
    bottom.set_ylim(-0.5, len(names) - 0.5)
    bottom.set_xlabel("frame")
    bottom.set_title("dropped frames by the test that attributed them, coloured by cause")
    if dropped.size:
        bottom.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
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
    figure, axis = subplots(figsize=(6, 3.4))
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
