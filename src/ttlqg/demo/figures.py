"""The demo's figures: each one drawn from a :class:`~ttlqg.demo.DemoResult`, with its caption."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..outputs import save_figure

if TYPE_CHECKING:
    from .result import DemoResult

__all__ = ["FIGURES", "write_figures"]


# key: (file name, title, caption: what to look for)
FIGURES: dict[str, tuple[str, str, str]] = {
    "closed_loop_psd": (
        "closed_loop_psd.png",
        "Closed-loop residual PSDs",
        "Solid: measured (the paper's Welch estimate); dashed: predicted from the identified model and the "
        "measured delay; dotted: the injected vibrations. Look for the LQG curve lying flat near the noise "
        "floor where the open loop and the integrator show the vibration peaks, the integrator's overshoot "
        "above its bandwidth, and each measured curve following its prediction.",
    ),
    "rejection": (
        "rejection.png",
        "Rejection transfer functions",
        "Closed-loop over open-loop PSD, measured (solid) and analytic (dashed). Look for the LQG's notches "
        "at the injected vibrations (dotted lines in the PSD figure) and the two curves agreeing; the "
        "integrator rejects only below a few hertz and amplifies above.",
    ),
    "identification": (
        "identification.png",
        "Open-loop PSD and the identified model",
        "The open-loop acquisition's PSD with the model's expected Welch estimate and each component "
        "(atmosphere, vibrations, noise). Look for the model tracing the data over the whole band and one "
        "fitted peak per injected vibration.",
    ),
    "time_series": (
        "time_series.png",
        "Residual time series",
        "The first seconds of each closed-loop run on the same disturbance. Look for the LQG residual "
        "being the smallest and free of the vibration's oscillation.",
    ),
    "schedule": (
        "schedule.png",
        "Loop schedule (LQG run)",
        "The paper's schedule figure: exposure start, measurement and DM command of each frame against the "
        "frame boundaries. Look for each frame's command landing before the next exposure starts (the "
        "next vertical line): that is a one-frame loop delay.",
    ),
    "delays": (
        "delays.png",
        "Delay histograms (LQG run)",
        "The paper's three delay histograms, in frames. Look for exposure-to-command below 1 frame; the tail "
        "above it is the frames that had to be dropped.",
    ),
    "drops": (
        "drops.png",
        "Dropped frames, audited (LQG run)",
        "Per frame, how late the loop woke, picked its image up and computed, and what the bench spent on the "
        "frame and its noise, beside the thresholds the loop applied; below, each dropped frame on the row of "
        "the test that attributed it. Look for every host drop sitting above its threshold, and for few drops.",
    ),
    "delay_response": (
        "delay_response.png",
        "Measured loop delay",
        "Response of the measurement to a command, per lag, fitted on the random step sequence. Look for the "
        "response at lag 1 with a small share at lag 2 (the mirror still settling): their centre is the "
        "fractional delay the LQG was designed for.",
    ),
    "linearity": (
        "linearity.png",
        "FAST linearity",
        "Measured against applied amplitude for each mode. Look for the straight part covering the "
        "injected disturbance (a few tenths of a radian at most) and little cross-talk.",
    ),
    "self_tuning": (
        "self_tuning.png",
        "Self-tuning from closed loop",
        "The self-tuning run's residuals with each re-tune (solid: switched, dashed: refused), and the residual "
        "PSD before and after its first switch. Look for the vibration peaks gone after the switch and no "
        "burst at the switch itself (a bumpless switch).",
    ),
    "alignment": (
        "alignment.png",
        "Alignment grid search",
        "Fringe power over the coarse and fine tip/tilt grids. Look for one clear maximum inside the grid: "
        "the best flat.",
    ),
}


class _Series:
    """Residuals and RMS of a run, the two attributes the plot functions read."""

    def __init__(self, residuals: np.ndarray, rms: np.ndarray):
        self.residuals = residuals
        self.rms = rms


def write_figures(demo: DemoResult, folder: Path) -> dict[str, Path]:
    """Draw every figure of :data:`FIGURES` into ``folder`` as PNG; return their paths.

    Parameters
    ----------
    demo : DemoResult
        What :func:`ttlqg.demo.run_demo` returned.
    folder : Path
        Where the PNG files go (it exists).
    """
    # matplotlib loads when figures are drawn, not when a saved demo is read back.
    from .. import plots
    from ..identification.figures import plot_identification
    from ..optics.figures import plot_alignment, plot_linearity
    from ..realtime.figures import plot_delay_response, plot_delays, plot_drops, plot_schedule
    from ..tuning.figures import plot_self_tuning

    fs = demo.fs
    series = {key: _Series(run.residuals, run.rms) for key, run in demo.runs.items()}
    controllers = {key: run.controller for key, run in demo.runs.items()}
    marks = {i: [v.frequency for v in axis.vibrations] for i, axis in enumerate(demo.injected.axes)}
    lqg = demo.runs["lqg"].result
    figures = {
        "closed_loop_psd": plots.plot_closed_loop_psds(
            {key: s.residuals for key, s in series.items()},
            fs,
            plant=demo.plant,
            controllers=controllers,
            marks=marks,
            title="closed loop on the simulated bench (real time)",
            units=demo.model.units,
        ),
        "rejection": plots.plot_rejection(
            series, "openloop", fs, plant=demo.plant, controllers=controllers, title="rejection transfer functions"
        ),
        "identification": plot_identification(demo.identification, title="open-loop acquisition"),
        "time_series": plots.plot_time_series(
            series, fs, n_samples=min(300, lqg.residuals.shape[0]), title="residuals, same disturbance"
        ),
        "schedule": plot_schedule(lqg, first=_schedule_start(lqg)),
        "delays": plot_delays(lqg),
        "drops": plot_drops(lqg),
        "delay_response": plot_delay_response(demo.delay),
        "linearity": plot_linearity(demo.linearity),
        "alignment": plot_alignment(demo.alignment),
    }
    if demo.self_tuning is not None:
        tuning = demo.self_tuning
        figures["self_tuning"] = plot_self_tuning(
            tuning.result.interpolated_residuals(), fs, tuning.events, settle=tuning.settle, units=demo.model.units
        )
    paths = {}
    for key, figure in figures.items():
        path = folder / FIGURES[key][0]
        save_figure(figure, path, dpi=100)
        paths[key] = path
    return paths


def _schedule_start(result: Any) -> int:
    """The first of 20 frames to show: around the first dropped frame if there is one, else frame 100."""
    n = result.arrays["frame"].size
    dropped = np.flatnonzero(~result.kept)
    start = int(dropped[0]) - 8 if dropped.size else 100
    return int(min(max(start, 0), max(n - 20, 0)))
