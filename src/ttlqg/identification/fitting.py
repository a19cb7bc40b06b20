"""Bounded least squares on the log PSD (lmfit) and its standard errors."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import lmfit
import numpy as np
from numpy.typing import NDArray

from .spectrum import WelchSpectrum

__all__: list[str] = []  # the fits' helpers (private names): used by .components and .quality

def _whittle(spectrum: WelchSpectrum, psd: NDArray, model: NDArray, bins: NDArray) -> float:
    """Whittle deviance ``2 K sum(ln S + P / S)`` of a model at ``bins``."""
    ratio = psd[bins] / model[bins]
    return float(2 * spectrum.averages * np.sum(np.log(model[bins]) + ratio))


def _minimize(
    residual: Callable[[lmfit.Parameters], NDArray],
    params: lmfit.Parameters,
    weights: NDArray | float = 1.0,
) -> lmfit.minimizer.MinimizerResult:
    """Bounded least squares, then standard errors that allow for correlated bins.

    ``residual`` returns ``weights * (ln P - ln model)`` on contiguous bins. lmfit's own
    errors assume independent residuals; neighbouring bins of a Hann-windowed Welch
    estimate are correlated (0.44 at one bin, 0.03 at two), so the covariance is
    recomputed with the sandwich formula
    :math:`s^2 (J^T J)^{-1} J^T D T D J (J^T J)^{-1}`, ``T`` that bin correlation,
    ``D`` the weights and :math:`s^2` the variance of the unweighted residuals. A
    parameter left on a bound gets no standard error. These are statistical errors
    only: the interplay between components adds systematic ones.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # trial steps at extreme parameters
        result = lmfit.minimize(residual, params, method="least_squares")
    _sandwich_errors(residual, result, weights)
    return result


_BIN_CORRELATION = (1.0, 4.0 / 9.0, 1.0 / 36.0)  # Hann: |sum w^2 e^{-2 pi i j t / M}|^2 / (sum w^2)^2


def _sandwich_errors(
    residual: Callable[[lmfit.Parameters], NDArray], result: lmfit.minimizer.MinimizerResult, weights: NDArray | float
) -> None:
    names = list(result.var_names)
    trial = result.params.copy()
    base = residual(trial)
    free = []
    columns = []
    for name in names:
        parameter = result.params[name]
        value = parameter.value
        step = 1e-6 * max(abs(value), 1e-3)
        room_up, room_down = parameter.max - value, value - parameter.min
        if min(room_up, room_down) <= 2 * step:
            parameter.stderr = None  # on (or at) a bound: not estimable from a local fit
            continue
        trial[name].value = value + step
        up = residual(trial)
        trial[name].value = value - step
        down = residual(trial)
        trial[name].value = value
        columns.append((up - down) / (2 * step))
        free.append(name)
    result.covar = None
    if not free or base.size <= len(free):
        for name in free:
            result.params[name].stderr = None
        return
    jacobian = np.column_stack(columns)
    weight = np.broadcast_to(np.asarray(weights, dtype=float), base.shape)
    unweighted = base / weight
    scale = float(np.sum(unweighted**2) / (base.size - len(free)))
    correlated = weight[:, None] * _apply_bin_correlation(weight[:, None] * jacobian)
    information = jacobian.T @ jacobian
    try:
        inverse = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        for name in free:
            result.params[name].stderr = None
        return
    covariance = scale * inverse @ (jacobian.T @ correlated) @ inverse
    full = np.zeros((len(names), len(names)))
    index = [names.index(name) for name in free]
    full[np.ix_(index, index)] = covariance
    result.covar = full
    for name, variance in zip(free, np.diag(covariance), strict=True):
        result.params[name].stderr = float(np.sqrt(variance)) if variance > 0 else None


def _apply_bin_correlation(matrix: NDArray) -> NDArray:
    """``T @ matrix`` for the banded Toeplitz bin correlation ``T``."""
    out = _BIN_CORRELATION[0] * matrix.copy()
    for lag, rho in enumerate(_BIN_CORRELATION[1:], start=1):
        out[lag:] += rho * matrix[:-lag]
        out[:-lag] += rho * matrix[lag:]
    return out


def _propagate(
    function: Callable[[NDArray], NDArray], values: NDArray, result: lmfit.minimizer.MinimizerResult, names: list[str]
) -> NDArray | None:
    """Standard errors of ``function(values)`` from the fit's covariance (delta method)."""
    if result.covar is None:
        return None
    index = [result.var_names.index(name) for name in names]
    covariance = result.covar[np.ix_(index, index)]
    step = 1e-7
    jacobian = np.empty((values.size, values.size))
    for j in range(values.size):
        shifted = values.copy()
        shifted[j] += step
        jacobian[:, j] = (function(shifted) - function(values)) / step
    return np.sqrt(np.clip(np.diag(jacobian @ covariance @ jacobian.T), 0.0, None))
