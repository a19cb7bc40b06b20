"""Bounded least squares on the log PSD (scipy's trust-region reflective) and its standard errors."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from .spectrum import WelchSpectrum

__all__: list[str] = []  # the fits' helpers (private names): used by .components and .quality


def _whittle(spectrum: WelchSpectrum, psd: NDArray, model: NDArray, bins: NDArray) -> float:
    """Whittle deviance ``2 K sum(ln S + P / S)`` of a model at ``bins``."""
    ratio = psd[bins] / model[bins]
    return float(2 * spectrum.averages * np.sum(np.log(model[bins]) + ratio))


@dataclass(frozen=True)
class _BoundedFit:
    """The optimum of :func:`_minimize`: values, and standard errors where the fit determines them.

    ``covariance`` is over all the parameters, in the order of ``names``, with zero rows
    and columns for those left on a bound; None when no standard error is estimable.
    """

    names: tuple[str, ...]
    values: NDArray
    stderr: tuple[float | None, ...]
    covariance: NDArray | None

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def error(self, name: str) -> float | None:
        return self.stderr[self.names.index(name)]


def _minimize(
    residual: Callable[[NDArray], NDArray],
    names: tuple[str, ...],
    start: NDArray,
    lower: NDArray,
    upper: NDArray,
    weights: NDArray | float = 1.0,
) -> _BoundedFit:
    """Bounded least squares from ``start``, then standard errors that allow for correlated bins.

    ``residual`` maps the parameter vector (in the order of ``names``) to
    ``weights * (ln P - ln model)`` on contiguous bins; ``lower`` and ``upper`` may be
    infinite. The minimiser is :func:`scipy.optimize.least_squares` (trust-region
    reflective, forward differences, unit scale, tolerances 1e-8; what lmfit's ``least_squares``
    method calls, called directly: lmfit's parameter objects cost more than these small
    fits' arithmetic). Its own errors would assume independent residuals; neighbouring
    bins of a Hann-windowed Welch estimate are correlated (0.44 at one bin, 0.03 at two),
    so the covariance is the sandwich formula
    :math:`s^2 (J^T J)^{-1} J^T D T D J (J^T J)^{-1}`, ``T`` that bin correlation,
    ``D`` the weights and :math:`s^2` the variance of the unweighted residuals. A
    parameter left on a bound gets no standard error. These are statistical errors
    only: the interplay between components adds systematic ones.
    """
    start = np.asarray(start, dtype=float)
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # trial steps at extreme parameters
        solution = scipy.optimize.least_squares(
            residual,
            start,
            jac="2-point",
            bounds=(lower, upper),
            method="trf",
            ftol=1e-8,
            xtol=1e-8,
            gtol=1e-8,
            x_scale=1.0,
            max_nfev=4000 * (start.size + 1),
        )
    values = np.asarray(solution.x, dtype=float)
    stderr, covariance = _sandwich_errors(residual, values, lower, upper, weights)
    return _BoundedFit(tuple(names), values, stderr, covariance)


_BIN_CORRELATION = (1.0, 4.0 / 9.0, 1.0 / 36.0)  # Hann: |sum w^2 e^{-2 pi i j t / M}|^2 / (sum w^2)^2


def _sandwich_errors(
    residual: Callable[[NDArray], NDArray], values: NDArray, lower: NDArray, upper: NDArray, weights: NDArray | float
) -> tuple[tuple[float | None, ...], NDArray | None]:
    """Standard errors and covariance at ``values`` (:func:`_minimize`), central differences."""
    base = residual(values)
    free = []
    columns = []
    for j, value in enumerate(values):
        step = 1e-6 * max(abs(value), 1e-3)
        if min(upper[j] - value, value - lower[j]) <= 2 * step:
            continue  # on (or at) a bound: not estimable from a local fit
        trial = values.copy()
        trial[j] = value + step
        up = residual(trial)
        trial[j] = value - step
        down = residual(trial)
        columns.append((up - down) / (2 * step))
        free.append(j)
    none: tuple[float | None, ...] = (None,) * values.size
    if not free or base.size <= len(free):
        return none, None
    jacobian = np.column_stack(columns)
    weight = np.broadcast_to(np.asarray(weights, dtype=float), base.shape)
    unweighted = base / weight
    scale = float(np.sum(unweighted**2) / (base.size - len(free)))
    correlated = weight[:, None] * _apply_bin_correlation(weight[:, None] * jacobian)
    information = jacobian.T @ jacobian
    try:
        inverse = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        return none, None
    covariance = scale * inverse @ (jacobian.T @ correlated) @ inverse
    full = np.zeros((values.size, values.size))
    full[np.ix_(free, free)] = covariance
    stderr: list[float | None] = [None] * values.size
    for j, variance in zip(free, np.diag(covariance), strict=True):
        stderr[j] = float(np.sqrt(variance)) if variance > 0 else None
    return tuple(stderr), full


def _apply_bin_correlation(matrix: NDArray) -> NDArray:
    """``T @ matrix`` for the banded Toeplitz bin correlation ``T``."""
    out = _BIN_CORRELATION[0] * matrix.copy()
    for lag, rho in enumerate(_BIN_CORRELATION[1:], start=1):
        out[lag:] += rho * matrix[:-lag]
        out[:-lag] += rho * matrix[lag:]
    return out


def _propagate(
    function: Callable[[NDArray], NDArray], values: NDArray, fit: _BoundedFit, names: list[str]
) -> NDArray | None:
    """Standard errors of ``function(values)`` from the fit's covariance (delta method)."""
    if fit.covariance is None:
        return None
    index = [fit.names.index(name) for name in names]
    covariance = fit.covariance[np.ix_(index, index)]
    step = 1e-7
    jacobian = np.empty((values.size, values.size))
    for j in range(values.size):
        shifted = values.copy()
        shifted[j] += step
        jacobian[:, j] = (function(shifted) - function(values)) / step
    return np.sqrt(np.clip(np.diag(jacobian @ covariance @ jacobian.T), 0.0, None))
