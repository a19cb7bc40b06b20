"""Commands on telemetry files and the models made from them: identify, resample, replay, tune, sweep, pol."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import click

from ..errors import ParameterError
from ..outputs import check_figure_path, check_outputs, save_figure, write_series
from ..persistence import check_document_path
from ..sampling_laws import NOISE_LAWS, SAMPLING_LAWS
from .app import (
    IDENTIFY_OPTION,
    OUTPUT_FILE,
    apply,
    cli,
    identification,
    model_options,
    read_with_rate,
    reports_errors,
    stderr,
    stdout,
    warn,
)
from .app import telemetry_options as telemetry
from .tables import delay_modes_table, floor_table, markov_comparison_table, resampling_table, sweep_table

__all__ = [
    "identify_command",
    "resample_command",
    "replay_command",
    "tune_command",
    "sweep_command",
    "pol_command",
    "delay_modes_command",
]


@cli.command("identify")
@click.argument("file", type=click.Path(path_type=Path))
@apply(telemetry + model_options())
@click.option("-o", "--output", type=OUTPUT_FILE, default=None, help="Write the model as JSON.")
@click.option("--result", type=OUTPUT_FILE, default=None,
              help="Write the whole result (model, spectrum, fits): .h5 or .json.")  # fmt: skip
@click.option("--plot", type=OUTPUT_FILE, default=None, help="Write the PSD fit figure (PNG).")
@click.option("--units", default="units", help="Measurement units, recorded in the model.")
@reports_errors
def identify_command(file: Path, fs: float | None, dataset: str | None, loop_delay: int | None, drop_nonfinite: bool,
                     modes: str | None, reconstructor: Path | None,
                     n_vibrations: str, ar_order: str, refine: bool, identify_options: tuple[str, ...],
                     output: Path | None, result: Path | None, plot: Path | None, units: str) -> None:  # fmt: skip
    """Identify a disturbance model from open-loop telemetry FILE (or a pyRTC session: its folder)."""
    check_outputs({"--output": output, "--result": result, "--plot": plot},
                  {"FILE": file, "--reconstructor": reconstructor})  # fmt: skip
    check_document_path("--output", output)
    check_document_path("--result", result)
    check_figure_path("--plot", plot)
    options = identification(n_vibrations, ar_order, refine, (f"units={units}", *identify_options))
    data, fs = read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay, modes, reconstructor)
    from .. import identification as workflow  # the fitting libraries load once the file has been read

    with stderr.status(f"identifying {data.shape[0]} samples x {data.shape[1]} axes"):
        found = workflow.identify(data, fs, **options.kwargs())
    click.echo(found.report())  # plain text: no markup, no wrapping inside a table row
    for path, document, what in ((output, found.model, "model"), (result, found, "identification result")):
        if path is not None:
            document.save(path)
            stderr.print(f"{what} written to {path}")
    if plot is not None:
        save_figure(found.plot(title=file.name), plot, dpi=120)
        stderr.print(f"figure written to {plot}")


@cli.command("resample")
@click.argument("model_file", type=click.Path(path_type=Path))
@click.option("--fs", type=float, required=True, help="The new frame rate in Hz.")
@click.option("--noise", type=click.Choice(NOISE_LAWS), default="constant", show_default=True,
              help="The measurement noise per frame: kept, or in proportion to the rate (photon-limited).")
@click.option("--sampling", type=click.Choice(SAMPLING_LAWS), default=None,
              help="What a frame measured [default: the model's own; version-1 files: exposure].")
@click.option("-o", "--output", type=OUTPUT_FILE, required=True, help="The model at the new rate (JSON).")
@reports_errors
def resample_command(model_file: Path, fs: float, noise: str, sampling: str | None, output: Path) -> None:
    """Take a model made at one frame rate (ttlqg identify -o) to another, through its continuous-time form."""
    from dataclasses import replace

    from ..disturbance import DisturbanceModel

    check_outputs({"--output": output}, {"MODEL_FILE": model_file})
    check_document_path("--output", output)
    model = DisturbanceModel.load(model_file)
    if sampling is not None:
        model = replace(model, sampling=sampling)
    continuous = model.continuous()
    resampled = continuous.at_rate(fs, noise=noise)
    stdout.print(resampling_table(continuous, resampled))
    resampled.save(output)
    stderr.print(f"model at {fs:g} Hz written to {output}")


@cli.command("replay")
@click.argument("file", type=click.Path(path_type=Path))
@apply(telemetry + model_options())
@click.option("--delay", type=int, required=True, help="Loop delay in frames (>= 1).")
@click.option("--train-fraction", type=float, default=0.5, show_default=True, help="Share used to identify and tune.")
@click.option("-o", "--output", type=OUTPUT_FILE, default=None,
              help="Write the result: .json the scores, .h5 the scores and every run.")  # fmt: skip
@click.option("--plot", type=OUTPUT_FILE, default=None, help="Write rejection transfer functions (PNG).")
@click.option("--controller-file", type=click.Path(path_type=Path), default=None,
              help="Also replay a controller from `ttlqg tune` (its row is 'file').")  # fmt: skip
@reports_errors
def replay_command(file: Path, fs: float | None, dataset: str | None, loop_delay: int | None, drop_nonfinite: bool,
                   modes: str | None, reconstructor: Path | None, n_vibrations: str, ar_order: str, refine: bool,
                   identify_options: tuple[str, ...], delay: int,
                   train_fraction: float, output: Path | None, plot: Path | None,
                   controller_file: Path | None) -> None:  # fmt: skip
    """Identify on the first part of FILE, then replay open loop, integrator, LQG and predictive on the rest."""
    from ..analysis import check_controller
    from ..controller_file import check_controller_file, load_controller
    from ..tuning.evaluation import FLOOR_DESCRIPTION, replay_experiment

    check_outputs({"--output": output, "--plot": plot},
                  {"FILE": file, "--controller-file": controller_file, "--reconstructor": reconstructor})  # fmt: skip
    check_document_path("--output", output)
    check_figure_path("--plot", plot)
    extra = {}
    if controller_file is not None:
        extra["file"], document = load_controller(controller_file)
        check_controller_file(document, fs=fs, delay=delay, source=controller_file.name)
    options = identification(n_vibrations, ar_order, refine, identify_options)
    data, fs = read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay, modes, reconstructor)
    if controller_file is not None:  # the rate the file carries (AOT), and the loop's axes and stability
        check_controller_file(document, fs=fs, delay=delay, source=controller_file.name)
        label = f"--controller-file {controller_file.name}"
        check_controller(extra["file"], n_axes=data.shape[1], delay=delay, name=label)
    with stderr.status("identifying on the training part, replaying on the test part"):
        replay = replay_experiment(data, fs, delay, train_fraction=train_fraction, extra=extra, options=options)
    worse = set(replay.lqg_worse_than_integrator)
    rows = [
        (key, [(rms, " (!)" if key == "lqg" and name in worse else "") for rms, name in
               zip(replay.rms[key].tolist(), replay.axis_names, strict=True)])
        for key in replay.rms
    ]  # fmt: skip
    title = f"{file.name}: replay on the test part, delay {delay}"
    stdout.print(floor_table(title, replay.axis_names, rows, replay.floor.tolist()))
    stdout.print(f"integrator gain per axis (tuned on the training part): {replay.integrator_gain.tolist()}")
    stdout.print(f"prediction floor: the {FLOOR_DESCRIPTION} (longest history {replay.config.floor_order} lags)")
    if output is not None:
        replay.save(output)
        stderr.print(f"result written to {output}")
    for warning in replay.warnings:
        warn(warning)
    if plot is not None:
        save_figure(replay.plot(title=file.name), plot, dpi=120)
        stderr.print(f"figure written to {plot}")


@cli.command("tune")
@click.argument("file", type=click.Path(path_type=Path))
@apply(telemetry + model_options())
@click.option("--delay", type=int, default=None, help="Loop delay in frames (>= 1), or --delay-model.")
@click.option("--delay-model", type=click.Path(path_type=Path), default=None,
              help="The loop's delay modes (ttlqg delay-modes -o): tune the LQGs for a delay that jumps instead.")
@click.option("--train-fraction", type=float, default=0.5, show_default=True, help="Share used to train.")
@click.option("-o", "--output", type=OUTPUT_FILE, required=True, help="Controller file (JSON).")
@reports_errors
def tune_command(file: Path, fs: float | None, dataset: str | None, loop_delay: int | None, drop_nonfinite: bool,
                 modes: str | None, reconstructor: Path | None, n_vibrations: str, ar_order: str, refine: bool,
                 identify_options: tuple[str, ...], delay: int | None, delay_model: Path | None,
                 train_fraction: float, output: Path) -> None:  # fmt: skip
    """Train integrator, LQG and predictive on the first part of FILE, score them on the rest, write the best."""
    from ..controller_file import controller_kinds, save_controller
    from ..tuning.evaluation import tune_controllers

    check_outputs({"--output": output}, {"FILE": file, "--reconstructor": reconstructor, "--delay-model": delay_model})
    if (delay is None) == (delay_model is None):
        raise ParameterError("give one of --delay or --delay-model")
    options = identification(n_vibrations, ar_order, refine, identify_options)
    data, fs = read_with_rate(file, fs, dataset, drop_nonfinite, loop_delay, modes, reconstructor)
    if delay_model is not None:
        _tune_for_delay_modes(file, data, fs, delay_model, train_fraction, options, output)
        return
    with stderr.status("training on the first part, scoring on the rest"):
        tuned = tune_controllers(data, fs, delay, train_fraction=train_fraction, options=options)
    scores = tuned.scores()
    rows = [(key + (" (chosen)" if key == tuned.winner else ""), [(rms, "") for rms in scores["rms"][key]])
            for key in controller_kinds(tuned=True)]  # fmt: skip
    title = f"{file.name}: held-back part, delay {delay} (RMS, and / floor)"
    stdout.print(floor_table(title, scores["axis_names"], rows, scores["floor"]))
    save_controller(output, tuned.controller, delay=delay, fs=fs, model=tuned.model, scores=scores)
    stderr.print(f"{tuned.winner} controller written to {output} (ttlqg run --controller-file, ttlqg replay)")


def _tune_for_delay_modes(file: Path, data: Any, fs: float, delay_model: Path, train_fraction: float,
                          options: dict[str, Any], output: Path) -> None:  # fmt: skip
    """``ttlqg tune --delay-model``: every LQG for a jumping delay replayed on the held-back part."""
    from rich.table import Table

    from ..controller_file import save_controller
    from ..markov_delay import MarkovDelay
    from ..tuning.delay_modes import tune_for_delay_modes

    chain = MarkovDelay.load(delay_model)
    with stderr.status("training on the first part, replaying on the rest with the delay modes"):
        tuned = tune_for_delay_modes(data, fs, chain, train_fraction=train_fraction, options=options)
    scores = tuned.scores
    table = Table(title=f"{file.name}: held-back part, delay modes {list(chain.delays)} (RMS; predicted)")
    for column in ("controller", *scores["axis_names"]):
        table.add_column(column)
    for name, predicted in scores["predicted"].items():
        rms = scores["rms"].get(name)
        cells = (["not mean-square stable"] * len(scores["axis_names"]) if rms is None else
                 [f"{r:.4g} ({math.sqrt(p):.4g})" for r, p in zip(rms, predicted, strict=True)])  # fmt: skip
        table.add_row(name + (" (chosen)" if name == tuned.winner else ""), *cells)
    stdout.print(table)
    delay = max(1, math.floor(chain.delays[0] + 1e-9))
    save_controller(output, tuned.controller, delay=delay, fs=fs, model=tuned.model, scores=scores)
    run = ("ttlqg run --controller-file (the loop tells it each frame's mode)" if tuned.winner == "mode-dependent"
           else "ttlqg run --controller-file")  # fmt: skip
    stderr.print(f"{tuned.winner} controller written to {output} ({run})")


@cli.command("sweep")
@click.argument("files", nargs=-1, required=True)
@click.option("--delay", "delays", type=int, multiple=True, default=(1,), show_default=True, help="Loop delay(s).")
@click.option("--fs", type=float, default=None, help="Sampling frequency in Hz (AOT files carry their own).")
@click.option("--n-vibrations", "n_vibrations", multiple=True, default=("10",), show_default=True,
              help="Vibrations per axis, or 'auto'; repeat for a grid.")  # fmt: skip
@click.option("--ar-order", "ar_orders", multiple=True, default=("2",), show_default=True,
              help="Atmosphere AR order, or 'auto'; repeat for a grid.")  # fmt: skip
@click.option("--refine/--no-refine", default=True, show_default=True, help="Time-domain refinement.")
@IDENTIFY_OPTION
@click.option("--out", type=click.Path(path_type=Path), default=Path("sweep_output"), show_default=True,
              help="Output folder; a sweep run again with it skips finished cells.")  # fmt: skip
@click.option("--workers", type=int, default=None, help="Local Dask workers (default: one per CPU).")
@click.option("--scheduler", default=None, help="Address of a running Dask scheduler, e.g. tcp://host:8786.")
@reports_errors
def sweep_command(files: tuple[str, ...], delays: tuple[int, ...], fs: float | None, n_vibrations: tuple[str, ...],
                  ar_orders: tuple[str, ...], refine: bool, identify_options: tuple[str, ...], out: Path,
                  workers: int | None, scheduler: str | None) -> None:  # fmt: skip
    """Replay every FILE (paths or globs; PATTERN@HZ gives a rate) at every delay and option set, on Dask.

    One table (Parquet and CSV) and an HTML summary in --out; run again with the same
    --out, a sweep skips the cells it finished.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ..tuning.sweep import SWEEP_FILES, expand_paths, plan_sweep, run_sweep

    if workers is not None and workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {workers}")
    options = [identification(n, a, refine, identify_options) for n in n_vibrations for a in ar_orders]
    paths = expand_paths(files)
    # Every file the sweep writes, fixed names in --out included, against every input, before any work.
    check_outputs({}, {"FILES": [path for path, _ in paths]}, folders={"--out": (out, SWEEP_FILES)})
    # The scheduler runs in this process: its routine notes are for -v, not for the terminal.
    verbose = logging.getLogger().level <= logging.INFO
    logging.getLogger("distributed").setLevel(logging.INFO if verbose else logging.ERROR)
    cells = plan_sweep(paths, delays, options, fs=fs)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=stderr, transient=False) as bar:
        task = bar.add_task("sweep", total=len(cells))

        def advance(done: int, total: int, cell: Any, rows: list[dict[str, Any]]) -> None:
            bar.update(task, completed=done, description=f"{Path(cell.path).name} d={cell.delay}")

        result = run_sweep(cells, out, scheduler=scheduler, n_workers=workers, progress=advance)
        bar.update(task, completed=len(cells), description="sweep")
    stdout.print(sweep_table(result, len(cells)))
    for _, row in result.table[result.table["error"].notna()].iterrows():
        warn(f"cell {row['file']} delay {row['delay']} failed: {row['error']}")
    stderr.print(f"table, summary and cells written to {out} ({result.seconds:.1f} s, {result.workers} workers)")
    if cells and result.failed == len(cells):  # a table of errors is no result: the command failed
        raise ParameterError(f"every cell of the sweep failed ({result.failed} of {len(cells)}; the errors above)")


@cli.command("pol")
@click.option("--residuals", type=click.Path(path_type=Path), required=True,
              help="Closed-loop residuals file, or an AOT file.")  # fmt: skip
@click.option("--commands", type=click.Path(path_type=Path), default=None, help="Applied commands file (not for AOT).")
@click.option("--delay", type=int, default=None, help="Loop delay in frames (AOT: default the file's).")
@click.option("-o", "--output", type=OUTPUT_FILE, required=True, help="Output file: .npy, .csv or .txt.")
@click.option("--commands-add", is_flag=True, help="Commands are corrector positions that add to the residual "
              "(ttlqg runs); default: they subtract (AO telemetry).")  # fmt: skip
@reports_errors
def pol_command(residuals: Path, commands: Path | None, delay: int | None, output: Path, commands_add: bool) -> None:
    """Rebuild pseudo-open-loop telemetry: pol_k = residual_k + command_{k-delay}.

    An AO Telemetry (AOT) file holds both series, its loop's delay and its sign
    convention: give it as --residuals alone.
    """
    from ..outputs import SERIES_SUFFIXES
    from ..telemetry.readers import pseudo_open_loop_from_files

    check_outputs({"--output": output}, {"--residuals": residuals, "--commands": commands})
    if output.suffix.lower() not in SERIES_SUFFIXES:  # before the work: the format is known from the name
        raise ParameterError(f"--output must end in .npy, .csv or .txt, got {output.name!r}")
    pol = pseudo_open_loop_from_files(residuals, commands, delay, commands_add=commands_add)
    write_series(output, pol, header=f"pseudo-open-loop of {residuals.name}, one column per axis")
    stderr.print(f"pseudo-open-loop {pol.shape} written to {output}")


@cli.command("export-aot")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=OUTPUT_FILE, required=True, help="AOT FITS file to write.")
@reports_errors
def export_aot_command(run: Path, output: Path) -> None:
    """Write a run's telemetry (HDF5) in the AO Telemetry standard (FITS).

    Needs aotpy: pip install 'ttlqg[aot]' (make demo installs it).
    """
    from ..realtime import ExperimentResult
    from ..telemetry.aot import export_aot

    check_outputs({"--output": output}, {"RUN": run})
    try:
        export_aot(ExperimentResult.load(run), output)
    except ImportError as error:
        raise click.ClickException(str(error)) from error
    stderr.print(f"AOT file written to {output}")


@cli.command("delay-modes")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("--base-delay", type=float, default=None,
              help="Delay of the most frequent mode, frames (e.g. the fractional delay a step run measured, mirror "
              "lag included) [default: the whole transport delays].")
@click.option("--min-share", type=float, default=0.001, show_default=True,
              help="Smallest share of the frames a mode must hold (rarer delays join the nearest mode).")
@click.option("--model", "model_path", type=click.Path(path_type=Path), default=None,
              help="A model (ttlqg identify -o): also compare fixed-delay and jump-aware LQGs on these modes.")
@click.option("-o", "--output", type=OUTPUT_FILE, default=None, help="The delay chain (JSON), for ttlqg run "
              "--delay-model.")
@reports_errors
def delay_modes_command(run: Path, base_delay: float | None, min_share: float, model_path: Path | None,
                        output: Path | None) -> None:
    """The loop's delay modes and their Markov chain, from a run's timestamps (ttlqg run -o)."""
    from ..disturbance import DisturbanceModel
    from ..markov_delay import compare_markov_delay
    from ..realtime import ExperimentResult, estimate_delay_modes

    check_outputs({"--output": output}, {"RUN": run, "--model": model_path})
    if output is not None:
        check_document_path("--output", output)
    chain = estimate_delay_modes(ExperimentResult.load(run), base_delay=base_delay, min_share=min_share)
    stdout.print(delay_modes_table(chain))
    counted = chain.config
    stderr.print(f"{counted['frames_with_mode']} frames with a delay, {counted['frames_without_mode']} without "
                 f"(start, stalls), {counted['merged_frames']} merged into a neighbouring mode")  # fmt: skip
    if model_path is not None:
        model = DisturbanceModel.load(model_path)
        if not math.isclose(model.fs, chain.fs):
            raise ParameterError(f"--model is for {model.fs:g} Hz, the run for {chain.fs:g} Hz: resample it first "
                                 "(ttlqg resample)")  # fmt: skip
        stdout.print(markov_comparison_table(compare_markov_delay(model, chain)))
    if output is not None:
        chain.save(output)
        stderr.print(f"delay chain written to {output}")
