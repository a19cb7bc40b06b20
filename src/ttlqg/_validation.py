"""Input checks shared by every module: validate once, at the boundary, name the argument."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import NonFiniteError, ParameterError, ShapeError


def as_matrix(value: ArrayLike, name: str, shape: tuple[int | None, int | None]) -> NDArray:
    """Return ``value`` as a finite float64 2-D array, checking its shape.

    ``None`` in ``shape`` accepts any size along that axis.
    """
    array = as_finite(value, name)
    if array.ndim != 2:
        raise ShapeError(f"{name} must be a 2-D array of shape {_shape_text(shape)}, got {array.ndim}-D")
    if any(want is not None and got != want for got, want in zip(array.shape, shape, strict=True)):
        raise ShapeError(f"{name} must have shape {_shape_text(shape)}, got {array.shape}")
    return array


def as_finite(value: ArrayLike, name: str) -> NDArray:
    """Return ``value`` as a float64 array, raising if it has NaN or infinite entries."""
    if np.iscomplexobj(value):
        imaginary = np.abs(np.imag(value))
        if imaginary.size and float(imaginary.max()) > 0:
            raise ParameterError(
                f"{name} must be real, got complex values (largest imaginary part {float(imaginary.max()):.3g})"
            )
        value = np.real(value)
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise ShapeError(f"{name} must be a numeric array, got {type(value).__name__}") from error
    bad = ~np.isfinite(array)
    if bad.any():
        if array.ndim == 0:
            raise NonFiniteError(f"{name} must be finite, got {float(array)!r}")
        where = np.argwhere(bad)[:3].tolist()
        raise NonFiniteError(f"{name} must be finite, found {int(bad.sum())} non-finite value(s), first at {where}")
    return array


def sum_is_finite(values: NDArray) -> bool:
    """Whether the sum of ``values`` in Python floats is finite: then every entry is.

    The real-time path's check (one ``tolist`` and a sum, against numpy's ``isfinite`` and
    ``all``, each of which costs 3-4x its warm time in a loop that sleeps between frames).
    A NaN or an infinity makes the sum NaN or infinite; so may an overflow of finite
    float64 entries, where a caller that must tell the two apart takes :func:`as_finite`.
    Float32 entries cannot overflow it.
    """
    return math.isfinite(sum(values.tolist()))


def as_series(value: ArrayLike, name: str, *, min_length: int = 2) -> NDArray:
    """Return a time series as a finite float64 array of shape ``(n_samples, n_axes)``."""
    array = as_finite(value, name)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2:
        raise ShapeError(f"{name} must have shape (n_samples,) or (n_samples, n_axes), got {array.shape}")
    if array.shape[0] < min_length:
        raise ShapeError(f"{name} must have at least {min_length} samples along axis 0, got {array.shape[0]}")
    return array


def check_covariance(matrix: NDArray, name: str, *, rtol: float = 1e-10) -> NDArray:
    """Check that a covariance matrix is symmetric positive semi-definite; return it symmetrised."""
    scale = max(float(np.abs(matrix).max(initial=0.0)), np.finfo(float).tiny)
    if np.abs(matrix - matrix.T).max(initial=0.0) > rtol * scale:
        raise ParameterError(f"{name} must be symmetric, got asymmetry {np.abs(matrix - matrix.T).max():.3g}")
    symmetric = 0.5 * (matrix + matrix.T)
    if symmetric.size:
        lowest = float(np.linalg.eigvalsh(symmetric).min())
        if lowest < -1e-10 * scale:
            raise ParameterError(f"{name} must be positive semi-definite, got smallest eigenvalue {lowest:.3g}")
    return symmetric


def positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float, raising unless it is finite and positive (or zero)."""
    number = real_scalar(value, name)
    if number < 0 or (number == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be {bound}, got {number!r}")
    return number


def real_scalar(value: float, name: str) -> float:
    """Return ``value`` as a finite float, raising a typed error otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real | np.ndarray) or np.ndim(value) != 0:
        raise ParameterError(f"{name} must be a real number, got {value!r}")
    number = float(value)
    if not np.isfinite(number):
        raise NonFiniteError(f"{name} must be finite, got {number!r}")
    return number


def frame_count(value: int, name: str, *, minimum: int = 0) -> int:
    """Return ``value`` as an int number of frames, raising unless it is an integer >= minimum."""
    return count(value, name, minimum=minimum, what="an integer number of frames")


def count(value: int, name: str, *, minimum: int = 0, what: str = "an integer") -> int:
    """Return ``value`` as an int, raising unless it is an integer >= minimum (``what`` it is, for the message)."""
    if isinstance(value, bool | np.bool_):
        raise ParameterError(f"{name} must be {what} >= {minimum}, got {value!r}")
    if not isinstance(value, numbers.Integral):
        if isinstance(value, numbers.Real) and float(value).is_integer():
            value = int(value)
        else:
            raise ParameterError(f"{name} must be {what} >= {minimum}, got {value!r}")
    if value < minimum:
        raise ParameterError(f"{name} must be {what} >= {minimum}, got {value!r}")
    return int(value)


def freeze(array: NDArray) -> NDArray:
    """Make an array read-only and return it."""
    array.setflags(write=False)
    return array


def _shape_text(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("*" if size is None else str(size) for size in shape) + ")"
