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
a symlink to an input is caught too), an output whose folder does not exist, and, for
a command that writes into a folder, every fixed name it will write there.

**Only regular files are replaced.** An output that exists and is not a regular file (a
device such as ``/dev/null``, a FIFO, a socket) is refused, by :func:`check_outputs`
before any work and by :func:`atomic_path` in any case: the rename would put a regular
file in its place. A path ending in ``/`` names a folder and is refused as a file output.
A write that fails raises :class:`~ttlqg.errors.OutputError` naming the file.
HDF5 files are built in memory and written as bytes (:func:`hdf5_output`): a write cut
short by a file-size limit is then an ordinary failed write, where the HDF5 library
writing to disk itself would be left in a broken state (tracebacks, then a crash).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from .errors import OutputError, ParameterError

__all__ = [
    "atomic_path",
    "hdf5_output",
    "check_destination",
    "remove_orphaned_temporaries",
    "write_text",
    "write_series",
    "save_figure",
    "check_outputs",
    "check_folder",
    "check_figure_path",
    "same_file",
    "output_folder",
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
    check_destination("path", destination)
    folder = destination.parent if str(destination.parent) else Path(".")
    # A writer of this same file killed outright (SIGKILL) left its temporary: clear it now.
    remove_orphaned_temporaries(folder, name=destination.name)
    try:
        handle, name = tempfile.mkstemp(prefix=f".{destination.name}.", suffix=f".tmp{destination.suffix}", dir=folder)
    except OSError as error:
        raise OutputError(f"{destination}: cannot be written ({error.strerror or error})") from error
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
    except OSError as error:
        with contextlib.suppress(OSError):
            temporary.unlink()
        if isinstance(error, OutputError):
            raise
        reason = error.strerror or str(error)
        raise OutputError(f"{destination}: could not be written ({reason}); it is unchanged") from error
    except BaseException:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise


@contextlib.contextmanager
def hdf5_output(path: str | os.PathLike[str]) -> Iterator[Any]:
    """An HDF5 file built in memory, written to ``path`` atomically when the block succeeds.

    Parameters
    ----------
    path : str or path-like
        The destination.

    Yields
    ------
    h5py.File
        The file to fill (in memory: the disk is written once, as bytes, by :func:`atomic_path`).
    """
    import io

    import h5py

    check_destination("path", Path(path))
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as handle:
        yield handle
    with atomic_path(path) as temporary:
        temporary.write_bytes(buffer.getbuffer())


def check_destination(option: str, path: str | os.PathLike[str]) -> None:
    """Refuse a file output that names a folder, or that exists and is not a regular file.

    Parameters
    ----------
    option : str
        The option or argument that gave the path, for the message.
    path : str or path-like
        The output.

    Raises
    ------
    ParameterError
        ``path`` ends in a separator, is a folder, or is a device, FIFO or socket.
    """
    text = os.fspath(path)
    if text.endswith((os.sep, "/")):
        raise ParameterError(f"{option} {text} ends in '/', which names a folder; give a file path")
    destination = Path(text)
    if destination.is_dir():
        raise ParameterError(f"{option} {destination} is a folder; give a file path")
    if destination.exists() and not destination.is_file():
        raise ParameterError(
            f"{option} {destination} is {_kind(destination)}, not a regular file: ttlqg replaces regular files "
            "only (writing would put a regular file in its place); give a file path"
        )


def _kind(path: Path) -> str:
    """What a path that is not a regular file is, in words."""
    import stat

    mode = path.stat().st_mode
    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "not a regular file"


_TEMPORARY_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp(\.[^.]*)?$")
""":func:`atomic_path`'s temporary names: ``tempfile.mkstemp``'s eight characters between the prefix and suffix."""


def remove_orphaned_temporaries(
    folder: str | os.PathLike[str], *, older_than_s: float = 60.0, name: str | None = None
) -> list[Path]:
    """Remove the temporaries that writers killed mid-write left in ``folder``.

    Parameters
    ----------
    folder : str or path-like
        The folder (not searched recursively); a missing folder holds none.
    name : str, optional
        Only the temporaries of the file of this name (:func:`atomic_path` clears its
        destination's before it writes).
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
        if not _TEMPORARY_NAME.match(entry.name) or (name is not None and not entry.name.startswith(f".{name}.")):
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
    outputs: Mapping[str, str | os.PathLike[str] | None],
    inputs: Mapping[str, str | os.PathLike[str] | Iterable[str | os.PathLike[str]] | None],
    *,
    folders: Mapping[str, tuple[str | os.PathLike[str] | None, Iterable[str]]] | None = None,
) -> None:
    """Refuse, before any work, outputs that would overwrite an input, collide, or cannot be written.

    Parameters
    ----------
    outputs : mapping of str to path or None
        Option name (for the message, e.g. ``"--output"``) to the file it writes; None
        entries are skipped.
    inputs : mapping of str to path, paths or None
        Option or argument name to the file (or files) the command reads.
    folders : mapping of str to (path or None, iterable of str), optional
        Option name to an output folder (created if missing) and the names the command
        writes in it: each is an output too. A name ending in ``/`` is a subfolder the
        command owns: no input may lie inside it.

    Raises
    ------
    ParameterError
        Naming the output option, the path and the input it would overwrite, or why it
        cannot be written (a folder, a device or FIFO, a missing or read-only folder).
    """
    sources = []
    for source, given in inputs.items():
        if given is None:
            continue
        paths = [given] if isinstance(given, str | os.PathLike) else list(given)
        sources += [(source, Path(path)) for path in paths]
    files = [(name, Path(path), False) for name, path in outputs.items() if path is not None]
    owned = []
    for option, (folder, names) in (folders or {}).items():
        if folder is None:
            continue
        folder = Path(folder)
        check_folder(option, folder)
        for entry in names:
            if entry.endswith("/"):
                owned.append((f"{option} {folder}", folder / entry.rstrip("/")))
            else:
                files.append((f"{option} {folder} (its {entry})", folder / entry, True))
    for name, path, inside in files:
        for source, input_path in sources:
            if same_file(path, input_path):
                raise ParameterError(
                    f"{name} {'' if inside else str(path) + ' '}is the input {source} ({input_path}): ttlqg never "
                    "writes over its inputs; choose another output " + ("folder" if inside else "path")
                )
        check_destination(name, path)
        if not inside:
            check_folder(name, path.parent if str(path.parent) else Path("."), create=False)
    for name, subfolder in owned:
        for source, input_path in sources:
            inside = False
            with contextlib.suppress(OSError, RuntimeError, ValueError):  # a path that resolves to nothing
                inside = input_path.resolve().is_relative_to(subfolder.resolve())
            if inside:
                raise ParameterError(
                    f"{name}: the input {source} ({input_path}) lies in {subfolder}, which the command "
                    "writes; move it or choose another output folder"
                )
    for index, (name, path, _) in enumerate(files):
        for other, other_path, _ in files[index + 1 :]:
            if same_file(path, other_path):  # resolved paths first, so outputs yet to be written count too
                raise ParameterError(f"{name} and {other} are the same file ({path}); give each its own path")


def check_folder(option: str, folder: str | os.PathLike[str], *, create: bool = True) -> None:
    """Refuse an output folder that is a file, or that cannot be written (or, ``create=False``, is missing).

    Parameters
    ----------
    option : str
        The option that gave the folder, for the message.
    folder : str or path-like
        The folder.
    create : bool, optional
        The command creates it when missing (default): then its nearest existing parent
        must be a writable folder.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ParameterError(f"{option}: {folder} is a file, not a folder")
    existing = folder
    if not folder.exists():
        if not create:
            raise ParameterError(f"{option}: folder {folder} does not exist")
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            raise ParameterError(f"{option}: {existing} is a file, so folder {folder} cannot be made")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ParameterError(f"{option}: folder {existing} is not writable")


def output_folder(folder: str | os.PathLike[str]) -> Path:
    """Create a folder for a command's outputs; a new one gets a ``.gitignore`` that ignores it whole.

    A demo's folder holds only what the demo wrote: made inside a clone under any name
    (``make demo DEMO_OUT=elsewhere``), it stays out of ``git status``, as pytest's cache
    does. A folder that already existed is the user's, and is left as it is.

    Parameters
    ----------
    folder : str or path-like
        The folder.

    Returns
    -------
    Path
    """
    folder = Path(folder)
    if not folder.exists():
        folder.mkdir(parents=True)
        write_text(folder / ".gitignore", "# written by ttlqg: everything here is its output\n*\n")
    return folder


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
