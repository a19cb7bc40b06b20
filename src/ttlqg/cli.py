"""The ``ttlqg`` command: the demo, identify telemetry, replay controllers on it, pseudo-open-loop, the bench.

Every command exits 0 on success; on bad input it prints one line ``error: ...`` to
stderr and exits 2 (``--debug`` shows the traceback instead).
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np
from rich.console import Console
from rich.table import Table

from . import __version__
from .errors import NotCausalError, ParameterError, TtlqgError
from .evaluation import MAX_REPLAY_DELAY, replay_experiment
from .outputs import atomic_path, check_figure_path, check_outputs, save_figure, write_text

if TYPE_CHECKING:
    from .disturbance import DisturbanceModel

# The numerical modules (scipy, lmfit, matplotlib behind them) are imported where a
# command uses them, so that `ttlqg --help` and argument errors answer at once.

__all__ = ["main", "cli"]

_stdout = Console()
_stderr = Console(stderr=True)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _describe(error: BaseException) -> str:
    """One line for an exception: its own message for ttlqg, file and value errors, else with its type."""
    if isinstance(error, MemoryError):
        return "not enough memory for this input (" + (_one_line(str(error)) or "MemoryError") + ")"
    if isinstance(error, TtlqgError | OSError | ValueError):
        return _one_line(str(error)) or type(error).__name__
    return f"{type(error).__name__}: {_one_line(str(error))} (unexpected; --debug shows the traceback)"


def _reports_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """The CLI's error boundary: any exception becomes one ``error:`` line on stderr and exit status 2.

    Click's own errors (usage, bad parameters) pass through to :class:`_OneLineErrors`,
    which prints them the same way. ``--debug`` re-raises instead, for the traceback.
    """

    @wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        debug = click.get_current_context().find_root().params.get("debug", False)
        try:
            return command(*args, **kwargs)
        except click.ClickException:
            raise
        except Exception as error:
            if debug:
                raise
            click.echo(f"error: {_describe(error)}", err=True)
            sys.exit(2)

    return wrapper


class _OneLineErrors(click.Group):
    """A command group whose usage errors are one ``error:`` line and exit 2, as every other error.

    ``--help`` and ``--version`` still print in full and exit 0.
    """

    def main(self, args: Any = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: Any) -> Any:  # fmt: skip
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.ClickException as error:
            click.echo(f"error: {_one_line(error.format_message())}", err=True)
            sys.exit(2)
        except click.exceptions.Abort:
            click.echo("error: interrupted", err=True)
            sys.exit(2)
        sys.exit(result if isinstance(result, int) else 0)


def _count_or_auto(value: str, option: str) -> int | str:
    """The value of an option that takes a non-negative integer or ``auto``."""
    if value == "auto":
        return value
    try:
        count = int(value)
    except ValueError:
        count = -1
    if count < 0:
        raise click.BadParameter(f"{option} must be a non-negative integer or 'auto', got {value!r}")
    return count


@click.group(cls=_OneLineErrors)
@click.version_option(__version__, prog_name="ttlqg")
@click.option("--debug", is_flag=True, help="Show tracebacks and debug logging.")
@click.option("-v", "--verbose", is_flag=True, help="Log what the fits decide.")
def cli(debug: bool, verbose: bool) -> None:
    """Optimal (LQG) tip-tilt control: identification and replay of telemetry."""
    level = logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    # Library warnings (numpy's RuntimeWarnings on trial steps, astropy's header notes)
    # are for developers: logged with -v or --debug, not printed in a user's terminal.
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if debug else logging.INFO if verbose else logging.ERROR)


_telemetry_options = [
    click.option("--fs", type=float, default=None, help="Sampling frequency in Hz (AOT files carry their own)."),
    click.option("--dataset", default=None, help="HDF5 dataset, FITS HDU, or AOT loop to read."),
    click.option(
        "--loop-delay", type=int, default=None, help="AOT closed loop: its delay in whole frames (default: the file's)."
    ),
    click.option("--drop-nonfinite", is_flag=True, help="Drop samples holding NaN/inf instead of failing."),
]


def _identification(n_vibrations: str, ar_order: str, refine: bool) -> dict[str, Any]:
    """The identification keywords of :func:`_model_options`, parsed."""
    return {
        "n_vibrations": _count_or_auto(n_vibrations, "--n-vibrations"),
        "ar_order": _count_or_auto(ar_order, "--ar-order"),
        "refine": refine,
    }


def _floor_table(
    title: str, axis_names: list[str], rows: list[tuple[str, list[tuple[float, str]]]], floor: list[float]
) -> Table:
    """RMS and RMS / floor per axis, one row per controller, then the floor itself.

    ``rows`` holds each controller's label and, per axis, its RMS with a mark to print
    after it (``""``, or ``" (!)"`` for an LQG worse than the integrator).
    """
    table = Table(title=title)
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


def _read_with_rate(
    file: Path, fs: float | None, dataset: str | None, drop_nonfinite: bool, loop_delay: int | None
) -> tuple[np.ndarray, float]:
    """The series of FILE and its sampling frequency: ``--fs``, or the file's own (AOT), never two that disagree."""
    from .io import read_telemetry_and_rate, resolve_rate

    data, own = read_telemetry_and_rate(file, dataset=dataset, drop_nonfinite=drop_nonfinite, loop_delay=loop_delay)
    return data, resolve_rate(file.name, fs, own, option="--fs")


def _model_options(n_vibrations: str = "10") -> list[Callable[..., Any]]:
    """The identification options; ``n_vibrations`` is the default of ``--n-vibrations``."""
    return [
        click.option(
            "--n-vibrations", default=n_vibrations, show_default=True, help="Vibrations per axis, or 'auto' (BIC)."
        ),
        click.option(
            "--ar-order", default="2", show_default=True, help="Order of the atmospheric AR model, or 'auto' (BIC)."
        ),
        click.option(
            "--refine/--no-refine",
            default=True,
            show_default=True,
            help="Refine the PSD fit by the series' time-domain likelihood.",
        ),
    ]


def _apply(options: list[Callable[..., Any]]) -> Callable[..., Any]:
    def decorate(function: Callable[..., Any]) -> Callable[..., Any]:
        for option in reversed(options):
            function = option(function)
        return function

    return decorate


@cli.command("identify")
@click.argument("file", type=click.Path(path_type=Path))
@_apply(_telemetry_options + _model_options())
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None, help="Write the model as JSON.")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Write the PSD fit figure (PNG).")
@click.option("--units", default="units", help="Measurement units, recorded in the model.")
@_reports_errors
def identify_command(
    file: Path,
    fs: float | None,
    dataset: str | None,
    loop_delay: int | None,
    drop_nonfinite: bool,
    n_vibrations: str,
    ar_order: str,
    refine: bool,
    output: Path | None,
    plot: Path | None,
    units: str,
) -> None:
    """Identify a disturbance model from open-loop telemetry FILE."""
    from .identify import identify

    check_outputs({"--output": output, "--plot": plot}, {"FILE": file})
    check_figure_path("--plot", plot)
    data, fs = _read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay)
    with _stderr.status(f"identifying {data.shape[0]} samples x {data.shape[1]} axes"):
        model = identify(
            data,
            fs,
            units=units,
            **_identification(n_vibrations, ar_order, refine),
        )
    _print_model(model)
    if output is not None:
        model.to_json(output)
        _stderr.print(f"model written to {output}")
    if plot is not None:
        from .plots import plot_identification

        save_figure(plot_identification(data, model, title=file.name), plot, dpi=120)
        _stderr.print(f"figure written to {plot}")


@cli.command("replay")
@click.argument("file", type=click.Path(path_type=Path))
@_apply(_telemetry_options + _model_options())
@click.option("--delay", type=int, required=True, help="Loop delay in frames (>= 1).")
@click.option("--train-fraction", type=float, default=0.5, show_default=True, help="Share used to identify and tune.")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None, help="Write the result as JSON.")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Write rejection transfer functions (PNG).")
@click.option(
    "--controller-file",
    type=click.Path(path_type=Path),
    default=None,
    help="Also replay a controller from `ttlqg tune` (its row is 'file').",
)
@_reports_errors
def replay_command(
    file: Path,
    fs: float | None,
    dataset: str | None,
    loop_delay: int | None,
    drop_nonfinite: bool,
    n_vibrations: str,
    ar_order: str,
    refine: bool,
    delay: int,
    train_fraction: float,
    output: Path | None,
    plot: Path | None,
    controller_file: Path | None,
) -> None:
    """Identify on the first part of FILE, then replay open loop, integrator, LQG and predictive on the rest."""
    check_outputs({"--output": output, "--plot": plot}, {"FILE": file, "--controller-file": controller_file})
    check_figure_path("--plot", plot)
    extra = {}
    if controller_file is not None:
        from .controller_file import load_controller

        extra["file"], document = load_controller(controller_file)
        if document["delay"] != delay:
            raise ParameterError(f"{controller_file.name} is for a delay of {document['delay']} frames, not {delay}")
    data, fs = _read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay)
    with _stderr.status("identifying on the training part, replaying on the test part"):
        result, runs, model = replay_experiment(
            data,
            fs,
            delay,
            train_fraction=train_fraction,
            extra=extra,
            **_identification(n_vibrations, ar_order, refine),
        )
    worse = set(result["lqg_worse_than_integrator"])
    names = result["config"]["axis_names"]
    rows = []
    for key in ("openloop", "integrator", "lqg", "predictive", *extra):
        marks = [" (!)" if key == "lqg" and name in worse else "" for name in names]
        rows.append((key, list(zip(result["rms"][key], marks, strict=True))))
    _stdout.print(_floor_table(f"{file.name}: replay on the test part, delay {delay}", names, rows, result["floor"]))
    _stdout.print(f"integrator gain per axis (tuned on the training part): {result['integrator_gain']}")
    _stdout.print(
        "prediction floor: an AR predictor (order by AIC) trained on the training part, scored on the test part"
    )
    if output is not None:
        write_text(output, json.dumps(result, indent=2) + "\n")
        _stderr.print(f"result written to {output}")
    for warning in result["warnings"]:
        _stderr.print(f"warning: {warning}")
    if plot is not None:
        from .controllers import LQG, Integrator
        from .plots import plot_rejection

        plant = model.to_statespace(delay=delay)
        controllers = {"integrator": Integrator(result["integrator_gain"]), "lqg": LQG(plant)}
        figure = plot_rejection(runs, "openloop", fs, plant=plant, controllers=controllers, title=f"{file.name}")
        save_figure(figure, plot, dpi=120)
        _stderr.print(f"figure written to {plot}")


@cli.command("pol")
@click.option(
    "--residuals", type=click.Path(path_type=Path), required=True, help="Closed-loop residuals file, or an AOT file."
)
@click.option("--commands", type=click.Path(path_type=Path), default=None, help="Applied commands file (not for AOT).")
@click.option("--delay", type=int, default=None, help="Loop delay in frames (AOT: default the file's).")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Output file: .npy, .csv or .txt.")
@click.option(
    "--commands-add",
    is_flag=True,
    help="Commands are corrector positions that add to the residual (ttlqg runs); "
    "default: they subtract (AO telemetry).",
)
@_reports_errors
def pol_command(residuals: Path, commands: Path | None, delay: int | None, output: Path, commands_add: bool) -> None:
    """Rebuild pseudo-open-loop telemetry: pol_k = residual_k + command_{k-delay}.

    An AO Telemetry (AOT) file holds both series, its loop's delay and its sign
    convention: give it as --residuals alone.
    """
    from . import _validation as check
    from .aot_input import is_aot_file
    from .io import FITS_SUFFIXES, read_telemetry, read_telemetry_and_rate
    from .pol import pseudo_open_loop

    if delay is not None:
        check.frame_count(delay, "--delay", minimum=1)
    check_outputs({"--output": output}, {"--residuals": residuals, "--commands": commands})
    suffix = output.suffix.lower()
    if suffix not in (".npy", ".csv", ".txt"):
        raise ParameterError(f"--output must end in .npy, .csv or .txt, got {output.name!r}")
    aot = residuals.name.lower().endswith(FITS_SUFFIXES) and is_aot_file(residuals)
    if aot:
        if commands is not None or commands_add:
            raise ParameterError(
                f"{residuals.name} is an AOT file: it holds its commands and their sign; drop --commands"
            )
        pol, _ = read_telemetry_and_rate(residuals, loop_delay=delay)
    else:
        if commands is None or delay is None:
            raise ParameterError("--commands and --delay are required unless --residuals is an AOT file")
        pol = pseudo_open_loop(read_telemetry(residuals), read_telemetry(commands), delay, commands_add=commands_add)
    with atomic_path(output) as temporary:
        if suffix == ".npy":
            with open(temporary, "wb") as handle:  # a file object: np.save adds no ".npy" of its own
                np.save(handle, pol)
        else:
            header = f"pseudo-open-loop of {residuals.name}, one column per axis"
            np.savetxt(temporary, pol, delimiter=",", header=header, fmt="%.17g")
    _stderr.print(f"pseudo-open-loop {pol.shape} written to {output}")


@cli.group("bench")
def bench_group() -> None:
    """Align, calibrate and check the linearity of the FAST bench (simulated by default)."""


_bench_options = [
    click.option(
        "--config",
        "config_path",
        type=click.Path(path_type=Path),
        default=None,
        help="Bench configuration JSON (default: the simulated SEAL-like bench).",
    ),
    click.option(
        "--out",
        type=click.Path(path_type=Path),
        default=Path("bench_output"),
        show_default=True,
        help="Folder for figures and files.",
    ),
]


def _bench_setup(config_path: Path | None, out: Path) -> tuple[Any, Any]:
    from .optics import BenchConfig, SimulatedBench

    config = BenchConfig() if config_path is None else BenchConfig.from_json(str(config_path))
    out.mkdir(parents=True, exist_ok=True)
    return SimulatedBench(config), config


def _bench_align(bench: Any, out: Path) -> Any:
    from .optics import align, sidelobe_geometry
    from .plots import plot_alignment

    with _stderr.status("alignment: coarse and fine tip/tilt grid search"):
        result = align(bench.fourier_twin(), sidelobe_geometry(bench.config))  # a quadratic bench: its twin
    save_figure(plot_alignment(result), out / "alignment.png", dpi=110)
    _write_alignment(out / "alignment.h5", result, bench)
    injected = -np.array(bench.config.misalignment)
    _stdout.print(
        f"best flat: tip {result.best_flat[0]:+.4f}, tilt {result.best_flat[1]:+.4f} rad rms "
        f"(simulated misalignment to cancel: {injected[0]:+.4f}, {injected[1]:+.4f})"
    )
    return result


def _bench_calibrate(bench: Any, config: Any, out: Path, best_flat: np.ndarray) -> Any:
    from .optics import FastSensor, calibrate, sidelobe_geometry
    from .optics.files import write_calibration

    with _stderr.status("calibration: poking each mode"):
        calibration = calibrate(bench, FastSensor(sidelobe_geometry(bench.config)), best_flat)
    write_calibration(out / "calibration.h5", calibration, config)
    _stdout.print(
        f"calibration: singular values {np.array2string(calibration.singular_values, precision=0)}, kept "
        f"{calibration.n_kept}; validation error {calibration.validation_error[calibration.n_kept - 1]:.4f} rad rms"
    )
    return calibration


def _write_alignment(path: Path, result: Any, bench: Any) -> None:
    """Best flat, its averaged image and both grids, self-described (HDF5)."""
    import h5py

    with atomic_path(path) as temporary, h5py.File(temporary, "w") as handle:
        handle.attrs["schema"] = "ttlqg.fast_alignment"
        handle.attrs["software_version"] = __version__
        handle.attrs["units"] = "mirror commands in rad rms; image in photo-electrons"
        handle.attrs["modes"] = json.dumps(list(bench.modes))
        handle.attrs["bench_config"] = json.dumps(bench.config.to_dict())
        handle["best_flat"] = result.best_flat
        handle["image"] = result.image
        for name, (tips, tilts, grid) in (("coarse", result.coarse), ("fine", result.fine)):
            group = handle.create_group(name)
            group["tip"], group["tilt"], group["fringe_power"] = tips, tilts, grid


@bench_group.command("align")
@_apply(_bench_options)
@_reports_errors
def bench_align(config_path: Path | None, out: Path) -> None:
    """Find the best flat by grid search on fringe power."""
    bench, _ = _bench_setup(config_path, out)
    _bench_align(bench, out)
    _stderr.print(f"alignment.png and alignment.h5 (best flat, averaged image, grids) written to {out}")


@bench_group.command("calibrate")
@_apply(_bench_options)
@_reports_errors
def bench_calibrate(config_path: Path | None, out: Path) -> None:
    """Align, then build the interaction and command matrices (calibration.h5)."""
    bench, config = _bench_setup(config_path, out)
    result = _bench_align(bench, out)
    _bench_calibrate(bench, config, out, result.best_flat)
    _stderr.print(f"calibration.h5 and alignment.png written to {out}")


@bench_group.command("linearity")
@_apply(_bench_options)
@click.option("--amplitude", type=float, default=0.6, show_default=True, help="Largest swept amplitude (rad rms).")
@_reports_errors
def bench_linearity(config_path: Path | None, out: Path, amplitude: float) -> None:
    """Align, calibrate, then sweep each mode and measure all of them."""
    from .optics import measure_linearity
    from .plots import plot_linearity

    bench, config = _bench_setup(config_path, out)
    if not 0 < amplitude < config.max_command:  # before aligning: the sweep adds to a flat that is not zero
        raise ParameterError(f"--amplitude must be in (0, max_command = {config.max_command:g}), got {amplitude:g}")
    result = _bench_align(bench, out)
    calibration = _bench_calibrate(bench, config, out, result.best_flat)
    with _stderr.status("linearity: sweeping every mode"):
        linearity = measure_linearity(bench, calibration, amplitude=amplitude)
    save_figure(plot_linearity(linearity), out / "linearity.png", dpi=110)
    ranges = linearity.linear_range()
    table = Table(title="linearity (slopes fitted over the linear range)")
    for column in ("mode", "linear range (rad rms)", "slope", "worst cross-talk"):
        table.add_column(column, justify="right")
    for i, mode in enumerate(linearity.modes):
        own, cross = linearity.slopes(max(ranges[i], linearity.amplitudes[linearity.amplitudes > 0][1]))
        table.add_row(mode, f"{ranges[i]:.2f}", f"{own[i]:.3f}", f"{cross[i]:.3f}")
    _stdout.print(table)
    summary = {
        "modes": list(linearity.modes),
        "amplitudes": linearity.amplitudes.tolist(),
        "response": linearity.response.tolist(),
        "linear_range": ranges.tolist(),
        "tolerance": linearity.tolerance,
        "units": "rad rms",
        "config": config.to_dict(),
        "software_version": __version__,
    }
    write_text(out / "linearity.json", json.dumps(summary) + "\n")
    _stderr.print(f"linearity.png, linearity.json and calibration.h5 written to {out}")


@cli.command("run")
@click.option(
    "--controller",
    "controller_name",
    type=click.Choice(["openloop", "integrator", "lqg"]),
    default=None,
    help="Controller to run (or --controller-file).",
)
@click.option(
    "--controller-file",
    type=click.Path(path_type=Path),
    default=None,
    help="Run a controller written by `ttlqg tune` instead.",
)
@click.option("--gain", type=float, default=0.3, show_default=True, help="Integrator gain.")
@click.option("--leak", type=float, default=1.0, show_default=True, help="Integrator leak.")
@click.option("--model", "model_path", type=click.Path(path_type=Path), default=None, help="Model JSON for LQG.")
@click.option("--delay", type=int, default=1, show_default=True, help="Loop delay (frames) for the LQG design.")
@click.option(
    "--schedule",
    "schedule_spec",
    default="none",
    show_default=True,
    help="Disturbance, e.g. 'sine:amplitude=0.05,frequency=2+noise:tip=0.005'.",
)
@click.option("--duration", type=float, required=True, help="Seconds of closed loop.")
@click.option("--fs", type=float, default=None, help="Frame rate in Hz (default: the bench's).")
@click.option(
    "--config", "config_path", type=click.Path(path_type=Path), default=None, help="Bench configuration JSON."
)
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None, help="Telemetry HDF5 file.")
@click.option("--offline", is_flag=True, help="Run offline (one process, simulated clock) instead of real time.")
@click.option("--scheduling", type=click.Choice(["sleep-spin", "spin"]), default="sleep-spin", show_default=True)
@click.option("--pin-cpus", is_flag=True, help="Pin the bench and the control loop to separate CPUs (Linux).")
@click.option(
    "--fit-to-machine/--no-fit-to-machine",
    default=True,
    show_default=True,
    help="Real time: run the largest bench whose measured frame cost keeps up on this machine.",
)
@click.option("--plot-timing", type=click.Path(path_type=Path), default=None, help="Folder for schedule/delay figures.")
@click.option(
    "--self-tune",
    is_flag=True,
    help="Start with the controller given (the integrator if none) and re-tune an LQG from the loop's own "
    "telemetry every --tune-interval seconds, switching bumplessly when it is predicted better.",
)
@click.option("--tune-interval", type=float, default=20.0, show_default=True, help="Seconds between re-tunes.")
@_reports_errors
def run_command(
    controller_name: str | None,
    controller_file: Path | None,
    gain: float,
    leak: float,
    model_path: Path | None,
    delay: int,
    schedule_spec: str,
    duration: float,
    fs: float | None,
    config_path: Path | None,
    output: Path | None,
    offline: bool,
    scheduling: str,
    pin_cpus: bool,
    fit_to_machine: bool,
    plot_timing: Path | None,
    self_tune: bool,
    tune_interval: float,
) -> None:
    """Run one closed-loop experiment on the FAST bench (simulated by default)."""
    from dataclasses import replace

    from .controllers import LQG, Integrator, OpenLoop
    from .disturbance import DisturbanceModel
    from .optics import BenchConfig
    from .realtime import Experiment, parse_schedule

    check_outputs(
        {"--output": output}, {"--config": config_path, "--model": model_path, "--controller-file": controller_file}
    )
    if controller_name is not None and controller_file is not None:
        raise ParameterError("give one of --controller or --controller-file, not both")
    if controller_name is None and controller_file is None:
        if not self_tune:
            raise ParameterError("give one of --controller or --controller-file")
        controller_name = "integrator"  # what a self-tuning loop starts from by default
    config = BenchConfig() if config_path is None else BenchConfig.from_json(str(config_path))
    if fs is not None:
        config = replace(config, frame_rate=fs)
    if controller_file is not None:
        from .controller_file import load_controller

        controller, document = load_controller(controller_file)
        if not np.isclose(document["fs"], config.frame_rate):
            raise ParameterError(
                f"{controller_file.name} is for {document['fs']:g} Hz, the bench runs at {config.frame_rate:g} Hz "
                "(--fs to change the bench's rate)"
            )
    elif controller_name == "openloop":
        controller: Any = OpenLoop(2)
    elif controller_name == "integrator":
        controller = Integrator(gain, leak)
    else:
        if model_path is None:
            raise click.BadParameter("--controller lqg needs --model model.json (from ttlqg identify)")
        if delay > MAX_REPLAY_DELAY:
            raise ParameterError(f"--delay must be at most {MAX_REPLAY_DELAY} frames, got {delay}")
        if delay < 1:
            raise NotCausalError(
                f"--delay must be >= 1 frame for an LQG that closes a loop, got {delay}: a command computed "
                "from frame k cannot act on frame k"
            )
        model = DisturbanceModel.from_json(str(model_path))
        if not np.isclose(model.fs, config.frame_rate):
            raise click.BadParameter(
                f"the model's fs={model.fs:g} Hz differs from the frame rate {config.frame_rate:g} Hz"
            )
        controller = LQG(model.to_statespace(delay=delay))
    if self_tune:
        from .self_tuning import SelfTuning

        if delay < 1:
            raise NotCausalError(f"--delay must be >= 1 frame for a self-tuning loop, got {delay}")
        controller = SelfTuning(
            config.frame_rate, delay, initial=controller, interval=tune_interval, asynchronous=not offline
        )
    experiment = Experiment(
        parse_schedule(schedule_spec),
        duration,
        config=config,
        offline=offline,
        scheduling=scheduling,
        pin_cpus=pin_cpus,
        fit_to_machine=fit_to_machine,
    )
    if experiment.bench_choice is not None:
        _stderr.print(f"bench: {experiment.bench_choice.describe()}")
    with _stderr.status("aligning and calibrating the bench"):
        experiment.prepare()
    # No spinner here: its refresh thread would take the GIL from the real-time loop.
    _stderr.print(f"running {controller.name} for {duration:g} s ({'offline' if offline else 'real time'})")
    result = experiment.run(controller, output=output)
    latency = result.latency_percentiles()
    _stdout.print(
        f"{controller.name}: rms tip {result.rms[0]:.4g}, tilt {result.rms[1]:.4g} rad; dropped "
        f"{result.n_dropped}/{result.arrays['frame'].size} frames"
        + "".join(f", {name} {count}" for name, count in result.drops_by_cause().items() if count)
        + "; exposure-to-command p50/p99/max "
        + "/".join(f"{v:.2f}" for v in latency["exposure_to_command"])
        + " frames"
    )
    for event in result.metadata["controller"].get("self_tuning", []):
        verdict = "switched to" if event["accepted"] else "kept"
        _stdout.print(f"re-tune at frame {event['frame']}: {verdict} {event['controller']}: {event['reason']}")
    if output is not None:
        _stderr.print(f"telemetry written to {output}")
    if plot_timing is not None:
        from .plots import plot_delays, plot_schedule

        plot_timing.mkdir(parents=True, exist_ok=True)
        save_figure(plot_schedule(result), plot_timing / "schedule.png", dpi=110)
        save_figure(plot_delays(result), plot_timing / "delays.png", dpi=110)
    if not result.completed:
        click.echo(f"error: the run ended early: {result.reason}", err=True)
        sys.exit(1)


@cli.command("export-aot")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="AOT FITS file to write.")
@_reports_errors
def export_aot_command(run: Path, output: Path) -> None:
    """Write a run's telemetry (HDF5) in the AO Telemetry standard (FITS, needs aotpy)."""
    from .realtime import ExperimentResult
    from .realtime.aot import export_aot

    check_outputs({"--output": output}, {"RUN": run})
    try:
        export_aot(ExperimentResult.load(run), output)
    except ImportError as error:
        raise click.ClickException(str(error)) from error
    _stderr.print(f"AOT file written to {output}")


def _print_model(model: DisturbanceModel) -> None:
    if model.mixing is not None:
        angle = model.config.get("decoupling_angle_degrees", float("nan"))
        _stdout.print(
            f"the disturbance is coupled across {', '.join(model.measured_axis_names)}: modelled in axes rotated by "
            f"{angle:.1f} deg ({', '.join(a.name for a in model.axes)}), where each axis predicts itself "
            f"{100 * model.config.get('decoupling_gain', float('nan')):.1f}% better"
        )
    for axis in model.axes:
        table = Table(
            title=f"axis {axis.name}: noise sigma {_pm(axis.noise_sigma, axis.noise_sigma_stderr)} {model.units}"
        )
        table.add_column("vibration", justify="right")
        table.add_column("frequency (Hz)", justify="right")
        table.add_column("damping", justify="right")
        table.add_column(f"sigma ({model.units})", justify="right")
        table.add_column("note")
        for index, v in enumerate(axis.vibrations, start=1):
            note = "" if v.damping_determined else "narrower than a PSD bin: damping, sigma not determined"
            table.add_row(
                str(index),
                _pm(v.frequency, v.frequency_stderr),
                _pm(v.damping, v.damping_stderr),
                _pm(v.sigma, v.sigma_stderr),
                note,
            )
        _stdout.print(table)
        if axis.atmosphere is not None:
            a = axis.atmosphere
            errors = a.coefficients_stderr or (None,) * len(a.coefficients)
            coefficients = ", ".join(_pm(c, e) for c, e in zip(a.coefficients, errors, strict=True))
            _stdout.print(
                f"  atmosphere AR({len(a.coefficients)}): a = [{coefficients}], sigma {_pm(a.sigma, a.sigma_stderr)}"
            )
        if axis.fit is not None:
            how = "refined by the time-domain likelihood" if axis.fit.refined else "PSD fit only"
            _stdout.print(f"  fit: log-PSD rms {axis.fit.log_psd_rms:.3f} over {axis.fit.n_bins} bins ({how})")
            _print_adequacy(axis)
            for flag in axis.fit.flags:
                _stdout.print(f"  flag: {flag}")


def _print_adequacy(axis: Any) -> None:
    """The adequacy verdict in words: near 1 fine, above the limit what to try."""
    from .identify import ADEQUACY_LIMIT

    if not axis.fit.adequacy:
        _stdout.print("  adequacy: not computed (series too short for a held-back tail)")
        return
    ratios = ", ".join(f"d={d}: {ratio:.3f}" for d, ratio in sorted(axis.fit.adequacy.items()))
    _stdout.print(f"  adequacy (model / AR predictor, prediction error on held-back data): {ratios}")
    worst = max(axis.fit.adequacy.values())
    if worst > ADEQUACY_LIMIT:
        _stdout.print(
            f"  the model predicts {worst:.3g}x worse than a data-driven predictor: it leaves performance on the "
            "table. Try --ar-order auto, --n-vibrations auto, a longer series, or check the flags below "
            "(a predictor coupled across axes can exploit tip-tilt correlations this model does not have)."
        )
    else:
        _stdout.print(f"  the model predicts within {ADEQUACY_LIMIT:.2f}x of a data-driven predictor: adequate")


def _pm(value: float, error: float | None) -> str:
    return f"{value:.4g}" if error is None or not np.isfinite(error) else f"{value:.4g} ± {error:.2g}"


@cli.command("tune")
@click.argument("file", type=click.Path(path_type=Path))
@_apply(_telemetry_options + _model_options())
@click.option("--delay", type=int, required=True, help="Loop delay in frames (>= 1).")
@click.option("--train-fraction", type=float, default=0.5, show_default=True, help="Share used to train.")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Controller file (JSON).")
@_reports_errors
def tune_command(
    file: Path,
    fs: float | None,
    dataset: str | None,
    loop_delay: int | None,
    drop_nonfinite: bool,
    n_vibrations: str,
    ar_order: str,
    refine: bool,
    delay: int,
    train_fraction: float,
    output: Path,
) -> None:
    """Train integrator, LQG and predictive on the first part of FILE, score them on the rest, write the best."""
    from .controller_file import save_controller
    from .evaluation import TUNED, tune_controllers

    check_outputs({"--output": output}, {"FILE": file})
    data, fs = _read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay)
    with _stderr.status("training on the first part, scoring on the rest"):
        tuned = tune_controllers(
            data,
            fs,
            delay,
            train_fraction=train_fraction,
            **_identification(n_vibrations, ar_order, refine),
        )
    scores = tuned.scores()
    rows = [
        (key + (" (chosen)" if key == tuned.winner else ""), [(rms, "") for rms in scores["rms"][key]]) for key in TUNED
    ]
    title = f"{file.name}: held-back part, delay {delay} (RMS, and / floor)"
    _stdout.print(_floor_table(title, scores["axis_names"], rows, scores["floor"]))
    save_controller(output, tuned.controller, delay=delay, fs=fs, model=tuned.model, scores=scores)
    _stderr.print(f"{tuned.winner} controller written to {output} (ttlqg run --controller-file, ttlqg replay)")


@cli.command("sweep")
@click.argument("files", nargs=-1, required=True)
@click.option("--delay", "delays", type=int, multiple=True, default=(1,), show_default=True, help="Loop delay(s).")
@click.option("--fs", type=float, default=None, help="Sampling frequency in Hz (AOT files carry their own).")
@click.option("--n-vibrations", "n_vibrations", multiple=True, default=("10",), show_default=True,
              help="Vibrations per axis, or 'auto'; repeat for a grid.")  # fmt: skip
@click.option("--ar-order", "ar_orders", multiple=True, default=("2",), show_default=True,
              help="Atmosphere AR order, or 'auto'; repeat for a grid.")  # fmt: skip
@click.option("--refine/--no-refine", default=True, show_default=True, help="Time-domain refinement.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("sweep_output"), show_default=True,
              help="Output folder; a sweep run again with it skips finished cells.")  # fmt: skip
@click.option("--workers", type=int, default=None, help="Local Dask workers (default: one per CPU).")
@click.option("--scheduler", default=None, help="Address of a running Dask scheduler, e.g. tcp://host:8786.")
@_reports_errors
def sweep_command(
    files: tuple[str, ...],
    delays: tuple[int, ...],
    fs: float | None,
    n_vibrations: tuple[str, ...],
    ar_orders: tuple[str, ...],
    refine: bool,
    out: Path,
    workers: int | None,
    scheduler: str | None,
) -> None:
    """Replay every FILE (paths or globs; PATTERN@HZ gives a rate) at every delay and option set, on Dask.

    One table (Parquet and CSV) and an HTML summary in --out; run again with the same
    --out, a sweep skips the cells it finished.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .sweep import expand_paths, plan_sweep, run_sweep

    if workers is not None and workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {workers}")
    options = [
        _identification(n, a, refine)
        for n in n_vibrations
        for a in ar_orders
    ]  # fmt: skip
    # The scheduler runs in this process: its routine notes are for -v, not for the terminal.
    logging.getLogger("distributed").setLevel(
        logging.INFO if logging.getLogger().level <= logging.INFO else logging.ERROR
    )
    cells = plan_sweep(expand_paths(files), delays, options, fs=fs)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=_stderr, transient=False) as bar:
        task = bar.add_task("sweep", total=len(cells))

        def advance(done: int, total: int, cell: Any, rows: list[dict[str, Any]]) -> None:
            bar.update(task, completed=done, description=f"{Path(cell.path).name} d={cell.delay}")

        result = run_sweep(cells, out, scheduler=scheduler, n_workers=workers, progress=advance)
        bar.update(task, completed=len(cells), description="sweep")
    lqg = result.table[(result.table["controller"] == "lqg") & result.table["error"].isna()]
    table = Table(title=f"LQG in {len(cells)} cell(s): {result.computed} run, {result.skipped} already done")
    for column in ("file", "axis", "delay", "LQG / integrator", "LQG / floor"):
        table.add_column(column, justify="right")
    for _, row in lqg.iterrows():
        table.add_row(row["file"], str(row["axis"]), str(row["delay"]), f"{row['ratio_to_integrator']:.3f}",
                      f"{row['ratio_to_floor']:.3f}")  # fmt: skip
    _stdout.print(table)
    for _, row in result.table[result.table["error"].notna()].iterrows():
        _stderr.print(f"warning: cell {row['file']} delay {row['delay']} failed: {row['error']}")
    _stderr.print(f"table, summary and cells written to {out} ({result.seconds:.1f} s, {result.workers} workers)")


@cli.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=Path("demo_output"), show_default=True)
@click.option("--quick", is_flag=True, help="The one-minute version: smaller bench, shorter runs.")
@_apply(_model_options("auto"))
@click.option("--seed", type=int, default=1, show_default=True, help="Seed of the injected disturbance.")
@click.option("--closed-loop-seconds", type=float, default=None, help="Seconds per closed-loop run.")
@click.option("--scheduling", type=click.Choice(["sleep-spin", "spin"]), default="sleep-spin", show_default=True)
@click.option("--pin-cpus", is_flag=True, help="Pin the bench and the control loop to separate CPUs (Linux).")
@click.option(
    "--fit-to-machine/--no-fit-to-machine",
    default=True,
    show_default=True,
    help="Run the largest bench whose measured frame cost keeps up on this machine.",
)
@_reports_errors
def demo_command(
    out: Path,
    quick: bool,
    n_vibrations: str,
    ar_order: str,
    refine: bool,
    seed: int,
    closed_loop_seconds: float | None,
    scheduling: str,
    pin_cpus: bool,
    fit_to_machine: bool,
) -> None:
    """The paper's experiment on the simulated FAST bench, end to end, with an HTML report."""
    import time

    from .demo import DemoSettings, run_demo

    options: dict[str, Any] = dict(
        **_identification(n_vibrations, ar_order, refine),
        seed=seed,
        scheduling=scheduling,
        pin_cpus=pin_cpus,
        fit_to_machine=fit_to_machine,
    )
    if closed_loop_seconds is not None:
        options["closed_loop_seconds"] = closed_loop_seconds
    settings = DemoSettings.quick_settings(**options) if quick else DemoSettings(**options)
    start = time.perf_counter()
    # Plain lines, no spinner: a refresh thread would take the GIL from the real-time loop.

    def progress(line: str) -> None:
        _stderr.print(f"[{time.perf_counter() - start:5.1f} s] {line}")

    demo = run_demo(out, settings, progress=progress)
    summary = demo.summary()
    table = Table(title=f"closed loop on the simulated bench ({demo.fs:g} Hz, delay {summary['delay_used_frames']:g})")
    for column in ("controller", "rms tip", "rms tilt", "achieved/predicted", "dropped", "p50/p99 latency"):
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
    _stdout.print(table)
    for key, ok in summary["checks"].items():
        _stdout.print(f"  {'pass' if ok else 'FAIL'}  {key.replace('_', ' ')}")
    _stdout.print(f"report: {out / 'report.html'}  ({time.perf_counter() - start:.0f} s)")


def main() -> None:
    """Entry point of the ``ttlqg`` command."""
    cli(prog_name="ttlqg")


if __name__ == "__main__":
    main()
