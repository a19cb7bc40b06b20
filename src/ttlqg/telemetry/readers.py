"""Telemetry files in: ``.npy``, ``.csv``/``.txt``, FITS and HDF5, as ``(n_samples, n_axes)``.

Every reader returns native-endian float64 with time along axis 0. A two-row array
``(2, N)`` (or any ``(k, N)`` with ``k <= 8 < N``) is taken as axes-by-time and
transposed, with a logged note. Anything that is not a finite numeric series of at
least ``min_samples`` samples raises a typed error that says what was found; non-finite
samples are never interpolated: ``drop_nonfinite=True`` removes those rows, with a
warning (this joins the samples around each gap, so use it only for sparse glitches).
:func:`pseudo_open_loop_from_files` rebuilds the open loop from residual and command files
(or one AOT file). A pyRTC telemetry session (its folder or its ``session.json``) is read by
:mod:`ttlqg.telemetry.pyrtc_session`: its modes' pseudo-open loop, at its own rate.
"""

from __future__ import annotations

import contextlib
import logging
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from .._memory import available_memory
from ..errors import MissingFileError, NonFiniteError, ParameterError, ShapeError, TelemetryFormatError
from .aot import is_aot_file, read_aot
from .checks import MIN_SAMPLES
from .pol import pseudo_open_loop
from .pyrtc_session import is_pyrtc_session, read_pyrtc_session

__all__ = [
    "read_telemetry",
    "read_telemetry_and_rate",
    "pseudo_open_loop_from_files",
    "resolve_rate",
    "TEXT_SUFFIXES",
    "FITS_SUFFIXES",
    "HDF5_SUFFIXES",
    "DEFAULT_MIN_SAMPLES",
]

logger = logging.getLogger(__name__)

TEXT_SUFFIXES = (".csv", ".txt", ".dat", ".tsv")
FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz")
HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf")
DEFAULT_MIN_SAMPLES = MIN_SAMPLES
_MAX_AXES = 8


def read_telemetry(
    path: str | Path,
    *,
    dataset: str | None = None,
    drop_nonfinite: bool = False,
    min_samples: int = DEFAULT_MIN_SAMPLES,
) -> NDArray:
    """Read a tip/tilt (or any few-axis) time series from a file.

    Parameters
    ----------
    path : str or Path
        ``.npy``, ``.csv``/``.txt``/``.dat``/``.tsv`` (comma or whitespace separated,
        optional header lines and ``#`` comments), FITS (image, or the numeric columns
        of a binary table) or HDF5.
    dataset : str, optional
        HDF5: the dataset's path (needed when the file holds more than one). FITS: the
        HDU name or index (default: the first HDU with data).
    drop_nonfinite : bool, optional
        Remove rows holding NaN or infinity instead of raising. Default False.
    min_samples : int, optional
        Fewest samples accepted. Default 256.

    Returns
    -------
    ndarray, shape (n_samples, n_axes)
        float64, native byte order.

    Raises
    ------
    MissingFileError
        If ``path`` does not exist.
    TelemetryFormatError
        Unknown suffix, no numeric data, missing or ambiguous dataset.
    ShapeError
        Wrong rank or fewer than ``min_samples`` samples.
    NonFiniteError
        Non-finite samples (with their count and first positions) unless dropped.
    """
    return read_telemetry_and_rate(path, dataset=dataset, drop_nonfinite=drop_nonfinite, min_samples=min_samples)[0]


def read_telemetry_and_rate(
    path: str | Path,
    *,
    dataset: str | None = None,
    drop_nonfinite: bool = False,
    min_samples: int = DEFAULT_MIN_SAMPLES,
    loop_delay: int | None = None,
    modes: tuple[int, ...] | None = None,
    reconstructor: str | Path | None = None,
) -> tuple[NDArray, float | None]:
    """:func:`read_telemetry`, with the sampling frequency where the file states it.

    AO Telemetry (AOT) files carry their frame rate (:mod:`ttlqg.telemetry.aot`): for
    them ``dataset`` names the loop, ``loop_delay`` overrides the loop's delay (whole
    frames) and a closed loop comes back as its pseudo-open-loop series. So do pyRTC
    telemetry sessions (:func:`ttlqg.telemetry.pyrtc_session.read_pyrtc_session`): for them
    ``dataset`` names the residual stream, ``loop_delay`` the loop's delay, ``modes`` the
    modes (default tip and tilt, 0 and 1) and ``reconstructor`` the interaction matrix
    that turns slopes into modes. For every other format the rate is None.

    Parameters
    ----------
    path : str or Path
        Any file :func:`read_telemetry` reads.
    dataset : str, optional
        HDF5 dataset, FITS HDU, or AOT loop name.
    drop_nonfinite : bool, optional
        Remove rows holding NaN or infinity instead of raising. Default False.
    min_samples : int, optional
        Fewest samples accepted. Default 256.
    loop_delay : int, optional
        AOT or pyRTC closed loop: its delay in whole frames, instead of the file's.
    modes : tuple of int, optional
        pyRTC session: the modes to read. Default ``(0, 1)``.
    reconstructor : str or Path, optional
        pyRTC session: interaction (or control) matrix file. Default: the session
        config's ``loop.im_file``.

    Returns
    -------
    data : ndarray, shape (n_samples, n_axes)
        float64, native byte order.
    fs : float or None
        Hz, where the file states it.
    """
    path = Path(path)
    try:
        path.stat()
    except FileNotFoundError:
        raise MissingFileError(f"telemetry file not found: {path}") from None
    except OSError as error:  # a symlink loop, a permission: say which, not "not found"
        raise TelemetryFormatError(f"{path}: cannot be opened ({error.strerror or error})") from error
    if is_pyrtc_session(path):
        session = read_pyrtc_session(path, modes=modes, delay=loop_delay, reconstructor=reconstructor,
                                     residual_stream=dataset)  # fmt: skip
        label = path.name if path.is_dir() else path.parent.name
        return _as_series(session.open_loop, label, drop_nonfinite=drop_nonfinite, min_samples=min_samples), session.fs
    for option, value in (("modes", modes), ("reconstructor", reconstructor)):
        if value is not None:  # refused, never ignored
            raise ParameterError(f"{option} is a pyRTC session's option; {path.name} is not a pyRTC session")
    if path.is_dir():
        raise TelemetryFormatError(f"{path} is a folder, not a telemetry file (nor a pyRTC session: no session.json)")
    name = path.name.lower()
    # An option that the file's format has no use for is refused, never ignored.
    if dataset is not None and not name.endswith((*FITS_SUFFIXES, *HDF5_SUFFIXES)):
        raise ParameterError(
            f"dataset={dataset!r} names an HDF5 dataset, a FITS HDU or an AOT loop; {path.name} has none"
        )
    if loop_delay is not None and not (name.endswith(FITS_SUFFIXES) and is_aot_file(path)):
        raise ParameterError(f"loop_delay is an AOT file's or a pyRTC session's option; {path.name} is neither")
    if name.endswith(".npy"):
        raw = _read_npy(path)
    elif name.endswith(TEXT_SUFFIXES):
        raw = _read_text(path)
    elif name.endswith(FITS_SUFFIXES):
        if is_aot_file(path):
            aot = read_aot(path, loop=dataset, delay=loop_delay)
            logger.info("%s: AOT loop %r at %g Hz%s", path.name, aot.loop, aot.fs,
                        f", pseudo-open-loop with delay {aot.delay}" if aot.closed else "")  # fmt: skip
            series = _as_series(aot.open_loop, path.name, drop_nonfinite=drop_nonfinite, min_samples=min_samples)
            return series, aot.fs
        raw = _read_fits(path, dataset)
    elif name.endswith(HDF5_SUFFIXES):
        raw = _read_hdf5(path, dataset)
    else:
        known = (".npy", *TEXT_SUFFIXES, *FITS_SUFFIXES, *HDF5_SUFFIXES)
        raise TelemetryFormatError(f"{path.name}: unknown file type; expected one of {', '.join(known)}")
    return _as_series(raw, path.name, drop_nonfinite=drop_nonfinite, min_samples=min_samples), None


def pseudo_open_loop_from_files(
    residuals: str | Path, commands: str | Path | None = None, delay: int | None = None, *, commands_add: bool = False
) -> NDArray:
    """The pseudo-open loop of telemetry files: residuals and commands, or one AO Telemetry file.

    Parameters
    ----------
    residuals : path
        Closed-loop residuals (any format :func:`ttlqg.read_telemetry` reads), or an AOT
        FITS file, which holds both series, its loop's delay and its sign convention.
    commands : path, optional
        The applied commands (not with an AOT file).
    delay : int, optional
        Loop delay in frames (required without AOT; with AOT, default the file's).
    commands_add : bool, optional
        The commands add to the residual (ttlqg's runs); default they subtract (AO
        telemetry). Not with an AOT file, which says which.

    Returns
    -------
    ndarray, shape (n_samples, n_axes)

    Raises
    ------
    ParameterError
        Commands or their sign given with an AOT file, or missing without one.
    """
    if delay is not None:
        check.frame_count(delay, "delay", minimum=1)
    residuals = Path(residuals)
    if residuals.name.lower().endswith(FITS_SUFFIXES) and is_aot_file(residuals):
        if commands is not None or commands_add:
            raise ParameterError(
                f"{residuals.name} is an AOT file: it holds its commands and their sign; give no commands"
            )
        series, _ = read_telemetry_and_rate(residuals, loop_delay=delay)
        return series
    if commands is None or delay is None:
        raise ParameterError("commands and delay are required unless the residuals file is an AOT file")
    return pseudo_open_loop(read_telemetry(residuals), read_telemetry(commands), delay, commands_add=commands_add)


def _as_series(raw: np.ndarray, label: str, *, drop_nonfinite: bool, min_samples: int) -> NDArray:
    if raw.dtype.kind not in "biuf":
        raise TelemetryFormatError(f"{label}: no numeric data (dtype {raw.dtype})")
    data = np.asarray(raw, dtype=np.float64)  # promotes float32/int, converts big-endian to native
    if data.ndim == 1:
        data = data[:, None]
    elif data.ndim == 2:
        rows, columns = data.shape
        if rows <= _MAX_AXES < columns:
            logger.info("%s: shape %s read as %d axes by %d samples; transposed", label, data.shape, rows, columns)
            data = data.T
    else:
        raise ShapeError(f"{label}: expected shape (N,), (N, 2) or (2, N), got {data.ndim}-D shape {data.shape}")
    data = np.ascontiguousarray(data)
    if data.shape[1] > _MAX_AXES:
        raise ShapeError(
            f"{label}: expected at most {_MAX_AXES} axes (columns), got shape {data.shape}; "
            "is this an image rather than a time series?"
        )
    bad_rows = ~np.all(np.isfinite(data), axis=1)
    if bad_rows.any():
        where = np.flatnonzero(bad_rows)
        count = int((~np.isfinite(data)).sum())
        if not drop_nonfinite:
            raise NonFiniteError(
                f"{label}: {count} non-finite value(s) in {where.size} sample(s), first at sample(s) "
                f"{where[:5].tolist()}; use drop_nonfinite (--drop-nonfinite) to remove those samples"
            )
        logger.warning(
            "%s: dropped %d sample(s) holding non-finite values (first at %s)", label, where.size, where[:5].tolist()
        )
        data = data[~bad_rows]
    if data.shape[0] < min_samples:
        raise ShapeError(f"{label}: need at least {min_samples} samples, got {data.shape[0]}")
    return data


def resolve_rate(name: str, given: float | None, own: float | None, *, option: str = "fs") -> float:
    """The sampling frequency of a series: the one given, or the file's own (AOT), never two that disagree.

    Parameters
    ----------
    name : str
        The file's name, for messages.
    given : float or None
        The rate the user gave (Hz).
    own : float or None
        The rate the file states (:func:`read_telemetry_and_rate`), None for most formats.
    option : str, optional
        How the user gives it (``"--fs"`` in the CLI), for messages.

    Returns
    -------
    float
        Hz.
    """
    if own is None and given is None:
        raise ParameterError(f"{option} is required for {name}: only AOT files carry their sampling frequency")
    if own is not None and given is not None and abs(given / own - 1.0) > 1e-6:
        raise ParameterError(f"{option} {given:g} Hz disagrees with {name}'s own frame rate {own:g} Hz")
    return float(own if given is None else given)


def check_declared_size(label: str, shape: tuple[int, ...], itemsize: int, *, stored: int | None = None) -> None:
    """Refuse a file whose header claims more data than the file holds or than memory can take.

    The checks run on the header alone, before any array is allocated: a corrupt or
    hostile header then gives a clear error instead of a ``MemoryError`` (or a machine
    swapping for minutes). Reading needs the array and its float64 copy.
    """
    elements = 1
    for size in shape:
        elements *= int(size)
    declared = elements * int(itemsize)
    if stored is not None and declared > stored:
        raise TelemetryFormatError(
            f"{label}: header declares shape {tuple(shape)} ({declared:,} bytes) but the file holds only "
            f"{stored:,} bytes of data: truncated or corrupt"
        )
    needed = declared + elements * 8
    free = available_memory()
    if needed > free:
        raise TelemetryFormatError(
            f"{label}: header declares shape {tuple(shape)}, which needs {needed / 2**30:.3g} GiB to read; "
            f"{free / 2**30:.3g} GiB are available"
        )


def _read_npy(path: Path) -> np.ndarray:
    try:
        with open(path, "rb") as handle:
            version = np.lib.format.read_magic(handle)
            header = (
                np.lib.format.read_array_header_1_0(handle)
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0(handle)
            )
            offset = handle.tell()
        shape, _, dtype = header
        if dtype.hasobject:
            raise TelemetryFormatError(f"{path.name}: holds Python objects (dtype {dtype}), not numbers; refused")
        check_declared_size(path.name, shape, dtype.itemsize, stored=path.stat().st_size - offset)
        return np.load(path, allow_pickle=False)
    except TelemetryFormatError:
        raise
    except (ValueError, EOFError) as error:  # EOFError: an empty or cut-short file
        raise TelemetryFormatError(f"{path.name}: not a numeric .npy array ({error or 'empty file'})") from error


def _read_text(path: Path) -> np.ndarray:
    check_declared_size(path.name, (path.stat().st_size,), 8)  # at most one number per byte
    # utf-8-sig: a byte-order mark (spreadsheets write one) is not part of the first sample.
    lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    decimal_comma = _uses_decimal_comma(lines)
    if decimal_comma:
        logger.info("%s: decimal commas, fields between ';' or white space: read as such", path.name)
    rows: list[list[float]] = []
    header = 0
    for number, line in enumerate(lines, start=1):
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        if decimal_comma:
            stripped = stripped.replace(",", ".")
        fields = [field for field in stripped.replace(",", " ").replace(";", " ").split() if field]
        try:
            values = [float(field) for field in fields]
        except ValueError:
            if rows:
                raise TelemetryFormatError(
                    f"{path.name}: line {number} is not numeric: {line.strip()[:60]!r}"
                ) from None
            header += 1
            if header > 20:
                break
            continue
        if rows and len(values) != len(rows[0]):
            raise TelemetryFormatError(
                f"{path.name}: line {number} has {len(values)} column(s), earlier lines {len(rows[0])}"
            )
        rows.append(values)
    if not rows:
        raise TelemetryFormatError(f"{path.name}: no numeric data found")
    return np.array(rows, dtype=float)


_DECIMAL_COMMA = re.compile(r"^[\s;]*[-+]?\d+,\d+([eE][-+]?\d+)?([\s;]+[-+]?\d+(,\d+)?([eE][-+]?\d+)?)*[\s;]*$")


_FIELD_SEPARATOR = re.compile(r"\d[\s;]+[-+]?\d")
"""Two fields separated by ';' or white space."""

_INTEGER_PAIRS = re.compile(r"^[-+]?\d+,\d+(,[-+]?\d+,\d+)*$")
"""An even number of integers, comma-separated, nothing else: ambiguous with decimal commas."""


def _uses_decimal_comma(lines: list[str]) -> bool:
    """Whether a text file writes decimals with a comma (``-0,0135;0,0009``), as many locales do.

    Only a file whose data lines separate fields with ``;`` or white space (a tab) and
    hold commas only between digits qualifies; a file mixing such lines with ``.``
    decimals, or one whose every line is an even number of comma-separated integers
    (``-64,7923,-9,5137``: two decimal-comma numbers or four integers), is refused as
    ambiguous.
    """
    data = [line.split("#", 1)[0].strip() for line in lines]
    data = [line for line in data if line and (line[0].isdigit() or line[0] in "+-.;")]
    if not data:
        return False
    head = data[:200]
    # Fields between ';' or white space (a tab, spaces) holding commas between digits: decimal commas.
    separated = [line for line in head if _FIELD_SEPARATOR.search(line)]
    comma = [line for line in separated if "," in line and _DECIMAL_COMMA.match(line)]
    if comma:
        if any("." in line for line in data):
            raise TelemetryFormatError(
                "fields with both decimal commas and points: cannot tell which is the decimal mark"
            )
        return True
    if all(_INTEGER_PAIRS.match(line) for line in head):
        raise TelemetryFormatError(
            f"every line is an even number of integers between commas ({head[0][:40]!r}): decimal commas with "
            "',' between fields cannot be told from integer columns; write ';' (or a tab) between fields, or "
            "decimal points (12.0)"
        )
    return False


def _read_fits(path: Path, hdu: str | None) -> np.ndarray:
    from astropy.io import fits
    from astropy.utils.exceptions import AstropyWarning

    with _unreadable_as(path, "FITS"):
        with warnings.catch_warnings():
            # astropy's notes on odd headers (a truncated file, non-standard keywords) would be
            # printed, at opening or when the HDUs are listed (astropy reads them lazily); what
            # matters is checked below and raised with the file's name.
            warnings.simplefilter("ignore", AstropyWarning)
            hdus = fits.open(path, memmap=False)
            with hdus:
                return _fits_data(path, hdus, hdu)


def _fits_data(path: Path, hdus: Any, hdu: str | None) -> np.ndarray:
    """The telemetry array of an open FITS file: the HDU named, or the one HDU that holds data."""
    from astropy.io import fits

    if hdu is not None:
        key: str | int = int(hdu) if hdu.isdigit() else hdu
        try:
            chosen = hdus[key]
        except (KeyError, IndexError) as error:
            names = [h.name or str(i) for i, h in enumerate(hdus)]
            raise TelemetryFormatError(f"{path.name}: no HDU {hdu!r}; HDUs are {names}") from error
    else:
        holding = [(i, h) for i, h in enumerate(hdus) if _fits_declared(h)[0]]
        if not holding:
            raise TelemetryFormatError(f"{path.name}: no HDU holds data")
        if len(holding) > 1:  # which one is the telemetry is the user's to say, not the first's
            names = [h.name or str(i) for i, h in holding]
            raise TelemetryFormatError(
                f"{path.name}: {len(holding)} HDUs hold data ({names}); name one with dataset= (--dataset)"
            )
        chosen = holding[0][1]
    shape, itemsize = _fits_declared(chosen)
    # From the header alone, before astropy allocates the data.
    check_declared_size(path.name, shape, itemsize, stored=path.stat().st_size)
    if isinstance(chosen, fits.BinTableHDU | fits.TableHDU):
        table = chosen.data
        numeric = [
            n
            for n in table.columns.names
            if np.asarray(table[n]).dtype.kind in "biuf" and np.ndim(table[n]) == 1
        ]
        if not numeric:
            raise TelemetryFormatError(f"{path.name}: table HDU {chosen.name!r} has no numeric column")
        return np.column_stack([np.asarray(table[n], dtype=float) for n in numeric])
    return np.array(chosen.data)


@contextlib.contextmanager
def _unreadable_as(path: Path, kind: str) -> Iterator[None]:
    """Any failure of a format library inside the block as a TelemetryFormatError naming the file.

    The libraries fail in their own ways on a corrupt header (astropy: a TypeError for a
    non-integer NAXIS); every one of them is a file that cannot be read.
    """
    try:
        yield
    except TelemetryFormatError:
        raise
    except (OSError, TypeError, ValueError, KeyError, IndexError, AttributeError, RuntimeError) as error:
        raise TelemetryFormatError(
            f"{path.name}: not a readable {kind} file ({type(error).__name__}: {error})"
        ) from error


def _fits_declared(hdu: Any) -> tuple[tuple[int, ...], int]:
    """The data shape (NAXISn, last first) and bytes per element a FITS header declares; () if none."""
    header = hdu.header
    try:
        naxis = int(header.get("NAXIS", 0))
        shape = tuple(int(float(header.get(f"NAXIS{i}", 0))) for i in range(naxis, 0, -1))
        itemsize = max(abs(int(header.get("BITPIX", 8))) // 8, 1)
    except (TypeError, ValueError) as error:
        raise TelemetryFormatError(f"HDU {hdu.name!r}: malformed NAXIS/BITPIX keywords ({error})") from error
    if not shape or min(shape) <= 0:
        return (), itemsize
    return shape, itemsize


def _read_hdf5(path: Path, dataset: str | None) -> np.ndarray:
    import h5py

    with _unreadable_as(path, "HDF5"), h5py.File(path, "r") as handle:
        names: list[str] = []
        handle.visititems(lambda name, item: names.append(name) if isinstance(item, h5py.Dataset) else None)
        if dataset is None:
            if len(names) != 1:
                raise TelemetryFormatError(
                    f"{path.name}: holds {len(names)} datasets {names[:10]}; name one with dataset= (--dataset)"
                )
            dataset = names[0]
        if dataset not in handle or not isinstance(handle[dataset], h5py.Dataset):
            raise TelemetryFormatError(f"{path.name}: no dataset {dataset!r}; datasets are {names[:10]}")
        item = handle[dataset]
        check_declared_size(f"{path.name}:{dataset}", item.shape, item.dtype.itemsize)
        return np.array(item)
