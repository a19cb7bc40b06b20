"""Writing files so that nothing is lost: atomic replacement, and never over an input.

Every file ttlqg writes goes through :func:`atomic_path`: the content is written to a
temporary file in the destination's own folder (same file system, so the final
:func:`os.replace` is atomic), flushed to disk, and only then renamed over the
destination. A write that fails part-way (a full disk, a file-size limit, an
interrupt) leaves the previous file as it was and no temporary behind; a reader sees
either the old file or the new one, never a partial one. Only a process killed outright
(SIGKILL, a power cut) can leave its temporary behind: a hidden name,
``.<name>.<8 characters>.tmp<suffix>``, that no reader takes for the destination;
:func:`remove_orphaned_temporaries` clears them from a folder that a writer resumes.

:func:`check_outputs` refuses, before any work is done, an output that is one of the
command's inputs (compared by resolved path and by device and inode, so a hard link or
a symlink to an input is caught too), and an output whose folder does not exist.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from .errors import ParameterError

__all__ = [
    "atomic_path",
    "remove_orphaned_temporaries",
    "write_text",
    "write_series",
    "save_figure",
    "check_outputs",
    "check_figure_path",
    "same_file",
]

SERIES_SUFFIXES = (".npy", ".csv", ".txt")
"""The formats :func:`write_series` writes."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, create: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces it when the block succeeds.

    The temporary name keeps ``path``'s suffix, so writers that choose a format from
    the extension (matplotlib, astropy) still do. On an exception the temporary file is
    removed and ``path`` is untouched.

    Parameters
    ----------
    path : str or path-like
        The destination.
    create : bool, optional
        Create the temporary file, empty (default); False yields a free name instead,
        for writers that refuse to write over an existing file (astropy's FITS).

    Yields
    ------
    pathlib.Path
        Where to write the content.
    """
    destination = Path(path)
    folder = destination.parent if str(destination.parent) else Path(".")
    handle, name = tempfile.mkstemp(prefix=f".{destination.name}.", suffix=f".tmp{destination.suffix}", dir=folder)
    os.close(handle)
    temporary = Path(name)
    if not create:
        temporary.unlink()
    try:
        yield temporary
        with open(temporary, "rb+") as written:  # the content on disk before the rename makes it visible
            os.fsync(written.fileno())
        if destination.exists():
            with contextlib.suppress(OSError):  # keep the destination's permissions, as an in-place write would
                os.chmod(temporary, destination.stat().st_mode & 0o7777)
        else:  # mkstemp makes it private (0600); a new output gets the mode open() would give it
            os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, destination)
    except BaseException:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise


_TEMPORARY_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp(\.[^.]*)?$")
""":func:`atomic_path`'s temporary names: ``tempfile.mkstemp``'s eight characters between the prefix and suffix."""


def remove_orphaned_temporaries(folder: str | os.PathLike[str], *, older_than_s: float = 60.0) -> list[Path]:
    """Remove the temporaries that writers killed mid-write left in ``folder``.

    Parameters
    ----------
    folder : str or path-like
        The folder (not searched recursively); a missing folder holds none.
    older_than_s : float, optional
        Only temporaries last modified at least this long ago (s, default 60) are
        removed, so that a writer still at work beside this one keeps its file: a
        temporary lives for the milliseconds to seconds one write takes.

    Returns
    -------
    list of pathlib.Path
        The files removed.
    """
    if not older_than_s >= 0:
        raise ParameterError(f"older_than_s must be >= 0 seconds, got {older_than_s!r}")
    directory = Path(folder)
    if not directory.is_dir():
        return []
    cutoff = time.time() - older_than_s
    removed = []
    for entry in directory.iterdir():
        if not _TEMPORARY_NAME.match(entry.name):
            continue
        with contextlib.suppress(OSError):  # gone already, or not ours to remove
            if entry.is_file() and entry.stat().st_mtime <= cutoff:
                entry.unlink()
                removed.append(entry)
    return removed


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_path`).

    Parameters
    ----------
    path : str or PathLike
        The file.
    text : str
        Its content.
    """
    with atomic_path(path) as temporary:
        temporary.write_text(text, encoding="utf-8")


def write_series(path: str | os.PathLike[str], series: Any, *, header: str = "") -> None:
    """Write a series atomically: ``.npy`` (binary), ``.csv`` or ``.txt`` (comma-separated, full precision).

    Parameters
    ----------
    path : str or PathLike
        The file: ``.npy``, ``.csv`` or ``.txt``.
    series : array_like
        The series, ``(n_samples, n_axes)``.
    header : str, optional
        A first comment line of a text file.

    Raises
    ------
    ParameterError
        Another suffix.
    """
    import numpy as np

    destination = Path(path)
    suffix = destination.suffix.lower()
    if suffix not in SERIES_SUFFIXES:
        raise ParameterError(f"output must end in .npy, .csv or .txt, got {destination.name!r}")
    with atomic_path(destination) as temporary:
        if suffix == ".npy":
            with open(temporary, "wb") as handle:  # a file object: np.save adds no ".npy" of its own
                np.save(handle, series)
        else:
            np.savetxt(temporary, series, delimiter=",", header=header, fmt="%.17g")


def save_figure(figure: Any, path: str | os.PathLike[str], **options: Any) -> None:
    """``figure.savefig(path, **options)`` atomically (the format from ``path``'s suffix, PNG if none).

    Parameters
    ----------
    figure : matplotlib.figure.Figure
        The figure.
    path : str or PathLike
        The file.
    **options
        Passed to ``figure.savefig`` (``dpi``).
    """
    destination = Path(path)
    options.setdefault("format", destination.suffix[1:].lower() or "png")
    with atomic_path(destination) as temporary:
        figure.savefig(temporary, **options)


def check_figure_path(option: str, path: str | os.PathLike[str] | None) -> None:
    """Refuse, before any work, a figure path whose suffix matplotlib cannot write (PNG when it has none).

    Parameters
    ----------
    option : str
        The option's name, for the message (``--plot``).
    path : str or PathLike or None
        The figure's path (None: nothing to check).
    """
    if path is None:
        return
    suffix = Path(path).suffix[1:].lower()
    if not suffix:
        return
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    if suffix not in formats:
        raise ParameterError(f"{option} {path}: figures are written as {', '.join(sorted(formats))}, not {suffix!r}")


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Whether two paths name one file: the same resolved path, or the same device and inode.

    Parameters
    ----------
    a, b : str or PathLike
        The two paths.
    """
    first, second = Path(a), Path(b)
    try:
        if first.resolve() == second.resolve():
            return True
    except (OSError, RuntimeError):  # a symlink loop resolves to nothing we could write over
        return False
    try:
        return os.path.samefile(first, second)
    except OSError:  # one of them does not exist yet: not the same file
        return False


def check_outputs(
    outputs: Mapping[str, str | os.PathLike[str] | None], inputs: Mapping[str, str | os.PathLike[str] | None]
) -> None:
    """Refuse outputs that would overwrite an input, that collide, or whose folder is missing.

    Parameters
    ----------
    outputs : mapping of str to path or None
        Option name (for the message, e.g. ``"--output"``) to the path it writes; None
        entries are skipped.
    inputs : mapping of str to path or None
        Option or argument name to a file the command reads.

    Raises
    ------
    ParameterError
        Naming the output option, the path and the input it would overwrite.
    """
    given = [(name, Path(path)) for name, path in outputs.items() if path is not None]
    for name, path in given:
        for source, input_path in inputs.items():
            if input_path is not None and same_file(path, input_path):
                raise ParameterError(
                    f"{name} {path} is the input {source} ({input_path}): ttlqg never writes over its inputs; "
                    "choose another output path"
                )
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise ParameterError(f"{name} {path}: folder {folder} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ParameterError(f"{name} {path}: folder {folder} is not writable")
        if path.is_dir():
            raise ParameterError(f"{name} {path} is a folder; give a file path")
    for index, (name, path) in enumerate(given):
        for other, other_path in given[index + 1 :]:
            if same_file(path, other_path):  # resolved paths first, so outputs yet to be written count too
                raise ParameterError(f"{name} and {other} are the same file ({path}); give each its own path")


def _umask() -> int:
    """The process's umask, read without changing it (Linux), else by setting and restoring it."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # not thread-safe for that instant: only where /proc is missing
    os.umask(mask)
    return mask
