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
from .errors import NotCausalError, ParameterError, ShapeError, TtlqgError
from .outputs import atomic_path, check_outputs, save_figure, write_text

if TYPE_CHECKING:
    from .disturbance import DisturbanceModel
    from .simulate import SimulationResult

# The numerical modules (scipy, lmfit, matplotlib behind them) are imported where a
# command uses them, so that `ttlqg --help` and argument errors answer at once.

__all__ = ["main", "cli"]

_stdout = Console()
_stderr = Console(stderr=True)
MAX_REPLAY_DELAY = 100
"""Largest loop delay (frames) ``replay`` designs for: the LQG gains two states per frame of
delay, and 100 frames (0.1 s at 1 kHz) is beyond any AO loop."""
INTEGRATOR_GAINS = np.round(np.arange(0.01, 2.0, 0.01), 2)
"""Gain grid the replay command scans for the integrator, per axis."""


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


def _read_with_rate(
    file: Path, fs: float | None, dataset: str | None, drop_nonfinite: bool, loop_delay: int | None
) -> tuple[np.ndarray, float]:
    """The series of FILE and its sampling frequency: ``--fs``, or the file's own (AOT), never two that disagree."""
    from .io import read_telemetry_and_rate

    data, own = read_telemetry_and_rate(file, dataset=dataset, drop_nonfinite=drop_nonfinite, loop_delay=loop_delay)
    if own is None and fs is None:
        raise ParameterError(f"--fs is required for {file.name}: only AOT files carry their sampling frequency")
    if own is not None and fs is not None and abs(fs / own - 1.0) > 1e-6:
        raise ParameterError(f"--fs {fs:g} Hz disagrees with {file.name}'s own frame rate {own:g} Hz")
    return data, float(own if fs is None else fs)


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
    data, fs = _read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay)
    with _stderr.status(f"identifying {data.shape[0]} samples x {data.shape[1]} axes"):
        model = identify(
            data,
            fs,
            n_vibrations=_count_or_auto(n_vibrations, "--n-vibrations"),
            ar_order=_count_or_auto(ar_order, "--ar-order"),
            units=units,
            refine=refine,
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
) -> None:
    """Identify on the first part of FILE, then replay open loop, integrator and LQG on the rest."""
    check_outputs({"--output": output, "--plot": plot}, {"FILE": file})
    data, fs = _read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay)
    with _stderr.status("identifying on the training part, replaying on the test part"):
        result, runs, model = replay_experiment(
            data,
            fs,
            delay,
            train_fraction=train_fraction,
            n_vibrations=_count_or_auto(n_vibrations, "--n-vibrations"),
            ar_order=_count_or_auto(ar_order, "--ar-order"),
            refine=refine,
        )
    worse = set(result["lqg_worse_than_integrator"])
    table = Table(title=f"{file.name}: replay on the test part, delay {delay}")
    table.add_column("controller")
    for name in result["config"]["axis_names"]:
        table.add_column(f"{name} rms", justify="right")
        table.add_column(f"{name} / floor", justify="right")
    floor = result["floor"]
    for key in ("openloop", "integrator", "lqg"):
        cells = []
        for name, rms, limit in zip(result["config"]["axis_names"], result["rms"][key], floor, strict=True):
            mark = " (!)" if key == "lqg" and name in worse else ""
            cells += [f"{rms:.4g}{mark}", f"{rms / limit:.3f}"]
        table.add_row(key, *cells)
    table.add_row("prediction floor", *[cell for limit in floor for cell in (f"{limit:.4g}", "1")])
    _stdout.print(table)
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


def replay_experiment(
    data: np.ndarray,
    fs: float,
    delay: int,
    *,
    train_fraction: float = 0.5,
    n_vibrations: int | str = 10,
    ar_order: int | str = 2,
    refine: bool = True,
    floor_order: int | str = "aic",
) -> tuple[dict[str, Any], dict[str, Any], DisturbanceModel]:
    """Identify and tune on a training part, then replay every controller on the rest.

    Parameters
    ----------
    data : ndarray, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) series.
    fs : float
        Sampling frequency in Hz.
    delay : int
        Loop delay in frames.
    train_fraction : float, optional
        Leading share of the series used to identify the model and tune the integrator.
    n_vibrations : int or "auto", optional
        Passed to :func:`ttlqg.identify`.
    ar_order : int or "auto", optional
        Passed to :func:`ttlqg.identify`.
    refine : bool, optional
        Passed to :func:`ttlqg.identify`.
    floor_order : int or "aic", optional
        Order of the d-step AR predictor that sets the floor (trained on the training
        part, scored on the test part); ``"aic"`` (default) chooses it.

    Returns
    -------
    result : dict
        JSON-ready: ``rms`` (``openloop``, ``integrator``, ``lqg``: one value per axis),
        ``floor`` (RMS of the d-step prediction error per axis, on the test part),
        ``ratio_to_floor``, ``integrator_gain``, ``training`` (predicted and replayed
        RMS of the integrator and the LQG on the training part),
        ``lqg_worse_than_integrator`` (axis names), ``warnings``, ``model``, ``config``.
    runs : dict
        The :class:`~ttlqg.SimulationResult` of each controller on the test part.
    model : DisturbanceModel
        The model identified on the training part.
    """
    from . import _validation as check
    from .io import DEFAULT_MIN_SAMPLES as MIN_SAMPLES
    from .series_checks import check_resolvable, check_sampling_frequency

    # Every check that needs no fit comes first: a bad delay is refused in microseconds, not minutes.
    fs = check_sampling_frequency(fs)
    data = check.as_series(data, "data", min_length=2)
    delay = check.frame_count(delay, "delay", minimum=1)
    train_fraction = check.real_scalar(train_fraction, "train_fraction")
    if not 0.05 <= train_fraction <= 0.95:
        raise ParameterError(f"train_fraction must be in [0.05, 0.95], got {train_fraction}")
    split = round(data.shape[0] * train_fraction)
    n_test = data.shape[0] - split
    if split < MIN_SAMPLES or n_test < MIN_SAMPLES:
        raise ShapeError(
            f"data: {data.shape[0]} samples split {split} / {n_test} at train_fraction={train_fraction:g}; "
            f"each part needs at least {MIN_SAMPLES} samples"
        )
    largest = min(MAX_REPLAY_DELAY, split // 20, n_test // 20)
    if delay > largest:
        raise ParameterError(
            f"delay must be at most {largest} frames for this series ({split} training and {n_test} test samples: "
            f"the prediction floor needs 20 samples per frame of delay; never more than {MAX_REPLAY_DELAY}), "
            f"got {delay}"
        )
    names = ("tip", "tilt") if data.shape[1] == 2 else tuple(f"axis{i}" for i in range(data.shape[1]))
    check_resolvable(data[:split], names)
    check_resolvable(data[split:], names)
    train, test = data[:split], data[split:]
    from .controllers import LQG, Integrator, OpenLoop
    from .identify import identify
    from .prediction import fit_ar_predictor
    from .simulate import integrator_replay_variance, replay

    model = identify(train, fs, n_vibrations=n_vibrations, ar_order=ar_order, refine=refine)
    plant = model.to_statespace(delay=delay)
    centred_train = train - train.mean(axis=0)
    variances = integrator_replay_variance(centred_train, INTEGRATOR_GAINS, delay)
    gains = INTEGRATOR_GAINS[np.argmin(variances, axis=0)]
    # One continuous run over the whole series (centred by the training mean, all the
    # controllers know), scored on the test part: the controllers enter it settled, as
    # the floor's predictor does with its lags in the training part.
    centred = data - train.mean(axis=0)
    controllers = {"openloop": OpenLoop(data.shape[1]), "integrator": Integrator(gains), "lqg": LQG(plant)}
    whole = replay(centred, controllers, delay)
    runs = {name: _part(run, slice(split, None)) for name, run in whole.items()}
    predictor = fit_ar_predictor(train, delay, order=floor_order)
    context = split - predictor.order - delay + 1  # the predictor's lags reach back into the training part
    floor = np.sqrt(predictor.error_variance(data[context:]))
    rms = {name: runs[name].rms.tolist() for name in controllers}
    settled = slice(split // 10, split)  # the first tenth of the training part lets the controllers settle
    training = _training_comparison(plant, controllers, {name: _part(run, settled) for name, run in whole.items()})
    names = list(model.measured_axis_names)
    worse, warnings = [], []
    for i, name in enumerate(names):
        reasons = [
            how
            for how in ("predicted", "replayed")
            # 0.5%: a tie (an f^-4 spectrum, where an integrator is near optimal) is not a verdict.
            if training[how]["lqg"][i] > training[how]["integrator"][i] * 1.005
        ]
        if reasons:
            worse.append(name)
            warnings.append(
                f"axis {name}: the LQG is {' and '.join(reasons)} worse than the tuned integrator on the training "
                "part; the model does not describe this axis well enough (see its adequacy and flags)"
            )
    for axis in model.axes:
        warnings += [f"axis {axis.name}: {flag}" for flag in (axis.fit.flags if axis.fit else ())]
    result = {
        "rms": rms,
        "floor": floor.tolist(),
        "ratio_to_floor": {name: (np.array(values) / floor).tolist() for name, values in rms.items()},
        "integrator_gain": gains.tolist(),
        "training": training,
        "lqg_worse_than_integrator": worse,
        "warnings": warnings,
        "model": model.to_dict(),
        "config": {
            "fs": fs,
            "delay": delay,
            "train_fraction": train_fraction,
            "n_train": int(split),
            "n_test": int(test.shape[0]),
            "n_vibrations": n_vibrations,
            "ar_order": ar_order,
            "refine": refine,
            "floor_order": predictor.order,
            "floor": "AR predictor (order by AIC unless given) trained on the training part, scored on the test part",
            "floor_units": "rms",
            "axis_names": names,
            "software_version": __version__,
        },
    }
    return result, runs, model


def _part(run: SimulationResult, part: slice) -> SimulationResult:
    """The samples ``part`` of a run."""
    from .simulate import SimulationResult

    noiseless = None if run.noiseless_residuals is None else run.noiseless_residuals[part]
    return SimulationResult(run.name, run.residuals[part], run.commands[part], noiseless)


def _training_comparison(
    plant: Any, controllers: dict[str, Any], runs: dict[str, SimulationResult]
) -> dict[str, dict[str, list[float]]]:
    """RMS of the integrator and the LQG on the training part: predicted by the model and replayed."""
    from .analysis import predicted_variance
    from .errors import UnstableClosedLoopError

    predicted = {}
    for name in ("integrator", "lqg"):
        try:
            predicted[name] = np.sqrt(predicted_variance(plant, controllers[name])).tolist()
        except UnstableClosedLoopError:
            predicted[name] = [float("inf")] * plant.n_outputs
    return {"predicted": predicted, "replayed": {name: runs[name].rms.tolist() for name in ("integrator", "lqg")}}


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
    required=True,
    help="Controller to run.",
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
@_reports_errors
def run_command(
    controller_name: str,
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
) -> None:
    """Run one closed-loop experiment on the FAST bench (simulated by default)."""
    from dataclasses import replace

    from .controllers import LQG, Integrator, OpenLoop
    from .disturbance import DisturbanceModel
    from .optics import BenchConfig
    from .realtime import Experiment, parse_schedule

    check_outputs({"--output": output}, {"--config": config_path, "--model": model_path})
    config = BenchConfig() if config_path is None else BenchConfig.from_json(str(config_path))
    if fs is not None:
        config = replace(config, frame_rate=fs)
    if controller_name == "openloop":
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
        n_vibrations=_count_or_auto(n_vibrations, "--n-vibrations"),
        ar_order=_count_or_auto(ar_order, "--ar-order"),
        refine=refine,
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
