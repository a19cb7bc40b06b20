"""The ``ttlqg`` command group: its error boundary and the options several commands share.

Every command exits 0 on success; on bad input it prints one line ``error: ...`` to
stderr and exits 2 (``--debug`` shows the traceback instead).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import traceback
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np
from rich.console import Console

from .._version import __version__
from ..errors import ParameterError, TtlqgError

if TYPE_CHECKING:
    from ..identification import IdentifyOptions

# The numerical modules (scipy and matplotlib behind them) are imported where a
# command uses them, so that `ttlqg --help` and argument errors answer at once.

__all__ = ["cli", "main", "reports_errors", "apply", "stdout", "stderr", "warn"]

stdout = Console()
stderr = Console(stderr=True)

_warned: set[str] = set()
"""The warnings this command printed: each is printed once, logged by the library or reported by a result."""


def warn(message: str) -> None:
    """Print ``warning: message`` on stderr, unless this command already printed it (logged or not).

    Parameters
    ----------
    message : str
        The warning, without its ``warning:`` prefix.
    """
    if message not in _warned:
        _warned.add(message)
        stderr.print(f"warning: {message}")


class _WarningOnce(logging.Filter):
    """A library warning as the CLI prints its own (``warning: ...``), and only once per message.

    The workflows both log their warnings and return them with their results (for a caller
    without logging); the CLI printed each twice, in two styles.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno != logging.WARNING:
            return True
        message = record.getMessage()
        if message in _warned:
            return False
        _warned.add(message)
        return True


class _CliFormatter(logging.Formatter):
    """``warning: message`` for warnings, the logger's level and name for the rest (``-v``, ``--debug``)."""

    def format(self, record: logging.LogRecord) -> str:
        if record.levelno == logging.WARNING:
            return f"warning: {record.getMessage()}"
        return super().format(record)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _describe(error: BaseException) -> str:
    """One line for an exception: its own message for ttlqg, file and value errors, else with its type."""
    if isinstance(error, MemoryError):
        return "not enough memory for this input (" + (_one_line(str(error)) or "MemoryError") + ")"
    if isinstance(error, TtlqgError | OSError | ValueError):
        return _one_line(str(error)) or type(error).__name__
    return f"{type(error).__name__}: {_one_line(str(error))} (unexpected; --debug shows the traceback)"


def reports_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """The CLI's error boundary: any exception becomes one ``error:`` line on stderr and exit status 2.

    Click's own errors (usage, bad parameters) pass through to :class:`_OneLineErrors`,
    which prints them the same way. ``--debug`` prints the traceback first; the status is
    2 either way (an interrupt included: a command that did not finish failed).

    Parameters
    ----------
    command : callable
        A click command's function.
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
                traceback.print_exc()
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
        except click.exceptions.NoArgsIsHelpError as error:  # bare `ttlqg`: the usage in full, then status 2
            click.echo(error.ctx.get_help() if error.ctx is not None else error.format_message(), err=True)
            sys.exit(2)
        except click.ClickException as error:
            click.echo(f"error: {_one_line(error.format_message())}", err=True)
            sys.exit(2)
        except click.exceptions.Abort:
            click.echo("error: interrupted", err=True)
            sys.exit(2)
        sys.exit(result if isinstance(result, int) else 0)


@click.group(cls=_OneLineErrors)
@click.version_option(__version__, prog_name="ttlqg")
@click.option("--debug", is_flag=True, help="Show tracebacks and debug logging.")
@click.option("-v", "--verbose", is_flag=True, help="Log what the fits decide.")
def cli(debug: bool, verbose: bool) -> None:
    """Optimal (LQG) tip-tilt control: identification and replay of telemetry."""
    level = logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING
    _warned.clear()  # once per command (a test runs many in one process)
    root = logging.getLogger()
    before = list(root.handlers)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    for handler in root.handlers:  # basicConfig's own, where it made one (not a host's, as pytest's)
        if handler not in before:
            handler.setFormatter(_CliFormatter("%(levelname)s %(name)s: %(message)s"))
            handler.addFilter(_WarningOnce())
    # Library warnings (numpy's RuntimeWarnings on trial steps, astropy's header notes)
    # are for developers: logged with -v or --debug, not printed in a user's terminal.
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if debug else logging.INFO if verbose else logging.ERROR)


def main() -> None:
    """Entry point of the ``ttlqg`` command."""
    _exit_on_terminate()
    cli(prog_name="ttlqg")


def _exit_on_terminate() -> None:
    """SIGTERM ends the command as an interrupt does: the files being written are removed, not left half-made.

    The handler raises :class:`SystemExit` in the main thread, so every :func:`ttlqg.outputs.atomic_path`
    block on the way out removes its temporary; the status is 2 (the command did not finish).
    """
    import signal

    def terminate(signum: int, frame: Any) -> None:
        click.echo("error: terminated (SIGTERM); nothing half-written is left", err=True)
        sys.exit(2)

    with contextlib.suppress(ValueError, OSError):  # not the main thread: leave the signal as it is
        signal.signal(signal.SIGTERM, terminate)


def apply(options: list[Callable[..., Any]]) -> Callable[..., Any]:
    """Decorate a command with a list of options, in order.

    Parameters
    ----------
    options : list of callable
        Click option decorators, applied first to last.
    """

    def decorate(function: Callable[..., Any]) -> Callable[..., Any]:
        for option in reversed(options):
            function = option(function)
        return function

    return decorate


class OutputFile(click.Path):
    """A file the command writes: a path ending in ``/`` names a folder and is refused before click drops the slash."""

    name = "file"

    def __init__(self) -> None:
        super().__init__(path_type=Path)

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, str) and value.endswith(("/", os.sep)):
            self.fail(f"{value} ends in '/', which names a folder; give a file path", param, ctx)
        return super().convert(value, param, ctx)


OUTPUT_FILE = OutputFile()
"""The type of every file output option (``-o``, ``--result``, ``--plot``)."""


class RegistryChoice(click.Choice):
    """A choice among names a registry lists, read when the option is used or shown, not at import.

    ``ttlqg --help`` and argument errors must not import scipy (the controllers do): the
    names come from ``names()`` the first time click needs them. ``shown``, where given, is
    what a command's ``--help`` lists without reading the registry (importing the
    controllers took ``ttlqg run --help`` from 0.1 s to 0.8 s); a test holds it equal to
    the registry's names.
    """

    def __init__(self, names: Callable[[], tuple[str, ...]], shown: tuple[str, ...] | None = None) -> None:
        self._names = names
        self._shown = shown
        self._resolved: tuple[str, ...] | None = None
        super().__init__((), case_sensitive=True)

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str | None:
        if self._shown is None or self._resolved is not None:
            return super().get_metavar(param, ctx)
        return "[" + "|".join(self._shown) + "]"

    @property  # type: ignore[override]
    def choices(self) -> tuple[str, ...]:
        if self._resolved is None:
            self._resolved = tuple(self._names())
        return self._resolved

    @choices.setter
    def choices(self, value: Any) -> None:  # click's constructor sets it; the registry is the truth
        pass


BENCH_CONTROLLER_KINDS = ("openloop", "integrator", "lqg", "markov-lqg")
"""What ``ttlqg run --help`` lists for ``--controller``: :func:`bench_controller_kinds` (tested)."""


def bench_controller_kinds() -> tuple[str, ...]:
    """The kinds ``ttlqg run --controller`` offers (:func:`ttlqg.realtime.bench_run.bench_kinds`)."""
    from ..realtime.bench_run import bench_kinds

    return bench_kinds()


def count_or_auto(value: str, option: str) -> int | str:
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


telemetry_options = [
    click.option(
        "--fs", type=float, default=None, help="Sampling frequency in Hz (AOT files, pyRTC sessions carry their own)."
    ),
    click.option("--dataset", default=None, help="HDF5 dataset, FITS HDU, AOT loop, or pyRTC residual stream to read."),
    click.option(
        "--loop-delay",
        type=int,
        default=None,
        help="AOT or pyRTC closed loop: its delay in whole frames (default: the file's).",
    ),
    click.option("--drop-nonfinite", is_flag=True, help="Drop samples holding NaN/inf instead of failing."),
    click.option("--modes", default=None, help="pyRTC session: the modes to read, e.g. 0,1 (the default: tip, tilt)."),
    click.option(
        "--reconstructor",
        type=click.Path(path_type=Path),
        default=None,
        help="pyRTC session: its interaction-matrix file (default: the session config's loop.im_file).",
    ),
]


def model_options(n_vibrations: str = "10") -> list[Callable[..., Any]]:
    """The identification options; ``n_vibrations`` is the default of ``--n-vibrations``."""
    return [
        click.option(
            "--n-vibrations",
            default=n_vibrations,
            show_default=True,
            help="Most vibrations per axis (fewer where fewer peaks stand out of the spectrum), or 'auto' (BIC).",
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
        IDENTIFY_OPTION,
    ]


IDENTIFY_OPTION = click.option(
    "--identify-option",
    "identify_options",
    multiple=True,
    metavar="NAME=VALUE",
    help="Any other option of identify (an IdentifyOptions field), VALUE as JSON: holdout=0.3, band=[1,40], "
    "decouple=false, adequacy_delays=[1,3]; repeatable.",
)
"""``--identify-option``: every identification option reaches every command that identifies."""


def identification(
    n_vibrations: str, ar_order: str, refine: bool, identify_options: tuple[str, ...] = ()
) -> IdentifyOptions:
    """The identification options of :func:`model_options`, parsed.

    Parameters
    ----------
    n_vibrations, ar_order : str
        ``--n-vibrations`` and ``--ar-order``: a count or ``auto``.
    refine : bool
        ``--refine/--no-refine``.
    identify_options : tuple of str, optional
        Each ``--identify-option NAME=VALUE``; VALUE is JSON, or text where it is not.

    Returns
    -------
    IdentifyOptions

    Raises
    ------
    ParameterError
        A malformed or unknown option, or one that has a flag of its own (named).
    """
    import json

    from ..identification import IdentifyOptions

    fields = set(IdentifyOptions().kwargs())
    own = {"n_vibrations": "--n-vibrations", "ar_order": "--ar-order", "refine": "--refine/--no-refine"}
    values: dict[str, Any] = {}
    for given in identify_options:
        name, equals, text = given.partition("=")
        name = name.strip().replace("-", "_")
        if not equals or not name:
            raise ParameterError(f"--identify-option must be NAME=VALUE, got {given!r}")
        if name in own:
            raise ParameterError(f"--identify-option {name}: use {own[name]} for it")
        if name not in fields:
            raise ParameterError(f"--identify-option: unknown option {name!r}; known: {sorted(fields - set(own))}")
        try:
            values[name] = json.loads(text)
        except json.JSONDecodeError:
            values[name] = text  # a word (units=mas) needs no quotes
    try:
        return IdentifyOptions(
            n_vibrations=count_or_auto(n_vibrations, "--n-vibrations"),
            ar_order=count_or_auto(ar_order, "--ar-order"),
            refine=refine,
            **values,  # JSON lists become the tuples the options hold when they are made
        )
    except ParameterError as error:
        raise ParameterError(f"--identify-option: {error}") from error


def parse_modes(text: str | None) -> tuple[int, ...] | None:
    """``--modes 0,1`` as a tuple of mode indices (None when not given)."""
    if text is None:
        return None
    try:
        modes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise ParameterError(f"--modes must be comma-separated mode indices, e.g. 0,1; got {text!r}") from None
    if any(mode < 0 for mode in modes):
        raise ParameterError(f"--modes must be indices >= 0, got {text!r}")
    return modes


def read_with_rate(
    file: Path,
    fs: float | None,
    dataset: str | None,
    drop_nonfinite: bool,
    loop_delay: int | None,
    modes: str | None = None,
    reconstructor: Path | None = None,
) -> tuple[np.ndarray, float]:
    """The series of FILE and its rate: ``--fs``, or the file's own (AOT, pyRTC), never two that disagree."""
    from ..telemetry.readers import read_telemetry_and_rate, resolve_rate

    data, own = read_telemetry_and_rate(file, dataset=dataset, drop_nonfinite=drop_nonfinite, loop_delay=loop_delay,
                                        modes=parse_modes(modes), reconstructor=reconstructor)  # fmt: skip
    return data, resolve_rate(file.name, fs, own, option="--fs")
