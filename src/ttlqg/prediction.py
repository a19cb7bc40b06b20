r"""Data-driven linear prediction: the AR predictor that sets what any linear controller can reach.

With ``y_k = ol_k + u_{k-d}``, a controller that chooses ``u_k`` from the past can at
best cancel a prediction of :math:`ol_{k+d}`; the error of the best linear predictor is
the floor of every linear controller with ``d`` frames of delay. It is estimated here
by a direct ``d``-step vector autoregression, coupled across the axes,

.. math::

    \hat{ol}_{k+d} = \sum_{j=0}^{p-1} \Theta_j^T\, ol_{k-j},

fitted by least squares on a **training** series and scored on another (a predictor
scored on its own training data is optimistic by about ``p m / N``). The order ``p``
is chosen by Akaike's criterion on the training residuals,
:math:`N \ln\det\hat\Sigma_p + 2 p m^2`, over ``1 .. max_order``; all orders come
from one Gram matrix, lags ordered so that order ``p`` uses its leading block.

This module fits and scores predictors; it holds no controller. The controller that
commands the opposite of a prediction, :class:`ttlqg.Predictive`, is in
:mod:`ttlqg.predictive` (the adjective: what a controller is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .errors import ParameterError, ShapeError
from .models import split_delay

__all__ = [
    "ARPredictor",
    "fit_ar_predictor",
    "fit_ar_predictors",
    "heldout_prediction_floor",
    "decoupling_rotation",
    "rotation_matrix",
    "fit_ridge_predictor",
    "RIDGE_ORDERS",
    "RIDGE_STRENGTHS",
    "MAX_AR_ORDER",
]

MAX_AR_ORDER = 64
"""Default cap on the predictor's order (lags per axis)."""


@dataclass(frozen=True)
class ARPredictor:
    """A ``delay``-step linear predictor of a multi-axis series.

    Attributes
    ----------
    coefficients : ndarray, shape (order * n_axes, n_axes)
        Rows ordered lag-major: lag 0 of every axis, then lag 1, ...
    mean : ndarray, shape (n_axes,)
        Training mean, removed before predicting.
    order : int
        Lags per axis.
    delay : int
        Prediction horizon in frames.
    training_variance : ndarray, shape (n_axes,)
        Mean square error on the training series, units squared.
    fraction : float
        Fractional part ``alpha`` of the horizon, in ``[0, 1)`` (default 0). With it the
        predictor is the command law of a loop whose correction at frame ``t`` is
        :math:`(1 - \alpha) u_{t-d} + \alpha u_{t-d-1}` (the fractional delay of
        :meth:`ttlqg.StateSpace.with_delay`): it predicts ``z_t`` by
        ``coefficients`` applied to the blended window
        :math:`(1 - \alpha) x_{t-d} + \alpha x_{t-d-1}` (:func:`fit_ridge_predictor`),
        which is the ``order + 1`` predictor of :attr:`effective_coefficients` on
        :math:`x_{t-d}`.
    """

    coefficients: NDArray
    mean: NDArray
    order: int
    delay: int
    training_variance: NDArray
    fraction: float = 0.0

    @property
    def effective_coefficients(self) -> NDArray:
        """The coefficients on the plain window ending ``delay`` frames back: order ``order + 1`` when fractional."""
        return _blend(self.coefficients, self.fraction, self.n_axes) if self.fraction else self.coefficients

    @property
    def n_axes(self) -> int:
        """Number of axes."""
        return int(self.mean.size)

    def errors(self, series: ArrayLike) -> NDArray:
        """Prediction errors on a series: row ``i`` is sample ``order - 1 + delay + i``.

        Parameters
        ----------
        series : array_like, shape (n_samples, n_axes)
            In the training units.

        Returns
        -------
        ndarray, shape (n_samples - order - delay + 1, n_axes)
            One row fewer with a fractional horizon (its window reaches a frame further back).
        """
        order = self.order + (1 if self.fraction else 0)
        data = check.as_series(series, "series", min_length=order + self.delay)
        if data.shape[1] != self.n_axes:
            raise ShapeError(f"series must have {self.n_axes} column(s), got {data.shape[1]}")
        return _prediction_errors(data - self.mean, self.effective_coefficients, order, self.delay)

    def error_variance(self, series: ArrayLike) -> NDArray:
        """Mean square prediction error on ``series`` per axis, units squared."""
        return np.mean(self.errors(series) ** 2, axis=0)


def lagged_regression(data: NDArray, order: int, delay: int, n_rows: int | None = None) -> tuple[NDArray, NDArray]:
    """Lagged regressors (lag-major columns) and ``delay``-ahead targets.

    Row ``j`` predicts ``data[order - 1 + j + delay]`` from ``data[order - 1 + j - lag]``,
    ``lag = 0 .. order - 1``; ``n_rows`` (default: every row the series allows) can
    be fewer, so that several delays share one regressor matrix.
    """
    if n_rows is None:
        n_rows = data.shape[0] - order - delay + 1
    lagged = np.hstack([data[order - 1 - lag : order - 1 - lag + n_rows] for lag in range(order)])
    return lagged, data[order - 1 + delay : order - 1 + delay + n_rows]


def _blend_matrix(order: int, fraction: float, n_axes: int) -> NDArray:
    """``T`` with ``x_blended = T^T x``: order ``order + 1`` window to the blended order ``order`` one.

    :math:`(1 - \alpha)` on lags ``0 .. order - 1`` and :math:`\alpha` on lags ``1 .. order``.
    """
    k = order * n_axes
    T = np.zeros((k + n_axes, k))
    T[:k] += (1.0 - fraction) * np.eye(k)
    T[n_axes:] += fraction * np.eye(k)
    return T


def _blend(coefficients: NDArray, fraction: float, n_axes: int) -> NDArray:
    """Coefficients on the blended window as coefficients on the plain window one lag longer."""
    return _blend_matrix(coefficients.shape[0] // n_axes, fraction, n_axes) @ coefficients


def _prediction_errors(centred: NDArray, coefficients: NDArray, order: int, delay: int) -> NDArray:
    """``target - lagged @ coefficients`` as sums of convolutions, without the lagged matrix.

    The lagged matrix of a long series is ``order * n_axes`` columns wide; filling it
    costs far more than the products (it is mostly fresh memory), so each axis pair's
    prediction is one ``valid`` convolution instead.
    """
    n_samples, n_axes = centred.shape
    n_rows = n_samples - order - delay + 1
    target = centred[order - 1 + delay : order - 1 + delay + n_rows]
    errors = np.array(target, dtype=float, copy=True)
    taps = coefficients.reshape(order, n_axes, n_axes)  # [lag, from axis, to axis]
    for source in range(n_axes):
        for axis in range(n_axes):
            errors[:, axis] -= np.convolve(centred[:, source], taps[:, source, axis], mode="valid")[:n_rows]
    return errors


def _lagged_products(
    centred: NDArray, order: int, delays: list[int], chunk_rows: int = 8192
) -> tuple[NDArray, list[NDArray], list[NDArray], int]:
    """Gram matrix ``X^T X``, and ``X^T T_d``, ``T_d^T T_d`` per delay, of :func:`lagged_regression`.

    Accumulated over blocks of ``chunk_rows`` rows so that the lagged matrix is never
    built whole (at 1 kHz and order 64 it would be ~100 MB of fresh memory, which
    costs more to fill than the products do). The rows are those the longest delay
    allows, shared by every delay. Returns the products and the row count.
    """
    longest = max(delays)
    n_rows = centred.shape[0] - order - longest + 1
    n_columns = order * centred.shape[1]
    gram = np.zeros((n_columns, n_columns))
    cross = [np.zeros((n_columns, centred.shape[1])) for _ in delays]
    energy = [np.zeros((centred.shape[1], centred.shape[1])) for _ in delays]
    for first in range(0, n_rows, chunk_rows):
        rows = min(chunk_rows, n_rows - first)
        block = centred[first:]
        lagged, _ = lagged_regression(block, order, longest, rows)
        gram += lagged.T @ lagged
        for index, d in enumerate(delays):
            target = block[order - 1 + d : order - 1 + d + rows]
            cross[index] += lagged.T @ target
            energy[index] += target.T @ target
    return gram, cross, energy, n_rows


def fit_ar_predictor(
    train: ArrayLike, delay: int, *, order: int | str = "aic", max_order: int = MAX_AR_ORDER
) -> ARPredictor:
    """Fit a ``delay``-step AR predictor (module docstring).

    Parameters
    ----------
    train : array_like, shape (n_samples,) or (n_samples, n_axes)
        Training series, in units.
    delay : int
        Prediction horizon ``d >= 1`` in frames.
    order : int or "aic", optional
        Lags per axis, or ``"aic"`` (default) to choose by Akaike's criterion.
    max_order : int, optional
        Largest order ``"aic"`` considers (also capped so that every order has ten
        training rows per coefficient). Default :data:`MAX_AR_ORDER`.

    Returns
    -------
    ARPredictor
    """
    return fit_ar_predictors(train, (delay,), order=order, max_order=max_order)[0]


def fit_ar_predictors(
    train: ArrayLike, delays: tuple[int, ...], *, order: int | str = "aic", max_order: int = MAX_AR_ORDER
) -> list[ARPredictor]:
    """:func:`fit_ar_predictor` for several delays, sharing one Gram matrix.

    The rows are those the longest delay can use, so every delay is fitted on the
    same samples.

    Parameters
    ----------
    train : array_like, shape (n_samples,) or (n_samples, n_axes)
        Training series, in units.
    delays : tuple of int
        Prediction horizons in frames.
    order, max_order
        As for :func:`fit_ar_predictor`.

    Returns
    -------
    list of ARPredictor
        One per delay, in order.
    """
    horizons = [check.frame_count(d, "delay", minimum=1) for d in delays]
    if not horizons:
        raise ParameterError("delays must hold at least one delay, got none")
    longest = max(horizons)
    data = check.as_series(train, "train", min_length=2)
    n_samples, n_axes = data.shape
    if isinstance(order, str):
        if order != "aic":
            raise ParameterError(f"order must be a positive integer or 'aic', got {order!r}")
        cap = check.count(max_order, "max_order", minimum=1)
        orders = range(1, max(1, min(cap, (n_samples - longest) // (10 * n_axes + 1))) + 1)
    else:
        fixed = check.count(order, "order", minimum=1)
        orders = range(fixed, fixed + 1)
    largest = orders[-1]
    n_rows = n_samples - largest - longest + 1
    if n_rows < 10 * largest * n_axes:
        raise ShapeError(
            f"train must have at least {10 * largest * n_axes + largest + longest - 1} samples for "
            f"order={largest}, delay={longest}, got {n_samples}"
        )
    mean = data.mean(axis=0)
    centred = data - mean
    gram, crosses, energies, _ = _lagged_products(centred, largest, horizons)
    predictors = []
    for d, cross, energy in zip(horizons, crosses, energies, strict=True):
        best = None
        for p in orders:
            k = p * n_axes
            try:
                coefficients = np.linalg.solve(gram[:k, :k], cross[:k])
            except np.linalg.LinAlgError:
                coefficients = np.linalg.lstsq(gram[:k, :k], cross[:k], rcond=None)[0]
            # Residual covariance from the Gram blocks: E^T E = T^T T - C^T X^T T (normal equations).
            residual = (energy - cross[:k].T @ coefficients) / n_rows
            sign, logdet = np.linalg.slogdet(0.5 * (residual + residual.T))
            score = n_rows * logdet + 2 * p * n_axes**2 if sign > 0 else np.inf
            if best is None or score < best[0]:
                best = (score, p, coefficients, np.diag(residual).copy())
        assert best is not None
        _, p, coefficients, variance = best
        predictors.append(ARPredictor(coefficients, mean, int(p), d, variance))
    return predictors


def heldout_prediction_floor(
    train: ArrayLike, test: ArrayLike, delay: int, *, order: int | str = "aic", max_order: int = MAX_AR_ORDER
) -> NDArray:
    """Mean square error of the AR predictor trained on ``train`` and scored on ``test``.

    Parameters
    ----------
    train, test : array_like, shape (n_samples, n_axes)
        Consecutive parts of one open-loop series (same units and axes).
    delay : int
        Loop delay in frames.
    order, max_order
        As for :func:`fit_ar_predictor`.

    Returns
    -------
    ndarray, shape (n_axes,)
        Units squared.
    """
    predictor = fit_ar_predictor(train, delay, order=order, max_order=max_order)
    return predictor.error_variance(test)


def rotation_matrix(angle: float) -> NDArray:
    """The 2 x 2 rotation ``[[cos, -sin], [sin, cos]]`` by ``angle`` radians.

    Parameters
    ----------
    angle : float
        Radians.
    """
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def decoupling_rotation(train: ArrayLike, *, order: int = 32, step_degrees: float = 1.0) -> tuple[float, float]:
    """The rotation of two axes whose rotated axes, each predicted on its own, predict best.

    A disturbance coupled across tip and tilt (a vibration along a direction between
    them shows on both, in phase) is independent in some rotated pair of axes. The
    angle is found on a grid over [0, 90) degrees (a quarter turn only swaps and flips
    the axes): for each, the one-step error of a univariate AR(``order``) predictor of
    each rotated axis, both from one Gram matrix of the lagged two-axis series. The
    criterion is the total of the two errors, which a rotation leaves unchanged for
    any predictor of both axes together, so it measures what predicting each axis
    alone loses.

    Parameters
    ----------
    train : array_like, shape (n_samples, 2)
        Training series, in units.
    order : int, optional
        Lags of the univariate predictors (capped so that there are ten rows per
        coefficient). Default 32.
    step_degrees : float, optional
        Grid step. Default 1.

    Returns
    -------
    angle : float
        Radians, in [0, pi/2): the model's axes are ``z = y @ rotation_matrix(angle)``.
    gain : float
        Relative decrease of the total one-step error from angle 0 to ``angle``
        (0 when the axes are already the best pair).
    """
    data = check.as_series(train, "train", min_length=64)
    if data.shape[1] != 2:
        raise ShapeError(f"train must have 2 columns (tip, tilt), got {data.shape[1]}")
    step = check.positive(step_degrees, "step_degrees")
    lags = max(1, min(check.count(order, "order", minimum=1), (data.shape[0] - 1) // 21))
    centred = data - data.mean(axis=0)
    gram, (cross,), (energy,), n_rows = _lagged_products(centred, lags, [1])
    blocks = gram.reshape(lags, 2, lags, 2)  # [lag, axis, lag, axis]
    cross = cross.reshape(lags, 2, 2)  # [lag, regressor axis, target axis]
    angles = np.deg2rad(np.arange(0.0, 90.0, step))
    totals = np.empty(angles.size)
    for index, angle in enumerate(angles):
        rotation = rotation_matrix(angle)
        total = 0.0
        for column in range(2):
            u = rotation[:, column]
            g = np.einsum("iajb,a,b->ij", blocks, u, u)
            x = np.einsum("iab,a,b->i", cross, u, u)
            try:
                coefficients = np.linalg.solve(g, x)
            except np.linalg.LinAlgError:
                coefficients = np.linalg.lstsq(g, x, rcond=None)[0]
            total += (u @ energy @ u - x @ coefficients) / n_rows
        totals[index] = total
    best = int(np.argmin(totals))
    gain = float(1.0 - totals[best] / totals[0]) if totals[0] > 0 else 0.0
    return float(angles[best]), max(gain, 0.0)


RIDGE_ORDERS = (4, 8, 16, 32)
"""History lengths (lags per axis) :func:`fit_ridge_predictor` chooses among."""

RIDGE_STRENGTHS = (0.0, 1e-6, 1e-4, 1e-2)
"""Ridge strengths, relative to the Gram matrix's mean diagonal, it chooses among."""


def fit_ridge_predictor(
    train: ArrayLike,
    delay: float,
    *,
    orders: tuple[int, ...] = RIDGE_ORDERS,
    strengths: tuple[float, ...] = RIDGE_STRENGTHS,
    validation: float = 0.25,
) -> ARPredictor:
    """A ``delay``-step predictor coupled across the axes, by ridge regression chosen on held-back data.

    The history length and the ridge strength are the pair whose predictor, fitted on
    the first ``1 - validation`` of ``train``, predicts its last ``validation`` best
    (summed over the axes): cross-validation forward in time, as a controller meets
    its data. The chosen pair is then fitted on all of ``train``.

    Parameters
    ----------
    train : array_like, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) series, in units.
    delay : float
        Prediction horizon ``>= 1`` in frames, whole or fractional: ``d + alpha`` fits the
        command law of a loop with that fractional delay (:attr:`ARPredictor.fraction`),
        by the same regression on the blended window.
    orders : tuple of int, optional
        Candidate history lengths. Default :data:`RIDGE_ORDERS`.
    strengths : tuple of float, optional
        Candidate ridge strengths, relative to the mean diagonal of the Gram matrix.
        Default :data:`RIDGE_STRENGTHS`.
    validation : float, optional
        Share of ``train``, at its end, held back to choose. Default 0.25.

    Returns
    -------
    ARPredictor
        ``training_variance`` is the chosen pair's error on the held-back share.
    """
    horizon = check.real_scalar(delay, "delay")
    if horizon < 1:
        raise ParameterError(f"delay must be >= 1 frame, got {delay!r}")
    d, fraction = split_delay(horizon)
    extra = 1 if fraction else 0  # the blended window reaches one lag further back
    data = check.as_series(train, "train", min_length=2)
    validation = check.real_scalar(validation, "validation")
    if not 0.05 <= validation <= 0.5:
        raise ParameterError(f"validation must be in [0.05, 0.5], got {validation:g}")
    candidates = sorted({check.count(p, "orders", minimum=1) for p in orders})
    ridges = sorted({check.positive(r, "strengths", allow_zero=True) for r in strengths})
    if not candidates or not ridges:
        raise ParameterError("orders and strengths must each hold at least one value")
    n_samples, n_axes = data.shape
    split = n_samples - round(validation * n_samples)
    usable = [
        p for p in candidates if split - p - extra - d + 1 >= 10 * p * n_axes and n_samples - split > p + extra + d
    ]
    if not usable:
        raise ShapeError(
            f"train must have at least {round((10 * candidates[0] * n_axes + candidates[0] + d) / (1 - validation))} "
            f"samples for order {candidates[0]}, delay {d}, got {n_samples}"
        )
    head = data[:split]
    mean = head.mean(axis=0)
    largest = usable[-1]
    gram, (cross,), _, _ = _lagged_products(head - mean, largest + extra, [d])

    def products(gram: NDArray, cross: NDArray, p: int) -> tuple[NDArray, NDArray]:
        """The normal equations of order ``p`` (on the blended window when fractional)."""
        k = (p + extra) * n_axes
        if not extra:
            return gram[:k, :k], cross[:k]
        T = _blend_matrix(p, fraction, n_axes)
        return T.T @ gram[:k, :k] @ T, T.T @ cross[:k]

    best: tuple[float, int, float, NDArray] | None = None
    for p in usable:
        block, right = products(gram, cross, p)
        scale = float(np.trace(block)) / block.shape[0]
        for ridge in ridges:
            coefficients = _ridge_solve(block, right, ridge * scale)
            effective = _blend(coefficients, fraction, n_axes) if extra else coefficients
            context = data[split - p - extra - d + 1 :]  # the lags reach back into the fitted part
            held = np.mean(_prediction_errors(context - mean, effective, p + extra, d) ** 2, axis=0)
            if best is None or float(held.sum()) < best[0]:
                best = (float(held.sum()), p, ridge, held)
    assert best is not None
    _, order, ridge, held = best
    mean = data.mean(axis=0)
    gram, (cross,), _, _ = _lagged_products(data - mean, order + extra, [d])
    block, right = products(gram, cross, order)
    scale = float(np.trace(block)) / block.shape[0]
    coefficients = _ridge_solve(block, right, ridge * scale)
    return ARPredictor(coefficients, mean, int(order), d, held, fraction)


def _ridge_solve(gram: NDArray, cross: NDArray, ridge: float) -> NDArray:
    system = gram + ridge * np.eye(gram.shape[0]) if ridge > 0 else gram
    try:
        return np.linalg.solve(system, cross)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(system, cross, rcond=None)[0]
