"""The CLI's tables: results as the terminal shows them (rich), nothing computed here."""

from __future__ import annotations

from typing import Any

from rich.table import Table


class FoldingTable(Table):
    """A table whose columns wrap their text onto more lines where the terminal is narrow, never cut it.

    rich cuts a cell that does not fit with an ellipsis by default: at 80 columns the demo's
    "achieved/predicted" header read "achieved/pre…".
    """

    def add_column(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("overflow", "fold")
        super().add_column(*args, **kwargs)


__all__ = [
    "floor_table",
    "linearity_table",
    "sweep_table",
    "demo_table",
    "run_summary",
    "resampling_table",
    "delay_modes_table",
    "markov_comparison_table",
]


def floor_table(
    title: str, axis_names: list[str], rows: list[tuple[str, list[tuple[float, str]]]], floor: list[float]
) -> Table:
    """RMS and RMS / floor per axis, one row per controller, then the floor itself.

    ``rows`` holds each controller's label and, per axis, its RMS with a mark to print
    after it (``""``, or ``" (!)"`` for an LQG worse than the integrator).

    Parameters
    ----------
    title : str
        The table's title.
    axis_names : list of str
        One pair of columns per axis.
    rows : list of (str, list of (float, str))
        Per controller: its label, and per axis its RMS and the mark after it.
    floor : list of float
        The prediction floor's RMS per axis.
    """
    table = FoldingTable(title=title)
    table.add_column("controller")
    for name in axis_names:
        table.add_column(f"{name} rms", justify="right")
        table.add_column(f"{name} / floor", justify="right")
    for label, values in rows:
        cells = []
        for (rms, mark), limit in zip(values, floor, strict=True):
            cells += [f"{rms:.4g}{mark}", f"{rms / limit:.3f}"]
        table.add_row(label, *cells)
    table.add_row("prediction floor", *[cell for limit in floor for cell in (f"{limit:.4g}", "1")])
    return table


def linearity_table(linearity: Any) -> Table:
    """Per mode: linear range, slope and worst cross-talk over that range.

    Parameters
    ----------
    linearity : LinearityResult
        From :func:`ttlqg.optics.measure_linearity`.
    """
    ranges = linearity.linear_range()
    table = FoldingTable(title="linearity (slopes fitted over the linear range)")
    for column in ("mode", "linear range (rad rms)", "slope", "worst cross-talk"):
        table.add_column(column, justify="right")
    for i, mode in enumerate(linearity.modes):
        own, cross = linearity.slopes(max(ranges[i], linearity.amplitudes[linearity.amplitudes > 0][1]))
        table.add_row(mode, f"{ranges[i]:.2f}", f"{own[i]:.3f}", f"{cross[i]:.3f}")
    return table


def sweep_table(result: Any, n_cells: int) -> Table:
    """The LQG's rows of a sweep: per file, axis and delay, its ratios to the integrator and the floor.

    Parameters
    ----------
    result : SweepResult
        What :func:`ttlqg.tuning.sweep.run_sweep` returned.
    n_cells : int
        Cells in the grid, for the title.
    """
    lqg = result.table[(result.table["controller"] == "lqg") & result.table["error"].isna()]
    table = FoldingTable(title=f"LQG in {n_cells} cell(s): {result.computed} run, {result.skipped} already done")
    for column in ("file", "axis", "delay", "LQG / integrator", "LQG / floor"):
        table.add_column(column, justify="right")
    for _, row in lqg.iterrows():
        table.add_row(row["file"], str(row["axis"]), str(row["delay"]), f"{row['ratio_to_integrator']:.3f}",
                      f"{row['ratio_to_floor']:.3f}")  # fmt: skip
    return table


def demo_table(summary: dict[str, Any], fs: float) -> Table:
    """The demo's closed-loop runs: RMS, achieved over predicted, drops and latency per controller.

    Parameters
    ----------
    summary : dict
        ``DemoResult.summary()``.
    fs : float
        The runs' frame rate in Hz.
    """
    title = f"closed loop on the simulated bench ({fs:g} Hz, delay {summary['delay_used_frames']:g})"
    table = FoldingTable(title=title)
    for column in ("controller", "rms tip", "rms tilt", "achieved / predicted", "dropped",
                   "latency p50/p99 (frames)"):  # fmt: skip
        table.add_column(column, justify="right")
    for run in summary["controllers"].values():
        latency = run["exposure_to_command_frames"]
        table.add_row(
            run["name"],
            f"{run['rms'][0]:.4g}",
            f"{run['rms'][1]:.4g}",
            " / ".join(f"{r:.3f}" for r in run["achieved_over_predicted"]),
            f"{run['dropped']}/{run['frames']}",
            f"{latency[0]:.2f}/{latency[1]:.2f}",
        )
    return table


def _bench_scheduling(bench: dict) -> str:
    if not bench["priority"]:
        return "normal scheduling"
    return f"SCHED_FIFO priority {bench['priority']}" + (", memory locked" if bench["memory_locked"] else "")


def run_summary(name: str, result: Any) -> list[str]:
    """A bench run in lines: RMS, drops by cause, latency, scheduling, the loop's path, then each re-tune.

    Parameters
    ----------
    name : str
        The run's label.
    result : ExperimentResult
        The run's telemetry.
    """
    latency = result.latency_percentiles()
    lines = [
        f"{name}: rms tip {result.rms[0]:.4g}, tilt {result.rms[1]:.4g} rad; dropped "
        f"{result.n_dropped}/{result.arrays['frame'].size} frames"
        + "".join(f", {cause} {count}" for cause, count in result.drops_by_cause().items() if count)
        + "; exposure-to-command p50/p99/max "
        + "/".join(f"{v:.2f}" for v in latency["exposure_to_command"])
        + " frames"
    ]
    if result.metadata.get("offline"):  # the simulated clock carries this host's compute time: say what that means
        lines.append(
            "  offline: those times are the simulated read-out plus this machine's own compute time for each frame, "
            "which no frame waits for (a slow moment of the host shows as a long one; the loop is never late offline)"
        )
    said = result.metadata.get("realtime", {}).get("priority")
    if said:  # what the real-time processes ran with, and why not more
        from ..realtime import PriorityGrant

        bench = said.get("bench")
        lines.append(
            f"scheduling: loop {PriorityGrant.from_dict(said['loop']).describe()}"
            + ("" if bench is None else f"; bench process {_bench_scheduling(bench)}")
            + ("; the runaway guard demoted the loop" if said.get("loop_demoted") else "")
            + ("; the runaway guard demoted the bench" if said.get("bench_demoted") else "")
        )
    path = result.metadata.get("realtime", {}).get("loop_path")
    if path:  # which loop ran the frames (ttlqg.realtime.compiled), and why
        lines.append(f"loop path: {path['path']} ({path['reason']})")
    for event in result.metadata["controller"].get("self_tuning", []):
        verdict = "switched to" if event["accepted"] else "kept"
        lines.append(f"re-tune at frame {event['frame']}: {verdict} {event['controller']}: {event['reason']}")
    return lines


def resampling_table(continuous: Any, resampled: Any) -> Table:
    """A model's components at its own rate and at another, with how exactly each was embedded.

    Parameters
    ----------
    continuous : ttlqg.ContinuousModel
        The source model's continuous-time form.
    resampled : ttlqg.DisturbanceModel
        ``continuous.at_rate(fs)``: its components in the same order (atmosphere, vibrations).
    """
    import math

    table = FoldingTable(title=f"model at {continuous.fs:g} Hz -> {resampled.fs:g} Hz ({continuous.sampling} sampling)")
    for column in ("axis", "component", f"at {continuous.fs:g} Hz", f"at {resampled.fs:g} Hz", "embedding"):
        table.add_column(column)
    for axis, source, target in zip(continuous.axes, continuous.source.axes, resampled.axes, strict=True):
        kept = [c for c in axis.components if c.blocks]
        targets = ([target.atmosphere] if target.atmosphere is not None else []) + list(target.vibrations)
        originals = ([source.atmosphere] if source.atmosphere is not None else []) + list(source.vibrations)
        originals = [o for o, c in zip(originals, axis.components, strict=True) if c.blocks]
        for component, before, after in zip(kept, originals, targets, strict=True):
            if component.kind == "vibration":
                cells = [f"{v.frequency:.4g} Hz, damping {v.damping:.3g}, sigma {v.sigma:.3g}" for v in (before, after)]
            else:
                cells = [f"AR({len(a.coefficients)}), sigma {a.sigma:.3g}" for a in (before, after)]
            embedding = "exact" if component.exact else f"closest valid, {100 * component.mismatch:.2g}% off"
            table.add_row(axis.name, component.kind, *cells, embedding)
        noise = [f"sigma {math.sqrt(max(v, 0.0)):.3g}" for v in (source.noise_sigma**2, target.noise_sigma**2)]
        table.add_row(axis.name, "noise", *noise, "clipped at 0" if axis.noise_clipped else "")
    return table


def delay_modes_table(chain: Any) -> Table:
    """A delay chain's modes: delay, stationary share, mean run length, and its transitions with their errors.

    Parameters
    ----------
    chain : ttlqg.MarkovDelay
        The chain (from :func:`ttlqg.realtime.estimate_delay_modes` or a file).
    """
    from ..markov_delay import NEVER_SEEN

    errors = chain.standard_errors
    caption = ("share: of the frames; mean run: frames a mode lasts once entered; -> d: probability of the next "
               "frame's mode (± its standard error). A mode never seen has no run and no transitions.")
    table = FoldingTable(title=f"The loop's delay modes: mean delay {chain.mean_delay:.3f} frames", caption=caption)
    for column in ("mode", "delay (frames)", "share", "mean run (frames)",
                   *(f"-> {d:g}" for d in chain.delays)):  # fmt: skip
        table.add_column(column)
    for i, delay in enumerate(chain.delays):
        if not chain.stationary[i] > NEVER_SEEN:  # its row is the estimator's prior, not a measurement
            table.add_row(str(i), f"{delay:g}", "0 (never seen)", "-", *("-" for _ in chain.delays))
            continue
        cells = [f"{p:.4f}" + ("" if errors is None else f" ± {e:.4f}")
                 for p, e in zip(chain.transition[i], [None] * chain.n_modes if errors is None else errors[i],
                                 strict=True)]  # fmt: skip
        dwell = chain.dwell_frames[i]
        run = f"{dwell:.3g}" if dwell < float("inf") else "never left"
        table.add_row(str(i), f"{delay:g}", f"{chain.stationary[i]:.4f}", run, *cells)
    return table


def markov_comparison_table(comparison: Any) -> Table:
    """Fixed-delay and jump-aware controllers on one delay chain: variance and ratio to the bound.

    Parameters
    ----------
    comparison : ttlqg.markov_delay.MarkovDelayComparison
        From :func:`ttlqg.compare_markov_delay`.
    """
    import math

    bound = float(comparison.bound.sum())
    table = FoldingTable(title=f"on this delay chain (bound {bound:.4g}: no causal controller does better)")
    for column in ("controller", "design", "variance (sum of axes)", "/ bound"):
        table.add_column(column)
    for name, delay, noise, row in zip(comparison.names, comparison.design_delays, comparison.design_noise,
                                       comparison.analytic, strict=True):  # fmt: skip
        total = float(row.sum())
        design = "" if math.isnan(delay) else f"delay {delay:.3g}" + (f", design noise {noise:.2g}" if noise else "")
        if math.isfinite(total):
            table.add_row(name, design, f"{total:.4g}", f"{total / bound:.3f}")
        else:
            table.add_row(name, design, "not mean-square stable", "")
    return table
