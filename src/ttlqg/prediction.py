r"""Data-driven linear prediction: the AR predictor that sets what any linear controller can reach.

With ``y_k = ol_k + u_{k-d}``, a controller that chooses ``u_k`` from the past can at
best cancel a prediction of :math:`ol_{k+d}`; the error of the best linear predictor is
the floor of every linear controller with ``d`` frames of delay. It is estimated here
by a direct ``d``-step vector autoregression, coupled across the axes,

.. math::

    \hat{ol}_{k+d} = \sum_{j=0}^{p-1} \Theta_j^T\, ol_{k-j},

fitted by (ridge) least squares on a **training** series and scored on another (a
predictor scored on its own training data is optimistic by about ``p m / N``).

**How the floor is computed** (the one place this is said; replay, tune, sweep, the
report and identification's adequacy verdict all use it, through
:func:`fit_ar_predictor`'s default ``order="validated"``, the same fit as
:func:`fit_ridge_predictor` and so as :class:`ttlqg.Predictive`):

1. The training series is cut in time into four consecutive blocks (blocked
   cross-validation: ``1 / validation`` blocks). Each block in turn is held back; the
   candidate is fitted on the other three (leaving out the few rows whose target lies
   inside the held block, so no target is both fitted and scored) and its ``d``-step
   error measured on the held block. A candidate's score is its error over all four:
   every sample is predicted once, by a predictor that never saw it, so a short record
   is not judged on its last quarter alone.
2. The candidates are every order of :data:`RIDGE_ORDERS` (1 to 512 lags, about 1.5x
   apart) with at least :data:`ROWS_PER_COEFFICIENT` fitted rows per coefficient,
   every ridge strength of :data:`RIDGE_STRENGTHS`, and two couplings: each axis
   predicted from every axis's lags, or from its own only (a long univariate history
   is often better than a short coupled one, with half the coefficients). Each
   coupling climbs the orders until :data:`PATIENCE` orders in a row improve none of
   its axes.
3. Each axis (and delay) keeps the candidate with the lowest held-back error; that
   predictor is refitted on the whole training series.

A long, crowded spectrum (mains harmonics, close pairs of lines) needs hundreds of
lags: on the shipped telemetry and on the crowded generator of the tests the chosen
orders reach 128-512. What makes that cheap is that every candidate's normal
equations are blocks of one Gram matrix of the lagged series per block, built without
the lagged matrix (:func:`_lag_gram`: one FFT cross-correlation per axis pair, then
the Toeplitz-like recursion down the diagonals), and the held-back errors come from
the held block's Gram matrix as quadratic forms (recomputed in the time domain
where they cancel to rounding). The ridge grid's solves of one order are independent:
they run on one BLAS thread each, several at a time in threads of ttlqg's own
(:mod:`ttlqg._threads`). ``make bench`` times it (``bench_identify.py``): on the verdict's
80 s head at 1 kHz, delays 1 and 2, 2.4-2.6 s on a slow 2-core VM (3.4 s with the solves
in sequence on OpenBLAS's threads; 4.9 s against 21.8 s with two other processes running),
where the PSD fit of the same series took 5.8 s, against 0.06 s for the AIC-chosen order
of at most 64 lags it replaced.

``order="aic"`` (Akaike's criterion on the training residuals,
:math:`N \ln\det\hat\Sigma_p + 2 p m^2`, over the same grid with ten rows per
coefficient) and a fixed integer order remain for comparison: both are weaker
yardsticks on short records with crowded spectra.

This module fits and scores predictors; it holds no controller. The controller that
commands the opposite of a prediction, :class:`ttlqg.Predictive`, is in
:mod:`ttlqg.predictive` (the adjective: what a controller is).
"""

from __future__ import annotations

import contextlib
import itertools
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from ._threads import map_in_own_threads, own_threads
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

MAX_AR_ORDER = 512
"""Default cap on the predictor's order (lags per axis)."""

RIDGE_ORDERS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512)
"""History lengths (lags per axis) a validated predictor chooses among: about 1.5x apart, so
that the chosen order is within 25% of the best while the cost stays that of a few fits."""

RIDGE_STRENGTHS = (0.0, 1e-6, 1e-4, 1e-2)
"""Ridge strengths, relative to the normal matrix's mean diagonal, it chooses among."""

ROWS_PER_COEFFICIENT = 3
"""Fewest fitted rows per coefficient a validated candidate may have (fewer: it is not scored).
The validation, not this bound, decides how long a history the data supports."""

MIN_HELD_ROWS = 20
"""Fewest held-back rows a validated fit is scored on."""

_PARALLEL_UNKNOWNS = 96
"""Unknowns from which a validated fit's solves are spread over threads (smaller ones cost less than a hand-off)."""

PATIENCE = 3
"""Orders of the grid in a row (a factor of about 3.4 in length) that must bring no
improvement before a validated fit stops trying longer histories of one structure."""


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
    prediction is one ``valid`` convolution instead: direct for short predictors, by FFT
    for long ones (hundreds of lags), where the direct sum would cost ``n * order``.
    """
    n_samples, n_axes = centred.shape
    n_rows = n_samples - order - delay + 1
    target = centred[order - 1 + delay : order - 1 + delay + n_rows]
    errors = np.array(target, dtype=float, copy=True)
    taps = coefficients.reshape(order, n_axes, n_axes)  # [lag, from axis, to axis]
    if order > 64:
        size = 1 << int(np.ceil(np.log2(n_samples + order)))
        signal = np.fft.rfft(centred, size, axis=0)  # [frequency, from axis]
        filters = np.fft.rfft(taps, size, axis=0)  # [frequency, from axis, to axis]
        predicted = np.fft.irfft(np.einsum("fa,fab->fb", signal, filters), size, axis=0)
        return errors - predicted[order - 1 : order - 1 + n_rows]
    for source in range(n_axes):
        for axis in range(n_axes):
            errors[:, axis] -= np.convolve(centred[:, source], taps[:, source, axis], mode="valid")[:n_rows]
    return errors


def _lagged_products(
    centred: NDArray, order: int, delays: list[int]
) -> tuple[NDArray, list[NDArray], list[NDArray], int]:
    """Gram matrix ``X^T X``, and ``X^T T_d``, ``T_d^T T_d`` per delay, of :func:`lagged_regression`.

    All blocks of one :func:`_lag_gram` (the lagged matrix is never built). The rows are
    those the longest delay allows, shared by every delay. Returns the products and the
    row count.
    """
    n_axes, longest = centred.shape[1], max(delays)
    n_rows = centred.shape[0] - order - longest + 1
    gram = _lag_gram(centred, longest + order, longest, order - 1, order - 1 + n_rows)
    regressors = slice(longest * n_axes, None)
    blocks = [slice((longest - d) * n_axes, (longest - d + 1) * n_axes) for d in delays]
    crosses = [gram[regressors, target] for target in blocks]
    energies = [gram[target, target] for target in blocks]
    return gram[regressors, regressors], crosses, energies, n_rows


def _fft_correlations(long: NDArray, short: NDArray) -> NDArray:
    """``r[k, a, b] = sum_n long[n + k, b] * short[n, a]`` for ``k = 0 .. len(long) - len(short)``.

    Every axis pair's ``valid`` cross-correlation from one FFT per column (numpy's: the
    controllers that import this module run in real-time processes, which need not load
    scipy.signal).
    """
    n_long, n_short = long.shape[0], short.shape[0]
    size = 1 << int(np.ceil(np.log2(n_long + n_short)))
    spectrum_long = np.fft.rfft(long, size, axis=0)
    spectrum_short = np.conj(np.fft.rfft(short, size, axis=0))
    products = spectrum_long[:, None, :] * spectrum_short[:, :, None]  # [frequency, a, b]
    return np.fft.irfft(products, size, axis=0)[: n_long - n_short + 1]


def _lag_gram(centred: NDArray, n_columns: int, lead: int, first: int, stop: int) -> NDArray:
    """Gram matrix of the lagged columns of a series over a range of rows, without building them.

    Column ``c = 0 .. n_columns - 1`` of axis ``a`` holds ``centred[t + lead - c, a]`` for
    the rows ``t = first .. stop - 1``; the matrix is indexed ``c * n_axes + a`` (lag-major,
    as :func:`lagged_regression`). Its first block row is one cross-correlation per axis
    pair; every other entry follows down its diagonal, since moving both columns one lag
    on moves the sum one row back: ``G[c, c'] = G[c - 1, c' - 1] + u u'^T - w w'^T`` with
    the sample entering (``t = first - 1``) and the one leaving (``t = stop - 1``). The
    cost is ``O(n log n + n_columns^2)`` per axis pair instead of ``O(n n_columns^2)``.
    """
    n_axes = centred.shape[1]
    if first + lead - (n_columns - 1) < 0 or stop - 1 + lead > centred.shape[0] - 1 or stop <= first:
        raise ShapeError(f"rows {first}..{stop - 1} with {n_columns} columns need samples outside the series")
    k = n_columns * n_axes
    if stop - first <= n_columns:  # a few rows (a fold's edge): the lagged rows themselves cost less
        rows = centred[np.arange(first + lead, stop + lead)[:, None] - np.arange(n_columns)[None, :]].reshape(-1, k)
        return rows.T @ rows
    gram = np.empty((k, k))
    newest = centred[first + lead : stop + lead]
    window = centred[first + lead - (n_columns - 1) : stop + lead]
    correlations = _fft_correlations(window, newest)[::-1]  # [c', a, b]: sum_t x_a[t + lead] x_b[t + lead - c']
    gram[:n_axes] = correlations.transpose(1, 0, 2).reshape(n_axes, k)
    gram[:, :n_axes] = gram[:n_axes].T
    entering = centred[first - 1 + lead - np.arange(n_columns - 1)].reshape(-1)  # u[c] for c = 0 .. K - 2
    leaving = centred[stop - 1 + lead - np.arange(n_columns - 1)].reshape(-1)
    for c in range(1, n_columns):
        rows = slice(c * n_axes, (c + 1) * n_axes)
        above = slice((c - 1) * n_axes, c * n_axes)
        gram[rows, n_axes:] = (
            gram[above, :-n_axes]
            + np.outer(entering[above], entering)
            - np.outer(leaving[above], leaving)
        )
    return gram


@dataclass(frozen=True)
class _Candidate:
    """One predictor structure the validation scores: coupled across the axes or one axis alone."""

    order: int
    ridge: float
    axis: int | None  # None: every axis's lags predict each axis


def _validated_fit(
    data: NDArray,
    delays: list[int],
    fraction: float,
    orders: list[int],
    ridges: list[float],
    validation: float,
    *,
    in_threads: bool = True,
) -> list[ARPredictor]:
    """Per axis and delay, the order, ridge and coupling that predict held-back blocks best (module docstring).

    The ridge grid's factorisations run on BLAS's one thread each, several at a time in
    threads of our own (:mod:`ttlqg._threads`: on a machine shared with other work,
    OpenBLAS's own threads cost several times what they save). ``in_threads=False``:
    one after another on BLAS's own threads, as before that module (what
    ``benchmarks/bench_identify.py`` compares); the predictors are the same.
    """
    with own_threads() if in_threads else contextlib.nullcontext():
        return _validated_fit_in(data, delays, fraction, orders, ridges, validation, in_threads)


def _validated_fit_in(
    data: NDArray,
    delays: list[int],
    fraction: float,
    orders: list[int],
    ridges: list[float],
    validation: float,
    in_threads: bool,
) -> list[ARPredictor]:
    n_samples, n_axes = data.shape
    lead = max(delays)
    extra = 1 if fraction else 0
    n_folds = max(2, round(1.0 / validation))

    def fitted_rows(p: int) -> int:  # rows left to fit when one block (and the rows aimed into it) is held back
        return int((n_samples - lead - (p + extra - 1)) * (1.0 - 1.0 / n_folds)) - lead

    usable = [p for p in orders if fitted_rows(p) >= ROWS_PER_COEFFICIENT * p]
    held_rows = (n_samples - lead - (orders[0] + extra - 1)) // n_folds
    if not usable or held_rows < MIN_HELD_ROWS:
        p = orders[0]
        needed = (ROWS_PER_COEFFICIENT * p + lead) / (1.0 - 1.0 / n_folds) + lead + p + extra
        needed = max(needed, n_folds * MIN_HELD_ROWS + lead + p + extra)
        raise ShapeError(
            f"train must have at least {int(np.ceil(needed))} samples for order {p}, delay {lead} "
            f"(a validated predictor), got {n_samples}"
        )
    mean = data.mean(axis=0)
    centred = data - mean
    targets = [(lead - d) * n_axes + a for d in delays for a in range(n_axes)]  # [delay-major, axis]

    # Blocks of rows, the same for every order; the first starts where the shortest order can,
    # so that each order fits on every row it can use (order p's first row is p + extra - 1).
    stop = n_samples - lead
    bounds = np.linspace(usable[0] + extra - 1, stop, n_folds + 1).round().astype(int)
    usable = [p for p in usable if bounds[1] - (p + extra - 1) >= MIN_HELD_ROWS]
    widest = lead + usable[-1] + extra
    later = [_lag_gram(centred, widest, lead, a, b) for a, b in itertools.pairwise(bounds[1:])]
    aimed = [_lag_gram(centred, widest, lead, b - lead, b) for b in bounds[2:-1]]

    def folds(p: int) -> tuple[NDArray, list[NDArray], list[NDArray], list[int], list[int]]:
        """Order ``p``'s Gram matrices: of all its rows, of each block, of the rest of each block; the bounds.

        The later blocks' are the leading blocks of the widest order's; only the first block
        (which starts at order ``p``'s first row) is order ``p``'s own. A row just before a
        held block aims at a target inside it: it is left out of that fold's fit.
        """
        k = (lead + p + extra) * n_axes
        first = p + extra - 1
        own = [first] + [int(b) for b in bounds[1:]]
        held = [_lag_gram(centred, lead + p + extra, lead, first, own[1])] + [g[:k, :k] for g in later]
        whole = sum(held[1:], held[0].copy())
        edge = _lag_gram(centred, lead + p + extra, lead, max(first, own[1] - lead), own[1])
        fits = [whole - held[0], whole - held[1] - edge] + [
            whole - h - g[:k, :k] for h, g in zip(held[2:], aimed, strict=True)
        ]
        return whole, held, fits, [b - a for a, b in itertools.pairwise(own)], own

    def system(gram: NDArray, candidate: _Candidate, columns: list[int]) -> tuple[NDArray, NDArray, NDArray]:
        """Normal matrix, right-hand sides and target energies of one structure (blended when fractional)."""
        lags = np.arange(lead, lead + candidate.order + extra)
        axes = range(n_axes) if candidate.axis is None else (candidate.axis,)
        index = (lags[:, None] * n_axes + np.array(axes)[None, :]).reshape(-1)
        block, right = gram[np.ix_(index, index)], gram[np.ix_(index, columns)]
        if extra:
            blend = _blend_matrix(candidate.order, fraction, len(axes))
            block, right = blend.T @ block @ blend, blend.T @ right
        return block, right, gram[columns, columns]

    def solve(block: NDArray, right: NDArray, ridge: float) -> NDArray | None:
        scale = float(np.trace(block)) / block.shape[0]
        system_matrix = block + ridge * scale * np.eye(block.shape[0]) if ridge > 0 else block
        try:
            factor = np.linalg.cholesky(system_matrix)
            theta = scipy.linalg.cho_solve((factor, True), right, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        return theta if np.all(np.isfinite(theta)) else None

    structures: list[tuple[int | None, list[int]]] = [(None, list(range(len(targets))))]
    if n_axes > 1:
        structures += [(a, [i for i, t in enumerate(targets) if t % n_axes == a]) for a in range(n_axes)]
    best_error = np.full(len(targets), np.inf)
    best: list[_Candidate | None] = [None] * len(targets)
    # Each structure climbs the grid until PATIENCE orders in a row improve none of its targets.
    own_best = {axis: np.full(len(which), np.inf) for axis, which in structures}
    stale = dict.fromkeys(own_best, 0)
    for p in usable:
        active = [(axis, which) for axis, which in structures if stale[axis] < PATIENCE]
        if not active:
            break
        whole, held, fits, n_held, bounds = folds(p)
        for axis, which in active:
            if axis is None and fitted_rows(p) < ROWS_PER_COEFFICIENT * p * n_axes:
                stale[axis] = PATIENCE
                continue
            columns = [targets[i] for i in which]
            improved = False
            systems = [system(fit, _Candidate(p, 0.0, axis), columns)[:2] for fit in fits]
            scored = [system(h, _Candidate(p, 0.0, axis), columns) for h in held]
            # Every (ridge, fold) solve is independent: spread over our own threads when large.
            tasks = [(block, right, ridge) for ridge in ridges for block, right in systems]
            if in_threads and systems[0][0].shape[0] >= _PARALLEL_UNKNOWNS:
                solutions = map_in_own_threads(lambda task: solve(*task), tasks)
            else:
                solutions = [solve(*task) for task in tasks]
            for r, ridge in enumerate(ridges):
                candidate = _Candidate(p, ridge, axis)
                error = np.zeros(len(which))
                for fold, (theta, (held_block, held_right, held_energy)) in enumerate(
                    zip(solutions[r * n_folds : (r + 1) * n_folds], scored, strict=True)
                ):
                    if theta is None:
                        error[:] = np.inf
                        break
                    quadratic = np.einsum("ij,ij->j", theta, held_block @ theta)
                    part = held_energy - 2.0 * np.einsum("ij,ij->j", theta, held_right) + quadratic
                    # The quadratic form cancels to rounding where the error is far below the signal (a
                    # noiseless line, a huge ill-conditioned fit): there the errors are computed as they are.
                    rounding = 1e-12 * (held_energy + np.abs(theta).sum(axis=0) ** 2 * np.abs(held_block).max())
                    for j in np.flatnonzero(part < 10.0 * rounding):
                        part[j] = _held_error(centred, (bounds[fold], bounds[fold + 1]), lead,
                                              delays[which[j] // n_axes], theta[:, j], candidate, fraction,
                                              which[j] % n_axes)  # fmt: skip
                    error += np.maximum(part, 0.0)
                error /= sum(n_held)
                improved |= bool(np.any(error < own_best[axis]))
                own_best[axis] = np.minimum(own_best[axis], error)
                for j, i in enumerate(which):
                    if error[j] < best_error[i]:
                        best_error[i], best[i] = float(error[j]), candidate
            stale[axis] = 0 if improved else stale[axis] + 1
    for i, candidate in enumerate(best):  # every candidate singular: least squares on the smallest
        best[i] = candidate or _Candidate(usable[0], max(ridges), None)
    # Refit each chosen structure on the whole of train, then lay the columns out as one coupled predictor.
    refitted: dict[int, NDArray] = {}
    for candidate in set(best):
        assert candidate is not None
        which = [i for i, chosen in enumerate(best) if chosen == candidate]
        whole = folds(candidate.order)[0]
        block, right, _ = system(whole, candidate, [targets[i] for i in which])
        theta = solve(block, right, candidate.ridge)
        if theta is None:
            theta = np.linalg.lstsq(block, right, rcond=None)[0]
        refitted.update({i: theta[:, j] for j, i in enumerate(which)})
    predictors = []
    for di, d in enumerate(delays):
        indices = range(di * n_axes, (di + 1) * n_axes)
        order = max(best[i].order for i in indices)  # type: ignore[union-attr]
        coefficients = np.zeros((order * n_axes, n_axes))
        for a, i in enumerate(indices):
            candidate = best[i]
            assert candidate is not None
            _place(coefficients, refitted[i], candidate, a)
        predictors.append(ARPredictor(coefficients, mean, int(order), d, best_error[list(indices)].copy(), fraction))
    return predictors


def _place(coefficients: NDArray, theta: NDArray, candidate: _Candidate, axis: int) -> None:
    """Write one structure's coefficients for target ``axis`` into a coupled, lag-major matrix (zeros stay)."""
    n_axes = coefficients.shape[1]
    if candidate.axis is None:  # every axis's lags, lag-major as theta is
        coefficients[: candidate.order * n_axes, axis] = theta
    else:  # one source axis: its rows of each lag
        coefficients[candidate.axis : candidate.order * n_axes : n_axes, axis] = theta


def _held_error(
    centred: NDArray,
    rows: tuple[int, int],
    lead: int,
    delay: int,
    theta: NDArray,
    candidate: _Candidate,
    fraction: float,
    axis: int,
) -> float:
    """Sum of squared errors over the rows ``rows`` of one axis's predictor, computed in the time domain."""
    n_axes = centred.shape[1]
    coefficients = np.zeros((candidate.order * n_axes, n_axes))
    _place(coefficients, theta, candidate, axis)
    order = candidate.order
    if fraction:
        coefficients, order = _blend(coefficients, fraction, n_axes), order + 1
    first, stop = rows
    segment = centred[first - (order - 1) : stop + delay]
    errors = _prediction_errors(segment, coefficients, order, delay)[:, axis]
    return float(np.sum(errors**2))


def fit_ar_predictor(
    train: ArrayLike, delay: int, *, order: int | str = "validated", max_order: int = MAX_AR_ORDER
) -> ARPredictor:
    """Fit a ``delay``-step AR predictor (module docstring).

    Parameters
    ----------
    train : array_like, shape (n_samples,) or (n_samples, n_axes)
        Training series, in units.
    delay : int
        Prediction horizon ``d >= 1`` in frames.
    order : int, "validated" or "aic", optional
        ``"validated"`` (default): per axis, the order (of :data:`RIDGE_ORDERS`), the
        ridge and the coupling that predict held-back blocks of ``train`` best, refitted
        on all of it (:func:`fit_ridge_predictor`); ``"aic"``: the coupled least-squares
        order of the same grid that minimises Akaike's criterion on the training
        residuals, with ten training rows per coefficient; an integer: that order, by
        least squares.
    max_order : int, optional
        Largest order ``"validated"`` and ``"aic"`` consider. Default :data:`MAX_AR_ORDER`.

    Returns
    -------
    ARPredictor
        ``training_variance`` is the held-back error when validated, the training
        residuals' otherwise.
    """
    return fit_ar_predictors(train, (delay,), order=order, max_order=max_order)[0]


def fit_ar_predictors(
    train: ArrayLike, delays: tuple[int, ...], *, order: int | str = "validated", max_order: int = MAX_AR_ORDER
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
        if order not in ("validated", "aic"):
            raise ParameterError(f"order must be a positive integer, 'validated' or 'aic', got {order!r}")
        cap = check.count(max_order, "max_order", minimum=1)
        grid = [p for p in RIDGE_ORDERS if p <= cap] + ([cap] if cap not in RIDGE_ORDERS else [])
        if order == "validated":
            return _validated_fit(data, horizons, 0.0, *_grid(tuple(grid), RIDGE_STRENGTHS, 0.25))
        orders = [p for p in grid if n_samples - p - longest + 1 >= 10 * p * n_axes] or [1]
    else:
        orders = [check.count(order, "order", minimum=1)]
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
    train: ArrayLike, test: ArrayLike, delay: int, *, order: int | str = "validated", max_order: int = MAX_AR_ORDER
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


def fit_ridge_predictor(
    train: ArrayLike,
    delay: float,
    *,
    orders: tuple[int, ...] = RIDGE_ORDERS,
    strengths: tuple[float, ...] = RIDGE_STRENGTHS,
    validation: float = 0.25,
) -> ARPredictor:
    """The validated ``delay``-step predictor (module docstring): the best linear predictor ``train`` supports.

    For each axis, the history length, the ridge strength and the coupling (every
    axis's lags, or the axis's own) are those whose predictors, each fitted with one
    block of ``train`` held back, predict the held-back blocks best (blocked
    cross-validation in time: ``1 / validation`` blocks). The chosen predictors are
    then fitted on all of ``train``.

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
        Share of ``train`` held back at a time (one block of ``round(1 / validation)``).
        Default 0.25.

    Returns
    -------
    ARPredictor
        ``order`` is the longest chosen history (the other axes' coefficients padded
        with zeros); ``training_variance`` is the chosen predictors' error on the
        held-back blocks (mean square, units squared).

    Raises
    ------
    ShapeError
        When ``train`` is too short for the shortest candidate (three fitted rows per
        coefficient and :data:`MIN_HELD_ROWS` held back).
    """
    horizon = check.real_scalar(delay, "delay")
    if horizon < 1:
        raise ParameterError(f"delay must be >= 1 frame, got {delay!r}")
    d, fraction = split_delay(horizon)
    data = check.as_series(train, "train", min_length=2)
    return _validated_fit(data, [d], fraction, *_grid(orders, strengths, validation))[0]


def _grid(orders: tuple[int, ...], strengths: tuple[float, ...], validation: float) -> tuple[list, list, float]:
    """The candidate orders and ridges, sorted, and the validation share, checked."""
    validation = check.real_scalar(validation, "validation")
    if not 0.05 <= validation <= 0.5:
        raise ParameterError(f"validation must be in [0.05, 0.5], got {validation:g}")
    candidates = sorted({check.count(p, "orders", minimum=1) for p in orders})
    ridges = sorted({check.positive(r, "strengths", allow_zero=True) for r in strengths})
    if not candidates or not ridges:
        raise ParameterError("orders and strengths must each hold at least one value")
    return candidates, ridges, validation
