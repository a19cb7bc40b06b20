"""Commands on the FAST bench: bring it up (bench align/calibrate/linearity), run a loop, the demo."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from .._priority import DEFAULT_PRIORITY
from ..errors import ParameterError
from ..outputs import check_outputs, save_figure
from .app import (
    BENCH_CONTROLLER_KINDS,
    OUTPUT_FILE,
    RegistryChoice,
    apply,
    bench_controller_kinds,
    cli,
    identification,
    model_options,
    reports_errors,
    stderr,
    stdout,
)
from .tables import demo_table, linearity_table, run_summary

__all__ = ["bench_group", "run_command", "demo_command"]

_FIT_HELP = ("Real time: run the largest bench that keeps up where it will run (each candidate timed in a process "
             "at the bench's priority and placement), stepping down by detector size, then fidelity.")
_BENCH_FILE_HELP = ("Bench configuration JSON: any BenchConfig fields, the rest default "
                    "(docs: the bench configuration file; example: examples/bench_config.json).")
_bench_size_options = [
    click.option("--bench-config", "--config", "config_path", type=click.Path(path_type=Path), default=None,
                 help=_BENCH_FILE_HELP),
    click.option("--detector-pixels", type=int, default=None, callback=lambda _c, _p, v: _validated_size(v),
                 help="Detector side in pixels, one of the validated benches (the pupil with it, the sampling in "
                      "lambda/D kept; another size through --bench-config)."),
    click.option("--fidelity", type=click.Choice(["fourier", "quadratic"]), default=None,
                 help="Image model: full Fourier optics, or its quadratic expansion (one matrix product a frame)."),
]  # fmt: skip


def _validated_size(pixels: int | None) -> int | None:
    """``--detector-pixels``: one of the validated benches' sizes (imported only when given: the CLI starts fast)."""
    if pixels is None:
        return None
    from ..optics.budget import LADDER_SIZES

    sizes = [detector for _, detector in LADDER_SIZES]
    if pixels not in sizes:
        raise click.BadParameter(f"{pixels} is not one of the validated sizes {sizes} (another through --bench-config)")
    return pixels


def _bench_config(base: Any, config_path: Path | None, detector_pixels: int | None, fidelity: str | None) -> Any:
    """The bench the options describe: ``base`` or the file's, resized and with the fidelity given."""
    from dataclasses import replace

    from ..optics import BenchConfig
    from ..optics.budget import resized

    config = base if config_path is None else BenchConfig.load(config_path)
    if detector_pixels is not None:
        config = resized(config, detector_pixels)
    if fidelity is not None:
        config = replace(config, fidelity=fidelity)
    return config

_bench_options = [
    click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
                 help="Bench configuration JSON (default: the simulated SEAL-like bench)."),
    click.option("--out", type=click.Path(path_type=Path), default=Path("bench_output"), show_default=True,
                 help="Folder for figures and files."),
]  # fmt: skip
_loop_options = [
    click.option("--scheduling", type=click.Choice(["sleep-spin", "spin"]), default="sleep-spin", show_default=True),
    click.option("--pin-cpus", is_flag=True, help="Pin the bench and the control loop to separate CPUs (Linux)."),
    click.option("--fit-to-machine/--no-fit-to-machine", default=True, show_default=True, help=_FIT_HELP),
    click.option("--realtime-priority", type=click.IntRange(1, 99), default=DEFAULT_PRIORITY, show_default=True,
                 help="Real time: the SCHED_FIFO priority of the loop, bench and writer processes, with memory "
                      "locked, where permitted (root, CAP_SYS_NICE or RLIMIT_RTPRIO); otherwise the run says why."),
    click.option("--no-realtime-priority", is_flag=True, help="Run the real-time processes at normal priority."),
]  # fmt: skip


@cli.group("bench")
def bench_group() -> None:
    """Align, calibrate and check the linearity of the FAST bench (simulated by default)."""


STAGE_FILES = {
    "align": ("alignment.png", "alignment.h5", "setup.h5"),
    "calibrate": ("alignment.png", "alignment.h5", "calibration.h5", "setup.h5"),
    "linearity": ("alignment.png", "alignment.h5", "calibration.h5", "linearity.png", "linearity.json", "setup.h5"),
}
"""What ``ttlqg bench STAGE --out DIR`` writes in DIR (each checked against --config before any work)."""

TIMING_FIGURES = ("schedule.png", "delays.png", "drops.png")
"""What ``ttlqg run --plot-timing DIR`` writes in DIR."""


def _bring_up(config_path: Path | None, out: Path, through: str, amplitude: float = 0.5) -> Any:
    """The bench brought up to ``through``, each stage's files and figure written to ``out``."""
    from ..optics import BenchConfig, SimulatedBench, bring_up
    from ..optics.figures import plot_alignment, plot_linearity

    check_outputs({}, {"--config": config_path}, folders={"--out": (out, STAGE_FILES[through])})

    config = BenchConfig() if config_path is None else BenchConfig.load(config_path)
    out.mkdir(parents=True, exist_ok=True)
    with stderr.status(f"bench bring-up (alignment grid search, then up to: {through})"):
        setup = bring_up(SimulatedBench(config), config, through=through, linearity_amplitude=amplitude)
    save_figure(plot_alignment(setup.alignment), out / "alignment.png", dpi=110)
    setup.alignment.save(out / "alignment.h5")
    flat, injected = setup.alignment.best_flat, -np.array(config.misalignment)
    stdout.print(f"best flat: tip {flat[0]:+.4f}, tilt {flat[1]:+.4f} rad rms "
                 f"(simulated misalignment to cancel: {injected[0]:+.4f}, {injected[1]:+.4f})")  # fmt: skip
    if setup.calibration is not None:
        c = setup.calibration
        c.save(out / "calibration.h5")
        stdout.print(f"calibration: singular values {np.array2string(c.singular_values, precision=0)}, kept "
                     f"{c.n_kept}; validation error {c.validation_error[c.n_kept - 1]:.4f} rad rms")  # fmt: skip
    if setup.linearity is not None:
        save_figure(plot_linearity(setup.linearity), out / "linearity.png", dpi=110)
        setup.linearity.save(out / "linearity.json")
        stdout.print(linearity_table(setup.linearity))
    setup.save(out / "setup.h5")
    return setup


@bench_group.command("align")
@apply(_bench_options)
@reports_errors
def bench_align(config_path: Path | None, out: Path) -> None:
    """Find the best flat by grid search on fringe power."""
    _bring_up(config_path, out, "align")
    stderr.print(f"alignment.png, alignment.h5 (best flat, averaged image, grids) and setup.h5 written to {out}")


@bench_group.command("calibrate")
@apply(_bench_options)
@reports_errors
def bench_calibrate(config_path: Path | None, out: Path) -> None:
    """Align, then build the interaction and command matrices (calibration.h5)."""
    _bring_up(config_path, out, "calibrate")
    stderr.print(f"calibration.h5, alignment.png and setup.h5 written to {out}")


@bench_group.command("linearity")
@apply(_bench_options)
@click.option("--amplitude", type=float, default=0.6, show_default=True, help="Largest swept amplitude (rad rms).")
@reports_errors
def bench_linearity(config_path: Path | None, out: Path, amplitude: float) -> None:
    """Align, calibrate, then sweep each mode and measure all of them."""
    _bring_up(config_path, out, "linearity", amplitude)
    stderr.print(f"linearity.png, linearity.json, calibration.h5 and setup.h5 written to {out}")


@cli.command("run")
@click.option("--controller", "controller_name", default=None,
              type=RegistryChoice(bench_controller_kinds, BENCH_CONTROLLER_KINDS),
              help="Controller to run (or --controller-file).")
@click.option("--controller-file", type=click.Path(path_type=Path), default=None,
              help="Run a controller written by `ttlqg tune` instead.")
@click.option("--gain", type=float, default=0.3, show_default=True, help="Integrator gain.")
@click.option("--leak", type=float, default=1.0, show_default=True, help="Integrator leak.")
@click.option("--model", "model_path", type=click.Path(path_type=Path), default=None, help="Model JSON for LQG.")
@click.option("--delay", type=int, default=None,
              help="Loop delay (frames) for the LQG design [default: 1; with --controller-file, the file's].")
@click.option("--schedule", "schedule_spec", default="none", show_default=True,
              help="Disturbance on the mirror: kinds joined by '+', each KIND:KEY=VALUE,... (defaults shown): "
              "none; step:tip=0.05,tilt=0,start=10 (from frame start); impulse:tip=0.05,tilt=0,period=50,start=0 "
              "(one frame every period); sine:amplitude=0.05,frequency=2,angle=0,phase=0 (Hz, rad); "
              "noise:tip=0.01,tilt=0.01,seed=0 (white, rms); file:path=run.npy (replay telemetry). "
              "E.g. 'sine:amplitude=0.05,frequency=2+noise:tip=0.005'.")
@click.option("--duration", type=float, required=True, help="Seconds of closed loop.")
@click.option("--fs", type=float, default=None, help="Frame rate in Hz (default: the bench's).")
@apply(_bench_size_options)
@click.option("-o", "--output", type=OUTPUT_FILE, default=None, help="Telemetry HDF5 file.")
@click.option("--offline", is_flag=True, help="Run offline (one process, simulated clock) instead of real time.")
@apply(_loop_options)
@click.option("--plot-timing", type=click.Path(path_type=Path), default=None, help="Folder for schedule/delay figures.")
@click.option("--self-tune", is_flag=True, help="Start with the controller given (the integrator if none) and re-tune "
              "an LQG from the loop's own telemetry every --tune-interval seconds, switching bumplessly when it is "
              "predicted better.")
@click.option("--tune-interval", type=float, default=20.0, show_default=True, help="Seconds between re-tunes.")
@click.option("--frame-times", type=click.Choice(("nominal", "measured")), default="nominal", show_default=True,
              help="measured: the LQG advances by each frame's measured interval, with the gain for it "
              "(ttlqg.TimingAwareLQG, from the model's continuous-time form).")
@click.option("--delay-model", type=click.Path(path_type=Path), default=None,
              help="With --controller markov-lqg and --model: the loop's delay modes (ttlqg delay-modes -o); the "
              "LQG is told each frame's mode from the timestamps (ttlqg.ModeDependentLQG).")
@click.option("--loop-path", type=click.Choice(("auto", "compiled", "python")), default="auto", show_default=True,
              help="Real time: the frames on the compiled loop (numba) where the controller and the bench allow "
              "it (auto), always (compiled: an error where it cannot be had), or on the Python reference loop.")
@reports_errors
def run_command(controller_name: str | None, controller_file: Path | None, gain: float, leak: float,
                model_path: Path | None, delay: int | None, schedule_spec: str, duration: float, fs: float | None,
                config_path: Path | None, detector_pixels: int | None, fidelity: str | None, output: Path | None,
                offline: bool, scheduling: str, pin_cpus: bool,
                fit_to_machine: bool, realtime_priority: int, no_realtime_priority: bool, plot_timing: Path | None,
                self_tune: bool, tune_interval: float, frame_times: str, delay_model: Path | None,
                loop_path: str) -> None:
    """Run one closed-loop experiment on the FAST bench (simulated by default)."""
    from ..optics import BenchConfig
    from ..realtime.bench_run import ControllerChoice, run_on_bench

    check_outputs({"--output": output},
                  {"--bench-config": config_path, "--model": model_path, "--controller-file": controller_file,
                   "--delay-model": delay_model},
                  folders={"--plot-timing": (plot_timing, TIMING_FIGURES)})  # fmt: skip
    if controller_name is not None and controller_file is not None:
        raise ParameterError("give one of --controller or --controller-file, not both")
    if controller_name is None and controller_file is None and not self_tune:
        raise ParameterError("give one of --controller or --controller-file")
    choice = ControllerChoice(controller_name or "integrator", controller_file, gain, leak, model_path, delay,
                              self_tune, tune_interval, frame_times, delay_model)
    config = _bench_config(BenchConfig(), config_path, detector_pixels, fidelity)
    # Plain lines, no spinner: its refresh thread would take the GIL from the real-time loop.
    result = run_on_bench(choice, duration, schedule=schedule_spec, config=config, frame_rate=fs, offline=offline,
                          scheduling=scheduling, pin_cpus=pin_cpus, fit_to_machine=fit_to_machine,
                          realtime_priority=None if no_realtime_priority else realtime_priority, output=output,
                          progress=stderr.print, loop_path=loop_path)
    for line in run_summary(result.metadata["controller"]["name"], result):
        stdout.print(line)
    if output is not None:
        stderr.print(f"telemetry written to {output}")
    if plot_timing is not None:
        from ..realtime.figures import plot_delays, plot_drops, plot_schedule

        plot_timing.mkdir(parents=True, exist_ok=True)
        save_figure(plot_schedule(result), plot_timing / "schedule.png", dpi=110)
        save_figure(plot_delays(result), plot_timing / "delays.png", dpi=110)
        save_figure(plot_drops(result), plot_timing / "drops.png", dpi=110)
    if not result.completed:  # the telemetry up to the failure is saved; the command failed
        click.echo(f"error: the run ended early: {result.reason}", err=True)
        sys.exit(2)


@cli.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=Path("demo_output"), show_default=True)
@click.option("--quick", is_flag=True, help="The one-minute version: smaller bench, shorter runs.")
@apply(model_options("auto"))
@click.option("--seed", type=int, default=1, show_default=True, help="Seed of the injected disturbance.")
@click.option("--closed-loop-seconds", type=float, default=None, help="Seconds per closed-loop run.")
@apply(_bench_size_options)
@apply(_loop_options)
@reports_errors
def demo_command(out: Path, quick: bool, n_vibrations: str, ar_order: str, refine: bool,
                 identify_options: tuple[str, ...], seed: int,
                 closed_loop_seconds: float | None, config_path: Path | None, detector_pixels: int | None,
                 fidelity: str | None, scheduling: str, pin_cpus: bool, fit_to_machine: bool,
                 realtime_priority: int, no_realtime_priority: bool) -> None:
    """The paper's experiment on the simulated FAST bench, end to end, with an HTML report.

    A demo that stops part-way still writes OUT/summary.json ("complete": false) and an
    OUT/report.html that says what completed, what did not and why, then fails (exit 2).
    """
    from ..demo import DemoError, DemoSettings, run_demo, write_demo, write_incomplete_demo

    identify = identification(n_vibrations, ar_order, refine, ("units=rad rms", *identify_options))
    options: dict[str, Any] = dict(identify=identify, seed=seed, scheduling=scheduling, pin_cpus=pin_cpus,
                                   fit_to_machine=fit_to_machine,
                                   realtime_priority=None if no_realtime_priority else realtime_priority)  # fmt: skip
    if closed_loop_seconds is not None:
        options["closed_loop_seconds"] = closed_loop_seconds
    if config_path is not None or detector_pixels is not None or fidelity is not None:
        check_outputs({}, {"--bench-config": config_path})
        default = (DemoSettings.quick_settings() if quick else DemoSettings()).bench
        options["bench"] = _bench_config(default, config_path, detector_pixels, fidelity)
    settings = DemoSettings.quick_settings(**options) if quick else DemoSettings(**options)
    start = time.perf_counter()
    # Plain lines, no spinner: a refresh thread would take the GIL from the real-time loop.
    def progress(line: str) -> None:
        stderr.print(f"[{time.perf_counter() - start:5.1f} s] {line}")

    try:
        demo = run_demo(settings, telemetry_folder=out, progress=progress)
    except DemoError as error:  # what completed is written, marked incomplete; the command fails
        if error.progress is not None:
            report = write_incomplete_demo(error.progress, out)
            stderr.print(f"incomplete report: {report} (what completed, what did not, and why)")
        raise
    write_demo(demo, out, progress=progress)
    summary = demo.summary()
    stdout.print(demo_table(summary, demo.fs))
    for key, ok in summary["checks"].items():
        stdout.print(f"  {'pass' if ok else 'FAIL'}  {key.replace('_', ' ')}")
    stdout.print(f"report: {out / 'report.html'}  ({time.perf_counter() - start:.0f} s)")
