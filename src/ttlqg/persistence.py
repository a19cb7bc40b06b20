"""Saving and loading: one convention for every result and configuration.

A type that is saved has ``to_dict()`` and ``from_dict(data)`` and inherits ``save(path)``
and ``load(path)`` from :class:`Document`. Its dictionary starts with a header::

    {"schema": "ttlqg.<name>", "version": <int>, "software_version": "0.1.0", ...fields}

- ``save(path)`` picks the format from the suffix. ``.h5`` or ``.hdf5`` writes every
  array as an HDF5 dataset and the rest as a JSON attribute, for results whose arrays
  are large. Any other suffix (``.json``) writes the dictionary as JSON, arrays as nested
  lists, through :func:`to_jsonable` (the one encoder). Both are written atomically
  (:func:`ttlqg.outputs.atomic_path`): a failed write leaves the old file whole.
- ``load(path)`` reads either (told apart by the file's first bytes). It checks the
  schema and that the version is one this code reads (``READS``; the type's
  ``from_dict`` converts an older version), and returns the object. A wrong file is a
  :class:`~ttlqg.errors.ParameterError` naming the file and what it should have been.

``from_dict`` accepts what ``to_dict`` gives and what a JSON file gives back (lists for
arrays), so ``T.from_dict(json.loads(json.dumps(to_jsonable(x.to_dict()))))`` equals ``x``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from ._version import __version__
from .errors import MissingFileError, ParameterError
from .outputs import check_destination, hdf5_output, write_text

__all__ = [
    "Document",
    "to_jsonable",
    "dumps",
    "header",
    "check_header",
    "read_document",
    "write_document",
    "as_array",
    "is_hdf5_path",
    "check_document_path",
    "loads",
    "DuplicateKeyError",
]

_ARRAY_KEY = "__hdf5_dataset__"  # in an HDF5 file's document: where an array went
_HDF5_SUFFIXES = (".h5", ".hdf5")
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"  # the first bytes of every HDF5 file

D = TypeVar("D", bound="Document")


def to_jsonable(value: Any, *, lenient: bool = False) -> Any:
    """``value`` as plain JSON types: numpy scalars and arrays, tuples, paths, enums, dataclasses.

    Parameters
    ----------
    value : object
        What to convert (recursively through dicts, lists and tuples).
    lenient : bool, optional
        Write anything else as its ``str`` instead of raising: for free-form metadata
        that must never stop a run's telemetry from being saved. Default False.

    Returns
    -------
    object
        Made of dict (string keys), list, str, int, float, bool and None.

    Raises
    ------
    TypeError
        A value with no JSON form (unless ``lenient``).
    """
    if value is None or isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {str(key): to_jsonable(item, lenient=lenient) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(item, lenient=lenient) for item in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value, lenient=lenient)
    if hasattr(value, "to_dict"):
        return to_jsonable(value.to_dict(), lenient=lenient)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value), lenient=lenient)
    if lenient:
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


class DuplicateKeyError(ValueError):
    """A JSON object that names one key twice (:func:`loads`); ``key`` is the key."""

    def __init__(self, key: str):
        super().__init__(f"the key {key!r} appears twice in one object: a file says each thing once")
        self.key = key


def _refuse_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    mapping: dict[str, Any] = {}
    for key, value in pairs:
        if key in mapping:
            raise DuplicateKeyError(key)
        mapping[key] = value
    return mapping


def loads(text: str | bytes) -> Any:
    """``json.loads``, refusing an object with a duplicated key (:class:`DuplicateKeyError`).

    The standard reader keeps the last of two: a hand-edited model with ``"fs": 100.0`` and
    then ``"fs": 1000.0`` was read as a 1000 Hz model, silently. Every file ttlqg reads
    (models, controllers, delay chains, sessions, documents) goes through this.

    Parameters
    ----------
    text : str or bytes
        The JSON.

    Raises
    ------
    DuplicateKeyError
        A key named twice in one object (a ``ValueError``).
    json.JSONDecodeError
        Not JSON.
    """
    return json.loads(text, object_pairs_hook=_refuse_duplicates)


def dumps(document: Any, *, indent: int | None = 2, lenient: bool = False) -> str:
    """JSON text of ``document`` through :func:`to_jsonable` (non-finite floats as ``NaN``/``Infinity``).

    Parameters
    ----------
    document : object
        What to write (anything :func:`to_jsonable` converts).
    indent : int or None, optional
        JSON indentation. Default 2.
    lenient : bool, optional
        As for :func:`to_jsonable`.
    """
    return json.dumps(to_jsonable(document, lenient=lenient), indent=indent)


def header(schema: str, version: int) -> dict[str, Any]:
    """The first keys of a saved document: schema, version and the software that wrote it.

    Parameters
    ----------
    schema : str
        ``ttlqg.<name>``.
    version : int
        The layout's version.
    """
    return {"schema": schema, "version": version, "software_version": __version__}


def check_header(data: Any, schema: str, reads: tuple[int, ...], what: str) -> int:
    """The version of a document after checking its schema and that it is one of ``reads``.

    Parameters
    ----------
    data : object
        A document read from a file.
    schema : str
        The schema it must have.
    reads : tuple of int
        The versions this code reads.
    what : str
        What the document is, for the message.

    Raises
    ------
    ParameterError
        Not a dictionary, another schema, or a version this code does not read.
    """
    if not isinstance(data, dict) or data.get("schema") != schema:
        found = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise ParameterError(f"not a ttlqg {what}: schema must be {schema!r}, got {found!r:.60}")
    version = data.get("version")
    if type(version) is not int or version not in reads:  # not True, not 1.0: exactly an integer
        raise ParameterError(f"{what} version must be one of {list(reads)}, got {version!r:.40}")
    return version


def is_hdf5_path(path: str | os.PathLike[str]) -> bool:
    """Whether :func:`write_document` writes ``path`` as HDF5 (a ``.h5`` or ``.hdf5`` suffix).

    Parameters
    ----------
    path : str or PathLike
        A file name.
    """
    return Path(path).suffix.lower() in _HDF5_SUFFIXES


def check_document_path(option: str, path: str | os.PathLike[str] | None) -> None:
    """Refuse, before any work, a document path whose suffix is not ``.json``, ``.h5`` or ``.hdf5``.

    Parameters
    ----------
    option : str
        The option that gave it, for the message (``--result``).
    path : str or PathLike or None
        The path (None: nothing to check).

    Raises
    ------
    ParameterError
        Another suffix (``r.npy`` would get JSON under a name that promises an array).
    """
    if path is None:
        return
    suffix = Path(path).suffix.lower()
    if suffix not in (".json", *_HDF5_SUFFIXES):
        raise ParameterError(
            f"{option} {Path(path).name}: a ttlqg result or model is written as .json, .h5 or .hdf5, "
            f"got {suffix or 'no suffix'}"
        )


def write_document(path: str | os.PathLike[str], document: dict[str, Any]) -> Path:
    """Write a document atomically: HDF5 for a ``.h5``/``.hdf5`` path, JSON for ``.json`` (any other suffix is refused).

    Parameters
    ----------
    path : str or PathLike
        The file; its suffix picks the format.
    document : dict
        What to write.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    destination = Path(path)
    check_destination("path", destination)
    check_document_path("path", destination)
    if not is_hdf5_path(destination):
        write_text(destination, dumps(document) + "\n")
        return destination
    arrays: dict[str, np.ndarray] = {}
    tree = _arrays_out(document, arrays)
    with hdf5_output(destination) as handle:
        handle.attrs["schema"] = document.get("schema", "")
        handle.attrs["version"] = document.get("version", 0)
        handle.attrs["document"] = dumps(tree, indent=None)
        for name, values in arrays.items():
            handle.create_dataset(name, data=values, compression="gzip" if values.size > 4096 else None)
    return destination


def read_document(path: str | os.PathLike[str], what: str = "document") -> dict[str, Any]:
    """The dictionary of a file written by :func:`write_document` (arrays as ndarrays from HDF5).

    Parameters
    ----------
    path : str or PathLike
        The file.
    what : str, optional
        What the document is, for the messages.

    Raises
    ------
    MissingFileError
        No such file.
    ParameterError
        Not a JSON object, not an HDF5 file with a document, or unreadable.
    """
    source = Path(path)
    if not source.exists():
        raise MissingFileError(f"{what} file not found: {source}")
    with open(source, "rb") as handle:
        signature = handle.read(len(_HDF5_SIGNATURE))
    if signature == _HDF5_SIGNATURE:
        import h5py

        try:
            with h5py.File(source, "r") as handle:
                if "document" not in handle.attrs:
                    raise ParameterError(f"{source.name}: not a ttlqg {what} file (no document attribute)")
                tree = loads(handle.attrs["document"])
                return _arrays_in(tree, handle)
        except ParameterError:
            raise
        except (OSError, KeyError, ValueError, TypeError, RecursionError) as error:
            raise ParameterError(f"{source.name}: not a readable ttlqg {what} file (HDF5): {error}") from error
    try:
        data = loads(source.read_text(encoding="utf-8"))
    except DuplicateKeyError as error:
        raise ParameterError(f"{source.name}: {error}") from error
    except UnicodeDecodeError as error:
        raise ParameterError(f"{source.name}: not a text (JSON) file ({error.reason})") from error
    except RecursionError as error:  # nested thousands deep: no document of ours is
        raise ParameterError(f"{source.name}: not a ttlqg {what} (its JSON is nested too deep to read)") from error
    except ValueError as error:  # invalid JSON, or an integer of thousands of digits
        raise ParameterError(f"{source.name}: not valid JSON ({str(error)[:120]})") from error
    if not isinstance(data, dict):
        raise ParameterError(f"{source.name}: a ttlqg {what} is a JSON object, got {type(data).__name__}")
    return data


def _arrays_out(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    """``value`` with each numeric array (more than 16 numbers) replaced by a reference to a dataset."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "biufc" and value.size > 16:
        name = f"array{len(arrays)}"
        arrays[name] = value
        return {_ARRAY_KEY: name}
    if isinstance(value, dict):
        return {key: _arrays_out(item, arrays) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_arrays_out(item, arrays) for item in value]
    return value


def _arrays_in(value: Any, handle: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {_ARRAY_KEY}:
            return np.array(handle[value[_ARRAY_KEY]])
        return {key: _arrays_in(item, handle) for key, item in value.items()}
    if isinstance(value, list):
        return [_arrays_in(item, handle) for item in value]
    return value


class Document:
    """Mix-in: ``save``/``load`` for a type with ``to_dict``/``from_dict`` (module docstring).

    A subclass sets ``SCHEMA`` (``"ttlqg.<name>"``), ``VERSION`` (what it writes) and
    ``READS`` (the versions its ``from_dict`` converts), and starts its ``to_dict`` with
    :meth:`header`.
    """

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int] = 1
    READS: ClassVar[tuple[int, ...]] = (1,)
    WHAT: ClassVar[str] = "document"

    @classmethod
    def header(cls) -> dict[str, Any]:
        """Schema, version and software version: the first keys of :meth:`to_dict`."""
        return header(cls.SCHEMA, cls.VERSION)

    FIELDS: ClassVar[frozenset[str] | None] = None
    """The top-level fields a document may have besides its header; None: not checked by :meth:`check`."""

    @classmethod
    def check(cls, data: Any) -> int:
        """The version of ``data`` after checking its header (:func:`check_header`) and, where the type
        lists its :attr:`FIELDS`, that it has no field of another kind (refused by name)."""
        version = check_header(data, cls.SCHEMA, cls.READS, cls.WHAT)
        if cls.FIELDS is not None:
            unknown = sorted(set(data) - cls.FIELDS - {"schema", "version", "software_version"})
            if unknown:
                raise ParameterError(f"unknown field(s) {unknown} in this {cls.WHAT}")
        return version

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - every subclass defines it
        raise NotImplementedError

    @classmethod
    def from_dict(cls: type[D], data: dict[str, Any]) -> D:  # pragma: no cover - every subclass defines it
        raise NotImplementedError

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write to ``path``: ``.json``, or ``.h5``/``.hdf5`` for arrays as datasets (atomic).

        Returns
        -------
        pathlib.Path
            The file written.
        """
        return write_document(path, self.to_dict())

    @classmethod
    def load(cls: type[D], path: str | os.PathLike[str]) -> D:
        """Read a file written by :meth:`save` (or by an older version this one reads)."""
        data = read_document(path, cls.WHAT)
        name = Path(path).name
        try:
            return cls.from_dict(data)
        except ParameterError as error:
            raise ParameterError(f"{name}: {error}") from error
        except KeyError as error:  # a field the type's from_dict needs
            raise ParameterError(f"{name}: not a complete ttlqg {cls.WHAT}: field {error} is missing") from error
        except (TypeError, ValueError, IndexError, AttributeError) as error:
            raise ParameterError(f"{name}: a field of this ttlqg {cls.WHAT} has the wrong form ({error})") from error


def as_array(value: Any, name: str, *, dtype: Any = float, ndim: int | None = None) -> np.ndarray:
    """A document's field as an array (lists from JSON, arrays from HDF5), with a clear error.

    Parameters
    ----------
    value : object
        The field's value.
    name : str
        The field's name, for the message.
    dtype : dtype, optional
        Default float.
    ndim : int, optional
        Dimensions it must have.
    """
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ParameterError(f"field {name!r} must be an array of numbers, got {str(value)[:60]!r}") from error
    if ndim is not None and array.ndim != ndim:
        raise ParameterError(f"field {name!r} must have {ndim} dimension(s), got shape {array.shape}")
    return array
